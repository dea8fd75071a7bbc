"""Shared helpers: file checks with clear errors, quiet text tables, HDF5 access, SE(3) interpolation, calibration."""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from tasks.core.geometry import check_poses, quat_to_rot, rotation_to_quaternion


def require_file(path, what: str, fix: str = "") -> Path:
    """``path`` as a Path, or FileNotFoundError naming what is missing and the fix."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what} not found: {p}" + (f"; {fix}" if fix else ""))
    return p


def loadtxt_quiet(source, **kwargs) -> np.ndarray:
    """``np.loadtxt(source, **kwargs)`` without numpy's "input contained no data" warning: an
    empty file comes back as an empty array and each reader decides what that means (a legal
    sequence without events, or a column-count error naming the file)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "loadtxt: input contained no data", UserWarning)
        return np.loadtxt(source, **kwargs)


def open_h5(path: Path, what: str):
    """``h5py.File(path, "r")``, or ValueError naming the file when it is empty, truncated or not HDF5."""
    import h5py

    try:
        return h5py.File(path, "r")
    except OSError as e:
        size = path.stat().st_size if path.exists() else 0
        raise ValueError(f"{path}: the {what} is not a readable HDF5 file ({size} bytes; {e}); "
                         "it may be truncated or of another format: copy or download it again") from None


def check_sorted_column(ds, where: str, col: Optional[int] = None, chunk: int = 1 << 20) -> None:
    """Check that a (column of an) HDF5 time dataset is finite and non-decreasing, in chunks.

    The readers' binary searches rely on it; an unsorted stream would give silently empty or
    wrong windows. Reads the column once, ``chunk`` rows at a time.
    """
    n = ds.shape[0]
    prev = None
    for a in range(0, n, chunk):
        try:
            v = np.asarray(ds[a : a + chunk, col] if col is not None else ds[a : a + chunk])
        except OSError as e:  # h5py's word for a dataset whose bytes are missing (a truncated file)
            raise ValueError(f"{where}: rows {a}..{min(a + chunk, n)} cannot be read ({e}); the file is truncated or "
                             "damaged: copy or download it again") from None
        if v.dtype.kind == "f" and not np.isfinite(v).all():
            i = a + int(np.argmax(~np.isfinite(v)))
            raise ValueError(f"{where}: non-finite time at row {i}; the file is damaged")
        bad = np.flatnonzero(np.diff(v) < 0)
        if prev is not None and len(v) and v[0] < prev:
            bad = np.concatenate([[-1], bad])
        if len(bad):
            i = a + int(bad[0]) + 1
            raise ValueError(f"{where}: times are not sorted (row {i} goes back in time); sort the events by time "
                             "(stable) and rewrite the file")
        if len(v):
            prev = v[-1]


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
        check_poses(self.poses, name)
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


# a likely unit slip between frame stamps and event times: the factor that brings the stamps
# into the events' range, and what it says
_UNIT_HINTS = ((1e-6, "the frame stamps look like microseconds (the events are in seconds)"),
               (1e-3, "the frame stamps look like milliseconds (the events are in seconds)"),
               (1e-9, "the frame stamps look like nanoseconds (the events are in seconds)"),
               (1e6, "the frame stamps look like seconds (the events are in microseconds)"))


def check_frame_stamps(ts: np.ndarray, events_lo: float, events_hi: float, where: str, frames: Optional[int] = None) -> None:
    """Refuse frame stamps that cannot pair frames with event windows: not 1-D finite numbers,
    not strictly increasing, a count other than the frames', or none inside the events' time
    range ``[events_lo, events_hi]`` (with the likely unit slip named)."""
    ts = np.asarray(ts)
    if ts.ndim != 1 or not np.issubdtype(ts.dtype, np.number) or not np.isfinite(ts).all():
        raise ValueError(f"{where}: frame stamps must be finite numbers, one per frame")
    if frames is not None and frames != len(ts):
        raise ValueError(f"{where}: {frames} frames but {len(ts)} frame stamps; the file is truncated or mis-assembled")
    if len(ts) == 0:
        raise ValueError(f"{where}: no frames")
    back = np.flatnonzero(np.diff(ts) <= 0)
    if back.size:
        i = int(back[0])
        raise ValueError(f"{where}: frame stamps are not increasing at frame {i + 1} ({ts[i]!r} then {ts[i + 1]!r}); "
                         "sort the frames by time (a reversed or shuffled stamp list pairs frames with the wrong events)")
    inside = (ts >= events_lo) & (ts <= events_hi)
    if not inside.any():
        hint = next((h for f, h in _UNIT_HINTS if ((ts * f >= events_lo) & (ts * f <= events_hi)).any()),
                    "the frames belong to another recording")
        raise ValueError(f"{where}: none of the {len(ts)} frame stamps ({ts[0]:g} .. {ts[-1]:g}) lies within the events' "
                         f"time range ({events_lo:g} .. {events_hi:g}); {hint}")


def check_polarity(p: np.ndarray, allowed: tuple, where: str) -> None:
    """Refuse polarity values outside ``allowed`` (the format's own encoding)."""
    bad = ~np.isin(p, allowed)
    if bad.any():
        vals = sorted({float(v) for v in np.asarray(p)[bad][:1000]})[:6]
        raise ValueError(f"{where}: polarity values {vals} are not the format's {list(allowed)}; the file is damaged or "
                         "in another encoding: convert it")
