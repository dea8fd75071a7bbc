"""Event Camera Dataset (ECD) txt sequences: events.txt, images.txt + images/,
groundtruth.txt, calib.txt (text files: read once, kept in memory)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from .common import PoseTrack, quat_to_rot, require_file


class ECDSequence:
    def __init__(self, folder) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"ECD sequence folder not found: {self.folder}")
        ev_path = require_file(self.folder / "events.txt", "ECD events.txt")
        try:
            ev = np.loadtxt(ev_path, ndmin=2)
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
        lines = require_file(self.folder / "images.txt", "ECD images.txt").read_text().split("\n")
        rows = [l.split() for l in lines if l.strip()]
        return [self.folder / r[1] for r in rows], np.array([float(r[0]) for r in rows])

    @staticmethod
    def load_frame(path) -> np.ndarray:
        from PIL import Image

        return np.asarray(Image.open(require_file(path, "ECD frame image")).convert("L"))

    @property
    def poses(self) -> PoseTrack:
        if self._poses is None:
            gt = np.loadtxt(require_file(self.folder / "groundtruth.txt", "ECD groundtruth.txt"), ndmin=2)
            T = np.tile(np.eye(4), (len(gt), 1, 1))
            T[:, :3, :3] = quat_to_rot(gt[:, 4:8])
            T[:, :3, 3] = gt[:, 1:4]
            self._poses = PoseTrack(gt[:, 0], T, str(self.folder / "groundtruth.txt"))
        return self._poses

    def calibration(self) -> dict:
        v = np.loadtxt(require_file(self.folder / "calib.txt", "ECD calib.txt"), ndmin=1)
        if v.size < 4:
            raise ValueError(f"{self.folder / 'calib.txt'}: expected 'fx fy cx cy k1 k2 p1 p2 k3'")
        return {"K": np.array([[v[0], 0, v[2]], [0, v[1], v[3]], [0, 0, 1.0]]), "distortion": v[4:]}
