"""Exact k-nearest-centre search for every event (Feature Propagation).

:func:`event_centre_knn`: for every event the ``k`` nearest centres of a
:class:`~ep2t.centres.CentreGrid` under the plain squared Euclidean distance in normalised
space, ties by index (the ordering of :mod:`ep2t.knn_keys`). ``impl="dense"`` is the obviously
correct reference (every distance, a stable sort); ``impl="fast"`` searches per-axis
candidates on the product grid and gives bit-identical results.
"""
from __future__ import annotations

import math
from typing import Tuple

import torch
from torch import Tensor

from .centres import CentreGrid
from .knn_keys import LOW32, SENTINEL, check_impl, pack_keys, sq_dist, unpack_keys

__all__ = ["event_centre_knn"]


def event_centre_knn(
    points: Tensor, grid: CentreGrid, k: int, impl: str = "fast", chunk: int = 8192
) -> Tuple[Tensor, Tensor]:
    """The ``k`` nearest centres of every event (squared Euclidean, normalised space).

    Args:
        points: float32 ``[B, N, 3]``; grid: the centre grid; k: ``1 <= k <= M``.
        impl: ``"fast"`` (per-axis candidates on the product grid, see below) or
            ``"dense"`` (all ``N x M`` distances and a stable full sort).
    Returns:
        ``idx`` int64 ``[B, N, k]`` centre indices, nearest first; ``d2`` float32 ``[B, N, k]``.
    """
    check_impl(impl)
    m = grid.num_centres
    if not 1 <= k <= m:
        raise ValueError(f"k must be in [1, {m}] (the number of centres), got {k}")
    points = points.float()
    centres = grid.coords(points.device, points.dtype)
    b, n, _ = points.shape
    flat = points.reshape(-1, 3)
    if impl == "dense":
        d = sq_dist(flat[:, None, :], centres[None, :, :])  # [B*N, M]
        d2, idx = torch.sort(d, dim=-1, stable=True)
        return idx[:, :k].reshape(b, n, k), d2[:, :k].reshape(b, n, k)
    keys = torch.empty(flat.shape[0], k, dtype=torch.int64, device=points.device)
    for s in range(0, flat.shape[0], chunk):
        keys[s : s + chunk] = _grid_event_keys(flat[s : s + chunk], grid, centres, k)
    idx, d2, _ = unpack_keys(keys)
    return idx.reshape(b, n, k), d2.reshape(b, n, k)


def _axis_runs(coord: Tensor, axis: Tensor, lo: Tensor, length: int):
    """Index runs ``lo .. lo + length - 1`` (clipped) along one sorted axis.

    Returns the indices ``[P, length]``, their validity, and the gap from ``coord`` to the
    nearest axis value *outside* the run (``inf`` where the run reaches the axis end).
    """
    n = axis.shape[0]
    idx = lo[:, None] + torch.arange(length, device=coord.device)
    valid = idx < n
    idx = idx.clamp_max(n - 1)
    hi = (lo + length - 1).clamp_max(n - 1)
    inf = torch.full_like(coord, math.inf)
    below = torch.where(lo > 0, coord - axis[(lo - 1).clamp_min(0)], inf)
    above = torch.where(hi < n - 1, axis[(hi + 1).clamp_max(n - 1)] - coord, inf)
    return idx, valid, torch.minimum(below, above).clamp_min(0)


def _box_keys(p: Tensor, grid: CentreGrid, centres: Tensor, runs, k: int):
    """k smallest keys over the product of per-axis runs, and whether that box is exact."""
    nx, ny, _ = grid.shape
    (ix, vx, gx), (iy, vy, gy), (it, vt, gt) = runs
    cidx = (it[:, :, None, None] * ny + iy[:, None, :, None]) * nx + ix[:, None, None, :]
    valid = vt[:, :, None, None] & vy[:, None, :, None] & vx[:, None, None, :]
    cidx, valid = cidx.reshape(p.shape[0], -1), valid.reshape(p.shape[0], -1)
    d = sq_dist(p[:, None, :], centres[cidx])
    key = pack_keys(d, cidx).masked_fill(~valid, SENTINEL)
    top = torch.topk(key, k, dim=1, largest=False, sorted=True).values
    # anything outside the box is farther than its smallest per-axis gap
    bound = torch.minimum(torch.minimum(gx * gx, gy * gy), gt * gt)
    _, dk, found = unpack_keys(top[:, k - 1])
    exact = found & ((dk < bound * (1 - 1e-5)) | torch.isinf(bound))
    return top, dk, exact


def _grid_event_keys(p: Tensor, grid: CentreGrid, centres: Tensor, k: int) -> Tensor:
    """Exact k nearest centres of points ``p`` [P, 3] on the product grid.

    Pass 1 searches the box formed by the k nearest values of each axis (k^3 centres;
    it holds at least k centres, so its k-th distance bounds the true one). Where the
    box might miss a closer centre (its k-th distance is not below the gap to the box's
    outside), pass 2 searches the box of every axis value within that bound: anything
    outside it is strictly farther than k centres inside, whatever the rounding.
    """
    axes = grid.axes(p.device, p.dtype)
    runs = []
    for a, ax in enumerate(axes):
        n = ax.shape[0]
        kk = min(k, n)
        i = torch.searchsorted(ax, p[:, a].contiguous())
        # the k nearest of a sorted axis are a contiguous run inside [i - k, i + k)
        lo = (i - kk).clamp(0, max(n - 2 * kk, 0))
        cand = lo[:, None] + torch.arange(min(2 * kk, n), device=p.device)
        top = torch.topk(pack_keys((p[:, a, None] - ax[cand]) ** 2, cand), kk, dim=1, largest=False).values
        runs.append(_axis_runs(p[:, a], ax, (top & LOW32).amin(1), kk))
    top, dk, exact = _box_keys(p, grid, centres, runs, k)
    if bool(exact.all()):
        return top
    bad = torch.nonzero(~exact).squeeze(1)
    pb = p[bad]
    r = dk[bad].sqrt() * (1 + 1e-5) + 1e-7
    runs = []
    for a, ax in enumerate(axes):
        lo = torch.searchsorted(ax, (pb[:, a] - r).contiguous())
        hi = torch.searchsorted(ax, (pb[:, a] + r).contiguous(), right=True)
        length = max(int((hi - lo).max()), 1)
        runs.append(_axis_runs(pb[:, a], ax, lo, length))
    top2, _, _ = _box_keys(pb, grid, centres, runs, k)
    top[bad] = top2
    return top
