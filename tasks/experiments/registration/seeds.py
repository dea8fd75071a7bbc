"""``python -m tasks registration --seeds 0,1,2``: the benchmark over several training seeds on
one world, with the spread of every row and paired confidence intervals between rows.

Each training seed is a complete run (``--train-seed S``, the world of ``--seed``) in
``<out>/seed<S>/``. Per framework (LCD, DeepI2P), split and representation: mean +- sd over
seeds of success, mean RE and mean TE. Per pair of representations (EP2T against
E-Statistic, grayscale and EP2T w/o TR; with ``--ablation`` every variant against full
EP2T): the difference of the means on the same test queries, its 95 % interval over seeds and
queries (:func:`tasks.eval.stats.compare`; consecutive, half-overlapping windows are correlated, and
the interval's block is read from the differences), the minimum detectable effect, the paper's
effect for the same pair (:mod:`tasks.eval.paper_effects`) and the verdict. RE and TE, the paper's
metrics, are primary: their p-values are Holm-adjusted together over every framework, split and
pair of the run; success is exploratory (unadjusted). ``<out>/metrics.json`` keeps every seed's
per-query values; :func:`table_from_metrics` recomputes the table from it.

DeepI2P rows keep the single-seed table's marks: a TE whose position the pose stage did not
solve in a seed (median TE not 10 % below the position prior's) is marked "= prior" with the
number of seeds, and an EP2T row whose tensoriser was LCD's, frozen, says so.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Callable, Dict, Iterator, List

import numpy as np

from tasks.eval.gates import gate_status, gate_verdict
from tasks.experiments.registration.metrics import CHALLENGING_GATE
from tasks.eval.paper_effects import REGISTRATION_PRIMARY, registration_effect
from tasks.eval.stats import adjust, compare, mean_sd, parse_seeds
from tasks.experiments.registration.profile import LABELS

PAIRS = [("ep2t", "estat"), ("ep2t", "gray"), ("ep2t", "ep2t_wo_tr")]  # (B, A): is B different from A?
METRICS = [("success", "success %", True, 100.0), ("RE", "RE (deg)", False, 1.0), ("TE", "TE (m)", False, 1.0)]


def pairs(reps: List[str], ablation: bool) -> List[tuple]:
    """The (B, A) pairs compared for these rows."""
    if ablation:
        return [(v, "ep2t") for v in reps if v != "ep2t" and "ep2t" in reps]
    return [(b, a) for b, a in PAIRS if a in reps and b in reps]


def _values(per_seed: Dict[int, Dict], key: str, split: str, rep: str, metric: str) -> np.ndarray:
    """``[seeds, queries]`` per-query values of one row."""
    return np.stack([np.asarray(per_seed[s][key][split][rep]["per_sample"][metric], np.float64) for s in sorted(per_seed)])


def _label(per_seed: Dict[int, Dict], key: str, split: str, rep: str) -> str:
    """The row's label; an EP2T that DeepI2P read frozen from LCD says so."""
    frozen = any(per_seed[s][key][split][rep].get("ep2t_frozen") for s in per_seed)
    return LABELS[rep] + (", frozen from LCD" if frozen else "")


def _unsolved_seeds(per_seed: Dict[int, Dict], key: str, split: str, rep: str) -> int:
    """In how many seeds a DeepI2P row did not solve the position (its median TE not 10 % below
    the position prior's; the rule of the single-seed table)."""
    n = 0
    for s in per_seed:
        rows = per_seed[s][key][split]
        prior = rows.get("prior")
        if key == "results_deepi2p" and rep != "prior" and prior is not None and rows[rep]["TE_median"] > 0.9 * prior["TE_median"]:
            n += 1
    return n


def pair_values(per_seed: Dict[int, Dict], ablation: bool = False) -> Iterator[Dict]:
    """Every comparison of a ``--seeds`` run, in table order: ``framework``, ``split``, the
    representations ``b`` and ``a``, ``metric``, its table ``label``, ``higher`` (is better),
    ``a_values`` / ``b_values`` ``[seeds, queries]``, the paper's relative effect ``paper`` and
    ``primary`` (one of the paper's metrics)."""
    first = per_seed[min(per_seed)]
    n = len(per_seed)
    for key, framework in (("results", "LCD"), ("results_deepi2p", "DeepI2P")):
        for split, per_rep in first.get(key, {}).items():
            reps = [r for r, m in per_rep.items() if "per_sample" in m]
            unsolved = {r: _unsolved_seeds(per_seed, key, split, r) for r in reps}
            for b, a in pairs(reps, ablation):
                for metric, label, higher, scale in METRICS:
                    if metric == "TE" and (unsolved[a] or unsolved[b]):
                        label = f"{label}, = prior in {unsolved[b]} / {unsolved[a]} of {n} seeds (B / A)"
                    yield {"framework": framework, "split": split, "b": b, "a": a, "B": _label(per_seed, key, split, b),
                           "A": _label(per_seed, key, split, a), "metric": metric, "label": label, "higher": higher,
                           "a_values": scale * _values(per_seed, key, split, a, metric),
                           "b_values": scale * _values(per_seed, key, split, b, metric),
                           "paper": registration_effect(framework, b, a, metric), "primary": metric in REGISTRATION_PRIMARY}


def summary_rows(per_seed: Dict[int, Dict], ablation: bool = False) -> Dict[str, List[Dict]]:
    """``{"variants": [...], "pairs": [...]}``: per-row spread and per-pair comparisons (the
    comparisons' p-value, detectable effect and paper's effect relative to A, block and role)."""
    first = per_seed[min(per_seed)]
    variants, compared, comparisons = [], [], []
    n = len(per_seed)
    for key, framework in (("results", "LCD"), ("results_deepi2p", "DeepI2P")):
        for split, per_rep in first.get(key, {}).items():
            reps = [r for r, m in per_rep.items() if "per_sample" in m]
            for rep in reps:
                unsolved = _unsolved_seeds(per_seed, key, split, rep)
                row = {"framework": framework, "split": split, "representation": _label(per_seed, key, split, rep)}
                for metric, label, _, scale in METRICS:
                    m = mean_sd(scale * _values(per_seed, key, split, rep, metric))
                    row[label] = f"{m['mean']:.3g}" + ("" if np.isnan(m["sd"]) else f" +- {m['sd']:.2g}")
                    if metric == "TE" and unsolved:
                        row[label] += f" (= prior in {unsolved} of {n} seeds)"
                variants.append(row)
    seeds = sorted(per_seed)
    a_gates = []  # per comparison, A's gate on the validation flight in every seed
    for pv in pair_values(per_seed, ablation):
        comparisons.append(compare(pv["a_values"], pv["b_values"], higher_is_better=pv["higher"], paper=pv["paper"],
                                   primary=pv["primary"]))
        compared.append({"framework": pv["framework"], "split": pv["split"], "B": pv["B"], "A": pv["A"], "metric": pv["label"]})
        fw = "lcd" if pv["framework"] == "LCD" else "deepi2p"
        # a test_challenging comparison is gated on the challenging validation flight where the run measured it
        # (worlds before v9 have none: their normal validation flight's gate stands for both)
        key = f"{fw}:{pv['a']}"
        if pv["split"] == "test_challenging" and all(key + CHALLENGING_GATE in per_seed[s].get("gates", {}) for s in seeds):
            key += CHALLENGING_GATE
        a_gates.append([per_seed[s].get("gates", {}).get(key) for s in seeds])
    adjust(comparisons)  # the primary comparisons of the run, one family
    for row, gates, c in zip(compared, a_gates, comparisons):
        # no verdict on a baseline that has not learned its task
        row.update({"A mean": f"{c.a['mean']:.3g}", "B mean": f"{c.b['mean']:.3g}", "B - A": f"{c.diff:+.3g}",
                    "95 % CI": f"[{c.lo:+.3g}, {c.hi:+.3g}]", "p": f"{c.p_adjusted if c.primary else c.p:.2g}",
                    "detectable (80 %)": c.detectable_text(), "paper": c.paper_text(), "block": c.block,
                    "role": c.role(), "A gate (val)": gate_status(gates, seeds), "verdict": gate_verdict(gates, seeds) or c.verdict})
    return {"variants": variants, "pairs": compared}


def _markdown(rows: List[Dict]) -> str:
    if not rows:
        return "(none)"
    cols = list(rows[0])
    return "\n".join(["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)] + ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows])


def summary_text(summary: Dict[str, List[Dict]], seeds: List[int], world_seed: int, wall: float) -> str:
    head = (f"E2P registration over training seeds {','.join(map(str, seeds))} on world seed {world_seed}"
            f" ({wall:.0f} s); 95 % CI over seeds and test queries (tasks.eval.stats: Banerjee's interval, block of correlated"
            " windows read from the data); p: Holm-adjusted over the primary comparisons (RE, TE), unadjusted for the"
            " exploratory ones; detectable: the difference found with 80 % power (relative to A); paper: the paper's"
            " effect relative to A")
    return (head + "\n\nper row, mean +- sd over seeds\n" + _markdown(summary["variants"])
            + "\n\npaired differences (B - A on the same queries)\n" + _markdown(summary["pairs"]))


def table_from_metrics(path: Path) -> str:
    """The table of a ``--seeds`` run, recomputed from its ``metrics.json`` (per seed, per query)."""
    m = json.loads(Path(path).read_text())
    per_seed = {int(s): r for s, r in m["per_seed"].items()}
    return summary_text(summary_rows(per_seed, m.get("ablation", False)), m["seeds"], m["world_seed"], m.get("wall_s", float("nan")))


def run_seeds(run: Callable[[argparse.Namespace], Dict], args: argparse.Namespace) -> Dict:
    """``run(args)`` per training seed of ``args.seeds`` (or once, as it is, without it)."""
    if not getattr(args, "seeds", None):
        return run(args)
    seeds = parse_seeds(args.seeds)
    base = Path(args.out) if args.out else Path("runs/registration") / time.strftime("%Y%m%d-%H%M%S-seeds")
    per_seed: Dict[int, Dict] = {}
    t0 = time.perf_counter()
    for s in seeds:
        a = argparse.Namespace(**vars(args))
        a.train_seed, a.seeds, a.out = s, None, str(base / f"seed{s}")
        print(f"\n--- registration: training seed {s} ({seeds.index(s) + 1} of {len(seeds)}), world seed {args.seed} ---")
        res = run(a)
        if not res:  # another torchrun rank
            return {}
        per_seed[s] = res
    ablation = getattr(args, "ablation", False)
    summary = summary_rows(per_seed, ablation)
    wall = time.perf_counter() - t0
    text = summary_text(summary, seeds, args.seed, wall)
    base.mkdir(parents=True, exist_ok=True)
    (base / "metrics.json").write_text(json.dumps({"seeds": seeds, "world_seed": args.seed, "ablation": ablation, "wall_s": wall, **summary,
                                                   "per_seed": {str(s): {k: r[k] for k in ("results", "results_deepi2p", "gates") if k in r} for s, r in per_seed.items()}}))
    (base / "table.md").write_text(text + "\n")
    print("\n" + text)
    print(f"written: {base}/table.md, metrics.json (per seed, per query); per seed: seed*/")
    return {"per_seed": per_seed, "summary": summary, "out": str(base)}
