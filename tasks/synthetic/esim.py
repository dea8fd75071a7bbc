"""ESIM-style event simulator (log-intensity contrast thresholds, per-pixel reference levels).

Each pixel keeps a reference log intensity ``ref``. Between two render samples ``(t0, L0)``
and ``(t1, L1)`` of ``L = log(I + eps)``, every crossing of the levels
``ref + k * C_on`` (upward) or ``ref - k * C_off`` (downward) emits an event at the time
interpolated linearly in log space, ``t0 + (t1 - t0) * (level - L0) / (L1 - L0)``, and
moves ``ref`` to that level. Thresholds vary per pixel (``N(C, sigma)``, clipped at 0.01).

Noise and non-idealities (all off with their defaults at 0):

* refractory period: a crossing within ``refractory`` seconds of the pixel's previous
  event emits nothing; the reference still moves (the crossing is consumed), so the
  pixel does not fire a burst of stale events afterwards;
* shot noise: Poisson events of random polarity at ``shot_noise_hz`` per pixel; they do
  not touch the reference;
* leak: the reference drifts down by ``leak_hz * C_on`` per second, which produces
  spontaneous ON events at about ``leak_hz`` per pixel.

Sampling (:func:`simulate`): adaptive, so that no pixel's log intensity changes by more
than ``max_log_step`` (default the threshold) between two accepted samples; a sample that
changes more is rejected and the step halved, down to ``min_dt`` (the documented rate cap:
occlusion edges jump across a point-sampled pixel, which no step resolves, and cheap
presets cap the render rate; there the linear interpolation spreads the crossings). Output events are
sorted by time (stable), with float64 seconds.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from tasks.data.filters import refractory_keep


@dataclasses.dataclass
class SimulatorConfig:
    contrast: float = 0.2
    sigma: float = 0.03
    refractory: float = 0.0
    shot_noise_hz: float = 0.0
    leak_hz: float = 0.0
    eps: float = 1e-3
    min_dt: float = 2e-4
    max_dt: float = 1e-2
    max_log_step: Optional[float] = None  # default: the contrast threshold


EVENT_DTYPE = np.dtype([("x", np.int16), ("y", np.int16), ("t", np.float64), ("p", np.int8)])


class EventSimulator:
    """Per-pixel state of a ``height x width`` event sensor; feed it samples in time order."""

    def __init__(self, height: int, width: int, config: SimulatorConfig = SimulatorConfig(), seed: int = 0) -> None:
        self.h, self.w, self.cfg = height, width, config
        self.rng = np.random.default_rng(seed)
        n = height * width
        c = config.contrast
        if config.sigma > 0:
            self.c_on = np.clip(self.rng.normal(c, config.sigma, n), 0.01, None)
            self.c_off = np.clip(self.rng.normal(c, config.sigma, n), 0.01, None)
        else:
            self.c_on = np.full(n, c)
            self.c_off = np.full(n, c)
        self.ref: Optional[np.ndarray] = None
        self.L: Optional[np.ndarray] = None
        self.t: float = 0.0
        self.last_t = np.full(n, -np.inf)

    def log_intensity(self, irradiance: np.ndarray) -> np.ndarray:
        return np.log(irradiance.astype(np.float64).reshape(-1) + self.cfg.eps)

    def reset(self, irradiance: np.ndarray, t: float) -> None:
        self.L = self.log_intensity(irradiance)
        self.ref = self.L.copy()
        self.t = float(t)
        self.last_t[:] = -np.inf

    def step(self, irradiance: np.ndarray, t1: float, log_irradiance: Optional[np.ndarray] = None) -> np.ndarray:
        """Events in ``(t, t1]`` given the new sample; returns a structured array, time-sorted.

        ``log_irradiance``: ``self.log_intensity(irradiance)`` when the caller has it already
        (:func:`simulate` computes it to test the step), so it is not computed twice."""
        if self.L is None:
            raise RuntimeError("call reset() with the first sample before step()")
        if t1 <= self.t:
            raise ValueError(f"samples must advance in time: got t1={t1} after t={self.t}")
        cfg = self.cfg
        L0, L1, t0 = self.L, self.log_intensity(irradiance) if log_irradiance is None else log_irradiance, self.t
        dt = t1 - t0
        if cfg.leak_hz > 0:
            self.ref = self.ref - cfg.leak_hz * self.c_on * dt
        diff = L1 - self.ref
        n_on = np.floor(np.maximum(diff, 0) / self.c_on).astype(np.int64)
        n_off = np.floor(np.maximum(-diff, 0) / self.c_off).astype(np.int64)
        chunks = []
        for n, sign, c in ((n_on, 1, self.c_on), (n_off, -1, self.c_off)):
            pix = np.nonzero(n)[0]
            if len(pix) == 0:
                continue
            counts = n[pix]
            rep = np.repeat(pix, counts)
            k = np.arange(len(rep)) - np.repeat(np.cumsum(counts) - counts, counts) + 1  # 1..n per pixel
            level = self.ref[rep] + sign * k * c[rep]
            dl = L1[rep] - L0[rep]
            frac = np.where(np.abs(dl) > 1e-12, (level - L0[rep]) / np.where(np.abs(dl) > 1e-12, dl, 1.0), 1.0)
            ts = t0 + dt * np.clip(frac, 0.0, 1.0)
            chunks.append((rep, ts, np.full(len(rep), sign, np.int8), k))
            self.ref[pix] += sign * counts * c[pix]
        events = self._refractory(chunks)
        if cfg.shot_noise_hz > 0:
            m = self.rng.poisson(cfg.shot_noise_hz * self.h * self.w * dt)
            if m:
                noise = np.empty(m, EVENT_DTYPE)
                pix = self.rng.integers(0, self.h * self.w, m)
                noise["x"], noise["y"] = pix % self.w, pix // self.w
                noise["t"] = t0 + dt * self.rng.random(m)
                noise["p"] = self.rng.choice(np.array([-1, 1], np.int8), m)
                events = np.concatenate([events, noise])
        self.L, self.t = L1, float(t1)
        order = np.argsort(events["t"], kind="stable")
        return events[order]

    def _refractory(self, chunks) -> np.ndarray:
        if not chunks:
            return np.empty(0, EVENT_DTYPE)
        pix = np.concatenate([c[0] for c in chunks])
        ts = np.concatenate([c[1] for c in chunks])
        ps = np.concatenate([c[2] for c in chunks])
        if self.cfg.refractory > 0:
            # per pixel, keep an event only if the pixel's last kept event (possibly from an
            # earlier step: self.last_t) is at least `refractory` earlier; the output stays in
            # (pixel, time) order, which the stable time sort in step() breaks ties by
            order = np.lexsort((ts, pix))
            pix, ts, ps = pix[order], ts[order], ps[order]
            keep = refractory_keep(pix, ts, self.cfg.refractory, self.last_t)
            pix, ts, ps = pix[keep], ts[keep], ps[keep]
        out = np.empty(len(pix), EVENT_DTYPE)
        out["x"], out["y"], out["t"], out["p"] = pix % self.w, pix // self.w, ts, ps
        return out


def simulate(
    render: Callable[[float], np.ndarray],
    t_start: float,
    t_end: float,
    sim: EventSimulator,
    dt0: float = 1e-3,
    on_sample: Optional[Callable[[float, np.ndarray], None]] = None,
    progress: Optional[Callable[[float], None]] = None,
) -> Tuple[np.ndarray, Dict[str, float]]:
    """Run ``sim`` over ``[t_start, t_end]`` with adaptive sampling of ``render(t) -> irradiance``.

    Returns the events (structured array x, y, t [float64 s], p [-1/+1], time-sorted) and
    statistics (accepted / rejected samples, mean step).
    """
    cfg = sim.cfg
    max_step = cfg.max_log_step or cfg.contrast
    img = render(t_start)
    sim.reset(img, t_start)
    if on_sample:
        on_sample(t_start, img)
    t, dt = t_start, dt0
    out: List[np.ndarray] = []
    accepted = rejected = 0
    while t < t_end - 1e-12:
        t1 = min(t + dt, t_end)
        img = render(t1)
        L1 = sim.log_intensity(img)
        change = float(np.max(np.abs(L1 - sim.L)))
        if change > max_step and (t1 - t) > cfg.min_dt * 1.0001:
            dt = max((t1 - t) / 2, cfg.min_dt)
            rejected += 1
            continue
        out.append(sim.step(img, t1, log_irradiance=L1))
        if on_sample:
            on_sample(t1, img)
        accepted += 1
        # aim the next step at ~70% of the allowed change
        grow = 0.7 * max_step / max(change, 1e-9)
        dt = float(np.clip((t1 - t) * np.clip(grow, 0.5, 2.0), cfg.min_dt, cfg.max_dt))
        t = t1
        if progress:
            progress(t)
    events = np.concatenate(out) if out else np.empty(0, EVENT_DTYPE)
    stats = {"accepted": accepted, "rejected": rejected, "mean_dt": (t_end - t_start) / max(accepted, 1),
             "events": len(events)}
    return events, stats
