"""DeepI2P with a grid representation: the model, its batches (scene points with frustum and
cell labels) and its training on the shared engine."""
from __future__ import annotations

from typing import Dict, List, Optional

import numpy as np
import torch
from torch import nn

from adapters.deepi2p.network import DeepI2PNet, deepi2p_loss
from adapters.deepi2p.solver import cell_labels
from adapters.inject import Injected
from tasks.core.seeding import init_digest, seeded
from ep2t import EP2T

from tasks.experiments.registration.inputs import row_input
from tasks.experiments.registration.lcd import collate_lcd
from tasks.experiments.registration.profile import DEEPI2P_REPS, Profile


CELL_GRID = (8, 8)


class _Resized(nn.Module):
    """A row input whose grid is resized (bilinear) to ``size x size``: DeepI2P reads the
    same grid size whatever the representation."""

    def __init__(self, inp: nn.Module, size: int) -> None:
        super().__init__()
        self.inp, self.size = inp, size

    def forward(self, batch: Dict) -> torch.Tensor:
        return nn.functional.interpolate(self.inp(batch), size=(self.size, self.size), mode="bilinear", align_corners=False)


class DeepI2PModel(nn.Module):
    """The row's input representation (``inputs.row_input``) -> grid resized to ``prof.patch``
    -> DeepI2P network, as ``adapters.inject.Injected(row input, DeepI2PNet)``."""

    def __init__(self, rep: str, prof: Profile, frozen_ep2t: Optional[nn.Module] = None, seed: int = 0) -> None:
        """``frozen_ep2t``: an already trained EP2T (the LCD one) used as a fixed tensoriser
        (no gradients, kept in eval mode); ``None`` trains a new EP2T jointly (the paper).
        ``init_sha256["backbone"]``: the initial network without its input convolution, the
        same for every representation."""
        super().__init__()

        if rep not in DEEPI2P_REPS:
            raise ValueError(f"DeepI2P takes a grid representation, one of {DEEPI2P_REPS}")
        self.rep = rep
        inp = row_input(rep, prof, seed, frozen_ep2t if rep == "ep2t" else None)
        self.ep2t_frozen = bool(getattr(inp, "frozen", False))
        with seeded(seed, "backbone"):  # its input convolution draws from a stream of its own
            net = DeepI2PNet(inp.out_channels, CELL_GRID, width=16, fusion=prof.deepi2p_fusion, point_features=prof.deepi2p_point_features)
        self.model = Injected(_Resized(inp, prof.patch), net)
        self.init_sha256 = {"backbone": init_digest((n, p) for n, p in net.named_parameters()
                                                    if n != f"image.{net.image.input_conv}.weight")}

    @property
    def net(self) -> DeepI2PNet:
        return self.model.backbone

    @property
    def ep2t(self) -> Optional[nn.Module]:
        """The row's EP2T (``None`` for grayscale and E-Statistic)."""
        t = self.model.native.inp.tensoriser
        return t if isinstance(t, EP2T) else None

    def forward(self, b: Dict):
        return self.model(b, b["scene_n"])


def _scene_labels(b: Dict, items: List[Dict], prof: Profile) -> None:
    """Add ``scene_n`` (points relative to the prior / radius), ``inside`` and ``cell`` labels to a batch."""
    if "scene_points" not in items[0]:
        raise ValueError("this E2P cache has no scene_points (DeepI2P needs map points inside and outside the frustum); "
                         "rebuild it with python -m tasks e2p-build, or use --frameworks lcd")
    pts = np.stack([it["scene_points"] for it in items]).astype(np.float64)
    prior = np.stack([it["scene_prior"] for it in items]).astype(np.float64)
    labels = [scene_labels_of(it) for it in items]
    b["scene_n"] = torch.from_numpy(((pts - prior[:, None]) / prof.scene_radius).astype(np.float32))
    b["inside"] = torch.from_numpy(np.stack([l[0] for l in labels]))
    b["cell"] = torch.from_numpy(np.stack([np.maximum(l[1], 0) for l in labels]).astype(np.int64))


def scene_labels_of(it: Dict):
    """GT ``(inside [P], cell [P])`` of one sample's scene points."""

    crop = it["frame"].shape[0]
    return cell_labels(it["scene_points"].astype(np.float64), it["T_cw"].astype(np.float64), it["K"].astype(np.float64), crop, crop, CELL_GRID)


def collate_deepi2p(prof: Profile):
    def fn(items: List[Dict]) -> Dict:
        b = collate_lcd(items, prof.grid)
        _scene_labels(b, items, prof)
        return b

    return fn


def deepi2p_step(ctx, b, alpha: Optional[float] = 0.5) -> Dict[str, float]:
    """One training step; ``alpha``: the focal weight of the inside class (``None``: balanced)."""
    with ctx.autocast():
        fr, cells = ctx.models["deepi2p"](b)
    loss = deepi2p_loss(fr.float(), cells.float(), b["inside"], b["cell"], alpha)
    ctx.backward_step(loss, "deepi2p")
    acc = (fr.argmax(-1).bool() == b["inside"]).float().mean().item()
    return {"loss": loss.item(), "frustum_acc": acc}
