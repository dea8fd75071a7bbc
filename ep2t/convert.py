"""Raw events in, validated float32 columns out: the one place user arrays are touched.

Each function takes what a user hands the library (numpy or torch arrays of any dtype, tonic
structured arrays, dicts of columns) and returns float32 ``[n, 4]`` rows ``(x, y, t, p)`` in the
library's conventions (pixels; seconds since the window start, made relative in 64-bit before
the float32 cast; polarity in {-1, +1}), or raises ``ValueError`` naming the problem and the fix.
"""
from __future__ import annotations

import math
import warnings
from typing import Any, Mapping, Optional, Tuple, Union

import numpy as np
import torch
from torch import Tensor

__all__ = ["ArrayLike", "TIME_UNITS", "to_tensor", "check_size", "prepare_sample", "is_structured", "split_columns", "fields"]

ArrayLike = Union[np.ndarray, Tensor]

_TIME_SCALE = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
_POLARITY_MODES = ("auto", "01", "pm1", "bool")
# share of distinct neighbouring stamps that may merge in the float32 cast (see _relative_time)
_MAX_MERGED = 0.05
# coarsest float32 input step accepted (seconds): float32 seconds are exact to it up to 8192 s,
# float32 microseconds up to about 8.6e9 us
_FLOAT32_INPUT_STEP = 1e-3


# --------------------------------------------------------------------------------------
# per-sample preparation (the only place raw user arrays are touched)
# --------------------------------------------------------------------------------------
def to_tensor(a: ArrayLike, name: str) -> Tensor:
    if isinstance(a, Tensor):
        if a.is_complex():
            raise ValueError(f"{name}: complex values are not supported; pass a real-valued array")
        return a.detach()
    a = np.asarray(a)
    if a.dtype == object or a.dtype.kind in "USVc":
        kind = {"U": "string", "S": "bytes", "V": "void", "c": "complex", "O": "object"}[a.dtype.kind]
        raise ValueError(f"{name}: {kind} arrays (dtype {a.dtype}) are not supported; pass a numeric array")
    if a.dtype.kind == "u" and a.dtype.itemsize >= 4:
        if a.dtype == np.uint64 and a.size and int(a.max()) > np.iinfo(np.int64).max:
            raise ValueError(f"{name}: uint64 values up to {int(a.max())} do not fit int64; subtract the stream's "
                             "start (in uint64) before building the batch")
        a = a.astype(np.int64)
    # a strided one-element view (a field of a packed structured array) counts as contiguous
    # for numpy but not for torch.from_numpy: copy whenever a stride is not a multiple of the item size
    a = np.ascontiguousarray(a)
    if any(st % a.itemsize for st in a.strides):
        a = a.copy()
    return torch.from_numpy(a)


def _map_polarity(p: Tensor, mode: str, where: str) -> Tensor:
    """Return polarity as float32 in {-1, +1}.

    ``mode``: ``"auto"`` (infer from the values), ``"01"`` (0 -> -1, 1 -> +1),
    ``"pm1"`` (already -1/+1) or ``"bool"`` (False -> -1, True -> +1).
    """
    if mode not in _POLARITY_MODES:
        raise ValueError(f"polarity={mode!r} is not one of {_POLARITY_MODES}")
    if p.numel() == 0:
        return p.to(torch.float32)
    if p.dtype == torch.bool:
        return p.to(torch.float32) * 2.0 - 1.0
    if p.is_floating_point() and not torch.isfinite(p).all():
        raise ValueError(f"{where}: polarity contains NaN or inf; clean the input first")
    # min/max first (cheap); the exact value set only when those leave doubt
    lo, hi = float(p.min()), float(p.max())
    if lo in (0.0, 1.0) and hi in (0.0, 1.0) and not p.is_floating_point():
        s = {lo, hi}
    elif lo in (-1.0, 1.0) and hi in (-1.0, 1.0) and not p.is_floating_point() and not bool((p == 0).any()):
        s = {lo, hi}
    else:
        s = set(torch.unique(p).to(torch.float64).tolist())
    if mode == "auto":
        if s <= {0.0, 1.0}:
            mode = "01"
        elif s <= {-1.0, 1.0}:
            mode = "pm1"
        else:
            raise ValueError(
                f"{where}: unknown polarity encoding, values {sorted(s)[:6]}; polarity must be "
                "{0,1}, {-1,+1} or bool (pass polarity='01' or 'pm1' to state it explicitly)"
            )
    if mode in ("01", "bool"):
        if not s <= {0.0, 1.0}:
            raise ValueError(f"{where}: polarity={mode!r} but values {sorted(s)[:6]} are not in {{0, 1}}")
        return p.to(torch.float32) * 2.0 - 1.0
    if not s <= {-1.0, 1.0}:
        raise ValueError(f"{where}: polarity='pm1' but values {sorted(s)[:6]} are not in {{-1, +1}}")
    return p.to(torch.float32)


def _relative_time(t: Tensor, t0: Optional[float], time_unit: str, where: str, structured: bool = False) -> Tensor:
    """Subtract the window start in 64-bit, then scale to seconds and cast to float32.

    Raises when the float32 result cannot resolve the stamps: when more than
    ``_MAX_MERGED`` of the adjacent, distinct 64-bit stamps become equal after the cast
    (absolute stamps with ``t0=0``: 1.5e9 s or ns since the epoch all collapse). A few
    merges are tolerated on purpose: a simulator's stamps can lie nanoseconds apart, below
    float32's step, without the time channels being wrong.
    """
    scale = _TIME_SCALE[time_unit]
    if t.dtype == torch.bool:
        raise ValueError(f"{where}: timestamps are bool; pass numeric timestamps")
    if t.dtype in (torch.float16, torch.bfloat16):
        raise ValueError(f"{where}: timestamps are {t.dtype}, which resolves only 8-11 bits (0.5 s steps at 1000 s); "
                         "pass float64 seconds or int64 ticks")
    if t0 is not None and not math.isfinite(float(t0)):
        raise ValueError(f"{where}: t0={t0!r} is not a finite window start; pass the window's first stamp (or None)")
    wide = t.to(torch.float64) if t.is_floating_point() else t.to(torch.int64)
    if wide.is_floating_point() and not torch.isfinite(wide).all():
        raise ValueError(f"{where}: timestamps contain NaN or inf; drop those events first")
    if wide.numel() == 0:
        return wide.to(torch.float32)
    lo, hi = wide.min(), wide.max()
    if t.dtype == torch.float32 and wide.numel() > 1:
        # float32 input resolves absolute stamps coarsely before any subtraction: at 1.7e9 s its
        # step is 128 s, so a 50 ms window arrives as one repeated value that no later check sees
        top = max(abs(float(lo)), abs(float(hi)))
        step = float(np.spacing(np.float32(top))) * scale
        if step > _FLOAT32_INPUT_STEP:
            raise ValueError(f"{where}: float32 timestamps near {top:g} {time_unit} resolve only {step:g} s steps, so events "
                             f"closer than that already share a stamp; pass the stamps as float64 or int64 ticks "
                             "(or relative to the window start)")
    if wide.is_floating_point():
        start = float(lo) if t0 is None else float(t0)
        rel = (wide - start) * scale
    else:
        lo_i, hi_i = int(lo), int(hi)
        t0f = float(lo_i) if t0 is None else float(t0)
        base = lo_i if t0 is None else int(np.floor(t0f))
        if hi_i - base > np.iinfo(np.int64).max or lo_i - base < np.iinfo(np.int64).min:
            raise ValueError(f"{where}: integer stamps {lo_i}..{hi_i} minus t0={t0!r} overflow int64; "
                             "pass a t0 close to the stamps (e.g. the window's first stamp)")
        # a fractional t0 on integer stamps: subtract its integer part exactly, the rest in float64
        rel = ((wide - base).to(torch.float64) - (t0f - base)) * scale
        if time_unit == "s" and hi_i - lo_i > 1000:
            warnings.warn(f"{where}: integer timestamps span {hi_i - lo_i} with time_unit='s' (over 1000 s in one "
                          "batch); if they are microseconds pass time_unit='us'", stacklevel=4)
    if structured and wide.is_floating_point() and time_unit != "s":
        span = float(hi - lo)
        limit = 1.0 if time_unit in ("us", "ns") else 1e-3
        if 0 < span < limit:
            warnings.warn(f"{where}: float timestamps span only {span:g} {time_unit} (time_unit={time_unit!r}); "
                          "if they are seconds pass time_unit='s'", stacklevel=4)
    neg = rel < 0
    if bool(neg.any()):
        raise ValueError(
            f"{where}: {int(neg.sum())} events lie before the window start t0={t0!r} (first stamp {float(lo)!r}); "
            "pass a t0 at or before the first event"
        )
    out = rel.to(torch.float32)
    if rel.numel() > 1:
        ordered = bool((rel[1:] >= rel[:-1]).all())  # the usual case: no sort needed
        srt = rel if ordered else torch.sort(rel).values
        distinct = srt[1:] > srt[:-1]
        n_distinct = int(distinct.sum())
        if n_distinct:
            s32 = srt.to(torch.float32)
            merged = int((distinct & (s32[1:] == s32[:-1])).sum())
            if merged > _MAX_MERGED * n_distinct:
                top = float(srt[-1])
                raise ValueError(
                    f"{where}: float32 cannot resolve these timestamps: relative times reach {top:g} s, where float32's "
                    f"step is {float(np.spacing(np.float32(top))):g} s, and {merged} of {n_distinct} distinct "
                    "neighbouring stamps would become equal; pass the window start as t0 (absolute stamps such "
                    "as 1.5e9 s or ns since the epoch), or the right time_unit"
                )
    return out


def check_size(height: Any, width: Any) -> None:
    """Refuse a sensor size that is not two positive ints (a bool is not a size)."""
    for name, v in (("height", height), ("width", width)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, (bool, np.bool_)) or v <= 0:
            raise ValueError(f"{name} must be a positive int (pixels), got {v!r}")


def prepare_sample(
    x: ArrayLike,
    y: ArrayLike,
    t: ArrayLike,
    p: ArrayLike,
    height: int,
    width: int,
    time_unit: str,
    t0: Optional[float],
    polarity: str,
    sort: bool,
    where: str,
    structured: bool = False,
) -> Tensor:
    """Columns of one sample -> validated float32 ``[n, 4]`` (x, y, t, p), time-sorted."""
    check_size(height, width)
    if time_unit not in _TIME_SCALE:
        raise ValueError(f"time_unit={time_unit!r} is not one of {sorted(_TIME_SCALE)}")
    cols = [to_tensor(c, f"{where} column {n}") for c, n in zip((x, y, t, p), "xytp")]
    n = cols[0].numel()
    for c, name in zip(cols, "xytp"):
        if c.ndim != 1 or c.numel() != n:
            raise ValueError(f"{where}: column {name} has shape {tuple(c.shape)}, expected [{n}]")
    xt, yt, tt, pt = cols
    for c, name in ((xt, "x"), (yt, "y")):
        if c.dtype == torch.bool:
            raise ValueError(f"{where}: column {name} is bool; pass pixel coordinates")
        if c.is_floating_point() and not torch.isfinite(c).all():
            raise ValueError(f"{where}: column {name} contains NaN or inf; drop those events first")
    xs = xt.to(torch.float32)
    ys = yt.to(torch.float32)
    if n and (float(xs.min()) < 0 or float(xs.max()) >= width or float(ys.min()) < 0 or float(ys.max()) >= height):
        bad_x = int(((xs < 0) | (xs >= width)).sum())
        bad_y = int(((ys < 0) | (ys >= height)).sum())
        raise ValueError(
            f"{where}: {bad_x} events have x outside [0, {width}) and {bad_y} have y outside "
            f"[0, {height}) (x range {float(xs.min()):g}..{float(xs.max()):g}, y range "
            f"{float(ys.min()):g}..{float(ys.max()):g}); pass the right height/width "
            "(tonic sensor_size is (W, H, P)) or crop the events first"
        )
    ts = _relative_time(tt, t0, time_unit, where, structured)
    ps = _map_polarity(pt, polarity, where)
    out = torch.empty(n, 4, dtype=torch.float32, device=xs.device)
    out[:, 0], out[:, 1], out[:, 2], out[:, 3] = xs, ys, ts, ps
    if n > 1:
        # order is judged on the 64-bit stamps: the float32 relative times can tie
        wide = tt.to(torch.float64) if tt.is_floating_point() else tt.to(torch.int64)
        if (wide[1:] < wide[:-1]).any():
            if not sort:
                raise ValueError(
                    f"{where}: timestamps are not sorted (non-decreasing); pass sort=True to "
                    "sort them (stable), or sort the stream first"
                )
            order = torch.sort(wide, stable=True).indices
            out = out[order]
    return out


def is_structured(x: Any) -> bool:
    """A numpy structured array (tonic's layout: named fields x, y, t, p)."""
    return isinstance(x, np.ndarray) and x.dtype.names is not None


def split_columns(arr: ArrayLike, columns: str, where: str) -> Tuple[ArrayLike, ...]:
    cols = columns.lower()
    if sorted(cols) != sorted("xytp"):
        raise ValueError(f"columns={columns!r} must be a permutation of 'xytp', e.g. 'txyp'")
    if isinstance(arr, Tensor):
        a = arr.detach()
    else:
        if isinstance(arr, Mapping) or is_structured(arr):
            raise ValueError(f"{where}: a structured array or dict of columns (fields x, y, t, p) is tonic's layout; "
                             "use EventBatch.from_tonic(events, sensor_size=(W, H, 2)) for it")
        a = np.asarray(arr)
    if a.ndim != 2 or a.shape[1] != 4:
        raise ValueError(
            f"{where}: expected an [N, 4] array with columns {columns!r}, got shape {tuple(a.shape)}"
        )
    return tuple(a[:, cols.index(c)] for c in "xytp")


def fields(sample: Any, where: str) -> Tuple[ArrayLike, ...]:
    """Columns x, y, t, p of a tonic structured array or a mapping of columns."""
    if is_structured(sample):
        names = sample.dtype.names
        missing = [f for f in "xytp" if f not in names]
        if missing:
            raise ValueError(f"{where}: structured array lacks fields {missing} (has {names})")
        return tuple(sample[f] for f in "xytp")
    if isinstance(sample, Mapping):
        missing = [f for f in "xytp" if f not in sample]
        if missing:
            raise ValueError(f"{where}: mapping lacks keys {missing} (has {list(sample)})")
        return tuple(sample[f] for f in "xytp")
    raise ValueError(
        f"{where}: expected a structured array with fields x, y, t, p (tonic) or a dict of "
        f"columns, got {type(sample).__name__}"
    )


TIME_UNITS = tuple(_TIME_SCALE)
