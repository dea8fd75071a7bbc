"""The benchmarks' event windows: moving edges with noise (the structure real windows have)
or uniform events, as ``EventBatch``es."""
from __future__ import annotations

import numpy as np

__all__ = ["edge_events", "uniform_events", "window_batch"]


def edge_events(n: int, size: int, seed: int, noise: float = 0.1) -> np.ndarray:
    """float64 ``[n, 4]`` (x, y, t s, p): events on moving line edges + uniform noise, time-sorted."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0, 0.05, n))
    n_edges = 12
    which = rng.integers(0, n_edges, n)
    angle = rng.uniform(0, np.pi, n_edges)
    offset0 = rng.uniform(0.2, 0.8, n_edges) * size
    speed = rng.uniform(-2000, 2000, n_edges)  # px / s
    along = rng.uniform(-0.5, 0.5, n) * size * rng.uniform(0.3, 1.0, n_edges)[which]
    c = size / 2
    nrm = offset0[which] - c + speed[which] * t + rng.normal(0, 1.0, n)  # distance of the edge from the centre
    x = np.mod(c + np.cos(angle[which]) * nrm - np.sin(angle[which]) * along, size)
    y = np.mod(c + np.sin(angle[which]) * nrm + np.cos(angle[which]) * along, size)
    is_noise = rng.random(n) < noise
    x[is_noise] = rng.uniform(0, size, is_noise.sum())
    y[is_noise] = rng.uniform(0, size, is_noise.sum())
    p = np.where(speed[which] > 0, 1.0, -1.0)
    p[is_noise] = rng.choice([-1.0, 1.0], is_noise.sum())
    return np.stack([np.floor(x), np.floor(y), t, p], 1)


def uniform_events(n: int, size: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.integers(0, size, n), rng.integers(0, size, n), np.sort(rng.uniform(0, 0.05, n)),
                     rng.choice([-1.0, 1.0], n)], 1).astype(np.float64)


def window_batch(kind: str, fen: int, points: int, size: int, seed: int = 0):
    from ep2t import EventBatch, sample_events

    window = (edge_events if kind == "edges" else uniform_events)(fen, size, seed)
    idx = sample_events(len(window), points, "random", seed)
    return EventBatch.from_array(window[idx], size, size)
