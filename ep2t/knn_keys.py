"""Distances and the packed (distance, index) keys shared by every k-nearest-neighbour search.

A key is one int64: the float32 bits of a non-negative distance in the high 32 bits (they
order like the float) and the candidate's index in the low 32 bits. Sorting keys therefore
orders by distance with ties by the lower index: a total order, so every search (dense,
bucketed, static) returns the same neighbours whatever the sort or the device.
"""
from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

__all__ = ["KNN_IMPLS", "check_impl", "SENTINEL", "LOW32", "weighted_sq_dist", "weighted_sq_dist_", "sq_dist", "pack_keys", "unpack_keys", "finish_knn"]

KNN_IMPLS = ("fast", "dense")  # every search's implementations: the fast path and its dense reference
SENTINEL = torch.iinfo(torch.int64).max  # "no candidate": larger than every real key
LOW32 = (1 << 32) - 1


def check_impl(impl: str) -> None:
    """Refuse an unknown search implementation, naming the known ones."""
    if impl not in KNN_IMPLS:
        raise ValueError(f"impl={impl!r} must be one of {KNN_IMPLS}")


def weighted_sq_dist(a: Tensor, b: Tensor, w_space: float, w_time: float) -> Tensor:
    """``w_space * (dx^2 + dy^2) / 2 + w_time * dt^2`` over the last axis (x, y, t).

    Every implementation calls this one function on the same coordinates, so their
    distances agree bit for bit.
    """
    d = a - b
    dx, dy, dt = d.unbind(-1)
    return w_space * ((dx * dx + dy * dy) * 0.5) + w_time * (dt * dt)


def weighted_sq_dist_(dx: Tensor, dy: Tensor, dt: Tensor, w_space: float, w_time: float) -> Tensor:
    """:func:`weighted_sq_dist` from the coordinate differences, computed in place on them
    (all three are overwritten; the result is ``dx``). The same float32 operations in the
    same order, so the same bits, without the temporaries."""
    dx.mul_(dx)
    dt.mul_(dt).mul_(w_time)
    return dx.add_(dy.mul_(dy)).mul_(0.5).mul_(w_space).add_(dt)


def sq_dist(a: Tensor, b: Tensor) -> Tensor:
    """Plain squared Euclidean distance over the last axis (x, y, t)."""
    d = a - b
    dx, dy, dt = d.unbind(-1)
    return dx * dx + dy * dy + dt * dt


def pack_keys(dist: Tensor, index: Tensor) -> Tensor:
    """int64 key ordering by (distance, index); ``dist`` float32 >= 0, ``index`` < 2**32."""
    bits = dist.to(torch.float32).contiguous().view(torch.int32).to(torch.int64)
    return (bits << 32) | index.to(torch.int64)


def unpack_keys(key: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """(index int64, distance float32, found bool) from keys; the sentinel is 'not found'."""
    found = key != SENTINEL
    index = torch.where(found, key & LOW32, torch.zeros_like(key))
    bits = torch.where(found, key >> 32, torch.full_like(key, 0x7F800000))  # +inf
    dist = bits.to(torch.int32).view(torch.float32)
    return index, dist, found


def finish_knn(idx: Tensor, dist: Tensor, found: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """Slots without a neighbour point at the nearest one (slot 0), or 0 when none exists."""
    idx = torch.where(found, idx, idx[..., :1].expand_as(idx))
    return idx, dist, found
