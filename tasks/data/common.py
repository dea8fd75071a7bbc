"""Shared helpers: file checks with clear errors, HDF5 access, SE(3) interpolation, calibration."""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from tasks.synthetic.geometry import rotation_to_quaternion


def require_file(path, what: str, fix: str = "") -> Path:
    """``path`` as a Path, or FileNotFoundError naming what is missing and the fix."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what} not found: {p}" + (f"; {fix}" if fix else ""))
    return p


def h5_dataset(f, key: str, path: Path):
    """Dataset ``key`` of the open HDF5 file ``f``, or KeyError naming the file and the key."""
    if key not in f:
        raise KeyError(f"{path}: missing key '{key}' (is this the right file of the sequence?)")
    return f[key]


def h5_searchsorted(ds, value: float, col: Optional[int] = None, side: str = "left") -> int:
    """``searchsorted`` over a sorted HDF5 column without reading it (O(log N) element reads)."""
    lo, hi = 0, ds.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        v = ds[mid, col] if col is not None else ds[mid]
        if v < value or (side == "right" and v == value):
            lo = mid + 1
        else:
            hi = mid
    return lo


# ---------------------------------------------------------------- SE(3)
def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """``[..., 4]`` (qx, qy, qz, qw) -> ``[..., 3, 3]``."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


class PoseTrack:
    """Timestamped poses ``[P, 4, 4]``; ``at(t)`` interpolates (slerp + linear translation).

    A time outside ``[ts[0], ts[-1]]`` raises ValueError naming the time and the range.
    """

    def __init__(self, ts: np.ndarray, poses: np.ndarray, name: str = "poses") -> None:
        ts = np.asarray(ts, dtype=np.float64)
        if len(ts) == 0:
            raise ValueError(f"{name}: no poses")
        if (np.diff(ts) < 0).any():
            order = np.argsort(ts, kind="stable")
            ts, poses = ts[order], poses[order]
        self.ts, self.poses, self.name = ts, np.asarray(poses, dtype=np.float64), name
        self.quats = rotation_to_quaternion(self.poses[:, :3, :3])
        # keep consecutive quaternions in one hemisphere so slerp takes the short way
        for i in range(1, len(self.quats)):
            if np.dot(self.quats[i - 1], self.quats[i]) < 0:
                self.quats[i] = -self.quats[i]

    def at(self, t: float) -> np.ndarray:
        t = float(t)
        if t < self.ts[0] - 1e-9 or t > self.ts[-1] + 1e-9:
            raise ValueError(f"{self.name}: no pose at t={t:.6f} (poses cover {self.ts[0]:.6f}..{self.ts[-1]:.6f}); "
                             "choose windows inside the ground-truth time range")
        i = int(np.clip(np.searchsorted(self.ts, t) - 1, 0, len(self.ts) - 2)) if len(self.ts) > 1 else 0
        if len(self.ts) == 1:
            return self.poses[0].copy()
        a = (t - self.ts[i]) / max(self.ts[i + 1] - self.ts[i], 1e-12)
        q0, q1 = self.quats[i], self.quats[i + 1]
        dot = float(np.clip(np.dot(q0, q1), -1, 1))
        if dot > 0.9995:
            q = q0 + a * (q1 - q0)
        else:
            th = np.arccos(dot)
            q = (np.sin((1 - a) * th) * q0 + np.sin(a * th) * q1) / np.sin(th)
        T = np.eye(4)
        T[:3, :3] = quat_to_rot(q)
        T[:3, 3] = (1 - a) * self.poses[i, :3, 3] + a * self.poses[i + 1, :3, 3]
        return T


# ---------------------------------------------------------------- calibration
def parse_simple_yaml(text: str) -> Dict:
    """Enough YAML for Kalibr / VECtor calibration files: nested maps, inline lists, and
    matrices written as ``- [a, b, c]`` rows. (No PyYAML dependency.)"""
    root: Dict = {}
    stack: List = [(-1, root)]
    last_key: List = [None]
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].rstrip()
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip())
        s = line.strip()
        while stack and indent <= stack[-1][0]:
            stack.pop()
        parent = stack[-1][1]
        if s.startswith("- "):
            row = _value(s[2:])
            key_owner, key = last_key[0]
            if not isinstance(key_owner.get(key), list):
                key_owner[key] = []
            key_owner[key].append(row)
            continue
        if ":" not in s:
            continue
        k, v = s.split(":", 1)
        k, v = k.strip(), v.strip()
        if v == "":
            node: Dict = {}
            parent[k] = node
            stack.append((indent, node))
            last_key[0] = (parent, k)
        else:
            parent[k] = _value(v)
            last_key[0] = (parent, k)
    return root


def _value(v: str):
    v = v.strip()
    if v.startswith("[") and v.endswith("]"):
        inner = v[1:-1].strip()
        return [_value(x) for x in inner.split(",")] if inner else []
    try:
        return int(v)
    except ValueError:
        pass
    try:
        return float(v)
    except ValueError:
        return v.strip("'\"")
