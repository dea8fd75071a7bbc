"""The reconstruction dataset: windows of ECD-layout sequences, each paired with a frame
(centred on it for cGAN, ending at it for BTEB), unrolled for recurrent training."""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
import torch

from tasks.core.engine import derive_seed
from tasks.data.dihedral import AUGMENTS, apply_to_events, apply_to_frames, draw_symmetry
from tasks.data.windows import check_window_counts, crop_window, subsample

__all__ = ["ReconWindows", "collate"]


class ReconWindows(torch.utils.data.Dataset):
    """Windows of ECD sequences, each paired with a frame.

    ``align="centre"``: the window is centred on frame ``k`` (cGAN); ``"end"``: it runs from
    frame ``k - span`` to frame ``k`` (BTEB). ``unroll`` consecutive windows form one item;
    items start every ``stride`` frames. With ``flow_span`` the item also carries, per window,
    the events of the ``flow_span`` intervals ending at the same frame (BTEB's flow input).
    ``augment="dihedral"`` (training only): each item is moved by one random symmetry of the
    square crop (:mod:`tasks.data.dihedral`), its events and frames alike, drawn from the seed,
    the epoch and the item.
    Item: ``events`` / ``ep2t_events`` [/ ``flow_events``]: lists of float32 ``[n, 4]``;
    ``frames`` float32 ``[L, 1, c, c]`` in [0, 1]; ``index`` (seq, k).
    """

    def __init__(self, folders: List[Path], cfg, train: bool, seed: int, align: str, unroll: int = 1,
                 span: int = 1, stride: int = 1, flow_span: int = 0, augment: str = "none") -> None:
        from tasks.data.ecd import ECDSequence

        if augment not in AUGMENTS:
            raise ValueError(f"augment={augment!r}: one of {', '.join(AUGMENTS)}")
        if augment != "none" and not train:
            raise ValueError("augment applies to training windows only (train=True)")
        self.augment = augment
        self.cfg, self.train, self.seed, self.align, self.unroll, self.epoch = cfg, train, seed, align, unroll, 0
        self.span, self.flow_span = span, flow_span
        self.seqs, self.frames, self.ts, self.half = [], [], [], []
        self.items: List[Tuple[int, int]] = []
        for s, folder in enumerate(folders):
            seq = ECDSequence(folder)
            paths, ts = seq.frames()
            if len(ts) < 2:
                raise ValueError(f"{folder}: needs at least 2 frames")
            imgs = np.stack([seq.load_frame(p) for p in paths])
            if cfg.crop > min(imgs.shape[1:]):
                raise ValueError(f"crop {cfg.crop} is larger than the frames {imgs.shape[2]}x{imgs.shape[1]} of {folder}")
            half = float(np.median(np.diff(ts))) / 2
            self.seqs.append(seq), self.frames.append(imgs), self.ts.append(ts), self.half.append(half)
            first = max(span, flow_span)
            ks = [k for k in range(1, len(ts) - 1) if ts[k] - half >= seq.events(0, 1)[0, 2]] if align == "centre" else list(range(first, len(ts)))
            # overlapping unrolled sequences (one per ``stride`` start frames): more training steps per epoch
            self.items += [(s, k) for k in ks[: len(ks) - unroll + 1 : stride]]
        if not self.items:
            raise ValueError(f"no windows in {[str(f) for f in folders]}")
        for s, seq in enumerate(self.seqs):  # before any training: windows that miss the events cannot train
            counts = [len(seq.events_between(*self.window(q, k))) for q, k in self.items if q == s]
            check_window_counts(counts, str(seq.folder))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def window(self, s: int, k: int, span: int = 0) -> Tuple[float, float]:
        ts = self.ts[s]
        if self.align == "end":
            return float(ts[k - (span or self.span)]), float(ts[k])
        return float(ts[k] - self.half[s]), float(ts[k] + self.half[s])

    def crop_origin(self, s: int, idx: int) -> Tuple[int, int]:
        h, w = self.frames[s].shape[1:]
        c = self.cfg.crop
        if not self.train:
            return (h - c) // 2, (w - c) // 2
        rng = np.random.default_rng(derive_seed(self.seed, self.epoch, idx, "recon-crop"))
        return int(rng.integers(0, h - c + 1)), int(rng.integers(0, w - c + 1))

    def __getitem__(self, idx: int) -> Dict:
        s, k0 = self.items[idx]
        y0, x0 = self.crop_origin(s, idx)
        c = self.cfg.crop
        sym = (False, False, False)
        if self.augment == "dihedral":
            sym = draw_symmetry(np.random.default_rng(derive_seed(self.seed, self.epoch, idx, "recon-dihedral")))
        evs, subs, frames, flow_evs = [], [], [], []
        for j, k in enumerate(range(k0, k0 + self.unroll)):
            ev = apply_to_events(self._crop_events(s, *self.window(s, k), y0, x0), c, sym)
            evs.append(ev)
            subs.append(subsample(ev, self.cfg.ep2t_points, derive_seed(self.seed, self.epoch, idx, j, "ep2t")))
            frames.append(apply_to_frames(self.frames[s][k, y0 : y0 + c, x0 : x0 + c].astype(np.float32)[None] / 255, sym))
            if self.flow_span:
                flow_evs.append(apply_to_events(self._crop_events(s, *self.window(s, k, self.flow_span), y0, x0), c, sym))
        out = {"events": evs, "ep2t_events": subs, "frames": np.stack(frames), "crop": c, "index": (s, k0)}
        if self.flow_span:
            out["flow_events"] = flow_evs
        return out

    def _crop_events(self, s: int, t0: float, t1: float, y0: int, x0: int) -> np.ndarray:
        """Events of ``[t0, t1)`` inside the crop, as float32 ``[n, 4]`` (crop pixels, s from ``t0``)."""
        c = self.cfg.crop
        return crop_window(self.seqs[s].events_between(t0, t1), t0, x0, y0, c, c)


def collate(items: List[Dict]) -> Dict:
    from ep2t import EventBatch

    c, L = items[0]["crop"], len(items[0]["events"])
    out = {key: [EventBatch.from_samples([it[key][j] for it in items], c, c) for j in range(L)]
           for key in ("events", "ep2t_events", "flow_events") if key in items[0]}
    out["frames"] = torch.from_numpy(np.stack([it["frames"] for it in items]))
    return out
