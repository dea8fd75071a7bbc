"""``python -m tasks e2p-build``: E2P caches from MVSEC-layout sequences (real or synthetic).

    python -m tasks e2p-build --data data/e2p --out data/e2p_cache
    python -m tasks e2p-build --data /path/to/mvsec --out cache --split train=indoor_flying1,indoor_flying2,indoor_flying3 --split test=indoor_flying4

Default splits (the paper's MVSEC-E2P): train = indoor_flying1-3 (random crops), test =
indoor_flying4 (centre crop), and test_challenging = indoor_flying4_challenging when the
synthetic preset wrote it. Each sequence's map accumulates its own LiDAR scans.
"""
from __future__ import annotations

import json
import os
import time
import uuid
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from ..progress import progress

DEFAULT_SPLITS = {"train": ["indoor_flying1", "indoor_flying2", "indoor_flying3"], "test": ["indoor_flying4"],
                  "test_challenging": ["indoor_flying4_challenging"]}


def build(data: Path, out: Path, splits: Dict[str, List[str]], fen: int = 20000, n_points: int = 4096, max_windows: int = 0,
          seed: int = 0, voxel: float = 0.05, crop: int = 256, train_stride: Optional[int] = None, scene_points: int = 1024,
          strides: Optional[Dict[str, int]] = None, refractory: float = 0.0, scene_radius: float = 6.0) -> Dict:
    """Write ``<split>.h5`` E2P caches. Windows are ``fen`` events, disjoint unless the split has a
    stride: ``train_stride`` for "train", ``strides[split]`` for any (overlapping windows give a
    denser gallery, or more test queries). ``refractory`` > 0 (seconds) passes every stream
    through a per-pixel refractory filter first (:mod:`tasks.data.filters`). ``scene_points`` /
    ``scene_radius``: DeepI2P's map points per sample and their radius around the position
    prior (see :func:`~tasks.data.e2p.build_samples`)."""
    from .e2p import build_samples, map_from_scans, sample_figure, write_cache
    from .filters import RefractoryFiltered
    from .mvsec import MVSECSequence

    data, out = Path(data), Path(out)
    t0 = time.perf_counter()
    build_id = uuid.uuid4().hex
    report: Dict = {"build_id": build_id, "data": str(data), "fen": fen, "points": n_points, "refractory_s": refractory, "scene_radius_m": scene_radius, "splits": {}}
    plans = []
    for split, names in splits.items():
        seqs = []
        for name in names:
            f = data / f"{name}_data.hdf5"
            if not f.exists():
                if split == "test_challenging" and splits is DEFAULT_SPLITS:
                    continue  # only the synthetic preset has it
                raise FileNotFoundError(f"{f} not found: split '{split}' needs sequence '{name}'; check --data/--split")
            seq = MVSECSequence(f)
            if refractory > 0:
                seq = RefractoryFiltered(seq, refractory)
                report.setdefault("refractory_kept", {})[name] = round(seq.kept_fraction, 4)
            seqs.append(seq)
        if seqs:
            plans.append((split, seqs))
    stride_of = {"train": train_stride, **(strides or {})}
    total = 0
    for split, seqs in plans:
        for s in seqs:
            n = len(s) // fen * (fen // stride_of[split] if stride_of.get(split) else 1)
            total += min(n, max_windows) if max_windows else n
    for split, seqs in plans:
        for s in seqs:
            if len(s) < fen:
                raise ValueError(f"{getattr(s, 'data_path', s.name)}: {len(s)} events, fewer than one {fen}-event window: "
                                 f"split '{split}' would get no sample from it; lower --fen or drop the sequence")
    _start_rebuild(out)
    poses: Dict[str, np.ndarray] = {}
    with progress(total, "E2P samples", unit="window") as bar:
        for split, seqs in plans:
            samples = []
            for k, s in enumerate(seqs):
                world = map_from_scans(s, voxel)
                samples += build_samples(s, world, fen=fen, crop=crop, n_points=n_points, mode="train" if split == "train" else "eval",
                                         seed=seed * 1000 + k, max_windows=max_windows or None, progress=bar.update,
                                         stride=stride_of.get(split), scene_points=scene_points, scene_radius=scene_radius)
            if not samples:
                raise ValueError(f"split '{split}' ({', '.join(x.name for x in seqs)}) yielded no window with map points "
                                 "in view; check the poses and the map, or the split's sequences")
            path = write_cache(out / f"{split}.h5", samples, {"fen": fen, "points": n_points, "refractory_s": refractory,
                                                              "sequences": ",".join(x.name for x in seqs), "build_id": build_id})
            pick = [samples[i] for i in sorted({0, len(samples) // 2, len(samples) - 1})] if samples else []
            if pick:
                sample_figure(out / f"samples_{split}.png", pick, f"E2P {split}: events | frame | frustum points (GT pose)")
            poses[split] = np.stack([x["T_cw"] for x in samples]).astype(np.float64)
            report["splits"][split] = {"file": str(path), "samples": len(samples), "sequences": [x.name for x in seqs],
                                       "mean_events_in_crop": round(float(sum(len(x["events"]) for x in samples) / max(len(samples), 1))),
                                       "mean_points_in_frustum": round(float(sum(x["n_in_frustum"] for x in samples) / max(len(samples), 1)))}
    _check_world(report, poses)
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    # the manifest last, atomically: its presence (and its build id) says the build finished
    tmp = out / "manifest.json.partial"
    tmp.write_text(json.dumps(report, indent=2))
    os.replace(tmp, out / "manifest.json")
    for split, r in report["splits"].items():
        print(f"{split:>17}: {r['samples']:5d} samples from {', '.join(r['sequences'])} -> {r['file']}")
    return report


def _check_world(report: Dict, poses: Dict[str, np.ndarray]) -> None:
    """Per non-train split, into ``report["splits"]``: ``queries`` and ``oracle_success`` (the
    share of its windows with some training window within both success thresholds: the
    ceiling of retrieval against the training gallery). Without a train split, nothing."""
    from .e2p import retrieval_oracle

    if "train" not in poses:
        return
    for split, T in poses.items():
        if split != "train":
            report["splits"][split].update(queries=int(len(T)), oracle_success=round(retrieval_oracle(T, poses["train"]), 4))


def _start_rebuild(out: Path) -> None:
    """Remove the old manifest first (so nothing reads the folder as complete while it is
    rewritten), and the split files it listed (a split the new build lacks must not linger)."""
    out.mkdir(parents=True, exist_ok=True)
    old = out / "manifest.json"
    if old.exists():
        try:
            files = [Path(r["file"]) for r in json.loads(old.read_text()).get("splits", {}).values()]
        except (OSError, ValueError, KeyError, TypeError):
            files = []
        old.unlink()
        for f in files:
            if f.parent.resolve() == out.resolve() and f.suffix == ".h5":
                f.unlink(missing_ok=True)


def add_parser(sub) -> None:
    p = sub.add_parser("e2p-build", help="build E2P caches (FEN windows, crops, frames, frustum map points)")
    p.add_argument("--data", type=Path, required=True, help="folder of <seq>_data.hdf5 / <seq>_gt.hdf5 / camchain*.yaml")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--split", action="append", default=None, help="NAME=seq1,seq2 (repeatable)")
    p.add_argument("--fen", type=int, default=20000)
    p.add_argument("--points", type=int, default=4096)
    p.add_argument("--crop", type=int, default=256)
    p.add_argument("--max-windows", type=int, default=0, help="per sequence, evenly spread (0 = all)")
    p.add_argument("--voxel", type=float, default=0.05, help="map voxel size in metres")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--refractory-ms", type=float, default=0.0,
                   help="per-pixel refractory filter on every stream before windowing, in ms (0 = off; the synthetic benchmark uses 1)")

    p.add_argument("--scene-radius", type=float, default=6.0, help="DeepI2P scene points: the map within this many metres of the position prior")

    def run(a):
        splits = DEFAULT_SPLITS
        if a.split:
            splits = {}
            for s in a.split:
                if "=" not in s:
                    raise SystemExit(f"--split {s!r}: expected NAME=seq1,seq2")
                k, v = s.split("=", 1)
                splits[k] = [x for x in v.split(",") if x]
        build(a.data, a.out, splits, a.fen, a.points, a.max_windows, a.seed, a.voxel, a.crop, refractory=a.refractory_ms / 1e3, scene_radius=a.scene_radius)

    p.set_defaults(fn=run)
