"""Recognition sets: N-Caltech101-like (saccades over static patterns) and N-Cars-like.

Patterns are analytic images (signed-distance shapes with soft edges over a faint
background texture), so any sub-pixel shift is rendered exactly. N-Caltech101-style
samples: the sensor makes three saccades (a triangle of ~100 ms each) in front of the
static pattern; N-Cars-style samples: 120x100, 100 ms, a car-like silhouette or clutter
moving across the view.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Dict, Tuple

import numpy as np

from .esim import EventSimulator, SimulatorConfig, simulate
from .writers import write_ncaltech_bin, write_ncars_dat

# every class stays distinguishable under the instance augmentations (any rotation, scale
# 0.25-0.4 of the frame): no two are one shape rotated (horizontal / vertical stripes were)
# or rescaled (a diamond was a square turned 45 deg, within the scale range)
SHAPES = ["circle", "square", "triangle", "cross", "ring", "stripes", "concentric", "checker", "ellipse", "star"]


def shape_sdf(name: str, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Signed distance (negative inside) of a unit-size shape in local coordinates."""
    if name == "circle":
        return np.hypot(u, v) - 0.8
    if name == "square":
        return np.maximum(np.abs(u), np.abs(v)) - 0.7
    if name == "triangle":
        return np.maximum.reduce([-v - 0.5, 0.866 * u + 0.5 * v - 0.5, -0.866 * u + 0.5 * v - 0.5])
    if name == "cross":
        return np.minimum(np.maximum(np.abs(u) - 0.8, np.abs(v) - 0.25), np.maximum(np.abs(u) - 0.25, np.abs(v) - 0.8))
    if name == "ring":
        return np.abs(np.hypot(u, v) - 0.6) - 0.18
    if name == "stripes":
        return np.maximum(np.sin(v * 8) * 0.2, np.maximum(np.abs(u), np.abs(v)) - 0.8)
    if name == "concentric":  # rings inside a disc: stripes bent round its centre
        return np.maximum(np.sin(np.hypot(u, v) * 16) * 0.2, np.hypot(u, v) - 0.85)  # two rings and a disc
    if name == "checker":
        return np.maximum(np.sin(u * 6) * np.sin(v * 6) * 0.3, np.maximum(np.abs(u), np.abs(v)) - 0.8)
    if name == "ellipse":  # 2:1, unlike any scaled circle
        return (np.hypot(u / 0.9, v / 0.45) - 1.0) * 0.45
    if name == "star":
        r, a = np.hypot(u, v), np.arctan2(v, u)
        return r - (0.45 + 0.3 * np.cos(5 * a))
    raise ValueError(name)


def pattern(name: str, rng: np.random.Generator, width: int, height: int) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """Intensity function ``f(x, y)`` of one random instance of class ``name``."""
    cx, cy = rng.uniform(0.35, 0.65) * width, rng.uniform(0.35, 0.65) * height
    scale = rng.uniform(0.25, 0.4) * min(width, height)
    ang = rng.uniform(0, 2 * np.pi)
    ca, sa = np.cos(ang), np.sin(ang)
    fx, fy, ph = rng.uniform(0.05, 0.15), rng.uniform(0.05, 0.15), rng.uniform(0, 6.28)

    def f(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        u, v = (x - cx) / scale, (y - cy) / scale
        u, v = ca * u + sa * v, -sa * u + ca * v
        inside = 1 / (1 + np.exp(np.clip(shape_sdf(name, u, v) * scale / 0.8, -50, 50)))
        background = 0.25 + 0.05 * np.sin(x * fx + ph) * np.sin(y * fy)
        return background + 0.55 * inside

    return f


def saccade_sample(f, width: int, height: int, rng: np.random.Generator, sim_cfg: SimulatorConfig, seed: int,
                   duration: float = 0.3, amplitude: float = 3.0) -> np.ndarray:
    """Events of a sensor making three saccades (a triangle) over the static image ``f``."""
    corners = np.array([[0, 0], [amplitude, amplitude * 0.6], [-amplitude * 0.4, amplitude], [0, 0]])
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)

    def render(t: float) -> np.ndarray:
        s = np.clip(t / duration, 0, 1) * 3
        i = min(int(s), 2)
        d = corners[i] + (corners[i + 1] - corners[i]) * (s - i)
        return f(xs + d[0], ys + d[1])

    sim = EventSimulator(height, width, sim_cfg, seed)
    events, _ = simulate(render, 0.0, duration, sim, dt0=1e-3)
    return events


def moving_sample(f, width: int, height: int, velocity: Tuple[float, float], sim_cfg: SimulatorConfig, seed: int,
                  duration: float = 0.1) -> np.ndarray:
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)

    def render(t: float) -> np.ndarray:
        return f(xs - velocity[0] * t, ys - velocity[1] * t)

    return simulate(render, 0.0, duration, EventSimulator(height, width, sim_cfg, seed), dt0=5e-4)[0]


def write_ncaltech_like(out: Path, n_classes: int, per_class: int, seed: int, size: Tuple[int, int] = (240, 180),
                        progress=None) -> Dict[str, int]:
    """``out/Caltech101/<class>/image_XXXX.bin``; sample sizes vary around ``size`` (W, H)."""
    rng = np.random.default_rng(seed)
    cfg = SimulatorConfig(min_dt=2e-3, max_dt=5e-3, sigma=0.03)
    counts = {}
    for c in range(n_classes):
        name = SHAPES[c % len(SHAPES)] + ("" if c < len(SHAPES) else f"_{c // len(SHAPES)}")
        for i in range(per_class):
            w = int(rng.integers(int(size[0] * 0.6), size[0] + 1))
            h = int(rng.integers(int(size[1] * 0.6), size[1] + 1))
            ev = saccade_sample(pattern(SHAPES[c % len(SHAPES)], rng, w, h), w, h, rng, cfg, seed * 100003 + c * 1000 + i)
            write_ncaltech_bin(out / "Caltech101" / name / f"image_{i + 1:04d}.bin", ev["x"], ev["y"],
                               np.round(ev["t"] * 1e6).astype(np.int64), ev["p"])
            counts[name] = counts.get(name, 0) + 1
            if progress:
                progress(1)
    return counts


def write_ncars_like(out: Path, per_class_train: int, per_class_test: int, seed: int, progress=None) -> Dict[str, int]:
    """``out/n-cars_{train,test}/{cars,background}/obj_XXXXX_td.dat``, 120x100, 100 ms."""
    rng = np.random.default_rng(seed)
    w, h = 120, 100
    cfg = SimulatorConfig(min_dt=5e-4, max_dt=2e-3)
    counts = {}
    k = 0
    for split, n in (("n-cars_train", per_class_train), ("n-cars_test", per_class_test)):
        for cls in ("cars", "background"):
            for i in range(n):
                if cls == "cars":
                    f = _car(rng, w, h)
                else:
                    f = pattern(SHAPES[int(rng.integers(len(SHAPES)))], rng, w, h)
                vel = (rng.uniform(60, 200) * rng.choice([-1, 1]), rng.uniform(-20, 20))
                ev = moving_sample(f, w, h, vel, cfg, seed * 7919 + k)
                k += 1
                write_ncars_dat(out / split / cls / f"obj_{i:05d}_td.dat", ev["x"], ev["y"],
                                np.round(ev["t"] * 1e6).astype(np.int64), ev["p"])
                counts[f"{split}/{cls}"] = counts.get(f"{split}/{cls}", 0) + 1
                if progress:
                    progress(1)
    return counts


def _car(rng: np.random.Generator, w: int, h: int):
    cx, cy = rng.uniform(0.35, 0.65) * w, rng.uniform(0.45, 0.6) * h
    L, H = rng.uniform(0.45, 0.6) * w, rng.uniform(0.18, 0.25) * h

    def f(x, y):
        body = np.maximum(np.abs(x - cx) - L / 2, np.abs(y - cy) - H / 2)
        cabin = np.maximum(np.abs(x - cx + L * 0.05) - L * 0.25, np.abs(y - (cy - H * 0.9)) - H * 0.45)
        wheels = np.minimum(np.hypot(x - (cx - L * 0.3), y - (cy + H / 2)), np.hypot(x - (cx + L * 0.3), y - (cy + H / 2))) - H * 0.4
        d = np.minimum(np.minimum(body, cabin), wheels)
        return 0.3 + 0.5 / (1 + np.exp(np.clip(d / 0.8, -50, 50)))

    return f
