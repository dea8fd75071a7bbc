"""Hand-crafted event tensorisers ("E-Statistic") as pure, batched functions.

Each maps an :class:`~ep2t.events.EventBatch` (``B`` samples, ``N`` padded rows) to a float32
grid ``[B, C, H, W]``, with optional per-event ``values`` (EP2T's learned weight) in which it is
differentiable. :class:`ep2t.estatistic.EStatistic` stacks them. Implementation rules:

* no Python loop over events or samples: one flat int64 index per event, one scatter;
* deterministic: on CPU ``scatter_add`` runs in event order; on CUDA the sort-based
  ``index_put_(accumulate=True)`` is used instead of float atomics; "latest" events are
  chosen by max-reductions with an explicit tie-break, never by last-write-wins;
* padded rows (``mask == False``) never contribute; empty samples give zero grids.

Channel orders are polarity-major with the negative polarity first (as EST and RVT):
``count_image`` -> ``[neg, pos]``; ``voxel_grid`` -> ``[neg bin 0..bins-1, pos bin 0..bins-1]``.

Time normalisation (:func:`normalized_time`): ``tn = (t - t_min) / (t_max - t_min)`` per sample
over the valid events; a window whose events share one stamp has ``tn = 0`` (as E2VID).
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from .traceable import tracing
from .events import EventBatch, require_batch

__all__ = [
    "normalized_time",
    "count_image",
    "timestamp_image",
    "voxel_grid",
    "stack_by_time",
    "stack_by_count",
    "feature_image",
    "check_count",
    "VOXEL_SCALINGS",
]

VOXEL_SCALINGS = ("bilinear", "tonic", "centered")


# ---- shared pieces ------------------------------------------------------------------
def check_count(v, name: str) -> int:
    """``v`` as an int >= 1 (``bins``, ``frames``), or a ValueError naming it."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"{name} must be an int >= 1, got {v!r}")
    return int(v)


def _check_values(batch: EventBatch, values: Optional[Tensor], allow_features: bool = False,
                  where: str = "this tensoriser") -> Optional[Tensor]:
    require_batch(batch, where)
    if values is None:
        return None
    if not isinstance(values, Tensor):
        raise ValueError(f"values must be a tensor, got {type(values).__name__}")
    b, n = batch.mask.shape
    if values.shape[:2] != (b, n) or values.ndim not in ((2, 3) if allow_features else (2,)):
        want = "[B, N] or [B, N, C]" if allow_features else "[B, N]"
        raise ValueError(f"values must be {want} = [{b}, {n}{', C' if allow_features else ''}], got {tuple(values.shape)}")
    if values.device != batch.device:
        raise ValueError(f"values on {values.device} but events on {batch.device}; move them together")
    return values


def normalized_time(batch: EventBatch) -> Tensor:
    """float32 ``[B, N]``: per-sample time in ``[0, 1]`` over valid events (0 on padding).

    ``(t - t_min) / (t_max - t_min)``; constant-time windows give 0 everywhere.
    """
    require_batch(batch, "normalized_time")
    # a contiguous copy first: reductions over the strided column are ~20x slower on CPU
    t, m = batch.t.contiguous(), batch.mask
    if t.shape[1] == 0:
        return torch.zeros_like(t)
    if not tracing() and bool(m.all()):
        # common case, no padding: no masked reductions needed
        t_min = t.amin(dim=1, keepdim=True)
        span = t.amax(dim=1, keepdim=True) - t_min
        inv = torch.where(span > 0, 1.0 / span.clamp_min(1e-30), torch.zeros_like(span))
        return ((t - t_min) * inv).clamp_(0.0, 1.0)
    big = torch.finfo(t.dtype).max
    t_min = torch.where(m, t, t.new_full((), big)).amin(dim=1, keepdim=True)
    t_max = torch.where(m, t, t.new_full((), -big)).amax(dim=1, keepdim=True)
    span = t_max - t_min
    safe = torch.where(span > 0, span, torch.ones_like(span))
    tn = torch.where(m & (span > 0), (t - t_min) / safe, torch.zeros_like(t))
    return tn.clamp_(0.0, 1.0)


# Flat indices are exact integers. Within a grid of fewer than 2**31 cells int32 is exact
# and halves the memory traffic of the index arithmetic (the dominant cost on CPU); larger
# grids switch to int64. Float indices (EST's float32 arithmetic) are never used.
_INT32_CELLS = 2**31 - 1


def _index_dtype(batch: EventBatch, channels: int) -> torch.dtype:
    cells = batch.batch_size * channels * batch.height * batch.width
    return torch.int32 if cells <= _INT32_CELLS else torch.int64


def _pixel_index(batch: EventBatch, dtype: torch.dtype = torch.int64) -> Tensor:
    """``[B, N]`` of ``dtype``: ``y * W + x`` of each event (floor of the coordinates).

    EventBatch guarantees ``0 <= x < W`` and ``0 <= y < H``, so no clamping is needed.
    """
    xy = batch.events[..., :2].to(dtype)
    return torch.add(xy[..., 0], xy[..., 1], alpha=batch.width)


def _base_index(batch: EventBatch, channels: int) -> Tensor:
    """``[B, N]`` flat index of channel 0 of each event in a ``[B, channels, H, W]`` grid."""
    dtype = _index_dtype(batch, channels)
    pix = _pixel_index(batch, dtype)
    if batch.batch_size == 1:
        return pix
    b = torch.arange(batch.batch_size, device=batch.device, dtype=dtype).unsqueeze(1)
    return torch.add(pix, b, alpha=channels * batch.height * batch.width)


def _polarity_index(batch: EventBatch, dtype: torch.dtype) -> Tensor:
    """``[B, N]``: 0 for negative, 1 for positive events."""
    return (batch.p > 0).to(dtype)


class _BincountSum(torch.autograd.Function):
    """``bincount(index, weight)`` with its gradient ``grad[index]``.

    On CPU, bincount is a single ordered pass over the events that accepts int32 indices:
    the fastest exact scatter-sum available, and deterministic.
    """

    @staticmethod
    def forward(ctx, index: Tensor, weight: Tensor, size: int) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(index)
        return torch.bincount(index, weights=weight, minlength=size).to(weight.dtype)

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        (index,) = ctx.saved_tensors
        return None, grad.index_select(0, index), None


def _scatter_sum(index: Tensor, weight: Tensor, size: int) -> Tensor:
    """``[size]`` vector of ``weight`` (1-D) summed at ``index`` (1-D int); differentiable.

    Deterministic on every device: CPU uses an ordered pass; CUDA uses the sort-based
    ``index_put_(accumulate=True)`` rather than order-dependent float atomics.
    """
    if index.device.type == "cpu" and weight.dtype in (torch.float32, torch.float64) and not tracing():
        return _BincountSum.apply(index, weight, size)
    out = torch.zeros(size, dtype=weight.dtype, device=weight.device)
    return out.index_put((index.to(torch.int64),), weight, accumulate=True)


def _masked_weight(batch: EventBatch, weight: Optional[Tensor]) -> Tensor:
    """Per-event weight with padding zeroed by ``where`` (so NaN in padding cannot leak)."""
    m = batch.mask
    if weight is None:
        return m.to(torch.float32)
    return torch.where(m, weight, torch.zeros((), dtype=weight.dtype, device=weight.device))


# ---- tensorisers ---------------------------------------------------------------------
def count_image(batch: EventBatch, values: Optional[Tensor] = None) -> Tensor:
    """Event count per pixel and polarity.

    Args:
        batch: ``B`` samples of ``N`` padded events.
        values: optional float ``[B, N]`` per-event weights (weighted counts).
    Returns:
        float32 ``[B, 2, H, W]``, channels ``[negative, positive]``.
    """
    values = _check_values(batch, values, where="count_image")
    hw = batch.height * batch.width
    base = _base_index(batch, 2)
    idx = torch.add(base, _polarity_index(batch, base.dtype), alpha=hw).reshape(-1)
    size = batch.batch_size * 2 * hw
    if values is None and tracing():  # static shapes: padding adds 0 (exact while counts < 2**24)
        out = _scatter_sum(idx, batch.mask.reshape(-1).to(torch.float32), size)
    elif values is None:
        # integer counting is exact and order-free on every device
        keep = batch.mask.reshape(-1)
        idx = idx if bool(keep.all()) else idx[keep]
        out = torch.bincount(idx, minlength=size).to(torch.float32)
    else:
        out = _scatter_sum(idx, _masked_weight(batch, values).reshape(-1), size)
    return out.view(batch.batch_size, 2, batch.height, batch.width)


def timestamp_image(batch: EventBatch, values: Optional[Tensor] = None) -> Tensor:
    """Normalised timestamp of the latest event per pixel and polarity.

    "Latest" is the largest normalised time; ties (same stamp, pixel and polarity) go to
    the event that comes last in the batch, so the result never depends on write order.

    Args:
        values: optional float ``[B, N]``; the pixel then holds ``tn * values`` of its
            latest event (differentiable in ``values``).
    Returns:
        float32 ``[B, 2, H, W]``, channels ``[negative, positive]``, values in ``[0, 1]``
        without ``values``; 0 where no event fell.
    """
    values = _check_values(batch, values, where="timestamp_image")
    if tracing():
        return _timestamp_image_static(batch, values)
    bsz, n = batch.mask.shape
    size = bsz * 2 * batch.height * batch.width
    tn = normalized_time(batch).reshape(-1)
    base = _base_index(batch, 2)
    idx = torch.add(base, _polarity_index(batch, base.dtype), alpha=batch.height * batch.width).reshape(-1).to(torch.int64)
    keep = batch.mask.reshape(-1)
    idx, tn_k = idx[keep], tn[keep]
    order = torch.arange(bsz * n, device=batch.device)[keep]
    # pass 1: the latest time per cell; pass 2: the last event index among those at that time
    t_cell = torch.full((size,), -1.0, device=batch.device).scatter_reduce(0, idx, tn_k, "amax")
    is_latest = tn_k == t_cell[idx]
    last = torch.full((size,), -1, dtype=torch.int64, device=batch.device)
    last = last.scatter_reduce(0, idx[is_latest], order[is_latest], "amax")
    filled = last >= 0
    src = last[filled]
    val = tn[src]
    if values is not None:
        val = val * values.reshape(-1)[src]
    out = torch.zeros(size, dtype=val.dtype, device=batch.device)
    out = out.masked_scatter(filled, val) if val.numel() else out
    return out.view(bsz, 2, batch.height, batch.width)


def _timestamp_image_static(batch: EventBatch, values: Optional[Tensor]) -> Tensor:
    """:func:`timestamp_image` with static shapes: padding takes part with a time of -1,
    which never wins a cell (the cells start at -1 and real times are >= 0)."""
    bsz, n = batch.mask.shape
    size = bsz * 2 * batch.height * batch.width
    tn = normalized_time(batch).reshape(-1)
    keep = batch.mask.reshape(-1)
    base = _base_index(batch, 2)
    idx = torch.add(base, _polarity_index(batch, base.dtype), alpha=batch.height * batch.width).reshape(-1).to(torch.int64)
    tn_k = torch.where(keep, tn, torch.full_like(tn, -1.0))
    t_cell = torch.full((size,), -1.0, device=batch.device).scatter_reduce(0, idx, tn_k, "amax")
    is_latest = keep & (tn_k == t_cell[idx])
    order = torch.where(is_latest, torch.arange(bsz * n, device=batch.device), torch.full_like(idx, -1))
    last = torch.full((size,), -1, dtype=torch.int64, device=batch.device).scatter_reduce(0, idx, order, "amax")
    filled = last >= 0
    src = last.clamp_min(0)
    val = tn[src]
    if values is not None:
        val = val * values.reshape(-1)[src]
    out = torch.where(filled, val, torch.zeros((), dtype=val.dtype, device=batch.device))
    return out.view(bsz, 2, batch.height, batch.width)


def _time_bins(tn: Tensor, bins: int, scaling: str) -> Tuple[Tensor, Tensor]:
    """Lower bin index (float, integral) and fraction toward the next bin for normalised times."""
    if scaling == "bilinear":
        pos = tn * (bins - 1)
    elif scaling == "tonic":
        pos = tn * bins
    elif scaling == "centered":
        pos = (tn * bins - 0.5).clamp(0.0, bins - 1.0)
    else:
        raise ValueError(f"scaling={scaling!r} must be one of {VOXEL_SCALINGS}")
    lower = pos.floor()
    return lower, pos - lower


def voxel_grid(
    batch: EventBatch, bins: int = 3, values: Optional[Tensor] = None, scaling: str = "bilinear"
) -> Tensor:
    """Per-polarity voxel grid with bilinear (tent) interpolation in time.

    Each event spreads ``1 - f`` to its lower time bin and ``f`` to the next, where the
    continuous bin position is

    * ``"bilinear"`` (default, E2VID/DSEC): ``(bins - 1) * tn``; weights sum to 1.
    * ``"tonic"``: ``bins * tn`` as ``tonic.transforms.ToVoxelGrid``; mass past the last
      bin is dropped, as in tonic: the last event of each window and the upper share of
      every event in the last bin are lost.
    * ``"centered"`` (Metavision): bin centres at ``(i + 0.5) / bins``, clamped at the
      edges so weights sum to 1.

    Args:
        bins: number of time bins (``>= 1``).
        values: optional float ``[B, N]`` per-event weights.
    Returns:
        float32 ``[B, 2 * bins, H, W]``: ``[neg bins..., pos bins...]``.
    """
    values = _check_values(batch, values, where="voxel_grid")
    bins = check_count(bins, "voxel_grid: bins")
    hw = batch.height * batch.width
    ch = 2 * bins
    lower_f, frac = _time_bins(normalized_time(batch), bins, scaling)
    w = _masked_weight(batch, values)
    w_hi = w * frac
    w_lo = w - w_hi
    base = _base_index(batch, ch)
    lower = lower_f.to(base.dtype)
    if scaling == "tonic":
        # position `bins` (the last event) and mass beyond the last bin fall off the grid
        w_lo = torch.where(lower < bins, w_lo, 0.0)
        w_hi = torch.where(lower + 1 < bins, w_hi, 0.0)
        lower = lower.clamp(max=bins - 1)
    # elsewhere lower + 1 == bins only at frac == 0, so the upper weight is already zero
    chan = torch.add(lower, _polarity_index(batch, base.dtype), alpha=bins)
    idx_lo = torch.add(base, chan, alpha=hw)
    # the upper index may step past this grid only where its weight is zero: keep it in range
    idx_hi = (idx_lo + hw).clamp_(max=batch.batch_size * ch * hw - 1)
    size = batch.batch_size * ch * hw
    out = _scatter_sum(idx_lo.reshape(-1), w_lo.reshape(-1), size) + _scatter_sum(idx_hi.reshape(-1), w_hi.reshape(-1), size)
    return out.view(batch.batch_size, ch, batch.height, batch.width)


def _signed_stack(batch: EventBatch, frame: Tensor, frames: int, values: Optional[Tensor]) -> Tensor:
    w = _masked_weight(batch, values) * batch.p
    base = _base_index(batch, frames)
    idx = torch.add(base, frame.to(base.dtype), alpha=batch.height * batch.width)
    out = _scatter_sum(idx.reshape(-1), w.reshape(-1), batch.batch_size * frames * batch.height * batch.width)
    return out.view(batch.batch_size, frames, batch.height, batch.width)


def stack_by_time(batch: EventBatch, frames: int = 3, values: Optional[Tensor] = None) -> Tensor:
    """SBT: the window split into ``frames`` equal time slices, each ``pos - neg`` count.

    Slice of an event: ``min(floor(tn * frames), frames - 1)``.

    Args:
        values: optional float ``[B, N]`` per-event weights.
    Returns:
        float32 ``[B, frames, H, W]`` (signed).
    """
    values = _check_values(batch, values, where="stack_by_time")
    frames = check_count(frames, "stack_by_time: frames")
    frame = (normalized_time(batch) * frames).to(torch.int64).clamp_(0, frames - 1)
    return _signed_stack(batch, frame, frames, values)


def stack_by_count(batch: EventBatch, frames: int = 3, values: Optional[Tensor] = None) -> Tensor:
    """SBN: the valid events split into ``frames`` groups of equal count, each ``pos - neg``.

    Event ``r`` (0-based rank among a sample's ``n`` valid events, in their stored time
    order) goes to frame ``floor(r * frames / n)``.

    Args:
        values: optional float ``[B, N]`` per-event weights.
    Returns:
        float32 ``[B, frames, H, W]`` (signed).
    """
    values = _check_values(batch, values, where="stack_by_count")
    frames = check_count(frames, "stack_by_count: frames")
    m = batch.mask.to(torch.int64)
    rank = m.cumsum(dim=1) - 1
    n = m.sum(dim=1, keepdim=True).clamp_min(1)
    frame = torch.div(rank.clamp_min(0) * frames, n, rounding_mode="floor").clamp_(0, frames - 1)
    return _signed_stack(batch, frame, frames, values)


def feature_image(batch: EventBatch, features: Tensor) -> Tensor:
    """Per-pixel mean of per-event feature vectors.

    Args:
        features: float ``[B, N, C]``.
    Returns:
        ``[B, C, H, W]`` in the dtype of ``features``; 0 where no event fell.
        Differentiable in ``features``.
    """
    features = _check_values(batch, features, allow_features=True, where="feature_image")
    if features.ndim != 3:
        raise ValueError(f"features must be [B, N, C], got {tuple(features.shape)}")
    bsz, n, c = features.shape
    hw = batch.height * batch.width
    b = torch.arange(bsz, device=batch.device).unsqueeze(1)
    idx = (b * hw + _pixel_index(batch, torch.int64)).reshape(-1)
    keep = batch.mask.reshape(-1)
    if tracing():  # static shapes: padding rows carry weight 0 instead of being dropped
        w = keep.to(features.dtype)
        counts = torch.zeros(bsz * hw, dtype=features.dtype, device=features.device).index_add(0, idx, w)
        feat = features.reshape(-1, c) * (w / counts[idx].clamp_min(1)).unsqueeze(1)
        sums = torch.zeros(bsz * hw, c, dtype=features.dtype, device=features.device).index_add(0, idx, feat)
        return sums.view(bsz, batch.height, batch.width, c).permute(0, 3, 1, 2)
    idx_k, feat_k = idx[keep], features.reshape(-1, c)[keep]
    # divide each event by its pixel's count first: the scatter then yields the mean
    # directly, and the division touches N rows instead of B*H*W
    counts = torch.bincount(idx_k, minlength=bsz * hw).to(features.dtype)
    feat_k = feat_k / counts[idx_k].unsqueeze(1)
    sums = torch.zeros(bsz * hw, c, dtype=features.dtype, device=features.device)
    if feat_k.device.type == "cpu":
        sums = sums.index_add(0, idx_k, feat_k)
    else:
        sums = sums.index_put((idx_k,), feat_k, accumulate=True)
    return sums.view(bsz, batch.height, batch.width, c).permute(0, 3, 1, 2)
