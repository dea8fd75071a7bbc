"""EST (Gehrig et al., ICCV 2019): end-to-end learned event representation + ResNet-34;
our own code following the paper.

* :class:`QuantizationLayer`: per sample, t is normalised to [0, 1]; for each of ``C`` bins
  ``i`` an event contributes ``t * k(t - i / (C - 1))`` to bin ``i`` of its polarity, where
  ``k`` is an MLP 1-30-30-1 (LeakyReLU 0.1). The MLP is *constructed* (not fitted) to equal
  the trilinear kernel ``max(0, 1 - (C - 1)|t|)`` exactly on [-1, 1] at initialisation;
  training then changes it. Output ``[B, 2 * C, H, W]`` (polarity-major: negative bins, then
  positive), built with int64 flat indices (the original used float32 and misplaced events
  on large grids).
* :func:`est_classifier`: torchvision ResNet-34 (random init; never a download), ``conv1``
  taking the representation's channels, ``fc`` to the classes, input resized to
  ``input_size`` (224 in the paper). ``weights=PATH`` loads a local ImageNet state dict
  (all layers but conv1 and fc).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ep2t import EventBatch
from ep2t.tensorize import normalized_time

__all__ = ["KernelMLP", "QuantizationLayer", "est_classifier", "ResizedResNet", "quantize_reference"]


class KernelMLP(nn.Module):
    """``k: [..] -> [..]``, an MLP 1-30-30-1 with LeakyReLU(0.1) equal to the trilinear kernel of ``bins`` at init."""

    def __init__(self, bins: int = 9, hidden: int = 30, seed: int = 0) -> None:
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(1, hidden), nn.Linear(hidden, hidden), nn.Linear(hidden, 1)
        self.act = nn.LeakyReLU(0.1)
        g = torch.Generator().manual_seed(seed)
        a, h = float(bins - 1), 1.0 / (bins - 1)
        with torch.no_grad():
            for lin in (self.l1, self.l2, self.l3):
                lin.weight.normal_(0, 0.1, generator=g)
                lin.bias.zero_()
            # layer 1, units 0-2: z_j = t + b_j with b = (h, 0, -h)
            b1 = torch.tensor([h, 0.0, -h])
            self.l1.weight[:3, 0] = 1.0
            self.l1.bias[:3] = b1
            # tri(t) = a relu(t + h) - 2a relu(t) + a relu(t - h) >= 0 on [-1, 1], so leaky(tri) = tri;
            # with relu(z) = (leaky(z) - 0.1 z) / 0.9 and coefficients summing to 0, the t terms cancel
            coef = torch.tensor([a, -2 * a, a]) / 0.9
            self.l2.weight[0].zero_()
            self.l2.weight[0, :3] = coef
            self.l2.bias[0] = (-0.1 * coef * b1).sum()
            self.l3.weight.zero_()
            self.l3.weight[0, 0] = 1.0
            self.l3.bias.zero_()

    def forward(self, t: Tensor) -> Tensor:
        x = self.act(self.l1(t.unsqueeze(-1)))
        x = self.act(self.l2(x))
        return self.l3(x).squeeze(-1)


class QuantizationLayer(nn.Module):
    """``EventBatch -> [B, 2 * bins, H, W]`` (see the module docstring); differentiable in the kernel."""

    def __init__(self, bins: int = 9) -> None:
        super().__init__()
        if bins < 2:
            raise ValueError("bins must be >= 2")
        self.bins, self.out_channels = bins, 2 * bins
        self.kernel = KernelMLP(bins)

    def forward(self, batch: EventBatch) -> Tensor:
        b, n = batch.mask.shape
        h, w, c = batch.height, batch.width, self.bins
        tn = normalized_time(batch)  # [B, N]
        centres = torch.linspace(0, 1, c, device=tn.device, dtype=tn.dtype)
        val = tn[..., None] * self.kernel(tn[..., None] - centres)  # [B, N, C]
        val = val * batch.mask[..., None].to(val.dtype)
        pol = (batch.p > 0).long()
        pix = batch.y.long() * w + batch.x.long()
        base = (torch.arange(b, device=tn.device)[:, None] * 2 + pol) * c  # [B, N]
        idx = ((base[..., None] + torch.arange(c, device=tn.device)) * (h * w) + pix[..., None])  # int64 [B, N, C]
        out = val.new_zeros(b * 2 * c * h * w).index_add(0, idx.flatten(), val.flatten())
        return out.view(b, 2 * c, h, w)


def quantize_reference(batch: EventBatch, kernel, bins: int) -> Tensor:
    """Per-event Python loop version of :class:`QuantizationLayer` (for tests)."""
    b = batch.batch_size
    out = torch.zeros(b, 2 * bins, batch.height, batch.width, dtype=torch.float64)
    tn = normalized_time(batch).double()
    for i in range(b):
        for j in range(batch.max_events):
            if not batch.mask[i, j]:
                continue
            x, y, p = int(batch.x[i, j]), int(batch.y[i, j]), int(batch.p[i, j] > 0)
            for k in range(bins):
                t = float(tn[i, j])
                kv = float(kernel(torch.tensor([t - k / (bins - 1)], dtype=torch.float32))[0])
                out[i, p * bins + k, y, x] += t * kv
    return out.float()


class ResizedResNet(nn.Module):
    """Resize to ``input_size`` then a torchvision ResNet; ``input_conv`` names its conv1."""

    input_conv = "net.conv1"

    def __init__(self, net: nn.Module, input_size: int) -> None:
        super().__init__()
        self.net, self.input_size = net, input_size

    def forward(self, x: Tensor) -> Tensor:
        if x.shape[-2:] != (self.input_size, self.input_size):
            x = F.interpolate(x, size=(self.input_size, self.input_size), mode="bilinear", align_corners=False)
        return self.net(x)


def est_classifier(in_channels: int, num_classes: int, input_size: int = 224, weights: Optional[str] = None, width: int = 64) -> ResizedResNet:
    """ResNet-34 (``width=64``; smaller for CPU presets) with ``conv1: in_channels -> width``."""
    from torchvision.models import resnet34
    from torchvision.models.resnet import BasicBlock, ResNet

    net = resnet34(weights=None, num_classes=num_classes) if width == 64 else _narrow_resnet34(BasicBlock, ResNet, width, num_classes)
    if weights is not None:
        p = Path(weights)
        if not p.is_file():
            raise FileNotFoundError(f"ResNet-34 weights file not found: {p} (a torchvision resnet34 state dict; nothing is downloaded)")
        sd = {k: v for k, v in torch.load(p, map_location="cpu", weights_only=True).items() if not k.startswith(("conv1.", "fc."))}
        missing, unexpected = net.load_state_dict(sd, strict=False)
        if unexpected or any(not k.startswith(("conv1.", "fc.")) for k in missing):
            raise ValueError(f"{p}: not a ResNet-34 state dict (missing {missing[:3]}, unexpected {unexpected[:3]})")
    net.conv1 = nn.Conv2d(in_channels, net.conv1.out_channels, 7, 2, 3, bias=False)
    return ResizedResNet(net, input_size)


def _narrow_resnet34(block, resnet_cls, width: int, num_classes: int) -> nn.Module:
    """ResNet-34's layout [3, 4, 6, 3] with every width scaled by ``width / 64`` (CPU presets)."""
    net = resnet_cls(block, [3, 4, 6, 3], num_classes=num_classes, width_per_group=64)
    # rebuild with narrower planes: torchvision's ResNet takes its widths from inplanes=64,
    # so construct layers by hand at the requested scale
    s = width / 64
    net.inplanes = width
    net.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
    net.bn1 = nn.BatchNorm2d(width)
    net.layer1 = net._make_layer(block, int(64 * s), 3)
    net.layer2 = net._make_layer(block, int(128 * s), 4, stride=2)
    net.layer3 = net._make_layer(block, int(256 * s), 6, stride=2)
    net.layer4 = net._make_layer(block, int(512 * s), 3, stride=2)
    net.fc = nn.Linear(int(512 * s), num_classes)
    return net
