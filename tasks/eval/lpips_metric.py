"""LPIPS (Zhang et al. 2018, ``lpips`` package, AlexNet) without any download.

The ``lpips`` package ships its linear calibration layers, but its AlexNet backbone comes
from torchvision's ImageNet weights, which torchvision would download. We build LPIPS with
a random backbone (``pnet_rand=True``: no download) and then load the ImageNet AlexNet
weights from a local file: ``--lpips-weights PATH`` or torchvision's file in the torch hub
cache (``<torch.hub.get_dir()>/checkpoints/alexnet-owt-*.pth``). Without such a file LPIPS
is *unavailable* and says why; a random backbone is never reported as LPIPS.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional, Tuple

import torch

__all__ = ["find_alexnet_weights", "make_lpips"]


def find_alexnet_weights(path: Optional[Path] = None) -> Tuple[Optional[Path], str]:
    if path is not None:
        p = Path(path)
        return (p, "") if p.is_file() else (None, f"--lpips-weights {p}: file not found")
    ckpt_dir = Path(torch.hub.get_dir()) / "checkpoints"
    found = sorted(ckpt_dir.glob("alexnet-owt-*.pth")) if ckpt_dir.is_dir() else []
    if found:
        return found[0], ""
    return None, (f"no ImageNet AlexNet weights: none in {ckpt_dir} (alexnet-owt-*.pth) and no --lpips-weights PATH given; "
                  "LPIPS is not computed with a random backbone")


def make_lpips(path: Optional[Path] = None, device: str = "cpu") -> Tuple[Optional[Callable], str]:
    """``(fn, "")`` with ``fn(pred, target) -> [B]`` on ``[B, 1, H, W]`` images in [0, 1], or ``(None, reason)``."""
    weights, why = find_alexnet_weights(path)
    if weights is None:
        return None, why
    try:
        import lpips
    except ImportError as e:  # pragma: no cover - lpips is a dependency
        return None, f"the lpips package cannot be imported ({e})"
    import warnings

    # Built with nothing pretrained (pretrained=False: no linear layers loaded; pnet_rand=True:
    # torchvision alexnet(weights=None)), then filled from two local files: lpips' linear
    # layers, which ship inside the package, and the backbone from ``weights``. No code path
    # here can reach the network.
    lin = Path(lpips.__file__).parent / "weights" / "v0.1" / "alex.pth"
    if not lin.is_file():
        return None, f"the lpips package lacks its linear-layer weights ({lin})"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # torchvision's deprecation note for pretrained=False
        model = lpips.LPIPS(net="alex", pretrained=False, pnet_rand=True, verbose=False)
    lin_sd = torch.load(lin, map_location="cpu", weights_only=True)
    # ``lin0..lin4`` are the layers; ``lins.*`` names the same modules again, and the
    # scaling layer's constants are set in the constructor
    missing = [k for k in model.state_dict() if k.startswith("lin") and not k.startswith("lins.") and k not in lin_sd]
    if missing:
        return None, f"{lin}: not lpips' linear-layer weights (missing {missing[0]})"
    model.load_state_dict(lin_sd, strict=False)  # the backbone's keys are not in this file
    sd = torch.load(weights, map_location="cpu", weights_only=True)
    # lpips keeps torchvision's AlexNet feature layers in slices named by their original index
    mapped = {}
    for name in model.net.state_dict():
        _, idx, kind = name.split(".")
        key = f"features.{idx}.{kind}"
        if key not in sd:
            return None, f"{weights}: not a torchvision AlexNet state dict (missing {key})"
        mapped[name] = sd[key]
    model.net.load_state_dict(mapped)
    model = model.to(device).eval()

    @torch.no_grad()
    def fn(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        p = (pred.clamp(0, 1) * 2 - 1).expand(-1, 3, -1, -1)
        t = (target.clamp(0, 1) * 2 - 1).expand(-1, 3, -1, -1)
        return model(p.to(device), t.to(device)).flatten()

    return fn, ""
