"""Event-stream filters applied before windowing (as ``tonic.transforms.RefractoryPeriod``).

Why a refractory filter for E2P: a fixed-event-number window (FEN, 20000 events) over a
scene with a very bright light is filled by the light's edges, each pixel there firing a
burst of ~log(contrast)/threshold events per pass. On the synthetic challenging flight
(HDR emitters) the median window then spans ~2 ms instead of ~23 ms and most of its
events sit on the emitter edges, so the window shows almost nothing of the scene. A
1 ms per-pixel refractory period keeps one event per burst and leaves ordinary scene
motion untouched (it removes <1 % of the normal flight's events).
"""
from __future__ import annotations

from typing import Optional

import numpy as np


def refractory_mask_reference(x: np.ndarray, y: np.ndarray, t: np.ndarray, period: float) -> np.ndarray:
    """Reference (a loop over events in time order): keep an event iff its pixel's last *kept*
    event is at least ``period`` seconds earlier. Returns a bool mask ``[N]``."""
    last = {}
    keep = np.zeros(len(t), bool)
    for i in np.argsort(t, kind="stable"):
        key = (int(x[i]), int(y[i]))
        if key not in last or t[i] - last[key] >= period:
            keep[i] = True
            last[key] = t[i]
    return keep


def refractory_keep(pix: np.ndarray, t: np.ndarray, period: float, last: Optional[np.ndarray] = None) -> np.ndarray:
    """The refractory rule on integer pixel ids ``pix [N]`` (>= 0): keep an event iff its
    pixel's last kept event is at least ``period`` earlier. Vectorised across pixels: events
    are grouped by pixel in time order (ties: input order) and the r-th event of every pixel
    is decided in one step, so the loop runs as often as the busiest pixel has events.

    ``last`` (float, indexed by pixel id): each pixel's last kept time before these events,
    updated in place (a simulator carries it from step to step); ``None``: no earlier events.
    Returns a bool mask ``[N]``."""
    order = np.lexsort((np.arange(len(t)), t, pix))
    p, ts = pix[order], t[order]
    first = np.ones(len(p), bool)
    first[1:] = p[1:] != p[:-1]
    rank = np.arange(len(p)) - np.nonzero(first)[0][np.cumsum(first) - 1]
    if last is None:
        last = np.full(int(p.max()) + 1, -np.inf)
    keep_sorted = np.zeros(len(p), bool)
    by_rank = np.argsort(rank, kind="stable")
    bounds = np.searchsorted(rank[by_rank], np.arange(int(rank.max()) + 2))
    for r in range(int(rank.max()) + 1):
        sel = by_rank[bounds[r] : bounds[r + 1]]  # at most one event per pixel
        ok = ts[sel] - last[p[sel]] >= period
        keep_sorted[sel[ok]] = True
        last[p[sel[ok]]] = ts[sel[ok]]
    keep = np.zeros(len(t), bool)
    keep[order] = keep_sorted
    return keep


def refractory_mask(x: np.ndarray, y: np.ndarray, t: np.ndarray, period: float) -> np.ndarray:
    """:func:`refractory_mask_reference`, vectorised (:func:`refractory_keep`), with input checks."""
    x, y, t = np.asarray(x), np.asarray(y), np.asarray(t, np.float64)
    if not (len(x) == len(y) == len(t)):
        raise ValueError(f"x, y, t must have one length, got {len(x)}, {len(y)}, {len(t)}")
    if not np.isfinite(period) or period < 0:
        raise ValueError(f"refractory period must be a finite number of seconds >= 0, got {period}")
    if len(t) == 0 or period == 0:
        return np.ones(len(t), bool)
    if not np.isfinite(t).all():
        raise ValueError("event times contain NaN or inf; drop those events first")
    return refractory_keep(y.astype(np.int64) * (int(x.max()) + 1) + x.astype(np.int64), t, period)


class RefractoryFiltered:
    """A sequence (e.g. :class:`tasks.data.mvsec.MVSECSequence`) whose events pass a per-pixel
    refractory filter of ``period`` seconds; everything else (frames, poses, calibration,
    scans) is the wrapped sequence's. The filtered events are held in memory."""

    def __init__(self, seq, period: float) -> None:
        self._seq, self.period = seq, float(period)
        ev = np.asarray(seq.events(0, None))
        self._ev = ev[refractory_mask(ev[:, 0], ev[:, 1], ev[:, 2], self.period)]
        self.kept_fraction = len(self._ev) / max(len(ev), 1)

    def __getattr__(self, name):  # frames, poses, calib, name, data_path, pose(), scans() ...
        return getattr(self._seq, name)

    def __len__(self) -> int:
        return len(self._ev)

    @property
    def t_start(self) -> float:
        return float(self._ev[0, 2]) if len(self._ev) else 0.0

    @property
    def t_end(self) -> float:
        return float(self._ev[-1, 2]) if len(self._ev) else 0.0

    def events(self, start: int = 0, stop: Optional[int] = None) -> np.ndarray:
        return self._ev[start:stop]

    def index_at(self, t: float, side: str = "left") -> int:
        return int(np.searchsorted(self._ev[:, 2], t, side=side))

    def events_between(self, t0: float, t1: float) -> np.ndarray:
        return self._ev[self.index_at(t0) : self.index_at(t1)]

    def times(self) -> np.ndarray:
        return self._ev[:, 2]
