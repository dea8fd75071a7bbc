"""Poses, pinhole cameras and smooth 6-DoF trajectories (numpy, float64).

Conventions: a pose ``T_wc`` (4x4) maps camera coordinates to world coordinates; the
camera frame is x right, y down, z forward (OpenCV). ``T_cw = inv(T_wc)``.
"""
from __future__ import annotations

import contextlib
import dataclasses
from typing import Iterator, Tuple

import numpy as np


def apply_linear(x, M):
    """``x @ M.T`` for ``x`` ``[N, k]`` and ``M`` ``[m, k]`` with small ``k``, as explicit
    multiply-adds (numpy arrays or torch tensors).

    Why not ``@``: BLAS may pick kernels by thread count, load or memory alignment, and a
    last-bit difference in a rendered intensity moves a threshold crossing of the event
    simulator, so the same seed could give different events. Elementwise products and sums
    are exact IEEE operations done in the same order every time. The sum accumulates in
    place (the same additions, one array fewer per term: a render calls this for every ray).
    Not ``addcmul``: its kernel fuses the multiply and the add (one rounding instead of two),
    which moves last bits.
    """
    out = x[:, 0:1] * M[:, 0][None]
    for j in range(1, M.shape[1]):
        out += x[:, j : j + 1] * M[:, j][None]
    return out


# True inside reference_arithmetic(): column_sum takes its plain reference path
_REFERENCE = [False]


@contextlib.contextmanager
def reference_arithmetic() -> Iterator[None]:
    """Within the block, :func:`column_sum` computes its plain reference, ``x.sum(1)`` (the
    renderer's tests and ``python -m tasks.benchmark synth`` compare both)."""
    _REFERENCE[0], before = True, _REFERENCE[0]
    try:
        yield
    finally:
        _REFERENCE[0] = before


def column_sum(x):
    """``x.sum(1)`` of a torch ``[N, k]`` tensor with 2 to 4 columns, to the bit, as
    explicit additions over whole columns.

    torch's CPU reduction over a short last dimension adds a row's elements one after the
    other onto a zero, ``((0 + x0) + x1) + x2``, one row at a time (2 to 4 columns; tested
    against ``x.sum(1)`` on values of mixed signs and magnitudes, where any other order would
    differ); the column additions do the same additions a whole column at a time (faster for
    a contiguous tensor; no faster for a strided slice of a wider tensor). Starting from ``x0`` instead of ``0 + x0`` differs only in
    a sign of zero (``0 + (-0) = +0``): the sums differ only where every element is ``-0``,
    which the final ``+ 0`` turns into ``+0`` (and leaves every other value as it is).
    Other widths and devices, and :func:`reference_arithmetic`, use ``x.sum(1)`` itself."""
    if _REFERENCE[0] or x.dim() != 2 or not 2 <= x.shape[1] <= 4 or x.device.type != "cpu":
        return x.sum(1)
    out = x[:, 0] + x[:, 1]
    for j in range(2, x.shape[1]):
        out += x[:, j]
    out += 0.0
    return out


@dataclasses.dataclass(frozen=True)
class Pinhole:
    """Pinhole intrinsics for a ``width x height`` sensor (defaults: MVSEC DAVIS 346x260)."""

    width: int = 346
    height: int = 260
    fx: float = 226.4
    fy: float = 226.4
    cx: float = 173.0
    cy: float = 130.0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def crop(self, x0: int, y0: int, width: int, height: int) -> "Pinhole":
        """Intrinsics of the crop whose top-left pixel is (x0, y0)."""
        return Pinhole(width, height, self.fx, self.fy, self.cx - x0, self.cy - y0)

    def rays(self) -> np.ndarray:
        """``[H, W, 3]`` camera-frame ray directions through pixel centres (integer pixel coordinates, z = 1)."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        return np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], -1)

    def project(self, pts_cam: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Camera-frame points ``[..., 3]`` -> pixel coordinates ``[..., 2]`` and depth ``[...]``."""
        z = pts_cam[..., 2]
        safe = np.where(np.abs(z) > 1e-9, z, 1e-9)
        return np.stack([self.fx * pts_cam[..., 0] / safe + self.cx, self.fy * pts_cam[..., 1] / safe + self.cy], -1), z


def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0]), roll: float = 0.0) -> np.ndarray:
    """``T_wc`` of a camera at ``position`` looking at ``target`` (world z up)."""
    z = target - position
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = position
    return T


def _catmull_rom(points: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Uniform Catmull-Rom spline through ``points`` [P, D] at parameters ``u`` in [0, P-1]."""
    p = np.concatenate([points[:1], points, points[-1:]], 0)
    i = np.clip(np.floor(u).astype(int), 0, len(points) - 2)
    s = (u - i)[..., None]
    p0, p1, p2, p3 = p[i], p[i + 1], p[i + 2], p[i + 3]
    return 0.5 * ((2 * p1) + (-p0 + p2) * s + (2 * p0 - 5 * p1 + 4 * p2 - p3) * s**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * s**3)


@dataclasses.dataclass
class Trajectory:
    """Smooth camera path: positions and look-at targets on Catmull-Rom splines in time.

    ``pose(t)`` returns ``T_wc`` at any time in ``[0, duration]`` (float64 seconds).
    """

    waypoints: np.ndarray  # [P, 3]
    targets: np.ndarray  # [P, 3]
    rolls: np.ndarray  # [P]
    duration: float

    def _u(self, t: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(t, dtype=np.float64) / self.duration, 0, 1) * (len(self.waypoints) - 1)

    def position(self, t) -> np.ndarray:
        return _catmull_rom(self.waypoints, self._u(t))

    def pose(self, t: float) -> np.ndarray:
        u = self._u(np.array([t]))
        pos = _catmull_rom(self.waypoints, u)[0]
        tgt = _catmull_rom(self.targets, u)[0]
        roll = float(_catmull_rom(self.rolls[:, None], u)[0, 0])
        return look_at(pos, tgt, roll=roll)

    def poses(self, ts: np.ndarray) -> np.ndarray:
        return np.stack([self.pose(float(t)) for t in ts])

    def arc_length(self, u_end: float, samples: int = 4000) -> float:
        """Path length (m) from the first waypoint to spline parameter ``u_end`` (in [0, P-1])."""
        p = _catmull_rom(self.waypoints, np.linspace(0.0, u_end, samples))
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())

    def retime(self, length: float, t_flight: float, samples: int = 4000) -> "Trajectory":
        """Set ``duration`` so that the first ``length`` metres of the path take ``t_flight``
        seconds (the path itself is unchanged; a path shorter than ``length`` is flown whole
        in ``t_flight``). Makes the mean speed over a recording independent of how far apart
        the random waypoints happen to lie."""
        u = np.linspace(0.0, len(self.waypoints) - 1, samples)
        p = _catmull_rom(self.waypoints, u)
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        u_end = float(np.interp(length, cum, u)) if length < cum[-1] else float(u[-1])
        self.duration = t_flight * (len(self.waypoints) - 1) / max(u_end, 1e-9)
        return self

    @staticmethod
    def random(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, duration: float, n_waypoints: int,
               max_roll: float = 0.05, look_spread: float = 1.5) -> "Trajectory":
        """Waypoints uniform in the box ``[lo, hi]``, targets on the far side of the room."""
        way = rng.uniform(lo, hi, size=(n_waypoints, 3))
        centre = (lo + hi) / 2
        tgt = centre + rng.uniform(-1, 1, size=(n_waypoints, 3)) * (hi - lo) * np.array([look_spread, look_spread, 0.2])
        return Trajectory(way, tgt, rng.uniform(-max_roll, max_roll, n_waypoints), duration)
