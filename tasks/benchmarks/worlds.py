"""``python -m tasks.benchmark worlds --seeds 0-9``: is every synthetic world a fair registration benchmark?

For each world seed, the registration profile's world is generated and built exactly as
``python -m tasks registration --seed S`` would (data only, no training; refused worlds are
redrawn, see :mod:`tasks.experiments.worlds`), and per test split it prints: the queries, the retrieval
oracle (some training window within TE < 0.5 m and RE < 5 deg), the success of random
retrieval (the floor) and the DeepI2P pose stage on ground-truth labels (the ceiling of the
classification framework; calibrated on the validation flight as in the benchmark), and the
validation split's windows and retrieval oracle (not part of a world's acceptance).
Worlds are kept under ``--work`` and reused by later runs and by ``registration --work``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Dict, List

import numpy as np

from tasks.eval.stats import parse_seeds
from tasks.benchmarks.timing import format_table


def world_row(seed: int, prof, work: Path) -> Dict[str, object]:
    """One seed's world figures (see the module docstring) as a flat dict."""
    from tasks.data.e2p import E2PDataset
    from tasks.experiments.registration import (calibrate_pose_stage, eval_pose_stage, gt_labeller, pose_stage_context, reference_metrics,
                               training_subset)
    from tasks.experiments.worlds import build_kwargs, prepare_world

    t0 = time.perf_counter()
    world = prepare_world(prof.world_name, seed, work, prof.seconds, build_kwargs(prof), prof.world_bounds)
    items = {s: ds.all_items() for s, ds in ((s, E2PDataset(world.cache / f"{s}.h5")) for s in ["train", *world.checks])}
    trained_on = training_subset(items["train"], prof)
    inside_fraction, pitches, calib = pose_stage_context(items["train"], trained_on, prof, items.get("val"))
    cal = calibrate_pose_stage(gt_labeller, calib, items["train"], prof, inside_fraction, pitches)
    g_pose = np.stack([it["T_cw"] for it in items["train"]]).astype(np.float64)
    row: Dict[str, object] = {"seed": seed, "attempt": world.attempt, "gallery": len(items["train"])}
    if "val" in world.checks:
        row.update({"val queries": world.checks["val"]["queries"], "val oracle %": round(100 * world.checks["val"]["oracle_success"], 1)})
    for split, c in world.checks.items():
        if split == "val":
            continue
        short = "normal" if split == "test" else "chall."
        rnd = reference_metrics(items[split], g_pose, seed)["random"]
        gt, _ = eval_pose_stage(gt_labeller, items[split], prof, cal)
        row.update({f"{short} queries": c["queries"], f"{short} oracle %": round(100 * c["oracle_success"], 1),
                    f"{short} random %": round(100 * rnd["success"], 1), f"{short} GT-label %": round(100 * gt["success"], 1),
                    f"{short} GT TE/RE med": f"{gt['TE_median']:.2f} m / {gt['RE_median']:.1f} deg"})
    row["s"] = round(time.perf_counter() - t0)
    return row


def bench_worlds(args: argparse.Namespace) -> List[Dict[str, object]]:
    from tasks.runtime.progress import progress
    from tasks.experiments.registration import Profile

    prof = Profile.get(args.profile)
    seeds = parse_seeds(args.seeds)
    work = Path(args.work)
    rows = []
    with progress(len(seeds), "worlds", unit="world") as bar:
        for seed in seeds:
            try:
                rows.append(world_row(seed, prof, work))
            except SystemExit as e:  # every attempt refused: a row that says so, and the sweep goes on
                print(e)
                rows.append({"seed": seed, "attempt": "refused"})
            bar.update(1)
    b = prof.world_bounds
    print(f"\nsynthetic E2P worlds, {prof.name} profile ({prof.seconds:g} s flights); bounds: >= {b.min_queries} queries and "
          f">= {100 * b.min_oracle:.0f} % retrieval oracle per test split; attempt > 0 = redrawn")
    print(format_table(rows, max((list(r) for r in rows), key=len)))
    ok = all(r["attempt"] != "refused" and r[f"{s} queries"] >= b.min_queries and r[f"{s} oracle %"] >= 100 * b.min_oracle
             for r in rows for s in ("normal", "chall."))
    print(f"\nevery world within the bounds: {ok}")
    work.mkdir(parents=True, exist_ok=True)
    (work / "worlds.json").write_text(json.dumps({"profile": prof.name, "rows": rows}, indent=2))
    print(f"written: {work / 'worlds.json'}")
    return rows


def add_parser(sub) -> None:
    p = sub.add_parser("worlds", help="synthetic registration worlds over seeds: queries, oracle, random floor, GT-label ceiling")
    p.add_argument("--seeds", default="0-9", help="world seeds: 0-9, 0,3,5 or 0-2,7")
    p.add_argument("--profile", choices=["quick", "paper"], default="quick")  # "large" reads quick's worlds
    p.add_argument("--work", default="runs/registration", help="where worlds are generated and reused (registration's --work)")
    p.set_defaults(fn=bench_worlds)
