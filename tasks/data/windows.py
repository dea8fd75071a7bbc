"""The event-window helper every window builder uses (flow windows, reconstruction windows,
E2P samples): keep the events inside a crop, move them to crop pixels and make time relative
to the window's start."""
from __future__ import annotations

import numpy as np


def crop_window(ev: np.ndarray, t0: float, x0: int, y0: int, width: int, height: int) -> np.ndarray:
    """Events ``ev [n, 4]`` (x, y, t s, p) with ``x0 <= x < x0 + width`` and ``y0 <= y < y0 +
    height`` as float32 ``[m, 4]``: x, y in crop pixels, t in s from ``t0``, p unchanged (order
    kept). The arithmetic is float64 and rounded once, so a window's times do not depend on how
    its file stored them."""
    ev = np.asarray(ev, dtype=np.float64)
    keep = (ev[:, 0] >= x0) & (ev[:, 0] < x0 + width) & (ev[:, 1] >= y0) & (ev[:, 1] < y0 + height)
    e = ev[keep]
    if not len(e):
        return np.zeros((0, 4), np.float32)
    return np.stack([e[:, 0] - x0, e[:, 1] - y0, e[:, 2] - t0, e[:, 3]], 1).astype(np.float32)


# the share of event windows that may be empty before a dataset is refused as unable to train
MAX_EMPTY_SHARE = 0.5


def check_window_counts(counts, where: str) -> None:
    """Refuse a dataset whose event windows are mostly empty (``counts``: events per window):
    frames whose stamps miss the events train on nothing and evaluate as if they had."""
    counts = np.asarray(counts)
    empty = int((counts == 0).sum())
    if len(counts) and empty > MAX_EMPTY_SHARE * len(counts):
        raise ValueError(f"{where}: {empty} of {len(counts)} event windows are empty; the frame stamps do not meet the "
                         "events (check their unit and order against the events', or the sequence's files)")


def subsample(ev: np.ndarray, n: int, seed: int) -> np.ndarray:
    """At most ``n`` events of ``ev [m, 4]`` (random, sorted, no duplicates)."""
    from ep2t import sample_events

    return ev[sample_events(len(ev), n, "random", seed)] if len(ev) > n else ev
