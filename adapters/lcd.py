"""LCD (Pham et al., AAAI 2020): retrieval-based 2D-3D registration, with EP2T plugged in.

* :class:`PatchNet`: a conv encoder (k4 s2, BN, ReLU) from a C-channel grid to a
  D-dim L2-normalised descriptor, and a mirrored transposed-conv decoder that
  reconstructs the grid (C = 1 grayscale, 13 E-Statistic, 77 EP2T). Grids are resized to
  ``size`` x ``size`` (adaptive average pooling) first. The decoder output is linear, not
  a sigmoid, because EP2T and E-Statistic channels are signed.
* :class:`PointNetAE`: shared MLP 64-64 | 64-128-1024, max-pool, FC to D (L2-normalised);
  decoder FC D->1024->1024->N*3. Input: point patches normalised to the unit sphere.
* :func:`lcd_loss`: MSE(2D reconstruction) + Chamfer(3D reconstruction) + triplet loss
  (margin 0.2, squared distances; every margin-violating negative in the batch, or the
  hardest only) between the two descriptor sets; other views of the same place
  (:func:`same_place_mask`) are not negatives.
* :class:`PointFeatureEncoder`: the "EP2T w/o TR" 2D side: EP2T point features, max-pool
  over events, linear to D (no tensorisation, no decoder).
"""
from __future__ import annotations

from typing import Dict, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tasks.core.seeding import independent


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 4, 2, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


def _up(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.ConvTranspose2d(c_in, c_out, 4, 2, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class PatchNet(nn.Module):
    """``forward(grid [B, C, H, W]) -> (descriptor [B, D], reconstruction [B, C, size, size], target)``."""

    def __init__(self, in_channels: int, dim: int = 256, size: int = 64, width: int = 32) -> None:
        super().__init__()
        if size % 16:
            raise ValueError(f"size must be a multiple of 16, got {size}")
        self.size = size
        w = [width, width * 2, width * 4, width * 8]
        # the layers whose shape depends on in_channels draw from a stream of their own, so
        # every other layer starts identical whatever the representation (A/B pairs)
        with independent():
            first, last = _block(in_channels, w[0]), nn.ConvTranspose2d(w[0], in_channels, 4, 2, 1)
        self.encoder = nn.Sequential(first, _block(w[0], w[1]), _block(w[1], w[2]), _block(w[2], w[3]),
                                     nn.Conv2d(w[3], dim, size // 16))
        self.decoder = nn.Sequential(nn.ConvTranspose2d(dim, w[3], size // 16), nn.BatchNorm2d(w[3]), nn.ReLU(inplace=True),
                                     _up(w[3], w[2]), _up(w[2], w[1]), _up(w[1], w[0]), last)

    def resize(self, grid: Tensor) -> Tensor:
        """``grid`` ``[B, C, H, W]`` pooled to ``[B, C, size, size]`` (adaptive average pooling).

        A contiguous grid already at that size is returned as it is: the pool's output would
        equal it to the bit (each output pixel the mean of one input pixel, its gradient the
        output's) and the CPU kernel costs about as much as PatchNet's first layer on a
        77-channel EP2T grid. Any other grid (another size, or another memory layout, which
        the pool's output keeps and a convolution's kernel, hence its last bits, depends on)
        is pooled as before."""
        if grid.shape[-2:] == (self.size, self.size) and grid.is_contiguous():
            return grid
        return F.adaptive_avg_pool2d(grid, self.size)

    def shared_parameters(self):
        """``(name, tensor)`` of the parameters whose shape does not depend on ``in_channels``."""
        return [(n, p) for n, p in self.named_parameters() if not n.startswith(("encoder.0.0.", "decoder.6."))]

    def forward(self, grid: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        x = self.resize(grid)
        z = self.encoder(x)
        return F.normalize(z.flatten(1), dim=1), self.decoder(z), x


class PointNetAE(nn.Module):
    """``forward(points [B, N, 3]) -> (descriptor [B, D], reconstruction [B, N_out, 3])``."""

    def __init__(self, dim: int = 256, n_out: int = 1024) -> None:
        super().__init__()
        self.n_out = n_out
        self.mlp1 = nn.Sequential(nn.Conv1d(3, 64, 1), nn.BatchNorm1d(64), nn.ReLU(True), nn.Conv1d(64, 64, 1), nn.BatchNorm1d(64), nn.ReLU(True))
        self.mlp2 = nn.Sequential(nn.Conv1d(64, 64, 1), nn.BatchNorm1d(64), nn.ReLU(True), nn.Conv1d(64, 128, 1), nn.BatchNorm1d(128), nn.ReLU(True),
                                  nn.Conv1d(128, 1024, 1), nn.BatchNorm1d(1024), nn.ReLU(True))
        self.fc = nn.Linear(1024, dim)
        self.decoder = nn.Sequential(nn.Linear(dim, 1024), nn.ReLU(True), nn.Linear(1024, 1024), nn.ReLU(True), nn.Linear(1024, n_out * 3))

    def forward(self, points: Tensor) -> Tuple[Tensor, Tensor]:
        z = self._code(points)
        return F.normalize(z, dim=1), self.decoder(z).view(-1, self.n_out, 3)

    def encode(self, points: Tensor) -> Tensor:
        """The descriptor ``[B, D]`` alone (``forward``'s first output, without the decoder)."""
        return F.normalize(self._code(points), dim=1)

    def _code(self, points: Tensor) -> Tensor:
        return self.fc(self.mlp2(self.mlp1(points.transpose(1, 2))).amax(dim=2))


class PointFeatureEncoder(nn.Module):
    """EP2T w/o TR: ``forward(point_features [B, N, C], mask [B, N]) -> descriptor [B, D]``."""

    def __init__(self, in_channels: int, dim: int = 256) -> None:
        super().__init__()
        self.fc = nn.Linear(in_channels, dim)

    def forward(self, feats: Tensor, mask: Tensor) -> Tensor:
        neg = torch.finfo(feats.dtype).min
        pooled = feats.masked_fill(~mask.unsqueeze(-1), neg).amax(dim=1)
        pooled = torch.where(mask.any(1, keepdim=True), pooled, torch.zeros_like(pooled))
        return F.normalize(self.fc(pooled), dim=1)


def normalise_points(points: Tensor) -> Tensor:
    """Centre each patch ``[B, N, 3]`` and scale it into the unit sphere."""
    c = points - points.mean(dim=1, keepdim=True)
    return c / c.norm(dim=2).amax(dim=1).clamp_min(1e-6)[:, None, None]


def chamfer(a: Tensor, b: Tensor) -> Tensor:
    """Symmetric Chamfer distance (mean squared nearest-neighbour distance), ``[B, N, 3]`` x ``[B, M, 3]``."""
    d = torch.cdist(a, b) ** 2
    return d.amin(2).mean() + d.amin(1).mean()


def triplet_loss(d2d: Tensor, d3d: Tensor, margin: float = 0.2, same_place: Optional[Tensor] = None,
                 mining: str = "all") -> Tensor:
    """Triplet loss on squared distances between 2D and 3D descriptors; positives are
    matching rows, negatives the other rows, in both directions (2D anchor -> 3D, 3D anchor
    -> 2D).

    ``mining``: ``"hardest"`` takes each anchor's hardest negative in the batch;
    ``"all"`` averages the hinge over every (anchor, negative) pair that still violates the
    margin ("batch all", Hermans et al. 2017). Hardest-only mining can settle in a
    collapsed embedding, every descriptor nearly the same vector, where the loss stays at
    about the margin (Schroff et al. 2015 report the same); batch-all keeps a gradient
    from every violating pair.

    ``same_place`` ``[B, B]`` bool marks pairs that are *not* negatives although they are
    different samples: views of the same place (e.g. two flights past one spot, or
    overlapping windows), whose retrieval counts as correct. Without it the hardest
    "negative" is often such a view and the loss pushes apart what should match. An
    anchor with no true negative left contributes nothing.
    """
    if mining not in ("hardest", "all"):
        raise ValueError(f"mining={mining!r} must be 'hardest' or 'all'")
    dist = torch.cdist(d2d, d3d) ** 2  # [B, B]
    pos = dist.diagonal()
    b = dist.shape[0]
    excluded = torch.eye(b, device=dist.device, dtype=torch.bool)
    if same_place is not None:
        if same_place.shape != (b, b):
            raise ValueError(f"same_place must be [{b}, {b}], got {tuple(same_place.shape)}")
        excluded = excluded | same_place.to(dist.device, torch.bool)
    if mining == "all":
        # rows: 2D anchor i against 3D negative j; columns: 3D anchor j against 2D negative i
        hinge = torch.cat([F.relu(pos[:, None] - dist + margin)[~excluded], F.relu(pos[None, :] - dist + margin)[~excluded]])
        active = hinge > 0
        return hinge[active].mean() if active.any() else dist.new_zeros(()) * dist.sum()
    off = dist.masked_fill(excluded, float("inf"))
    terms = []
    for hard in (off.amin(dim=1), off.amin(dim=0)):  # 2D anchors, then 3D anchors
        valid = torch.isfinite(hard)
        terms.append(F.relu(pos - hard + margin)[valid])
    t = torch.cat(terms)
    return t.mean() if t.numel() else dist.new_zeros(()) * dist.sum()


def same_place_mask(T_cw: Tensor, te_thr: float = 0.5, re_thr: float = 5.0) -> Tensor:
    """``[B, B]`` bool: pairs of world->camera poses ``[B, 4, 4]`` within ``te_thr`` m
    (camera centres) and ``re_thr`` degrees (geodesic), i.e. where retrieving one for the
    other would count as a success; the diagonal is True."""
    T = T_cw.double()
    R, t = T[:, :3, :3], T[:, :3, 3]
    C = -(R.transpose(1, 2) @ t.unsqueeze(-1)).squeeze(-1)  # camera centres
    te = torch.cdist(C, C)
    cos = ((torch.einsum("aji,bjk->abik", R, R).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    re = torch.rad2deg(torch.arccos(cos))
    return (te < te_thr) & (re < re_thr)


def lcd_loss(desc2d: Tensor, desc3d: Tensor, recon2d: Optional[Tensor], target2d: Optional[Tensor],
             recon3d: Tensor, points: Tensor, margin: float = 0.2, same_place: Optional[Tensor] = None,
             mining: str = "all") -> Dict[str, Tensor]:
    """The LCD objective; returns the terms and their sum under ``"loss"``
    (``same_place``, ``mining``: see :func:`triplet_loss`)."""
    out = {"triplet": triplet_loss(desc2d, desc3d, margin, same_place, mining), "chamfer": chamfer(recon3d, points)}
    # the target is the input grid, detached: a learned tensoriser (EP2T) must not lower this term by shrinking its own output
    out["recon2d"] = F.mse_loss(recon2d, target2d.detach()) if recon2d is not None else desc2d.new_zeros(())
    out["loss"] = out["triplet"] + out["chamfer"] + out["recon2d"]
    return out
