"""MVSEC HDF5 release reader (``<seq>_data.hdf5``, ``<seq>_gt.hdf5``, Kalibr yaml).

Lazy: files stay open and events are sliced by index or time (a binary search over the
HDF5 time column reads O(log N) elements), never loaded whole.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np

from tasks.data.common import (PoseTrack, check_frame_stamps, check_polarity, check_sorted_column, h5_dataset, h5_searchsorted, open_h5,
                     parse_simple_yaml, require_file)

EV = "davis/left/events"


class MVSECSequence:
    """One MVSEC sequence.

    Args:
        data: path of ``<seq>_data.hdf5``; gt: ``<seq>_gt.hdf5`` (default: beside it);
        calib: Kalibr yaml (default: the ``camchain-*.yaml`` beside it, if any).
    Times are ROS-epoch float64 seconds as stored; ``t_start``/``t_end`` bound the events.
    """

    def __init__(self, data, gt=None, calib=None) -> None:
        self.data_path = require_file(data, "MVSEC data file", "pass the <seq>_data.hdf5 path")
        name = self.data_path.name
        if not name.endswith("_data.hdf5"):
            raise ValueError(f"{self.data_path}: expected a name ending in _data.hdf5")
        self.name = name[: -len("_data.hdf5")]
        self.gt_path = Path(gt) if gt is not None else self.data_path.with_name(f"{self.name}_gt.hdf5")
        self._f = open_h5(self.data_path, "MVSEC data file")
        self._ev = h5_dataset(self._f, EV, self.data_path)
        if self._ev.ndim != 2 or self._ev.shape[1] != 4:
            raise ValueError(f"{self.data_path}: '{EV}' has shape {self._ev.shape}, expected [N, 4] (x, y, t, p)")
        if self._ev.dtype != np.float64:
            # float32 resolves ROS-epoch seconds (1.5e9) only to 128 s; integers hold whole seconds
            raise ValueError(f"{self.data_path}: '{EV}' is {self._ev.dtype}, expected float64 (x, y, t ROS-epoch "
                             "seconds, p) as MVSEC stores it: at 1.5e9 s float32 keeps 128 s steps and integers whole "
                             "seconds; rewrite the events as float64 from the source")
        check_sorted_column(self._ev, f"{self.data_path}:{EV} column t", col=2)
        if gt is not None or self.gt_path.exists():
            self._g = open_h5(require_file(self.gt_path, "MVSEC ground-truth file", "pass gt=<seq>_gt.hdf5"), "MVSEC ground-truth file")
        else:
            self._g = None  # events-only use is fine; ground-truth calls will say what is missing
        if calib is None:
            cands = sorted(self.data_path.parent.glob("camchain*.yaml"))
            calib = cands[0] if cands else None
        self.calib = read_kalibr(calib) if calib is not None else None
        self._poses: Optional[PoseTrack] = None

    # ------------------------------------------------------------------ events
    def __len__(self) -> int:
        return int(self._ev.shape[0])

    @property
    def t_start(self) -> float:
        return float(self._ev[0, 2]) if len(self) else 0.0

    @property
    def t_end(self) -> float:
        return float(self._ev[len(self) - 1, 2]) if len(self) else 0.0

    def events(self, start: int = 0, stop: Optional[int] = None) -> np.ndarray:
        """float64 ``[n, 4]`` (x, y, t s, p in {-1, +1}) rows ``start:stop`` (polarity checked)."""
        ev = self._ev[start:stop]
        check_polarity(ev[:, 3], (-1.0, 1.0), f"{self.data_path}:{EV} rows {start}..{stop}")
        return ev

    def index_at(self, t: float, side: str = "left") -> int:
        return h5_searchsorted(self._ev, t, col=2, side=side)

    def events_between(self, t0: float, t1: float) -> np.ndarray:
        """Events with ``t0 <= t < t1``."""
        return self.events(self.index_at(t0), self.index_at(t1))

    def times(self) -> np.ndarray:
        """All event times (reads one column; for window planning)."""
        return self._ev[:, 2]

    # ------------------------------------------------------------------ frames, scans
    def frames(self) -> Tuple[np.ndarray, np.ndarray]:
        """uint8 ``[F, H, W]`` (lazy HDF5 dataset) and float64 ``[F]`` timestamps (checked: one
        per frame, increasing, within the events' time; frames of the calibration's size)."""
        imgs = h5_dataset(self._f, "davis/left/image_raw", self.data_path)
        ts = h5_dataset(self._f, "davis/left/image_raw_ts", self.data_path)[:]
        where = f"{self.data_path}:davis/left/image_raw_ts"
        if imgs.ndim != 3:
            raise ValueError(f"{self.data_path}: 'davis/left/image_raw' has shape {imgs.shape}, expected [frames, H, W]")
        check_frame_stamps(ts, self.t_start, self.t_end, where, frames=int(imgs.shape[0]))
        res = self.calib.get("resolution") if self.calib else None
        if res and res != (0, 0) and tuple(res) != (int(imgs.shape[2]), int(imgs.shape[1])):
            raise ValueError(f"{self.data_path}: frames are {imgs.shape[2]}x{imgs.shape[1]} but the calibration says "
                             f"{res[0]}x{res[1]} (W x H); pass the camchain of this sequence")
        return imgs, ts

    def scans(self) -> Tuple[object, np.ndarray]:
        """LiDAR scans (lazy ``[S, maxpts, 4]``, NaN-padded) and ``[S]`` timestamps."""
        return h5_dataset(self._f, "velodyne/scans", self.data_path), h5_dataset(self._f, "velodyne/scans_ts", self.data_path)[:]

    def scan(self, i: int) -> np.ndarray:
        s, _ = self.scans()
        pts = s[i]
        return pts[np.isfinite(pts).all(1)]

    # ------------------------------------------------------------------ ground truth
    def _gt(self, key: str):
        if self._g is None:
            raise FileNotFoundError(f"{self.gt_path}: ground-truth file not found; pass gt=<seq>_gt.hdf5")
        return h5_dataset(self._g, key, self.gt_path)

    @property
    def poses(self) -> PoseTrack:
        """``T_world_cam`` (MVSEC ``davis/left/pose``) with interpolation at any time."""
        if self._poses is None:
            self._poses = PoseTrack(self._gt("davis/left/pose_ts")[:], self._gt("davis/left/pose")[:], f"{self.gt_path}:davis/left/pose")
        return self._poses

    def pose(self, t: float) -> np.ndarray:
        return self.poses.at(t)

    def flow(self) -> Tuple[object, np.ndarray]:
        """GT flow (lazy ``[G, 2, H, W]``) and ``[G]`` timestamps; flow i moves ts[i] -> ts[i+1]."""
        return self._gt("davis/left/flow_dist"), self._gt("davis/left/flow_dist_ts")[:]

    def gt_flow(self, t0: float, t1: float) -> np.ndarray:
        """Flow ``[2, H, W]`` from ``t0`` to ``t1`` (dt=1 / dt=4: one or four frame intervals).

        Inside one GT interval the GT flow is scaled by the fraction of the interval (as
        EV-FlowNet's evaluation does); across intervals consecutive flows are chained:
        each pixel is carried along the first flow, then along the next flow sampled
        (bilinearly) where it landed, the last one scaled to end at ``t1``.
        """
        flows, ts = self.flow()
        if t1 <= t0:
            raise ValueError(f"gt_flow: t1={t1} must be after t0={t0}")
        i = int(np.searchsorted(ts, t0, side="right") - 1)
        if i < 0 or t1 > ts[-1] + (ts[-1] - ts[-2] if len(ts) > 1 else 0):
            raise ValueError(f"{self.gt_path}: no GT flow covering {t0:.6f}..{t1:.6f} (flow covers {ts[0]:.6f}..{ts[-1]:.6f})")
        h, w = flows.shape[2:]
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        px, py = xs.copy(), ys.copy()
        t = t0
        while t < t1 - 1e-12:
            if i >= len(ts):
                raise ValueError(f"{self.gt_path}: GT flow ends before t1={t1:.6f}")
            dt_gt = (ts[i + 1] - ts[i]) if i + 1 < len(ts) else (ts[i] - ts[i - 1])
            seg_end = min(t1, ts[i] + dt_gt)
            frac = (seg_end - t) / dt_gt
            f = flows[i].astype(np.float64)
            fx, fy = _bilinear(f[0], px, py), _bilinear(f[1], px, py)
            px, py = px + frac * fx, py + frac * fy
            t = seg_end
            i += 1
        return np.stack([px - xs, py - ys]).astype(np.float32)


def event_count(data) -> int:
    """The number of events in an MVSEC ``<seq>_data.hdf5`` file, read from its events
    dataset's shape (no event is read, nothing is checked but the file and the key)."""
    path = require_file(data, "MVSEC data file", "pass the <seq>_data.hdf5 path")
    with open_h5(path, "MVSEC data file") as f:
        return int(h5_dataset(f, EV, path).shape[0])


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    h, w = img.shape
    x = np.clip(x, 0, w - 1)
    y = np.clip(y, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax, ay = x - x0, y - y0
    return (img[y0, x0] * (1 - ax) * (1 - ay) + img[y0, x1] * ax * (1 - ay) + img[y1, x0] * (1 - ax) * ay + img[y1, x1] * ax * ay)


def read_kalibr(path) -> Dict:
    """Kalibr camchain yaml -> dict with ``K`` (3x3), ``resolution`` (W, H), ``distortion``,
    ``distortion_model`` and ``T_cam_lidar`` (4x4, if present)."""
    p = require_file(path, "calibration yaml")
    y = parse_simple_yaml(p.read_text())
    if "cam0" not in y or "intrinsics" not in y["cam0"]:
        raise KeyError(f"{p}: missing key 'cam0.intrinsics'")
    c = y["cam0"]
    intr = c["intrinsics"]
    if not isinstance(intr, (list, tuple)) or len(intr) != 4:
        raise ValueError(f"{p}: cam0.intrinsics is {intr!r}; expected [fx, fy, cx, cy]")
    fx, fy, cx, cy = [float(v) for v in intr]
    if not all(np.isfinite([fx, fy, cx, cy])) or fx <= 0 or fy <= 0:
        raise ValueError(f"{p}: cam0.intrinsics {[fx, fy, cx, cy]} need finite values and fx, fy > 0")
    out = {"K": np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), "resolution": tuple(int(v) for v in c.get("resolution", (0, 0))),
           "distortion": np.array(c.get("distortion_coeffs", []), dtype=np.float64), "distortion_model": c.get("distortion_model", "")}
    if "T_cam_lidar" in c:
        T = np.array(c["T_cam_lidar"], dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"{p}: cam0.T_cam_lidar has shape {T.shape}; expected a finite 4x4 matrix")
        out["T_cam_lidar"] = T
    return out
