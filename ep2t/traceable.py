"""Static-shape paths for ``torch.compile(fullgraph=True)`` and ``torch.export``.

The eager fast paths compact and bucket events with data-dependent shapes (``nonzero``,
``bincount``, boolean indexing) and branch on tensor values (``bool(mask.all())``); a
compiler cannot trace either without a graph break or a guard on the data. While
:func:`tracing` is true, EP2T swaps each of them for an equivalent whose shapes depend only
on the input's shape:

* :func:`centre_knn_static` and :func:`event_centre_knn_static`: exact k-nearest-neighbour
  searches as a ``topk`` over packed (distance, index) keys, chunked over the (fixed)
  centres. They return what the dense references return, bit for bit.
* masked reductions as multiplications by the mask (see ``MaskedBatchNorm`` and the
  tensorisers), equal to the eager ones up to float32 rounding.

Nothing here validates values (that needs the host): validate inputs eagerly, for example
with ``EventBatch.from_*``, before handing them to a compiled or exported model.
"""
from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

from .knn_keys import SENTINEL, finish_knn, pack_keys, sq_dist, unpack_keys, weighted_sq_dist

__all__ = ["tracing", "centre_knn_static", "event_centre_knn_static"]


def tracing() -> bool:
    """True while ``torch.compile`` or ``torch.export`` traces the caller."""
    compiler = getattr(torch, "compiler", None)
    for name in ("is_compiling", "is_exporting"):
        fn = getattr(compiler, name, None)
        if fn is not None and fn():
            return True
    return False


def _smallest(key: Tensor, k: int) -> Tensor:
    """The ``k`` smallest keys along the last axis, ascending; sentinel-padded when the axis
    is shorter than ``k`` (the padding keeps the shape static for any event count)."""
    pad = key.new_full((*key.shape[:-1], k), SENTINEL)
    return torch.topk(torch.cat([key, pad], -1), k, dim=-1, largest=False, sorted=True).values


def centre_knn_static(points: Tensor, mask: Tensor, centres: Tensor, k: int, w_space: float, w_time: float,
                      chunk: int = 256) -> Tuple[Tensor, Tensor, Tensor]:
    """:func:`ep2t.neighbors.centre_knn` with static shapes: ``(idx, dist, found)``, each
    ``[B, M, k]``, equal to the dense reference's.

    Args:
        points: float32 ``[B, N, 3]``; mask: bool ``[B, N]``; centres: float32 ``[M, 3]``.
        chunk: centres per ``[B, chunk, N]`` distance block (bounds the memory).
    """
    b, n, _ = points.shape
    order = torch.arange(n, device=points.device)
    tops = []
    for s in range(0, centres.shape[0], chunk):
        d = weighted_sq_dist(centres[None, s : s + chunk, None, :], points[:, None, :, :], w_space, w_time)
        key = pack_keys(d, order).masked_fill(~mask[:, None, :], SENTINEL)  # [B, c, N]
        tops.append(_smallest(key, k))
    idx, dist, found = unpack_keys(torch.cat(tops, 1))
    return finish_knn(idx, dist, found)


def event_centre_knn_static(points: Tensor, centres: Tensor, k: int, chunk: int = 512) -> Tuple[Tensor, Tensor]:
    """:func:`ep2t.neighbors.event_centre_knn` with static shapes: ``idx`` int64 and ``d2``
    float32, each ``[B, N, k]``, equal to the dense reference's.

    Args:
        points: float32 ``[B, N, 3]``; centres: float32 ``[M, 3]`` with ``k <= M``.
        chunk: centres per ``[B * N, chunk]`` distance block; the per-chunk winners are merged.
    """
    b, n, _ = points.shape
    flat = points.reshape(-1, 1, 3)
    tops = []
    for s in range(0, centres.shape[0], chunk):
        c = centres[s : s + chunk]
        d = sq_dist(flat, c[None, :, :])  # [B*N, c]
        key = pack_keys(d, torch.arange(s, s + c.shape[0], device=points.device))
        tops.append(_smallest(key, k))
    top = _smallest(torch.cat(tops, 1), k) if len(tops) > 1 else tops[0]
    idx, d2, _ = unpack_keys(top)
    return idx.reshape(b, n, k), d2.reshape(b, n, k)
