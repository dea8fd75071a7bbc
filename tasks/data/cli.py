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
import re
import time
import uuid
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from tasks.core.argtypes import nonnegative_float, nonnegative_int, positive_float, positive_int
from tasks.runtime.progress import progress

DEFAULT_SPLITS = {"train": ["indoor_flying1", "indoor_flying2", "indoor_flying3"], "test": ["indoor_flying4"],
                  "test_challenging": ["indoor_flying4_challenging"]}


def _windows(n_events: int, fen: int, stride: Optional[int], max_windows: int) -> int:
    """Windows of ``fen`` events every ``stride`` events in ``n_events`` (an upper bound on a
    sequence's samples: windows outside the pose time range are skipped)."""
    n = n_events // fen * (fen // stride if stride else 1)
    return min(n, max_windows) if max_windows else n


def _too_short(name: str, n_events: int, fen: int, split: str) -> str:
    return (f"{name}: {n_events} events, fewer than one {fen}-event window: split '{split}' would get no sample from it; "
            "lower --fen or drop the sequence")


def sequence_samples(job: Dict, seq_job: Dict) -> Tuple[List[Dict], Optional[float]]:
    """The E2P samples of one sequence of a split job (:func:`split_cache`; ``seq_job``: its
    ``file``, ``index`` (its position in the build) and :func:`build_samples`'s keywords under
    ``kw``) and the share of events its refractory filter kept (``None`` without one). It
    sends ``("windows", index, n)`` once its window count is known, then ``("window", 1)``
    per sample (:func:`tasks.runtime.pool.send_to_parent`)."""
    from tasks.runtime.pool import send_to_parent
    from tasks.data.e2p import build_samples, map_from_scans
    from tasks.data.filters import RefractoryFiltered
    from tasks.data.mvsec import MVSECSequence

    seq = MVSECSequence(Path(seq_job["file"]))
    kept = None
    if job["refractory"] > 0:
        seq = RefractoryFiltered(seq, job["refractory"])
        kept = round(seq.kept_fraction, 4)
    kw = seq_job["kw"]
    if len(seq) < kw["fen"]:
        raise ValueError(_too_short(str(getattr(seq, "data_path", seq.name)), len(seq), kw["fen"], job["split"]))
    send_to_parent(("windows", seq_job["index"], _windows(len(seq), kw["fen"], kw["stride"], job["max_windows"])))
    world = map_from_scans(seq, job["voxel"])
    samples = build_samples(seq, world, max_windows=job["max_windows"] or None, progress=lambda n: send_to_parent(("window", n)), **kw)
    return samples, kept


def split_cache(job: Dict) -> Dict:
    """Build one split (``job``: ``split``, ``sequences`` (per sequence: ``name`` and
    :func:`sequence_samples`'s ``file``, ``index``, ``kw``), ``refractory``, ``voxel``,
    ``max_windows``, ``out``, ``attrs``) and write its ``<split>.h5`` and figure; returns its
    manifest entry, the share of events each sequence's filter kept (``refractory_kept``) and
    its windows' poses (``T_cw``, float64 ``[n, 4, 4]``). A pure function of ``job``: each
    sequence's crops and points draw from its own seed (``kw["seed"]``), so the split is the
    same bits in process and in a worker, and only this summary travels back from a worker."""
    from tasks.data.e2p import sample_figure, write_cache

    samples, kept = [], {}
    for sj in job["sequences"]:
        s, k = sequence_samples(job, sj)
        samples += s
        if k is not None:
            kept[sj["name"]] = k
    split, names = job["split"], [sj["name"] for sj in job["sequences"]]
    if not samples:
        raise ValueError(f"split '{split}' ({', '.join(names)}) yielded no window with map points "
                         "in view; check the poses and the map, or the split's sequences")
    out = Path(job["out"])
    path = write_cache(out / f"{split}.h5", samples, job["attrs"])
    pick = [samples[i] for i in sorted({0, len(samples) // 2, len(samples) - 1})]
    sample_figure(out / f"samples_{split}.png", pick, f"E2P {split}: events | frame | frustum points (GT pose)")
    entry = {"file": str(path), "samples": len(samples), "sequences": names,
             "mean_events_in_crop": round(float(sum(len(x["events"]) for x in samples) / len(samples))),
             "mean_points_in_frustum": round(float(sum(x["n_in_frustum"] for x in samples) / len(samples)))}
    return {"entry": entry, "refractory_kept": kept, "T_cw": np.stack([x["T_cw"] for x in samples]).astype(np.float64)}


def build(data: Path, out: Path, splits: Dict[str, List[str]], fen: int = 20000, n_points: int = 4096, max_windows: int = 0,
          seed: int = 0, voxel: float = 0.05, crop: int = 256, train_stride: Optional[int] = None, scene_points: int = 1024,
          strides: Optional[Dict[str, int]] = None, refractory: float = 0.0, scene_radius: float = 6.0, workers: int = 1,
          pool=None) -> Dict:
    """Write ``<split>.h5`` E2P caches. Windows are ``fen`` events, disjoint unless the split has a
    stride: ``train_stride`` for "train", ``strides[split]`` for any (overlapping windows give a
    denser gallery, or more test queries). ``refractory`` > 0 (seconds) passes every stream
    through a per-pixel refractory filter first (:mod:`tasks.data.filters`). ``scene_points`` /
    ``scene_radius``: DeepI2P's map points per sample and their radius around the position
    prior (see :func:`~tasks.data.e2p.build_samples`).

    The splits are built ``workers`` at a time (1: in this process; 0: one per core, at most
    one per split), or on ``pool`` (a :class:`tasks.runtime.pool.JobPool`, e.g. the one that
    generated the sequences): :func:`split_cache`, the same bits either way."""
    from tasks.runtime.parallel import available_cores
    from tasks.runtime.pool import job_pool, run_jobs
    from tasks.data.mvsec import event_count

    data, out = Path(data), Path(out)
    t0 = time.perf_counter()
    build_id = uuid.uuid4().hex
    report: Dict = {"build_id": build_id, "data": str(data), "fen": fen, "points": n_points, "refractory_s": refractory, "scene_radius_m": scene_radius, "splits": {}}
    stride_of = {"train": train_stride, **(strides or {})}
    jobs: List[Dict] = []
    estimate: List[int] = []  # windows per sequence before its filter (an upper bound, refined by its job)
    for split, names in splits.items():
        seqs = []
        for name in names:
            f = data / f"{name}_data.hdf5"
            if not f.exists():
                if split == "test_challenging" and splits is DEFAULT_SPLITS:
                    continue  # only the synthetic preset has it
                raise FileNotFoundError(f"{f} not found: split '{split}' needs sequence '{name}'; check --data/--split")
            n_events = event_count(f)
            if n_events < fen:  # checked for every sequence before any is built (after its filter it can only be fewer)
                raise ValueError(_too_short(str(f), n_events, fen, split))
            kw = dict(fen=fen, crop=crop, n_points=n_points, mode="train" if split == "train" else "eval", seed=seed * 1000 + len(seqs),
                      stride=stride_of.get(split), scene_points=scene_points, scene_radius=scene_radius)
            seqs.append(dict(name=name, file=str(f), index=len(estimate), kw=kw))
            estimate.append(_windows(n_events, fen, stride_of.get(split), max_windows))
        if seqs:
            jobs.append(dict(split=split, sequences=seqs, refractory=refractory, voxel=voxel, max_windows=max_windows, out=str(out),
                             attrs={"fen": fen, "points": n_points, "refractory_s": refractory,
                                    "sequences": ",".join(sj["name"] for sj in seqs), "build_id": build_id}))
    _start_rebuild(out)
    exact: Dict[int, int] = {}
    with progress(sum(estimate), "E2P samples", unit="window") as bar:
        def on_message(msg) -> None:
            if msg[0] == "windows":
                exact[msg[1]] = msg[2]
                bar.total = sum(exact.get(i, e) for i, e in enumerate(estimate))
            else:
                bar.update(msg[1])

        if pool is not None:
            built = run_jobs(split_cache, jobs, pool, on_message)
        else:
            with job_pool(min(workers or available_cores(), len(jobs))) as own:
                built = run_jobs(split_cache, jobs, own, on_message)
    poses: Dict[str, np.ndarray] = {}
    for job, res in zip(jobs, built):
        if res["refractory_kept"]:
            report.setdefault("refractory_kept", {}).update(res["refractory_kept"])
        report["splits"][job["split"]] = res["entry"]
        poses[job["split"]] = res["T_cw"]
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
    from tasks.data.e2p import retrieval_oracle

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


_PLAIN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


def parse_splits(items: List[str]) -> Dict[str, List[str]]:
    """``["NAME=seq1,seq2", ...]`` -> ``{NAME: [seq1, seq2]}``; a split name becomes a file
    name in ``--out``, so it must be a plain name, and every split must name a sequence."""
    splits: Dict[str, List[str]] = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"--split {item!r}: expected NAME=seq1,seq2")
        name, seqs = item.split("=", 1)
        if not _PLAIN.fullmatch(name) or ".." in name:
            raise SystemExit(f"--split {item!r}: the split name {name!r} must be a plain file name (letters, digits, '_', '.', "
                             "'-'; not starting with '.' or '-')")
        splits[name] = [x for x in seqs.split(",") if x]
        if not splits[name]:
            raise SystemExit(f"--split {item!r}: names no sequence; expected NAME=seq1,seq2")
    return splits


def check_out(data: Path, out: Path) -> None:
    """``--out`` must be a folder of its own: not the dataset, not inside it (the build would
    rewrite the dataset's files), not holding it."""
    d, o = Path(data).resolve(), Path(out).resolve()
    if o == d or d in o.parents or o in d.parents:
        raise SystemExit(f"--out {out} and --data {data} overlap: the caches must go to a folder outside the dataset "
                         "(e.g. a sibling folder)")
    manifest = Path(out) / "manifest.json"
    if manifest.exists():
        try:
            old = json.loads(manifest.read_text())
            ours = isinstance(old, dict) and "build_id" in old and "splits" in old  # what build() writes
        except (OSError, ValueError):
            ours = False
        if not ours:
            raise SystemExit(f"{manifest}: not a manifest that e2p-build wrote; it will not rewrite a file it did not "
                             "create: pass another --out")


def add_parser(sub) -> None:
    p = sub.add_parser("e2p-build", help="build E2P caches (FEN windows, crops, frames, frustum map points)")
    p.add_argument("--data", type=Path, required=True, help="folder of <seq>_data.hdf5 / <seq>_gt.hdf5 / camchain*.yaml")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--split", action="append", default=None, help="NAME=seq1,seq2 (repeatable)")
    p.add_argument("--fen", type=positive_int, default=20000)
    p.add_argument("--points", type=positive_int, default=4096)
    p.add_argument("--crop", type=positive_int, default=256)
    p.add_argument("--max-windows", type=nonnegative_int, default=0, help="per sequence, evenly spread (0 = all)")
    p.add_argument("--voxel", type=positive_float, default=0.05, help="map voxel size in metres")
    p.add_argument("--seed", type=nonnegative_int, default=0)
    p.add_argument("--refractory-ms", type=nonnegative_float, default=0.0,
                   help="per-pixel refractory filter on every stream before windowing, in ms (0 = off; the synthetic benchmark uses 1)")

    p.add_argument("--scene-radius", type=positive_float, default=6.0, help="DeepI2P scene points: the map within this many metres of the position prior")
    p.add_argument("--workers", type=nonnegative_int, default=0,
                   help="splits built at a time, in worker processes (0 = one per core, at most one per split; 1 = in this "
                        "process); the caches are the same bits whatever the count")

    def run(a):
        splits = parse_splits(a.split) if a.split else DEFAULT_SPLITS
        check_out(a.data, a.out)
        build(a.data, a.out, splits, a.fen, a.points, a.max_windows, a.seed, a.voxel, a.crop, refractory=a.refractory_ms / 1e3,
              scene_radius=a.scene_radius, workers=a.workers)

    p.set_defaults(fn=run)
