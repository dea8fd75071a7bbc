"""The optical-flow dataset: event windows between two frames of MVSEC-layout sequences, with
the frames and the ground-truth flow, cropped and flipped for training."""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch

from tasks.core.engine import derive_seed
from tasks.data.dihedral import apply_to_events, apply_to_flow, apply_to_frames, draw_symmetry
from tasks.data.windows import check_window_counts, crop_window, subsample

__all__ = ["FlowWindows", "collate"]


class FlowWindows(torch.utils.data.Dataset):
    """Event windows between frames ``i`` and ``i + dt`` of MVSEC-layout sequences.

    Item: ``events`` float32 ``[n, 4]`` (x, y, t s from the window start, p; crop coordinates),
    ``ep2t_events`` (a random subset for EP2T), ``prev`` / ``next`` float32 ``[1, h, w]`` in
    [0, 1], ``flow`` float32 ``[2, h, w]`` (pixels over the window), ``dt``.
    """

    def __init__(self, paths: List[Path], cfg, train: bool, seed: int = 0, dts: Optional[Tuple[int, ...]] = None) -> None:
        from tasks.data.mvsec import MVSECSequence

        self.seqs = [MVSECSequence(p) for p in paths]
        self.cfg, self.train, self.seed, self.epoch = cfg, train, seed, 0
        self.items: List[Tuple[int, int, int]] = []
        self.frames = []
        for s, seq in enumerate(self.seqs):
            frames, ts = seq.frames()
            self.frames.append((np.asarray(frames[:]), ts))
            _, fts = seq.flow()
            h, w = frames.shape[1:]
            if cfg.crop > min(h, w):
                raise ValueError(f"crop {cfg.crop} is larger than the {w}x{h} sensor of {seq.name}; lower crop in --config")
            for dt in dts or cfg.dts:
                for i in range(len(ts) - dt):
                    if ts[i] >= fts[0] and ts[i + dt] <= fts[-1] + (fts[-1] - fts[-2]):
                        self.items.append((s, i, dt))
        if not self.items:
            raise ValueError(f"no frame pairs with GT flow in {[str(p) for p in paths]}")
        for s, seq in enumerate(self.seqs):  # before any training: windows that miss the events cannot train
            ts = self.frames[s][1]
            counts = [seq.index_at(float(ts[i + dt])) - seq.index_at(float(ts[i])) for q, i, dt in self.items if q == s]
            check_window_counts(counts, str(seq.data_path))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, k: int) -> Dict:
        s, i, dt = self.items[k]
        seq, (frames, ts) = self.seqs[s], self.frames[s]
        h, w = frames.shape[1:]
        c = self.cfg.crop
        rng = np.random.default_rng(derive_seed(self.seed, self.epoch, k, "flow"))
        if self.train:
            y0, x0 = int(rng.integers(0, h - c + 1)), int(rng.integers(0, w - c + 1))
        elif (c, w, h) == (256, 346, 260):
            y0, x0 = 2, 45  # the MVSEC evaluation crop
        else:
            y0, x0 = (h - c) // 2, (w - c) // 2
        t0, t1 = float(ts[i]), float(ts[i + dt])
        ev = crop_window(seq.events_between(t0, t1), t0, x0, y0, c, c)
        prev = frames[i, y0 : y0 + c, x0 : x0 + c].astype(np.float32) / 255
        nxt = frames[i + dt, y0 : y0 + c, x0 : x0 + c].astype(np.float32) / 255
        flow = seq.gt_flow(t0, t1)[:, y0 : y0 + c, x0 : x0 + c].copy()
        augment = getattr(self.cfg, "augment", "hflip")
        if self.train and augment == "dihedral":  # one of the square crop's eight symmetries
            sym = draw_symmetry(np.random.default_rng(derive_seed(self.seed, self.epoch, k, "flow-dihedral")))
            ev = apply_to_events(ev, c, sym)
            prev, nxt, flow = apply_to_frames(prev, sym), apply_to_frames(nxt, sym), apply_to_flow(flow, sym)
        elif self.train and rng.random() < 0.5:  # horizontal flip: x -> c - 1 - x, flow_x -> -flow_x
            ev[:, 0] = c - 1 - ev[:, 0]
            prev, nxt, flow = prev[:, ::-1], nxt[:, ::-1], flow[:, :, ::-1] * np.array([-1, 1], np.float32)[:, None, None]
        sub = subsample(ev, self.cfg.ep2t_points, derive_seed(self.seed, self.epoch, k, "ep2t"))
        return {"events": ev, "ep2t_events": sub, "prev": np.ascontiguousarray(prev)[None], "next": np.ascontiguousarray(nxt)[None],
                "flow": np.ascontiguousarray(flow, dtype=np.float32), "dt": dt, "crop": c}


def collate(items: List[Dict]) -> Dict:
    from ep2t import EventBatch

    c = items[0]["crop"]
    out = {"events": EventBatch.from_samples([it["events"] for it in items], c, c),
           "ep2t_events": EventBatch.from_samples([it["ep2t_events"] for it in items], c, c),
           "dt": torch.tensor([it["dt"] for it in items])}
    for k in ("prev", "next", "flow"):
        out[k] = torch.from_numpy(np.stack([it[k] for it in items]))
    return out
