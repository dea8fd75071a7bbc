"""Recognition sets: N-Caltech101-like (saccades over static patterns) and N-Cars-like.

Patterns are analytic images (signed-distance shapes with soft edges over a faint
background texture), so any sub-pixel shift is rendered exactly. N-Caltech101-style
samples: the sensor makes three saccades (a triangle of ~100 ms each) in front of the
static pattern; N-Cars-style samples: 120x100, 100 ms, a cluttered street scene under
ego-motion, with or without a car (``street_scene``), and sensor shot noise.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Dict, List, Tuple

import numpy as np

from tasks.synthetic.esim import EventSimulator, SimulatorConfig, simulate
from tasks.synthetic.writers import write_ncaltech_bin, write_ncars_dat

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


def soft_mask(d: np.ndarray, edge: float = 0.8) -> np.ndarray:
    """The soft mask (1 inside, 0 outside) of a signed distance in pixels (negative inside),
    ``edge`` pixels wide."""
    return 1 / (1 + np.exp(np.clip(d / edge, -50, 50)))


def shape_mask(name: str, cx: float, cy: float, scale: float, ca: float, sa: float) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """Soft mask ``alpha(x, y)`` of shape ``name`` centred at ``(cx, cy)``, ``scale`` pixels
    per unit, turned by the angle whose cosine and sine are ``ca``, ``sa``."""

    def alpha(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        u, v = (x - cx) / scale, (y - cy) / scale
        u, v = ca * u + sa * v, -sa * u + ca * v
        return soft_mask(shape_sdf(name, u, v) * scale)

    return alpha


def pattern(name: str, rng: np.random.Generator, width: int, height: int) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """Intensity function ``f(x, y)`` of one random instance of class ``name``."""
    cx, cy = rng.uniform(0.35, 0.65) * width, rng.uniform(0.35, 0.65) * height
    scale = rng.uniform(0.25, 0.4) * min(width, height)
    ang = rng.uniform(0, 2 * np.pi)
    ca, sa = np.cos(ang), np.sin(ang)
    fx, fy, ph = rng.uniform(0.05, 0.15), rng.uniform(0.05, 0.15), rng.uniform(0, 6.28)
    inside = shape_mask(name, cx, cy, scale, ca, sa)

    def f(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        background = 0.25 + 0.05 * np.sin(x * fx + ph) * np.sin(y * fy)
        return background + 0.55 * inside(x, y)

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


# N-Cars-like scenes (data version 4). Earlier versions drew a lone car silhouette on a flat
# background against rotated shapes: every trained model reached 1.0 validation accuracy within
# a few epochs, so the set could not tell two models apart. Like the real recordings (a camera
# on a driving car), both classes now show a cluttered scene under ego-motion, background clutter
# includes car parts (boxes, discs), a car may be cut by the frame edge or partly occluded and
# may be darker or brighter than the road, and the sensor has shot noise.
NCARS_SIZE = (120, 100)  # (W, H)
NCARS_NOISE_HZ = 2.0  # shot noise, events per pixel per second (both polarities)
CLUTTER = SHAPES + ["box", "disc"]  # "box" and "disc" are car parts without the car
# the ranges the N-Cars-like generator draws from (the ceiling oracle knows them)
EGO_SPEED = (30.0, 200.0)  # px/s sideways, either direction
EGO_VERTICAL = 20.0  # px/s up or down, at most
CAR_CENTRE = ((0.15, 0.85), (0.4, 0.7))  # of the width, of the height
CAR_LENGTH = (0.35, 0.75)  # of the width
CAR_HEIGHT = (0.3, 0.45)  # the body's height over half its length


def write_ncars_like(out: Path, per_class_train: int, per_class_test: int, seed: int, progress=None,
                     more_train: int = 0) -> Dict[str, int]:
    """``out/n-cars_{train,test}/{cars,background}/obj_XXXXX_td.dat``, 120x100, 100 ms.

    A sample is a scene of 1-3 clutter objects (``CLUTTER``) over a textured road, moved by
    the ego-motion (30-200 px/s sideways); a ``cars`` sample adds one car at a random depth
    among the clutter layers (so clutter may occlude it). ``more_train`` training samples per
    class follow the test ones, from a random stream of their own (files numbered on from
    ``per_class_train``): the first ``per_class_train`` and the test samples keep the bits they
    have without them."""
    main, appended = np.random.default_rng(seed), np.random.default_rng([seed, 7])
    w, h = NCARS_SIZE
    cfg = SimulatorConfig(min_dt=5e-4, max_dt=2e-3, shot_noise_hz=NCARS_NOISE_HZ)
    counts = {}
    k = 0
    for split, n, first, rng in (("n-cars_train", per_class_train, 0, main), ("n-cars_test", per_class_test, 0, main),
                                 ("n-cars_train", more_train, per_class_train, appended)):
        for cls in ("cars", "background"):
            for i in range(first, first + n):
                f = street_scene(rng, w, h, with_car=cls == "cars")
                vel = (rng.uniform(*EGO_SPEED) * rng.choice([-1, 1]), rng.uniform(-EGO_VERTICAL, EGO_VERTICAL))
                ev = moving_sample(f, w, h, vel, cfg, seed * 7919 + k)
                k += 1
                write_ncars_dat(out / split / cls / f"obj_{i:05d}_td.dat", ev["x"], ev["y"],
                                np.round(ev["t"] * 1e6).astype(np.int64), ev["p"])
                counts[f"{split}/{cls}"] = counts.get(f"{split}/{cls}", 0) + 1
                if progress:
                    progress(1)
    return counts


Layer = Tuple[Callable[[np.ndarray, np.ndarray], np.ndarray], float]  # (soft mask alpha(x, y) in [0, 1], intensity)


def street_scene(rng: np.random.Generator, w: int, h: int, with_car: bool):
    """Intensity ``f(x, y)`` of one N-Cars-like scene (in the scene frame; ``moving_sample``
    applies the ego-motion): the road texture, then the layers back to front (painter's
    order), each blending its own intensity in by its soft mask."""
    base = rng.uniform(0.3, 0.45)
    fx, fy, ph = rng.uniform(0.05, 0.2), rng.uniform(0.05, 0.2), rng.uniform(0, 6.28)
    layers: List[Layer] = [_clutter(rng, w, h, str(rng.choice(CLUTTER)), base) for _ in range(int(rng.integers(1, 4)))]
    if with_car:
        layers.insert(int(rng.integers(0, len(layers) + 1)), _car(rng, w, h, base))

    def f(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        img = base + 0.06 * np.sin(x * fx + ph) * np.sin(y * fy)
        for alpha, level in layers:
            a = alpha(x, y)
            img = img * (1 - a) + level * a
        return img

    return f


def _level(rng: np.random.Generator, base: float) -> float:
    """An object's intensity: darker or brighter than the road, by a random contrast."""
    return float(np.clip(base * np.exp(rng.choice([-1, 1]) * rng.uniform(0.5, 1.2)), 0.05, 1.0))


def _clutter(rng: np.random.Generator, w: int, h: int, kind: str, base: float) -> Layer:
    """One clutter object anywhere in the view (it may be cut by the frame edge)."""
    cx, cy = rng.uniform(0, 1) * w, rng.uniform(0.1, 0.9) * h
    scale = rng.uniform(0.1, 0.3) * min(w, h)
    ang = rng.uniform(0, 2 * np.pi)
    ca, sa = np.cos(ang), np.sin(ang)
    if kind == "box":  # an axis-aligned car-body-like rectangle
        hw, hh = rng.uniform(0.1, 0.3) * w, rng.uniform(0.05, 0.12) * h
        return (lambda x, y: soft_mask(np.maximum(np.abs(x - cx) - hw, np.abs(y - cy) - hh))), _level(rng, base)
    if kind == "disc":  # a wheel-sized disc
        r = rng.uniform(0.04, 0.1) * h
        return (lambda x, y: soft_mask(np.hypot(x - cx, y - cy) - r)), _level(rng, base)
    return shape_mask(kind, cx, cy, scale, ca, sa), _level(rng, base)


def _car(rng: np.random.Generator, w: int, h: int, base: float) -> Layer:
    """A side-view car (body, cabin, two wheels), 0.35-0.75 of the view long, its centre
    anywhere from 0.15 to 0.85 of the width (so long cars leave the frame), facing left or right."""
    cx, cy = rng.uniform(*CAR_CENTRE[0]) * w, rng.uniform(*CAR_CENTRE[1]) * h
    L = rng.uniform(*CAR_LENGTH) * w
    H = L * rng.uniform(*CAR_HEIGHT) * 0.5  # body height
    face = rng.choice([-1, 1])  # which side the cabin leans to
    return (lambda x, y: soft_mask(car_sdf(x, y, cx, cy, L, H, face))), _level(rng, base)


def car_sdf(x: np.ndarray, y: np.ndarray, cx: float, cy: float, L: float, H: float, face: float) -> np.ndarray:
    """Signed distance (pixels, negative inside) of the N-Cars-like side-view car: a body
    ``L`` long and ``H`` high centred at ``(cx, cy)``, a cabin leaning to ``face`` (+-1) and
    two wheels at the body's lower edge."""
    body = np.maximum(np.abs(x - cx) - L / 2, np.abs(y - cy) - H / 2)
    cabin = np.maximum(np.abs(x - cx + face * L * 0.05) - L * 0.25, np.abs(y - (cy - H * 0.9)) - H * 0.45)
    wheels = np.minimum(np.hypot(x - (cx - L * 0.3), y - (cy + H / 2)), np.hypot(x - (cx + L * 0.3), y - (cy + H / 2))) - H * 0.4
    return np.minimum(np.minimum(body, cabin), wheels)
