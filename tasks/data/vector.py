"""VECtor reader: events h5 (microsecond t, 0/1 polarity, ms_to_idx, t_offset), gt.txt,
calibration yamls, dense ``.pcd`` map."""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional

import numpy as np

from tasks.core.geometry import invert, quat_to_rot

from tasks.data.common import PoseTrack, check_polarity, check_sorted_column, h5_dataset, loadtxt_quiet, open_h5, parse_simple_yaml, require_file


class VECtorSequence:
    """Lazy events (sliced through ``ms_to_idx``) and poses of one VECtor sequence.

    Times are seconds: ``(t_offset + t) / 1e6``. Poses (gt.txt) are the LiDAR/body pose
    ``T_map_lidar``; ``camera_pose(t)`` applies the camera-LiDAR extrinsic.
    """

    def __init__(self, events_h5, gt_txt=None, calib_dir=None, map_pcd=None) -> None:
        self.events_path = require_file(events_h5, "VECtor events file", "pass <seq>1.synced.left_event.hdf5")
        self._f = open_h5(self.events_path, "VECtor events file")
        for k in ("events/x", "events/y", "events/t", "events/p", "t_offset"):
            h5_dataset(self._f, k, self.events_path)
        t = self._f["events/t"]
        if t.dtype.kind not in "iu":
            raise ValueError(f"{self.events_path}: 'events/t' is {t.dtype}, expected integer microseconds (int64) as "
                             "VECtor stores them; float32 stamps lose microseconds after 16.7 s")
        n = t.shape[0]
        for k in ("events/x", "events/y", "events/p"):
            if self._f[k].shape != (n,):
                raise ValueError(f"{self.events_path}: '{k}' has shape {self._f[k].shape}, but 'events/t' has {n} "
                                 "entries: the columns must have one entry per event")
        check_sorted_column(t, f"{self.events_path}:events/t")
        self.t_offset = int(self._f["t_offset"][()])
        self._ms = self._f["ms_to_idx"][:] if "ms_to_idx" in self._f else None
        if self._ms is not None:
            self._check_ms_to_idx(t)
        self.gt_path = Path(gt_txt) if gt_txt else None
        self.calib_dir = Path(calib_dir) if calib_dir else self.events_path.parent
        self.map_path = Path(map_pcd) if map_pcd else None
        self._poses: Optional[PoseTrack] = None

    def _check_ms_to_idx(self, t) -> None:
        """``ms_to_idx[i]`` must be the first event with ``t >= 1000 i``: checked at 64 spread
        entries and the last (the windows are located through it)."""
        ms, n, where = self._ms, t.shape[0], f"{self.events_path}:ms_to_idx"
        if ms.ndim != 1 or ms.dtype.kind not in "iu":
            raise ValueError(f"{where}: {ms.dtype} {ms.shape}, expected a 1-D integer table")
        if len(ms) == 0:
            return
        if (np.diff(ms.astype(np.int64)) < 0).any() or int(ms.min()) < 0 or int(ms.max()) > n:
            raise ValueError(f"{where}: entries must be non-decreasing event indices in [0, {n}]; the table is damaged")
        for i in sorted(set(np.linspace(0, len(ms) - 1, 64).astype(int).tolist())):
            k = int(ms[i])
            ok = (k == n or int(t[k]) >= 1000 * i) and (k == 0 or int(t[k - 1]) < 1000 * i)
            if not ok:
                raise ValueError(f"{where}: entry {i} is {k}, which is not the first event at or after {i} ms "
                                 f"(t[{min(k, n - 1)}] = {int(t[min(k, n - 1)])} us); rebuild the table from events/t")

    def __len__(self) -> int:
        return int(self._f["events/t"].shape[0])

    def _slice(self, a: int, b: int) -> np.ndarray:
        f = self._f
        t = f["events/t"][a:b].astype(np.int64)
        out = np.empty((b - a, 4))
        out[:, 0], out[:, 1] = f["events/x"][a:b], f["events/y"][a:b]
        out[:, 2] = (self.t_offset + t) * 1e-6
        pol = f["events/p"][a:b]
        check_polarity(pol, (0, 1), f"{self.events_path}:events/p rows {a}..{b}")
        out[:, 3] = np.where(pol > 0, 1.0, -1.0)
        return out

    def events(self, start: int = 0, stop: Optional[int] = None) -> np.ndarray:
        """float64 ``[n, 4]`` (x, y, t seconds, p in {-1, +1})."""
        stop = len(self) if stop is None else min(stop, len(self))
        return self._slice(start, stop)

    def events_between(self, t0: float, t1: float) -> np.ndarray:
        """Events with ``t0 <= t < t1`` (seconds), located through ``ms_to_idx``."""
        rel0, rel1 = t0 * 1e6 - self.t_offset, t1 * 1e6 - self.t_offset
        ds = self._f["events/t"]
        if self._ms is not None and len(self._ms):
            m0 = int(np.clip(np.floor(rel0 / 1000), 0, len(self._ms) - 1))
            m1 = int(np.clip(np.ceil(rel1 / 1000) + 1, 0, len(self._ms) - 1))
            a, b = int(self._ms[m0]), int(self._ms[m1]) if m1 < len(self._ms) - 1 else len(self)
            b = max(b, a)
            t = ds[a:b]
            return self._slice(a + int(np.searchsorted(t, rel0)), a + int(np.searchsorted(t, rel1)))
        t = ds[:]
        return self._slice(int(np.searchsorted(t, rel0)), int(np.searchsorted(t, rel1)))

    @property
    def poses(self) -> PoseTrack:
        if self._poses is None:
            if self.gt_path is None:
                raise FileNotFoundError("VECtor: no gt.txt given; pass gt_txt=<seq>1.synced.gt.txt")
            gt = read_gt_txt(self.gt_path)
            T = np.tile(np.eye(4), (len(gt), 1, 1))
            T[:, :3, :3] = quat_to_rot(gt[:, 4:8], str(self.gt_path))
            T[:, :3, 3] = gt[:, 1:4]
            self._poses = PoseTrack(gt[:, 0], T, str(self.gt_path))
        return self._poses

    def calibration(self) -> Dict:
        intr = parse_simple_yaml(require_file(self.calib_dir / "left_event_camera_intrinsic_results.yaml", "VECtor intrinsics").read_text())
        ext = parse_simple_yaml(require_file(self.calib_dir / "camera_lidar_extrinsic_results.yaml", "VECtor camera-LiDAR extrinsic").read_text())
        if "camera_matrix" not in intr or "data" not in intr["camera_matrix"]:
            raise KeyError(f"{self.calib_dir}: missing key 'camera_matrix.data' in the intrinsics yaml")
        if "cam0" not in ext or "T_cam_lidar" not in ext["cam0"]:
            raise KeyError(f"{self.calib_dir}: missing key 'cam0.T_cam_lidar' in the extrinsic yaml")
        return {"K": np.array(intr["camera_matrix"]["data"], dtype=np.float64).reshape(3, 3),
                "resolution": (int(intr.get("image_width", 0)), int(intr.get("image_height", 0))),
                "T_cam_lidar": np.array(ext["cam0"]["T_cam_lidar"], dtype=np.float64)}

    def camera_pose(self, t: float) -> np.ndarray:
        """``T_map_cam = T_map_lidar @ inv(T_cam_lidar)`` at time ``t``."""

        return self.poses.at(t) @ invert(self.calibration()["T_cam_lidar"])

    def dense_map(self) -> np.ndarray:
        if self.map_path is None:
            raise FileNotFoundError("VECtor: no dense map given; pass map_pcd=<seq>.pcd")
        return read_pcd(self.map_path)


def read_gt_txt(path) -> np.ndarray:
    """``[P, 8]`` rows ``ts x y z qx qy qz qw`` after the two header lines."""
    p = require_file(path, "VECtor gt.txt")
    try:
        gt = loadtxt_quiet(p, skiprows=2, ndmin=2)  # an empty file is reported below, by column count
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{p}: malformed ground truth ({type(e).__name__}: {str(e)[:80]}); expected 2 header lines "
                         "then 'ts x y z qx qy qz qw'") from None
    if gt.shape[1] != 8:
        raise ValueError(f"{p}: {gt.shape[1]} columns, expected 8 (ts x y z qx qy qz qw)")
    if not np.isfinite(gt).all():
        raise ValueError(f"{p}: non-finite value on data line {int(np.argmax(~np.isfinite(gt).all(1))) + 1}")
    return gt


def read_pcd(path) -> np.ndarray:
    """float32 ``[P, 3]`` from an ASCII or binary PCD with fields x y z first."""
    p = require_file(path, "point cloud (.pcd)")
    raw = p.read_bytes()
    header, pos = {}, 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise ValueError(f"{p}: PCD header has no DATA line; expected the header lines (FIELDS, SIZE, POINTS, DATA) then the points")
        line = raw[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        if line.startswith("#") or not line:
            continue
        k, _, v = line.partition(" ")
        header[k.upper()] = v.split()
        if k.upper() == "DATA":
            break
    fields = header.get("FIELDS", [])
    if fields[:3] != ["x", "y", "z"]:
        raise ValueError(f"{p}: PCD fields {fields} do not start with x y z")
    for key in ("POINTS", "SIZE") if header["DATA"][:1] == ["binary"] else ("POINTS",):
        if not header.get(key):
            raise ValueError(f"{p}: PCD header lacks {key}; expected FIELDS, SIZE, POINTS and DATA")
    try:
        n = int(header["POINTS"][0])
    except ValueError:
        raise ValueError(f"{p}: PCD POINTS {header['POINTS'][0]!r} is not a count") from None
    if header["DATA"][0] == "ascii":
        pts = np.loadtxt(raw[pos:].decode().splitlines(), ndmin=2)[:, :3]
    elif header["DATA"][0] == "binary":
        sizes = [int(s) for s in header["SIZE"]]
        pts = np.frombuffer(raw[pos : pos + n * sum(sizes)], dtype=np.uint8).reshape(n, sum(sizes))
        pts = pts[:, :12].copy().view(np.float32).reshape(n, 3)
    else:
        raise ValueError(f"{p}: PCD DATA {header['DATA'][0]} not supported (ascii or binary)")
    if len(pts) != n:
        raise ValueError(f"{p}: truncated, {len(pts)} of {n} points")
    return pts.astype(np.float32)
