"""``python -m tasks generalisation``: all six (baseline, + EP2T) pairs of Table 3, one table.

Each experiment runs in this process (:func:`tasks.experiment.run` on its ``Experiment``)
with the options ``python -m tasks flow|reconstruction|recognition train ...`` would have
(built by ``common.options``, no command line); the rows come back as values, not read back
from disk.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Dict, List

from . import common, flow, recognition, reconstruction, seeds
from .seeds import run_seeds

EXPERIMENTS = {"flow": flow, "reconstruction": reconstruction, "recognition": recognition}
PAIRS = [("flow", "evflownet", "synthetic"), ("flow", "cgan", "synthetic"), ("reconstruction", "cgan", "synthetic"),
         ("reconstruction", "bteb", "synthetic"), ("recognition", "est", "ncaltech101"), ("recognition", "est", "ncars")]


def experiment_args(name: str, **over) -> argparse.Namespace:
    """The options of ``python -m tasks <name> train`` with ``over`` set, built in process."""
    mod = EXPERIMENTS[name]
    return common.options(mod.MODELS, mod.DATASETS, mod.EXTRA_DEFAULTS, **over)


def run_all(args: argparse.Namespace) -> Dict:
    rows: List[Dict] = []
    walls: List[str] = []
    t0 = time.perf_counter()
    for exp, model, dataset in PAIRS:
        t_pair = time.perf_counter()
        a = experiment_args(exp, model=model, dataset=dataset, preset=args.preset, seed=args.seed, seeds=args.seeds, work=Path(args.work),
                            world_seed=args.world_seed, out=Path(args.out) / exp / f"{dataset}-{model}" if args.out else None)
        print(f"\n=== {exp} {model} on {dataset} ===")
        rows += run_seeds(EXPERIMENTS[exp].run, a, exp)["rows"]
        walls.append(f"| {exp} | {model} | {dataset} | {time.perf_counter() - t_pair:.0f} |")
    table = seeds.table(rows) if args.seeds else common.table3(rows)
    table += ("\n\nwall time per experiment (both variants; synthetic data generation included where it was not cached yet)\n"
              "| experiment | model | dataset | wall s |\n|---|---|---|---|\n" + "\n".join(walls))
    dest = Path(args.out or "runs/generalisation")
    dest.mkdir(parents=True, exist_ok=True)
    which = f"training seeds {args.seeds}" if args.seeds else f"seed {args.seed}"
    (dest / "table.md").write_text(f"generalisation, {args.preset} preset, {which}, world seed {args.world_seed}, {time.perf_counter() - t0:.0f} s\n\n"
                                   + table + "\n")
    print(f"\nall generalisation experiments ({args.preset} preset, {time.perf_counter() - t0:.0f} s):")
    print(table)
    print(f"written: {dest}/table.md")
    return {"rows": rows}


def add_parser(sub) -> None:
    p = sub.add_parser("generalisation", help="train/evaluate all six (baseline, + EP2T) pairs on synthetic data; one table")
    p.add_argument("--preset", choices=common.PRESETS, default="cpu")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--seeds", default=None, help="several training seeds (0,1,2): spread, paired CI and verdict per metric")
    p.add_argument("--world-seed", type=int, default=0, help="the synthetic data's seed")
    p.add_argument("--out", default=None)
    p.add_argument("--work", type=Path, default=Path("runs/data"))
    p.set_defaults(fn=run_all)
