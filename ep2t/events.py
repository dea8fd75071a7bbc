"""Event containers, conversions, validation and window helpers.

The one container of the library is :class:`EventBatch`: a padded float32 tensor
``events`` of shape ``[B, N, 4]`` with columns ``(x, y, t, p)``, a bool ``mask`` of shape
``[B, N]`` saying which rows are real events, and the sensor ``height`` / ``width``.

Conventions (those of tonic, EST and E2VID where they agree):

* ``x``, ``y`` are pixel coordinates, ``0 <= x < width``, ``0 <= y < height``.
* ``t`` is in **seconds relative to the window start**. Absolute stamps (MVSEC float64
  seconds near 1.5e9, VECtor / tonic int64 microseconds) are made relative in 64-bit
  arithmetic *before* the float32 cast: float32 at 1.5e9 s resolves only ~128 s.
* ``p`` is ``-1.0`` or ``+1.0``. Inputs may use ``{0, 1}``, ``{-1, +1}`` or ``bool``.
* Padded rows are all-zero and ``mask`` is ``False`` there. A sample with no events is
  legal (its mask row is all ``False``) and yields zero grids in every tensoriser.

Every constructor validates its input and raises :class:`ValueError` naming the problem
and the fix. Nothing here loops over events in Python; loops over samples happen only in
the constructors that take Python lists of samples.
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "EventBatch",
    "Windows",
    "fen_windows",
    "fit_windows",
    "select_windows",
    "sample_events",
]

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
def _to_tensor(a: ArrayLike, name: str) -> Tensor:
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


def _check_size(height: Any, width: Any) -> None:
    """Refuse a sensor size that is not two positive ints (a bool is not a size)."""
    for name, v in (("height", height), ("width", width)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, (bool, np.bool_)) or v <= 0:
            raise ValueError(f"{name} must be a positive int (pixels), got {v!r}")


def _prepare_sample(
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
    _check_size(height, width)
    if time_unit not in _TIME_SCALE:
        raise ValueError(f"time_unit={time_unit!r} is not one of {sorted(_TIME_SCALE)}")
    cols = [_to_tensor(c, f"{where} column {n}") for c, n in zip((x, y, t, p), "xytp")]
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


def _is_structured(x: Any) -> bool:
    """A numpy structured array (tonic's layout: named fields x, y, t, p)."""
    return isinstance(x, np.ndarray) and x.dtype.names is not None


def _split_columns(arr: ArrayLike, columns: str, where: str) -> Tuple[ArrayLike, ...]:
    cols = columns.lower()
    if sorted(cols) != sorted("xytp"):
        raise ValueError(f"columns={columns!r} must be a permutation of 'xytp', e.g. 'txyp'")
    if isinstance(arr, Tensor):
        a = arr.detach()
    else:
        if isinstance(arr, Mapping) or _is_structured(arr):
            raise ValueError(f"{where}: a structured array or dict of columns (fields x, y, t, p) is tonic's layout; "
                             "use EventBatch.from_tonic(events, sensor_size=(W, H, 2)) for it")
        a = np.asarray(arr)
    if a.ndim != 2 or a.shape[1] != 4:
        raise ValueError(
            f"{where}: expected an [N, 4] array with columns {columns!r}, got shape {tuple(a.shape)}"
        )
    return tuple(a[:, cols.index(c)] for c in "xytp")


def _fields(sample: Any, where: str) -> Tuple[ArrayLike, ...]:
    """Columns x, y, t, p of a tonic structured array or a mapping of columns."""
    if _is_structured(sample):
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


def _compiling() -> bool:
    # value checks sync with the host; skip them while torch.compile traces (torch >= 2.3)
    fn = getattr(getattr(torch, "compiler", None), "is_compiling", None)
    return bool(fn()) if fn is not None else False


def require_batch(obj: Any, where: str) -> "EventBatch":
    """``obj`` if it is an :class:`EventBatch`, else a ``TypeError`` that says how to build one."""
    if isinstance(obj, EventBatch):
        return obj
    hint = ""
    if _is_structured(obj):
        hint = "ep2t.EventBatch.from_tonic(events, sensor_size=(W, H, 2))"
    elif isinstance(obj, (np.ndarray, Tensor)):
        hint = "ep2t.EventBatch.from_array(events, height=H, width=W, columns='xytp', time_unit='s')"
    else:
        hint = "ep2t.EventBatch.from_samples / from_array / from_tonic"
    raise TypeError(f"{where} expects an ep2t.EventBatch, got {type(obj).__module__}.{type(obj).__name__}; build one with {hint}")


# --------------------------------------------------------------------------------------
# the container
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class EventBatch:
    """A batch of event windows, padded to a common length.

    Attributes:
        events: float32 ``[B, N, 4]``, columns ``(x, y, t, p)``: pixels, seconds relative
            to the window start, polarity in ``{-1, +1}``. Padded rows are zero.
        mask: bool ``[B, N]``, ``True`` for real events.
        height: sensor height ``H`` in pixels.
        width: sensor width ``W`` in pixels.

    The direct constructor validates shapes, dtypes and the values of masked-in rows;
    use the ``from_*`` class methods to build a batch from raw data.
    """

    events: Tensor
    mask: Tensor
    height: int
    width: int

    def __post_init__(self) -> None:
        ev, m = self.events, self.mask
        if not isinstance(ev, Tensor) or not isinstance(m, Tensor):
            raise ValueError("EventBatch: events and mask must be torch tensors; use EventBatch.from_* for arrays")
        if ev.ndim != 3 or ev.shape[-1] != 4:
            raise ValueError(f"EventBatch: events must be [B, N, 4] (x, y, t, p), got {tuple(ev.shape)}")
        if ev.dtype != torch.float32:
            raise ValueError(f"EventBatch: events must be float32, got {ev.dtype}; use EventBatch.from_* to convert")
        if m.dtype != torch.bool:
            raise ValueError(f"EventBatch: mask must be bool, got {m.dtype}")
        if tuple(m.shape) != tuple(ev.shape[:2]):
            raise ValueError(
                f"EventBatch: mask shape {tuple(m.shape)} does not match events {tuple(ev.shape[:2])}; "
                "the mask must be [B, N] with one entry per event row"
            )
        if m.device != ev.device:
            raise ValueError(f"EventBatch: mask on {m.device} but events on {ev.device}; move both together")
        for name in ("height", "width"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"EventBatch: {name} must be a positive int, got {v!r}")
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "width", int(self.width))
        if ev.numel() and not _compiling():
            self._check_values()

    def _check_values(self) -> None:
        ev, m = self.events, self.mask
        if bool(m.all()):
            valid = ev.reshape(-1, 4)  # no padding: check in place, no masked copy
        else:
            valid = ev[m]
        if valid.numel() == 0:
            return
        if not bool(torch.isfinite(valid).all()):
            raise ValueError("EventBatch: events contain NaN or inf; drop those events first")
        lo = valid.amin(dim=0).tolist()
        hi = valid.amax(dim=0).tolist()
        if lo[0] < 0 or hi[0] >= self.width or lo[1] < 0 or hi[1] >= self.height:
            raise ValueError(
                f"EventBatch: coordinates outside the {self.width}x{self.height} sensor "
                f"(x {lo[0]:g}..{hi[0]:g}, y {lo[1]:g}..{hi[1]:g}); "
                "pass the right height/width or crop the events"
            )
        if lo[2] < 0:
            raise ValueError("EventBatch: negative times; t must be seconds relative to the window start")
        p = valid[:, 3]
        if not bool((p.abs() == 1).all()):
            raise ValueError("EventBatch: polarity must be -1 or +1 in events[..., 3]; use from_* to convert {0,1}")

    @classmethod
    def _trusted(cls, events: Tensor, mask: Tensor, height: int, width: int) -> "EventBatch":
        """Internal: wrap tensors the constructors have already validated (skips value checks)."""
        obj = object.__new__(cls)
        for k, v in (("events", events), ("mask", mask), ("height", int(height)), ("width", int(width))):
            object.__setattr__(obj, k, v)
        return obj

    # ------------------------------------------------------------------ properties
    @property
    def batch_size(self) -> int:
        """``B``."""
        return self.events.shape[0]

    @property
    def max_events(self) -> int:
        """``N``, the padded length."""
        return self.events.shape[1]

    @property
    def lengths(self) -> Tensor:
        """int64 ``[B]``: number of valid events per sample."""
        return self.mask.sum(dim=1)

    @property
    def device(self) -> torch.device:
        return self.events.device

    @property
    def x(self) -> Tensor:
        """float32 ``[B, N]`` pixel column."""
        return self.events[..., 0]

    @property
    def y(self) -> Tensor:
        """float32 ``[B, N]`` pixel row."""
        return self.events[..., 1]

    @property
    def t(self) -> Tensor:
        """float32 ``[B, N]`` seconds since the window start."""
        return self.events[..., 2]

    @property
    def p(self) -> Tensor:
        """float32 ``[B, N]`` polarity in {-1, +1} (0 on padding)."""
        return self.events[..., 3]

    def to(self, device: Union[str, torch.device], non_blocking: bool = False) -> "EventBatch":
        """The same batch on ``device``."""
        return EventBatch(
            self.events.to(device, non_blocking=non_blocking),
            self.mask.to(device, non_blocking=non_blocking),
            self.height,
            self.width,
        )

    def pin_memory(self) -> "EventBatch":
        """The same batch in page-locked host memory (``DataLoader(pin_memory=True)`` calls this)."""
        return EventBatch._trusted(self.events.pin_memory(), self.mask.pin_memory(), self.height, self.width)

    def downsample(self, factor: int) -> "EventBatch":
        """The same events on a sensor ``factor`` times coarser (as tonic's ``Downsample``).

        Pixel ``(x, y)`` becomes ``(x // factor, y // factor)`` on a
        ``ceil(H / factor) x ceil(W / factor)`` sensor; times and polarities are kept.
        A count image of the result is the count image of ``self`` sum-pooled over
        ``factor x factor`` blocks. Used where a network reads a small grid anyway: the
        tensorisers then never build the full-resolution one. ``factor=1`` returns ``self``.
        """
        if not isinstance(factor, (int, np.integer)) or isinstance(factor, bool) or factor < 1:
            raise ValueError(f"downsample: factor must be a positive int, got {factor!r}")
        if factor == 1:
            return self
        xy = torch.div(self.events[..., :2], factor, rounding_mode="floor") * self.mask.unsqueeze(-1)
        ev = torch.cat([xy, self.events[..., 2:]], -1)
        return EventBatch._trusted(ev, self.mask, -(-self.height // factor), -(-self.width // factor))

    def __len__(self) -> int:
        return self.batch_size

    def __repr__(self) -> str:
        return (
            f"EventBatch(B={self.batch_size}, N={self.max_events}, events={self.lengths.tolist()}, "
            f"height={self.height}, width={self.width}, device={self.device})"
        )

    # ------------------------------------------------------------------ conversions
    def to_packed(self) -> Tuple[Tensor, Tensor]:
        """Packed form: float32 ``[M, 4]`` events and int64 ``[M]`` batch index.

        ``M = lengths.sum()``; events keep their order, samples are concatenated in order.
        """
        b = torch.arange(self.batch_size, device=self.device).unsqueeze(1).expand_as(self.mask)
        return self.events[self.mask], b[self.mask]

    def unbind(self) -> List[Tensor]:
        """List of float32 ``[n_i, 4]`` tensors, one per sample (views where possible)."""
        return [self.events[i][self.mask[i]] for i in range(self.batch_size)]

    @classmethod
    def from_packed(
        cls,
        events: ArrayLike,
        batch_index: ArrayLike,
        batch_size: int,
        height: int,
        width: int,
        max_events: Optional[int] = None,
    ) -> "EventBatch":
        """Build from packed float32 ``[M, 4]`` (x, y, t, p) events and int ``[M]`` batch index.

        Events already follow the library conventions (relative seconds, p in {-1,+1}).
        The batch index need not be sorted; within a sample the order of rows is kept.
        ``batch_size`` is explicit because trailing samples may be empty.
        """
        ev = _to_tensor(events, "events").to(torch.float32)
        bi = _to_tensor(batch_index, "batch_index")
        if ev.ndim != 2 or ev.shape[1] != 4:
            raise ValueError(f"from_packed: events must be [M, 4], got {tuple(ev.shape)}")
        if bi.ndim != 1 or bi.numel() != ev.shape[0]:
            raise ValueError(f"from_packed: batch_index must be [{ev.shape[0]}], got {tuple(bi.shape)}")
        if bi.is_floating_point() or bi.dtype == torch.bool:
            raise ValueError(f"from_packed: batch_index must be an integer tensor, got {bi.dtype}")
        bi = bi.to(torch.int64).to(ev.device)
        if bi.numel() and (int(bi.min()) < 0 or int(bi.max()) >= batch_size):
            raise ValueError(
                f"from_packed: batch_index values {int(bi.min())}..{int(bi.max())} outside [0, {batch_size}); "
                "pass the right batch_size"
            )
        counts = torch.bincount(bi, minlength=batch_size)
        n = int(counts.max()) if batch_size and bi.numel() else 0
        if max_events is not None:
            if n > max_events:
                raise ValueError(f"from_packed: a sample has {n} events > max_events={max_events}; sample fewer")
            n = max_events
        order = torch.sort(bi, stable=True).indices
        sorted_b = bi[order]
        starts = torch.cumsum(counts, 0) - counts
        pos = torch.arange(bi.numel(), device=ev.device) - starts[sorted_b]
        out = ev.new_zeros(batch_size, n, 4)
        mask = torch.zeros(batch_size, n, dtype=torch.bool, device=ev.device)
        out[sorted_b, pos] = ev[order]
        mask[sorted_b, pos] = True
        return cls(out, mask, height, width)

    @classmethod
    def from_tensors(
        cls, samples: Sequence[Tensor], height: int, width: int, max_events: Optional[int] = None, trusted: bool = False
    ) -> "EventBatch":
        """Stack already-converted float32 ``[n_i, 4]`` samples (library conventions) into a batch.

        ``trusted=True`` skips the value checks (for samples produced by this module).
        """
        lens = [int(s.shape[0]) for s in samples]
        n = max(lens, default=0)
        if max_events is not None:
            if n > max_events:
                raise ValueError(
                    f"a sample has {n} events > max_events={max_events}; use ep2t.events.sample_events to subsample"
                )
            n = max_events
        _check_size(height, width)
        dev = samples[0].device if len(samples) else torch.device("cpu")
        if len(samples) == 1 and lens[0] == n:  # nothing to pad: no copy
            out = samples[0].to(torch.float32).unsqueeze(0)
            mask = torch.ones(1, n, dtype=torch.bool, device=dev)
        else:
            out = torch.zeros(len(samples), n, 4, dtype=torch.float32, device=dev)
            mask = torch.zeros(len(samples), n, dtype=torch.bool, device=dev)
            for i, s in enumerate(samples):
                out[i, : lens[i]] = s
                mask[i, : lens[i]] = True
        if trusted:
            return cls._trusted(out, mask, height, width)
        return cls(out, mask, height, width)

    @classmethod
    def from_samples(
        cls,
        samples: Sequence[ArrayLike],
        height: int,
        width: int,
        columns: str = "xytp",
        time_unit: str = "s",
        t0: Optional[Sequence[Optional[float]]] = None,
        polarity: str = "auto",
        sort: bool = False,
        max_events: Optional[int] = None,
    ) -> "EventBatch":
        """A list of variable-length ``[n_i, 4]`` arrays/tensors -> padded batch.

        Args:
            samples: numpy arrays or tensors of shape ``[n_i, 4]``; ``n_i = 0`` is legal.
            columns: the column order of the arrays, a permutation of ``"xytp"``.
            time_unit: unit of the raw stamps: ``"s"``, ``"ms"``, ``"us"`` or ``"ns"``.
            t0: per-sample window start in the raw unit (default: each sample's first stamp).
                Stamps are made relative to it in 64-bit before the float32 cast.
            polarity: ``"auto"``, ``"01"``, ``"pm1"`` or ``"bool"``.
            sort: sort unsorted samples by time (stable) instead of raising.
            max_events: pad every sample to this length (error if one is longer).
        """
        if isinstance(samples, (np.ndarray, Tensor)) and samples.ndim == 2:
            raise ValueError("from_samples takes a list of [n_i, 4] arrays; use from_array for one sample")
        if t0 is not None and len(t0) != len(samples):
            raise ValueError(f"t0 has {len(t0)} entries for {len(samples)} samples")
        prepared = []
        for i, s in enumerate(samples):
            where = f"sample {i}"
            cols = _split_columns(s, columns, where)
            prepared.append(
                _prepare_sample(*cols, height, width, time_unit, None if t0 is None else t0[i], polarity, sort, where)
            )
        return cls.from_tensors(prepared, height, width, max_events, trusted=True)

    @classmethod
    def from_array(
        cls,
        array: ArrayLike,
        height: int,
        width: int,
        columns: str = "xytp",
        time_unit: str = "s",
        t0: Optional[float] = None,
        polarity: str = "auto",
        sort: bool = False,
        max_events: Optional[int] = None,
    ) -> "EventBatch":
        """One ``[N, 4]`` array or tensor (column order ``columns``) -> a batch of one.

        See :meth:`from_samples` for the arguments.
        """
        return cls.from_samples(
            [array], height, width, columns, time_unit, None if t0 is None else [t0], polarity, sort, max_events
        )

    @classmethod
    def from_tonic(
        cls,
        samples: Union[np.ndarray, Mapping, Sequence[Union[np.ndarray, Mapping]]],
        sensor_size: Tuple[int, int, int],
        t0: Optional[Sequence[Optional[float]]] = None,
        time_unit: str = "us",
        polarity: str = "auto",
        sort: bool = False,
        max_events: Optional[int] = None,
    ) -> "EventBatch":
        """tonic structured arrays (fields x, y, t, p; t in microseconds) -> batch.

        Args:
            samples: one structured array / dict of columns, or a list of them.
            sensor_size: tonic's ``(W, H, P)``.
            t0: optional per-sample window start in microseconds.
        """
        if sensor_size is None:
            raise ValueError("from_tonic: sensor_size is None (tonic datasets whose sample sizes vary, such as "
                             "NCALTECH101, have no fixed sensor_size); pass (W, H, 2) yourself, e.g. the largest "
                             "frame of the dataset, or (int(ev['x'].max()) + 1, int(ev['y'].max()) + 1, 2) per sample")
        if not isinstance(sensor_size, (tuple, list)) or len(sensor_size) < 2:
            raise ValueError(f"sensor_size must be tonic's (W, H, P), got {sensor_size!r}")
        width, height = int(sensor_size[0]), int(sensor_size[1])
        if isinstance(samples, Mapping) or _is_structured(samples):
            samples = [samples]
        if t0 is not None and len(t0) != len(samples):
            raise ValueError(f"t0 has {len(t0)} entries for {len(samples)} samples")
        prepared = []
        for i, s in enumerate(samples):
            where = f"sample {i}"
            cols = _fields(s, where)
            prepared.append(
                _prepare_sample(*cols, height, width, time_unit, None if t0 is None else t0[i], polarity, sort, where,
                                structured=True)
            )
        return cls.from_tensors(prepared, height, width, max_events, trusted=True)

    @staticmethod
    def collate(batches: Sequence["EventBatch"]) -> "EventBatch":
        """Concatenate batches of the same sensor size along the batch axis."""
        if not batches:
            raise ValueError("collate: no batches given")
        h, w = batches[0].height, batches[0].width
        if any((b.height, b.width) != (h, w) for b in batches):
            raise ValueError("collate: batches have different sensor sizes; crop or resize first")
        samples = [s for b in batches for s in b.unbind()]
        return EventBatch.from_tensors(samples, h, w)


# --------------------------------------------------------------------------------------
# windows over a stream
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Windows:
    """Windows over a time-sorted stream.

    Attributes:
        start: int64 ``[W]`` first event index of each window.
        stop: int64 ``[W]`` one past the last event index.
        t_start: float64 ``[W]`` window start time (raw unit of the stream); for FEN windows
            the stamp of the first event, for FIT windows the interval start.
        t_end: float64 ``[W]`` window end time.
    """

    start: np.ndarray
    stop: np.ndarray
    t_start: np.ndarray
    t_end: np.ndarray

    def __len__(self) -> int:
        return len(self.start)

    def __getitem__(self, idx: Any) -> "Windows":
        return Windows(self.start[idx], self.stop[idx], self.t_start[idx], self.t_end[idx])


def _sorted_times(t: ArrayLike) -> np.ndarray:
    t = t.detach().cpu().numpy() if isinstance(t, Tensor) else np.asarray(t)
    if t.ndim != 1:
        raise ValueError(f"timestamps must be 1-D, got shape {t.shape}")
    t = t.astype(np.float64) if t.dtype.kind == "f" else t.astype(np.int64)
    if t.dtype.kind == "f" and not np.isfinite(t).all():
        raise ValueError("timestamps contain NaN or inf; drop those events first")
    if t.size > 1 and (np.diff(t) < 0).any():
        raise ValueError("timestamps are not sorted; sort the stream (np.argsort(t, kind='stable')) first")
    return t


def fen_windows(t: ArrayLike, num_events: int, stride: Optional[int] = None, drop_last: bool = True) -> Windows:
    """Fixed-event-number windows over a sorted stream.

    Args:
        t: ``[E]`` sorted timestamps (any unit).
        num_events: events per window (the paper uses 20000).
        stride: events between window starts (default ``num_events``: no overlap).
        drop_last: drop a final window shorter than ``num_events``.
    """
    stride = num_events if stride is None else stride
    for name, v in (("num_events", num_events), ("stride", stride)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, (bool, np.bool_)) or v <= 0:
            raise ValueError(f"{name} must be a positive int (events), got {v!r}")
    ts = _sorted_times(t)
    e = len(ts)
    last = e - num_events if drop_last else e - 1
    start = np.arange(0, max(last, -1) + 1, stride, dtype=np.int64) if e else np.zeros(0, np.int64)
    stop = np.minimum(start + num_events, e)
    t_start = ts[start].astype(np.float64) if len(start) else np.zeros(0)
    t_end = ts[stop - 1].astype(np.float64) if len(start) else np.zeros(0)
    return Windows(start, stop, t_start, t_end)


def fit_windows(
    t: ArrayLike,
    interval: float,
    stride: Optional[float] = None,
    t_begin: Optional[float] = None,
    t_end: Optional[float] = None,
) -> Windows:
    """Fixed-interval windows ``[t_begin + k*stride, ... + interval)`` over a sorted stream.

    Windows may be empty (``start == stop``): that is legal and gives zero grids.

    Args:
        t: ``[E]`` sorted timestamps.
        interval: window length, in the unit of ``t``.
        stride: time between window starts (default ``interval``).
        t_begin, t_end: covered span (default first / last stamp). Only complete windows.
    """
    if not interval > 0:
        raise ValueError(f"interval must be positive, got {interval}")
    stride = interval if stride is None else stride
    if not stride > 0:
        raise ValueError(f"stride must be positive, got {stride}")
    ts = _sorted_times(t)
    if len(ts) == 0 and (t_begin is None or t_end is None):
        return Windows(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    lo = float(ts[0]) if t_begin is None else float(t_begin)
    hi = float(ts[-1]) if t_end is None else float(t_end)
    count = int(np.floor((hi - lo - interval) / stride + 1e-9)) + 1 if hi - lo >= interval else 0
    t_start = lo + stride * np.arange(max(count, 0), dtype=np.float64)
    t_stop = t_start + interval
    start = np.searchsorted(ts, t_start, side="left").astype(np.int64)
    stop = np.searchsorted(ts, t_stop, side="left").astype(np.int64)
    return Windows(start, stop, t_start, t_stop)


def _pick(total: int, n: int, mode: str, seed: Optional[int]) -> np.ndarray:
    if n < 0:
        raise ValueError(f"n must be non-negative, got {n}")
    if total <= n:
        return np.arange(total, dtype=np.int64)
    if mode == "random":
        rng = np.random.default_rng(seed)
        return np.sort(rng.choice(total, size=n, replace=False)).astype(np.int64)
    if mode == "uniform":
        # evenly spaced, always including the first; distinct because total > n
        return np.floor(np.arange(n) * (total / n)).astype(np.int64)
    raise ValueError(f"mode={mode!r} must be 'random' or 'uniform'")


def select_windows(windows: Windows, n: int, mode: str = "uniform", seed: Optional[int] = None) -> Windows:
    """Pick ``n`` of the windows (all of them if fewer): ``"uniform"`` stride or ``"random"`` with ``seed``."""
    return windows[_pick(len(windows), n, mode, seed)]


def sample_events(num_events: int, n: int, mode: str = "random", seed: Optional[int] = None) -> np.ndarray:
    """Sorted int64 indices of ``n`` distinct events out of ``num_events``.

    With fewer than ``n`` events all indices are returned (no duplicates): pad the batch
    with ``max_events=n`` and let the mask mark the missing rows.
    ``mode``: ``"random"`` (without replacement, ``seed``) or ``"uniform"`` (even stride).
    """
    return _pick(num_events, n, mode, seed)
