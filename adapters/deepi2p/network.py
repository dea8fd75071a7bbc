"""DeepI2P (Li & Lee, CVPR 2021): image-to-point-cloud registration by classification; our
own compact implementation of the design (the pose stage is :mod:`adapters.deepi2p.solver`).

* :class:`GridEncoder`: a ResNet-style CNN on the C-channel grid (1 grayscale, 13
  E-Statistic, 77 EP2T) giving feature maps at strides 16 and 32 and a global vector.
* :class:`PointEncoder`: per-point shared MLP on :func:`point_features` of (xyz - prior) /
  radius (coordinates plus range and azimuth; ``features="xyz"``: the coordinates alone), a
  max-pooled global feature concatenated
  back to every point, a second shared MLP (a PointNet with global context; the paper uses
  an SO-Net-style hierarchy).
* Fusion (``fusion="film"``): the image's global vector modulates every point feature (FiLM:
  a per-channel scale and shift computed from it), then each point attends over the
  stride-16 image cells (dot-product attention, point feature as the query), and the
  attended image feature, the image's global vector and the point feature are concatenated.
  ``fusion="concat"`` leaves out the modulation: the image's global feature is only
  concatenated into the point branch, as in the paper's network. The multiplicative form
  lets "which directions are in view" depend on the image directly.
* Heads, per point: in-frustum logits (2; :func:`focal_loss`, gamma 2, the inside class
  weighted ``alpha``) and coarse image-cell logits (``grid[0] * grid[1]``; cross-entropy on
  inside points only).

Which fusion, point features and ``alpha`` the registration benchmark uses are fields of its
profile (``tasks.experiments.registration.profile``), chosen there on the validation flight.

Labels come from projecting the points with the GT pose and intrinsics
(:func:`adapters.deepi2p.solver.cell_labels`); the predicted labels go to
:func:`adapters.deepi2p.solver.solve_pose`.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tasks.core.seeding import independent

__all__ = ["GridEncoder", "point_features", "POINT_FEATURES", "FUSIONS", "PointEncoder", "DeepI2PNet", "focal_loss", "deepi2p_loss", "select_inside"]


def _block(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class GridEncoder(nn.Module):
    """``x [B, C, H, W] -> (f16 [B, 4w, H/16, W/16], f32 [B, 8w, H/32, W/32], g [B, 8w])``."""

    input_conv = "stem.0"

    def __init__(self, in_channels: int, width: int = 32) -> None:
        super().__init__()
        with independent():  # its shape depends on the representation: see tasks.core.seeding
            conv = nn.Conv2d(in_channels, width, 3, 2, 1, bias=False)
        self.stem = nn.Sequential(conv, nn.BatchNorm2d(width), nn.ReLU(inplace=True))
        self.s4, self.s8 = _block(width, width, 2), _block(width, 2 * width, 2)
        self.s16, self.s32 = _block(2 * width, 4 * width, 2), _block(4 * width, 8 * width, 2)
        self.channels = (4 * width, 8 * width)

    def forward(self, x: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        if x.shape[-1] % 32 or x.shape[-2] % 32:
            raise ValueError(f"GridEncoder needs H, W divisible by 32, got {tuple(x.shape[-2:])}")
        f16 = self.s16(self.s8(self.s4(self.stem(x))))
        f32 = self.s32(f16)
        return f16, f32, f32.mean((2, 3))


def point_features(pts: Tensor, eps: float = 1e-3) -> Tensor:
    """``pts [..., 3]`` (relative to the camera's position prior, z up) -> ``[..., 7]``: x, y, z,
    horizontal range, cos and sin of the azimuth, 3D range.

    Whether a point is in the frustum is, at a known position, a function of its direction
    (azimuth against the heading, elevation against the pitch), so the direction is given
    explicitly: from raw xyz alone a small MLP has to learn the angle itself."""
    r_h = pts[..., :2].norm(dim=-1, keepdim=True).clamp_min(eps)
    return torch.cat([pts, r_h, pts[..., :2] / r_h, pts.norm(dim=-1, keepdim=True)], -1)


POINT_FEATURES = ("direction", "xyz")
FUSIONS = ("film", "concat")


class PointEncoder(nn.Module):
    """``points [B, P, 3] -> (per-point [B, P, c], global [B, c])``. ``features``: "direction"
    (:func:`point_features`, 7 per point) or "xyz" (the 3 coordinates)."""

    def __init__(self, c: int = 128, features: str = "direction") -> None:
        super().__init__()
        if features not in POINT_FEATURES:
            raise ValueError(f"features={features!r} must be one of {POINT_FEATURES}")
        self.features = features
        self.mlp1 = nn.Sequential(nn.Linear(7 if features == "direction" else 3, 64), nn.ReLU(), nn.Linear(64, c), nn.ReLU())
        self.mlp2 = nn.Sequential(nn.Linear(2 * c, c), nn.ReLU(), nn.Linear(c, c), nn.ReLU())

    def forward(self, pts: Tensor) -> Tuple[Tensor, Tensor]:
        f = self.mlp1(point_features(pts) if self.features == "direction" else pts)
        g = f.amax(1)
        f = self.mlp2(torch.cat([f, g[:, None].expand_as(f)], -1))
        return f, f.amax(1)


class DeepI2PNet(nn.Module):
    """``forward(grid [B, C, H, W], points [B, P, 3] normalised) -> (frustum [B, P, 2], cells [B, P, gx*gy])``."""

    def __init__(self, in_channels: int, grid: Tuple[int, int] = (8, 8), width: int = 32, point_c: int = 128,
                 fusion: str = "film", point_features: str = "direction") -> None:
        super().__init__()
        if fusion not in FUSIONS:
            raise ValueError(f"fusion={fusion!r} must be one of {FUSIONS}")
        self.image = GridEncoder(in_channels, width)
        self.points = PointEncoder(point_c, point_features)
        c16, c32 = self.image.channels
        # image global vector -> (scale, shift) of the point features; absent under "concat"
        self.film = nn.Linear(c32, 2 * point_c) if fusion == "film" else None
        self.q = nn.Linear(point_c, c16)
        self.head = nn.Sequential(nn.Linear(point_c + c16 + c32 + point_c, 256), nn.ReLU(), nn.Linear(256, 128), nn.ReLU())
        self.frustum = nn.Linear(128, 2)
        self.cells = nn.Linear(128, grid[0] * grid[1])
        self.grid = grid

    def forward(self, x: Tensor, pts: Tensor) -> Tuple[Tensor, Tensor]:
        f16, _, g_img = self.image(x)
        fp, g_pts = self.points(pts)
        if self.film is not None:
            scale, shift = self.film(g_img)[:, None].chunk(2, -1)  # [B, 1, point_c] each
            fp = fp * (1 + scale) + shift
        keys = f16.flatten(2).transpose(1, 2)  # [B, cells16, c16]
        attn = torch.softmax(self.q(fp) @ keys.transpose(1, 2) / keys.shape[-1] ** 0.5, -1)  # [B, P, cells16]
        fused = torch.cat([fp, attn @ keys, g_img[:, None].expand(-1, fp.shape[1], -1), g_pts[:, None].expand_as(fp)], -1)
        h = self.head(fused)
        return self.frustum(h), self.cells(h)


def focal_loss(logits: Tensor, labels: Tensor, alpha: float = 0.5, gamma: float = 2.0) -> Tensor:
    """Binary focal loss over ``logits [..., 2]`` and bool/int ``labels [...]``."""
    logp = F.log_softmax(logits, -1)
    lp = logp.gather(-1, labels.long()[..., None]).squeeze(-1)
    w = torch.where(labels.bool(), torch.full_like(lp, alpha), torch.full_like(lp, 1 - alpha))
    return (-w * (1 - lp.exp()) ** gamma * lp).mean()


def deepi2p_loss(frustum: Tensor, cells: Tensor, inside: Tensor, cell_idx: Tensor, alpha: Optional[float] = 0.5) -> Tensor:
    """Focal loss on the frustum labels + cross-entropy of the cell on inside points.

    ``alpha`` is the weight of the "inside" class; ``None`` uses the batch's outside fraction,
    clamped to [0.5, 0.95] (only ~10 % of a scene's points lie in the frustum, and with
    alpha = 0.5 a short training run can settle on "everything outside"). The registration
    benchmark's choice is its profile's ``deepi2p_alpha``.
    """
    if alpha is None:
        alpha = float((1 - inside.float().mean()).clamp(0.5, 0.95))
    loss = focal_loss(frustum, inside, alpha)
    if inside.any():
        loss = loss + F.cross_entropy(cells[inside], cell_idx[inside])
    return loss


def select_inside(p_inside: Tensor, min_fraction: float = 0.05) -> Tensor:
    """Points the solver treats as inside: ``p_inside [B, P]`` >= 0.5, or, where fewer than
    ``min_fraction`` of a sample's points pass, its ``ceil(min_fraction * P)`` most likely
    points (a ranking is informative even when a weak classifier is never confident).
    Returns bool ``[B, P]``."""
    chosen = p_inside >= 0.5
    k = max(1, math.ceil(min_fraction * p_inside.shape[1]))
    top = torch.zeros_like(chosen).scatter_(1, p_inside.topk(k, dim=1).indices, True)
    few = chosen.sum(1, keepdim=True) < k
    return torch.where(few, top, chosen)
