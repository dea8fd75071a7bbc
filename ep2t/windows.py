"""Windows over a time-sorted stream: fixed event number (FEN), fixed interval (FIT), a
selection of them, and event sampling."""
from __future__ import annotations

import dataclasses
from typing import Any, Optional

import numpy as np
from torch import Tensor

from .convert import ArrayLike

__all__ = ["Windows", "fen_windows", "fit_windows", "select_windows", "sample_events"]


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
