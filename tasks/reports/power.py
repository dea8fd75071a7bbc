"""``python -m tasks power DIR``: how many training seeds and test samples a comparison needs to
see the paper's effect, from a finished ``--seeds`` run.

DIR is the output folder of ``registration --seeds ...`` or of one generalisation experiment's
``--seeds`` run (its ``metrics.json`` holds every seed's per-sample values). For each primary
comparison that the paper gives an effect for, the variance of the mean difference is split as
:mod:`tasks.eval.stats` estimates it: the seed part ``var(u) / S`` and the sample part
``(lambda_c + lambda_e / S) / n``. Carried to other designs (:func:`tasks.eval.stats.design`: the
same distributions, more seeds or test samples of the same correlation), the table gives the
fewest seeds at this test set, and the fewest test samples at these seeds, whose detectable
effect at 80 % power is at most the paper's, with the wall time the seeds imply (the run's own
time per seed; more test samples cost data generation and evaluation, which the run does not
time separately). "not reachable" means the part that does not shrink with more of the thing
varied already exceeds the paper's effect.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Dict, Iterator, Optional, Tuple

import numpy as np

from tasks.eval.stats import design, detectable_effect, paired_interval

MAX_SEEDS = 200
MAX_SAMPLE_FACTOR = 100


def _registration(m: Dict) -> Iterator[Tuple[str, Dict]]:
    from tasks.experiments.registration.seeds import pair_values

    per_seed = {int(s): r for s, r in m["per_seed"].items()}
    for pv in pair_values(per_seed, m.get("ablation", False)):
        yield f"{pv['framework']} {pv['split']}: {pv['B']} vs {pv['A']}, {pv['metric']}", pv


def _generalisation(m: Dict) -> Iterator[Tuple[str, Dict]]:
    from tasks.experiments.generalisation.seeds import row_values

    per_seed = {int(s): r for s, r in m["per_seed"].items()}
    first = per_seed[min(per_seed)]["rows"]
    for row in first:
        if row.get("key") is None or any(v not in per_seed[s]["results"] for s in per_seed for v in ("baseline", "ep2t")):
            continue
        yield f"{row['experiment']} {row['model']} ({row['dataset']}), {row['metric']}", row_values(per_seed, row)


def seconds_per_seed(m: Dict) -> Optional[float]:
    """The run's wall time per training seed: ``wall_s`` (registration) or the variants' summed
    training times (generalisation); ``None`` where the run recorded neither."""
    if m.get("wall_s"):
        return float(m["wall_s"]) / len(m["seeds"])
    walls = [sum(float(v.get("train_wall_s", 0.0)) for v in r.get("results", {}).values()) for r in m["per_seed"].values()]
    return float(np.mean(walls)) if walls and all(w > 0 for w in walls) else None


def plan(a: np.ndarray, b: np.ndarray, target: float) -> Dict:
    """The variance parts of ``b - a`` (``[seeds, samples]``) and the smallest designs whose
    detectable effect is at most ``target`` (absolute)."""
    iv = paired_interval(a, b, p_value=False)
    s, n = iv["seeds"], iv["samples"]
    seed_part = iv["var_seed"] / s
    sample_part = (iv["lambda_c"] + iv["lambda_e"] / s) / n
    need_seeds = next((k for k in range(2, MAX_SEEDS + 1) if detectable_effect(design(iv, k, n)) <= target), None)
    need_samples = None
    if detectable_effect(design(iv, s, n * MAX_SAMPLE_FACTOR)) <= target:
        lo, hi = 2, n * MAX_SAMPLE_FACTOR  # the detectable effect falls as samples grow: bisect
        while lo < hi:
            mid = (lo + hi) // 2
            lo, hi = (lo, mid) if detectable_effect(design(iv, s, mid)) <= target else (mid + 1, hi)
        need_samples = lo
    return {"seeds": s, "samples": n, "block": iv["block"], "detectable": detectable_effect(iv),
            "seed_share": seed_part / (seed_part + sample_part) if seed_part + sample_part > 0 else float("nan"),
            "need_seeds": need_seeds, "need_samples": need_samples}


def power_table(path: Path) -> str:
    """The planning table of the ``--seeds`` run whose ``metrics.json`` is ``path``."""
    m = json.loads(Path(path).read_text())
    if len(m.get("seeds", [])) < 2:
        raise SystemExit(f"{path}: a run of {len(m.get('seeds', []))} training seed(s); the seed variance needs at least two (--seeds 0,1,2)")
    first = next(iter(m["per_seed"].values()))
    items = _registration(m) if "results" in first and "rows" not in first else _generalisation(m)
    per_seed_s = seconds_per_seed(m)
    lines = ["| comparison | seeds x samples | block | seed share of the variance | A mean | paper's effect | detectable now |"
             " seeds needed (this test set) | wall time of those seeds | test samples needed (these seeds) |", "|" + "---|" * 10]
    for label, pv in items:
        if not pv["primary"] or not pv["paper"]:
            continue
        a_mean = float(pv["a_values"].mean())
        target = abs(pv["paper"] * a_mean)
        p = plan(pv["a_values"], pv["b_values"], target)
        need_s = "not reachable" if p["need_seeds"] is None else str(p["need_seeds"])
        wall = "-" if p["need_seeds"] is None or per_seed_s is None else f"{p['need_seeds'] * per_seed_s / 3600:.1f} h"
        need_n = "not reachable" if p["need_samples"] is None else f"{p['need_samples']} ({p['need_samples'] / p['samples']:.1f}x)"
        lines.append(f"| {label} | {p['seeds']} x {p['samples']} | {p['block']} | {100 * p['seed_share']:.0f} % | {a_mean:.4g} |"
                     f" {100 * pv['paper']:+.1f} % ({target:.3g}) | {p['detectable']:.3g} ({100 * p['detectable'] / abs(a_mean):.0f} %) |"
                     f" {need_s} | {wall} | {need_n} |")
    if len(lines) == 2:
        return f"{path}: no primary comparison with a paper effect"
    head = (f"power against the paper's effect (80 % power, two-sided 5 %, unadjusted), from {path}"
            + ("" if per_seed_s is None else f"; {per_seed_s:.0f} s per training seed in this run"))
    return head + "\n\n" + "\n".join(lines)


def run(args: argparse.Namespace) -> None:
    path = Path(args.dir)
    path = path / "metrics.json" if path.is_dir() else path
    if not path.is_file():
        raise SystemExit(f"{args.dir}: no metrics.json; give the --out folder of a finished --seeds run")
    print(power_table(path))


def add_parser(sub) -> None:
    p = sub.add_parser("power", help="seeds and test samples a --seeds run's comparisons need for the paper's effect")
    p.add_argument("dir", help="a finished --seeds run's output folder (or its metrics.json)")
    p.set_defaults(fn=run)

