"""``--seeds 0,1,2``: one generalisation experiment over several training seeds, with the
spread of every metric and a paired confidence interval for + EP2T against the baseline.

Each seed is a complete run of the experiment (both variants, the same data: the synthetic
world is ``--world-seed``'s) in ``<out>/seed<S>/``. Every row of the single-seed table names
the per-sample array behind it (``key``: e.g. the AEE of each test frame) and which direction
is good (``higher``); here those arrays, ``[seeds, samples]`` per variant and the same test
samples for both, go to :func:`tasks.eval.stats.compare`: mean +- sd over seeds per variant, the
difference of the means, its interval over seeds and test samples (the block of correlated
consecutive frames read from the differences), the minimum detectable effect, the paper's
effect (:mod:`tasks.eval.paper_effects`) and the verdict. The paper's metrics (AEE, MSE, SSIM, LPIPS,
top-1 accuracy) are primary: their p-values are Holm-adjusted together within the experiment;
the others (outliers) are exploratory, unadjusted. ``<out>/metrics.json`` keeps the per-seed,
per-sample values, so the table can be recomputed.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Callable, Dict, List

import numpy as np

from tasks.eval.gates import gate_status, gate_verdict
from tasks.eval.paper_effects import generalisation_effect, generalisation_primary
from tasks.eval.stats import adjust, compare, mean_sd, parse_seeds
from tasks.experiments.generalisation import common


def per_sample_values(results: Dict[int, Dict], variant: str, key: str) -> np.ndarray:
    """``[seeds, samples]`` of one variant's per-sample values of ``key``."""
    runs = [np.asarray(results[s]["results"][variant]["per_sample"][key], np.float64) for s in sorted(results)]
    if len({len(r) for r in runs}) != 1:
        raise ValueError(f"{variant} {key}: the seeds were tested on different numbers of samples {[len(r) for r in runs]};"
                         " a paired comparison needs the same test samples in every run")
    return np.stack(runs)


def row_values(per_seed: Dict[int, Dict], row: Dict) -> Dict:
    """One row's comparison: ``a_values`` (baseline) and ``b_values`` (+ EP2T) ``[seeds,
    samples]`` on the samples that have a value in every run, the paper's relative effect
    ``paper`` and ``primary`` (one of the paper's metrics)."""
    key = row["key"]
    a, b = per_sample_values(per_seed, "baseline", key), per_sample_values(per_seed, "ep2t", key)
    keep = np.isfinite(a).all(0) & np.isfinite(b).all(0)  # samples without a value (no valid pixel) in some run
    return {"a_values": a[:, keep], "b_values": b[:, keep], "higher": row["higher"],
            "paper": generalisation_effect(row["experiment"], row["model"], row["dataset"], key), "primary": generalisation_primary(key)}


def seed_rows(per_seed: Dict[int, Dict]) -> List[Dict]:
    """One row per single-seed row: both variants' mean +- sd over seeds, ``+ EP2T - baseline``
    with its 95 % interval, p-value, detectable and paper's effects and the verdict (see the
    module docstring)."""
    seeds = sorted(per_seed)
    first = per_seed[seeds[0]]["rows"]
    out, comparisons = [], []
    for i, row in enumerate(first):
        per = [per_seed[s]["rows"][i] for s in seeds]
        r = {k: row[k] for k in ("experiment", "dataset", "model", "metric")}
        ref = [p.get("reference") for p in per]
        r["reference"] = float(np.mean(ref)) if all(isinstance(x, float) for x in ref) else ref[0]
        r["seeds"] = len(seeds)
        values = {v: [p.get(v) for p in per] for v in ("baseline", "ep2t")}
        for v, xs in values.items():
            if all(isinstance(x, float) for x in xs):
                m = mean_sd(np.asarray(xs)[:, None])
                r[v] = f"{m['mean']:.4g}" + ("" if np.isnan(m["sd"]) else f" +- {m['sd']:.2g}")
            else:
                r[v] = xs[0]
        key = row.get("key")
        if key is None or any(v not in per_seed[s]["results"] for s in seeds for v in ("baseline", "ep2t")):
            r.update({c: "-" for c in ("difference", "95 % CI", "p", "detectable", "paper", "block", "role", "gate", "verdict")})
            out.append(r)
            continue
        pv = row_values(per_seed, row)
        c = compare(pv["a_values"], pv["b_values"], higher_is_better=row["higher"], paper=pv["paper"], primary=pv["primary"])
        comparisons.append((r, c))
        r["_samples"] = pv["a_values"].shape[1]
        out.append(r)
    adjust([c for _, c in comparisons])  # the experiment's primary comparisons, one family
    # the baseline's gate (validation split) in every seed: a comparison on a baseline that has
    # not learned its task gets no verdict
    gates = [per_seed[s]["results"].get("baseline", {}).get("gate") for s in seeds]
    failed = gate_verdict(gates, seeds)
    for r, c in comparisons:
        r.update({"difference": f"{c.diff:+.4g}", "95 % CI": f"[{c.lo:+.3g}, {c.hi:+.3g}]",
                  "p": f"{c.p_adjusted if c.primary else c.p:.2g}", "detectable": c.detectable_text(), "paper": c.paper_text(),
                  "block": c.block, "role": c.role(), "gate": gate_status(gates, seeds), "verdict": failed or c.verdict})
    return out


def table(rows: List[Dict]) -> str:
    """Markdown: the Table 3 layout with the spread, the paired difference and the verdict."""
    cols = ["experiment", "dataset", "model", "metric", "reference", "baseline", "ep2t", "difference", "95 % CI", "p", "detectable",
            "paper", "block", "role", "gate", "verdict", "seeds"]
    head = ["experiment", "dataset", "model", "metric", "trivial reference", "baseline (mean +- sd)", "+ EP2T (mean +- sd)",
            "+ EP2T - baseline", "95 % CI (paired)", "p", "detectable (80 %)", "paper's effect", "block", "role",
            "baseline gate (val)", "verdict", "seeds"]

    def f(v):
        return "-" if v is None else (v if isinstance(v, str) else f"{v:.4g}")

    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(f(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def table_from_metrics(path: Path) -> str:
    """The table of one experiment's ``--seeds`` run, recomputed from its ``metrics.json`` (per
    seed, per sample): the same intervals, p-values and verdicts as printed."""
    m = json.loads(Path(path).read_text())
    return table(seed_rows({int(s): r for s, r in m["per_seed"].items()}))


def run_seeds(run: Callable[[argparse.Namespace], Dict], args: argparse.Namespace, name: str) -> Dict:
    """``run(args)`` once per seed of ``args.seeds`` (or once, as it is, without ``--seeds``)."""
    if not getattr(args, "seeds", None):
        return run(args)
    seeds = parse_seeds(args.seeds)
    base = common.out_dir(args, name)
    per_seed: Dict[int, Dict] = {}
    for s in seeds:
        a = argparse.Namespace(**vars(args))
        a.seed, a.seeds, a.out = s, None, Path(base) / f"seed{s}"
        print(f"\n--- {name}: training seed {s} ({seeds.index(s) + 1} of {len(seeds)}) ---")
        res = run(a)
        if not res:  # another torchrun rank: rank 0 writes the table
            return {}
        per_seed[s] = res
    rows = seed_rows(per_seed)
    text = table(rows)
    # every seed's results carry the data fingerprint they were measured on (one value: same data)
    prints = sorted({str(res.get("run_key", {}).get("data_fingerprint")) for r in per_seed.values() for res in r["results"].values()})
    head = (f"{name}: {args.model} on {args.dataset} ({args.preset}); training seeds {','.join(map(str, seeds))}, "
            f"world seed {args.world_seed}" + ("" if prints == ["None"] else f"; data fingerprint {', '.join(prints)}")
            + "; CI: over seeds and test samples (Banerjee's interval, block read from the data); p: Holm-adjusted over"
            " the primary metrics, unadjusted for the exploratory ones; detectable: found with 80 % power; the paper's"
            " effect and the detectable one relative to the baseline")
    base.mkdir(parents=True, exist_ok=True)
    common.write_json(base / "metrics.json", {"seeds": seeds, "world_seed": args.world_seed, "rows": rows,
                                              "per_seed": {str(s): {"rows": r["rows"], "results": r["results"]} for s, r in per_seed.items()}})
    (base / "table.md").write_text(head + "\n\n" + text + "\n")
    print("\n" + head)
    print(text)
    print(f"written: {base}/table.md, metrics.json (per seed, per sample); per seed: seed*/")
    return {"rows": rows, "per_seed": per_seed, "out": str(base), "seeds": seeds}

