"""Static-shape paths for ``torch.compile(fullgraph=True)`` and ``torch.export``.

The eager fast paths compact and bucket events with data-dependent shapes (``nonzero``,
``bincount``, boolean indexing) and branch on tensor values (``bool(mask.all())``); a
compiler cannot trace either without a graph break or a guard on the data. While
:func:`tracing` is true, EP2T swaps each of them for an equivalent whose shapes depend only
on the input's shape:

* the k-nearest-neighbour searches: where torch has ``torch.library.custom_op`` (2.4 and
  later), the eager fast searches run as the opaque operators ``ep2t::centre_knn`` and
  ``ep2t::event_centre_knn`` (the compiler sees only their output shapes, ``[B, M, k]`` and
  ``[B, N, k]``); elsewhere :func:`centre_knn_static` and :func:`event_centre_knn_static`, a
  ``topk`` over packed (distance, index) keys chunked over the (fixed) centres. All return
  what the dense references return, bit for bit.
* masked reductions as multiplications by the mask (see ``MaskedBatchNorm`` and the
  tensorisers), equal to the eager ones up to float32 rounding.

Nothing here validates values (that needs the host): validate inputs eagerly, for example
with ``EventBatch.from_*``, before handing them to a compiled or exported model.
"""
from __future__ import annotations

from typing import List, Optional, Tuple

import torch
from torch import Tensor

from .knn_keys import SENTINEL, finish_knn, pack_keys, sq_dist, unpack_keys, weighted_sq_dist

__all__ = ["tracing", "centre_knn_static", "event_centre_knn_static", "traced_centre_knn", "traced_event_centre_knn"]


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


# ---- the eager fast searches as opaque operators ---------------------------------------
def _register_ops() -> bool:
    """Register ``ep2t::centre_knn`` and ``ep2t::event_centre_knn`` (torch >= 2.4); False on a
    torch without ``torch.library.custom_op`` (the static searches are used instead)."""
    custom_op = getattr(getattr(torch, "library", None), "custom_op", None)
    if custom_op is None:
        return False

    @custom_op("ep2t::centre_knn", mutates_args=())
    def centre_knn_op(points: Tensor, mask: Tensor, centres: Tensor, k: int, w_space: float, w_time: float,
                      chunk: int) -> Tuple[Tensor, Tensor, Tensor]:
        from .neighbors import centre_knn

        idx, dist, found = centre_knn(points, mask, centres, k, w_space, w_time, impl="fast", chunk=chunk)
        return idx.clone(), dist.clone(), found.clone()  # fresh tensors: an operator's outputs never alias

    @centre_knn_op.register_fake
    def _(points, mask, centres, k, w_space, w_time, chunk):
        shape = (points.shape[0], centres.shape[0], k)
        return (points.new_empty(shape, dtype=torch.int64), points.new_empty(shape),
                points.new_empty(shape, dtype=torch.bool))

    @custom_op("ep2t::event_centre_knn", mutates_args=())
    def event_centre_knn_op(points: Tensor, shape: List[int], margin: Optional[List[float]], k: int) -> Tuple[Tensor, Tensor]:
        from .centres import CentreGrid
        from .neighbors import event_centre_knn

        grid = CentreGrid(tuple(shape), None if margin is None else tuple(margin))
        idx, d2 = event_centre_knn(points, grid, k, impl="fast")
        return idx.clone(), d2.clone()

    @event_centre_knn_op.register_fake
    def _(points, shape, margin, k):
        out = (points.shape[0], points.shape[1], k)
        return points.new_empty(out, dtype=torch.int64), points.new_empty(out)

    return True


OPS = _register_ops()


def traced_centre_knn(points: Tensor, mask: Tensor, centres: Tensor, k: int, w_space: float, w_time: float,
                      chunk: int = 2048) -> Tuple[Tensor, Tensor, Tensor]:
    """The centre search inside a traced graph: the eager fast search as an operator, or the
    static one (see the module docstring)."""
    if OPS:
        return torch.ops.ep2t.centre_knn(points, mask, centres, k, float(w_space), float(w_time), chunk)
    return centre_knn_static(points, mask, centres, k, w_space, w_time)


def traced_event_centre_knn(points: Tensor, grid, k: int) -> Tuple[Tensor, Tensor]:
    """The event search inside a traced graph (``grid``: an :class:`ep2t.centres.CentreGrid`)."""
    if OPS:
        margin = None if grid.margin is None else [float(m) for m in grid.margin]
        return torch.ops.ep2t.event_centre_knn(points, [int(n) for n in grid.shape], margin, k)
    return event_centre_knn_static(points, grid.coords(points.device, points.dtype), k)
