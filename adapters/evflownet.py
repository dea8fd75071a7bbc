"""EV-FlowNet (Zhu et al., RSS 2018): an encoder-decoder predicting optical flow at four
scales from a 4-channel count/timestamp image; our own implementation of the paper's design.

Sizes (``base=64``): encoder 4 x (3x3 conv, stride 2) 64-128-256-512, two residual blocks of
512, decoder 4 x (concat skip, nearest x2 upsample, 3x3 conv) 256-128-64-32, each followed by
a 1x1 flow head whose output (``tanh * max_flow``) is concatenated into the next stage.
~14 M parameters at base 64; ``base`` scales every width (CPU presets use 16).

Losses: :func:`photometric_loss` (self-supervised: warp the next frame onto the previous by
the flow, Charbonnier photometric + 8-neighbour Charbonnier smoothness, all scales) and
:func:`epe_loss` (supervised end-point error when GT flow exists).
"""
from __future__ import annotations

from typing import List, Optional, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["EVFlowNet", "charbonnier", "photometric_loss", "smoothness_loss", "epe_loss", "warp"]


NORMS = ("batch", "group", "none")


def _norm_kind(norm: Union[bool, str]) -> str:
    """``True`` -> ``"batch"`` (EV-FlowNet's), ``False`` -> ``"none"``; names pass through."""
    kind = {True: "batch", False: "none"}.get(norm, norm) if isinstance(norm, bool) else norm
    if kind not in NORMS:
        raise ValueError(f"norm={norm!r} must be True, False or one of {', '.join(NORMS)}")
    return kind


def _norm_layer(kind: str, c: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(c)
    # GroupNorm: per-sample statistics, the same in training and evaluation (no running
    # statistics, no dependence on what else is in the batch); groups of >= 4 channels, <= 8 groups
    return nn.GroupNorm(max(1, min(8, c // 4)), c)


def _conv(cin: int, cout: int, stride: int = 1, norm: Union[bool, str] = True) -> nn.Sequential:
    kind = _norm_kind(norm)
    layers: List[nn.Module] = [nn.Conv2d(cin, cout, 3, stride, 1, bias=kind == "none")]
    if kind != "none":
        layers.append(_norm_layer(kind, cout))
    layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class _Residual(nn.Module):
    def __init__(self, c: int, norm: Union[bool, str]) -> None:
        super().__init__()
        self.a, self.b = _conv(c, c, norm=norm), nn.Conv2d(c, c, 3, 1, 1)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(x + self.b(self.a(x)))


class EVFlowNet(nn.Module):
    """``forward(x [B, C_in, H, W]) -> list of 4 flows [B, 2, H/8..H, W/8..W]`` (finest last), in
    pixels of each scale's resolution scaled to full-resolution pixels (the finest is the answer).

    H and W must be multiples of 16. ``norm``: ``True`` / ``"batch"`` (BatchNorm after every
    3x3 conv but the residual blocks' second), ``"group"`` (GroupNorm there instead) or
    ``False`` / ``"none"``.
    """

    input_conv = "enc.0.0"

    def __init__(self, in_channels: int = 4, base: int = 64, max_flow: float = 256.0, norm: Union[bool, str] = True) -> None:
        super().__init__()
        _norm_kind(norm)  # refuse an unknown name before building anything
        w = [base, 2 * base, 4 * base, 8 * base]
        self.enc = nn.ModuleList([_conv(in_channels, w[0], 2, norm), _conv(w[0], w[1], 2, norm), _conv(w[1], w[2], 2, norm), _conv(w[2], w[3], 2, norm)])
        self.res = nn.Sequential(_Residual(w[3], norm), _Residual(w[3], norm))
        dec_out = [w[2], w[1], w[0], max(w[0] // 2, 2)]
        skips = [w[3], w[2], w[1], w[0]]
        self.dec = nn.ModuleList()
        self.heads = nn.ModuleList()
        c_prev = w[3]
        for i in range(4):
            self.dec.append(_conv(c_prev + skips[i], dec_out[i], 1, norm))
            head = nn.Conv2d(dec_out[i], 2, 1)
            nn.init.normal_(head.weight, std=1e-3)  # start near zero flow
            nn.init.zeros_(head.bias)
            self.heads.append(head)
            c_prev = dec_out[i] + 2
        self.max_flow = max_flow

    def forward(self, x: Tensor) -> List[Tensor]:
        if x.shape[-1] % 16 or x.shape[-2] % 16:
            raise ValueError(f"EV-FlowNet needs H and W divisible by 16, got {tuple(x.shape[-2:])}; crop the input")
        skips = []
        for e in self.enc:
            x = e(x)
            skips.append(x)
        x = self.res(x)
        flows = []
        for i in range(4):
            x = torch.cat([x, skips[3 - i]], 1)
            x = F.interpolate(x, scale_factor=2, mode="nearest")
            x = self.dec[i](x)
            f = torch.tanh(self.heads[i](x)) * self.max_flow
            flows.append(f)
            x = torch.cat([x, f], 1)
        return flows


def charbonnier(x: Tensor, alpha: float = 0.45, eps: float = 1e-3) -> Tensor:
    return (x * x + eps * eps) ** alpha


def warp(img: Tensor, flow: Tensor) -> Tensor:
    """Sample ``img [B, C, H, W]`` at ``x + flow(x)`` (bilinear, border padding)."""
    b, _, h, w = img.shape
    ys, xs = torch.meshgrid(torch.arange(h, device=img.device, dtype=img.dtype), torch.arange(w, device=img.device, dtype=img.dtype), indexing="ij")
    gx = (xs + flow[:, 0]) / max(w - 1, 1) * 2 - 1
    gy = (ys + flow[:, 1]) / max(h - 1, 1) * 2 - 1
    return F.grid_sample(img, torch.stack([gx, gy], -1), mode="bilinear", padding_mode="border", align_corners=True)


def smoothness_loss(flow: Tensor) -> Tensor:
    """Charbonnier of flow differences to the 8 neighbours (4 unique directions)."""
    d = [flow[..., :, 1:] - flow[..., :, :-1], flow[..., 1:, :] - flow[..., :-1, :],
         flow[..., 1:, 1:] - flow[..., :-1, :-1], flow[..., 1:, :-1] - flow[..., :-1, 1:]]
    return sum(charbonnier(x).mean() for x in d) / 4


def photometric_loss(flows: List[Tensor], prev: Tensor, nxt: Tensor, smooth_weight: float = 0.5) -> Tensor:
    """EV-FlowNet's self-supervised loss over all scales; frames ``[B, 1, H, W]`` in [0, 1]."""
    full = prev.shape[-1]
    total = prev.new_zeros(())
    for f in flows:
        s = f.shape[-1] / full
        p = F.interpolate(prev, size=f.shape[-2:], mode="bilinear", align_corners=False) if s != 1 else prev
        n = F.interpolate(nxt, size=f.shape[-2:], mode="bilinear", align_corners=False) if s != 1 else nxt
        fs = f * s  # flows are in full-resolution pixels
        total = total + charbonnier(warp(n, fs) - p).mean() + smooth_weight * smoothness_loss(fs)
    return total


def epe_loss(flows: List[Tensor], gt: Tensor, valid: Optional[Tensor] = None) -> Tensor:
    """Mean end-point error over all scales against GT ``[B, 2, H, W]`` (full-resolution pixels);
    ``valid [B, 1, H, W]`` masks pixels without GT."""
    total = gt.new_zeros(())
    for f in flows:
        g = F.interpolate(gt, size=f.shape[-2:], mode="area") if f.shape[-2:] != gt.shape[-2:] else gt
        e = (f - g).norm(dim=1, keepdim=True)
        if valid is not None:
            v = F.interpolate(valid.float(), size=f.shape[-2:], mode="area") if f.shape[-2:] != valid.shape[-2:] else valid.float()
            total = total + (e * v).sum() / v.sum().clamp_min(1.0)
        else:
            total = total + e.mean()
    return total / len(flows)
