"""Event Camera Dataset (ECD) txt sequences: events.txt, images.txt + images/,
groundtruth.txt, calib.txt (text files: read once, kept in memory)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from tasks.core.geometry import quat_to_rot

from tasks.data.common import PoseTrack, check_frame_stamps, loadtxt_quiet, require_file


class ECDSequence:
    def __init__(self, folder) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"ECD sequence folder not found: {self.folder}")
        ev_path = require_file(self.folder / "events.txt", "ECD events.txt")
        try:
            ev = loadtxt_quiet(ev_path, ndmin=2)  # an empty events.txt is a legal sequence without events
        except ValueError as e:
            raise ValueError(f"{ev_path}: malformed line ({e}); expected 't x y p'") from None
        if ev.size and ev.shape[1] != 4:
            raise ValueError(f"{ev_path}: {ev.shape[1]} columns, expected 4 (t x y p)")
        ev = ev.reshape(-1, 4)
        bad = ~np.isfinite(ev).all(1)
        if bad.any():
            raise ValueError(f"{ev_path}: non-finite value on line {int(np.argmax(bad)) + 1}; expected numbers 't x y p'")
        if len(ev) > 1 and (np.diff(ev[:, 0]) < 0).any():
            raise ValueError(f"{ev_path}: timestamps decrease at line {int(np.argmax(np.diff(ev[:, 0]) < 0)) + 2}; "
                             "ECD events must be in time order (sort the file by its first column)")
        pol = np.unique(ev[:, 3])
        if not (set(pol.tolist()) <= {0.0, 1.0} or set(pol.tolist()) <= {-1.0, 1.0}):
            raise ValueError(f"{ev_path}: polarity values {pol[:6].tolist()} are not 0/1 (ECD) or -1/+1; "
                             "the fourth column must be the polarity")
        self._t = ev[:, 0]
        self._xyp = ev[:, 1:]
        self._poses: Optional[PoseTrack] = None

    def __len__(self) -> int:
        return len(self._t)

    def events(self, start: int = 0, stop: Optional[int] = None) -> np.ndarray:
        """float64 ``[n, 4]`` (x, y, t seconds, p in {-1, +1})."""
        sl = slice(start, stop)
        out = np.empty((len(self._t[sl]), 4))
        out[:, 0], out[:, 1] = self._xyp[sl, 0], self._xyp[sl, 1]
        out[:, 2] = self._t[sl]
        out[:, 3] = np.where(self._xyp[sl, 2] > 0, 1.0, -1.0)
        return out

    def events_between(self, t0: float, t1: float) -> np.ndarray:
        return self.events(int(np.searchsorted(self._t, t0)), int(np.searchsorted(self._t, t1)))

    def frames(self):
        """(list of image paths, float64 timestamps); load one with ``load_frame``."""
        path = require_file(self.folder / "images.txt", "ECD images.txt")
        ts, files = [], []
        for n, line in enumerate(path.read_text().split("\n"), 1):
            r = line.split()
            if not r:
                continue
            try:
                if len(r) != 2:
                    raise ValueError(f"{len(r)} columns")
                ts.append(float(r[0]))
            except ValueError as e:
                raise ValueError(f"{path}: line {n} {line.strip()!r} ({e}); expected 'timestamp images/frame_XXXXXXXX.png'") from None
            files.append(self.folder / r[1])
        ts = np.array(ts)
        if len(self._t):
            check_frame_stamps(ts, float(self._t[0]), float(self._t[-1]), str(path))
        return files, ts

    @staticmethod
    def load_frame(path) -> np.ndarray:
        from PIL import Image

        return np.asarray(Image.open(require_file(path, "ECD frame image")).convert("L"))

    @property
    def poses(self) -> PoseTrack:
        if self._poses is None:
            path = require_file(self.folder / "groundtruth.txt", "ECD groundtruth.txt")
            try:
                gt = loadtxt_quiet(path, ndmin=2)
            except ValueError as e:
                raise ValueError(f"{path}: malformed line ({e}); expected 'timestamp px py pz qx qy qz qw'") from None
            if gt.shape[1] != 8:
                raise ValueError(f"{path}: {gt.shape[1]} columns, expected 8 (timestamp px py pz qx qy qz qw)")
            if not np.isfinite(gt).all():
                raise ValueError(f"{path}: non-finite value on line {int(np.argmax(~np.isfinite(gt).all(1))) + 1}")
            T = np.tile(np.eye(4), (len(gt), 1, 1))
            T[:, :3, :3] = quat_to_rot(gt[:, 4:8], str(path))
            T[:, :3, 3] = gt[:, 1:4]
            self._poses = PoseTrack(gt[:, 0], T, str(self.folder / "groundtruth.txt"))
        return self._poses

    def calibration(self) -> dict:
        path = require_file(self.folder / "calib.txt", "ECD calib.txt")
        try:
            v = loadtxt_quiet(path, ndmin=1)
        except ValueError as e:
            raise ValueError(f"{path}: not numbers ({e}); expected one line 'fx fy cx cy k1 k2 p1 p2 k3'") from None
        if v.ndim != 1 or not 4 <= v.size <= 9 or not np.isfinite(v).all() or v[0] <= 0 or v[1] <= 0:
            raise ValueError(f"{path}: {v.reshape(-1)[:9].tolist()} is not a calibration: expected one line "
                             "'fx fy cx cy k1 k2 p1 p2 k3' (4 to 9 finite numbers, fx and fy > 0)")
        return {"K": np.array([[v[0], 0, v[2]], [0, v[1], v[3]], [0, 0, 1.0]]), "distortion": v[4:]}
