"""``python -m tasks tune flow|reconstruction|recognition|registration --set KEY=V1,V2 [--seeds 0,1] ...``:
choose one preset (or registration profile) setting on the validation split, without reading
a test split.

For every value and training seed, the run is trained with ``{KEY: value}`` as its ``--config``
override, into ``<out>/<KEY>=<value>/seed<S>/``: one variant of a generalisation pair (the
baseline unless ``--ep2t``), or the registration rows of ``--reps`` in one ``--frameworks``.
The score is the one that selects each row's epoch (the validation split's: flow's AEE averaged
over the dts, reconstruction's MSE, recognition's accuracy; registration: LCD's retrieval
success, DeepI2P's loss, or with ``--score auc`` its frustum AUC, which a setting of the
loss cannot move by itself, or with ``--score pose`` the error of the poses its pose stage
solves on the validation windows, what the test table reports), at the chosen epoch,
averaged over the rows. Only the training stages
and the per-epoch validation of the experiment protocol run: its ``evaluate`` (the test
splits) never does. Prints one row per value, mean +- sd over seeds, and names the best mean;
``tune.json`` keeps every score. Rerunning the same command resumes or reuses finished runs
(the engine's checkpoints). ``tune scene-radius --set scene_radius=4,6,8`` measures a data
setting instead, without training (:mod:`tasks.experiments.registration.scene_radius`).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Dict, List

import numpy as np

from tasks.core.argtypes import read_json_object
from tasks.core.experiment import train_stage
from tasks.eval.stats import parse_seeds
from tasks.experiments.generalisation import common, flow, recognition, reconstruction

EXPERIMENTS = {"flow": (flow, flow.FlowExperiment), "reconstruction": (reconstruction, reconstruction.ReconstructionExperiment),
               "recognition": (recognition, recognition.RecognitionExperiment)}


def parse_setting(text: str) -> tuple:
    """``"KEY=V1,V2"`` -> ``(KEY, [V1, V2])``, each value read as JSON (``true``, ``3e-4``,
    ``[8, 8, 2]``) or else kept as a string."""
    if "=" not in text:
        raise SystemExit(f"--set {text!r}: expected KEY=V1,V2 (e.g. dt_weight=true,false)")
    key, raw = text.split("=", 1)
    values: List[Any] = []
    for v in (x for x in raw.split(",") if x):
        try:
            values.append(json.loads(v))
        except json.JSONDecodeError:
            values.append(v)
    if len(values) < 2:
        raise SystemExit(f"--set {text!r}: give at least two values to choose from")
    return key, values


def read_base(path: Any, key: str) -> Dict[str, Any]:
    """``--base FILE``: JSON settings every compared run shares (``{}`` without one); the tuned
    ``key`` may not be among them."""
    if path is None:
        return {}
    base = read_json_object(Path(path), "--base", "settings")
    if key in base:
        raise SystemExit(f"--base {path} sets {key!r}, the setting being tuned; remove it from the file")
    return base


def registration_options(**over: Any) -> argparse.Namespace:
    """The options of ``python -m tasks registration`` (its parser's defaults) with ``over`` set."""
    from tasks.experiments.registration.run import add_parser

    p = argparse.ArgumentParser()
    add_parser(p.add_subparsers(dest="command"))
    a = p.parse_args(["registration"])
    bad = sorted(k for k in over if not hasattr(a, k))
    if bad:
        raise TypeError(f"unknown registration options {bad}")
    for k, v in over.items():
        setattr(a, k, v)
    return a


# DeepI2P's run score per ``--score``: (metric, higher is better)
DEEPI2P_SCORES = {"select": ("loss", False), "auc": ("frustum_auc", True), "pose": ("pose_error", False)}


def _train_registration(args: argparse.Namespace, out: Path, override: Path, seed: int) -> Dict[str, Dict]:
    """Train the rows of ``--reps`` in ``--frameworks`` (one framework) with the override; each
    row's validation selection record."""
    from tasks.runtime.parallel import pinned_threads
    from tasks.experiments.registration import RegistrationExperiment
    from tasks.experiments.registration.deepi2p import collate_deepi2p
    from tasks.experiments.registration.selection import deepi2p_val_auc

    frameworks = args.frameworks.split(",")
    if len(frameworks) != 1 or frameworks[0] not in ("lcd", "deepi2p"):
        raise SystemExit(f"tune registration: --frameworks {args.frameworks!r}: name one, lcd or deepi2p (their scores differ)")
    if args.score in ("auc", "pose") and frameworks[0] != "deepi2p":
        raise SystemExit(f"tune registration: --score {args.score} scores DeepI2P's frustum labels or poses; use it with --frameworks deepi2p")
    a = registration_options(out=str(out), config=str(override), seed=args.world_seed, train_seed=seed, reps=args.reps,
                             frameworks=frameworks[0], work=str(args.work))
    exp = RegistrationExperiment(a)
    if not exp.val:
        raise SystemExit("tune registration: this data has no validation split; nothing to choose on")
    records = {}
    try:
        # one torch thread per row, as the registration table trains its rows
        threads = exp.variant_threads if exp.dist.device.type == "cpu" else None
        with exp.session(), pinned_threads(threads):
            for v in exp.variants():
                models = exp.build(v)
                for st in exp.stages(v, models):
                    train_stage(st, exp.dist)
                exp.select(v, models)  # a frozen LCD EP2T read by a later DeepI2P row is the chosen one
                rec = exp.selections[v].chosen()
                # the chosen epoch, rescored by a measure the loss's weights do not enter
                if args.score == "auc":
                    model = models["deepi2p"]
                    rec = {**rec, "metric": "frustum_auc", "value": deepi2p_val_auc(model, exp.val, exp.prof, collate_deepi2p(exp.prof)),
                           "selected_by": rec["metric"]}
                elif args.score == "pose":  # what the table reports: the poses solved from the labels
                    m = exp.deepi2p_val_pose(models["deepi2p"])
                    rec = {**rec, "metric": "pose_error", "value": m["pose_error"], "success": m["success"], "RE_median": m["RE_median"],
                           "TE_median": m["TE_median"], "selected_by": rec["metric"]}
                records[v] = rec
    finally:
        exp.dist.close()
    return records


def _train_pair(args: argparse.Namespace, mod, cls, out: Path, override: Path, seed: int, variant: str) -> Dict[str, Dict]:
    """Train one variant of a generalisation pair with the override; its selection record."""
    over = dict(preset=args.preset, seed=seed, world_seed=args.world_seed, work=Path(args.work), out=out, config=override,
                variant=variant, **({"model": args.model} if args.model else {}), **({"dataset": args.dataset} if args.dataset else {}))
    exp = cls(common.options(mod.MODELS, mod.DATASETS, mod.EXTRA_DEFAULTS, **over))  # refuses an unknown KEY
    if not exp.has_validation():
        raise SystemExit(f"{args.experiment}: no validation split for these options; nothing to choose on")
    from tasks.runtime.parallel import pinned_threads

    try:
        # the thread count the experiment trains its variants with (--threads), so that a tuned
        # run is the run the experiment would make
        with pinned_threads(exp.thread_pin()):
            models = exp.build(variant)
            for st in exp.stages(variant, models):
                train_stage(st, exp.dist)
            # the baseline gate at the chosen epoch, on the validation split as the experiment
            # measures it: a setting that lowers the selection score may still fail the gate
            exp.select(variant, models)
            gate = exp.gate(models)
    finally:
        exp.dist.close()
    return {variant: json.loads((out / variant / "best.json").read_text())}, gate


def gate_summary(per_seed: Dict[str, Any]) -> str:
    """``"passed 2/3 (seed 1: MSE 0.0083, ...)"``: how many seeds' runs pass their gate, and the
    figures of those that fail; ``"none"`` where the experiment has no gate."""
    from tasks.eval.gates import gate_figures

    measured = {s: g for s, g in per_seed.items() if g is not None}
    if not measured:
        return "none"
    failed = [f"seed {s}: {gate_figures(g)}" for s, g in measured.items() if not g["passed"]]
    return f"passed {len(measured) - len(failed)}/{len(measured)}" + (f" ({'; '.join(failed)})" if failed else "")


def tune(args: argparse.Namespace) -> Dict[str, Any]:
    args.score = getattr(args, "score", "select")  # built without the parser: the default
    if args.work is None:
        args.work = Path("runs/registration" if args.experiment in ("registration", "scene-radius") else "runs/data")
    if args.experiment == "scene-radius":  # a data setting: measured on the validation windows, no training
        from tasks.experiments.registration.scene_radius import tune_scene_radius

        key, values = parse_setting(args.set)
        if key != "scene_radius" or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in values):
            raise SystemExit(f"tune scene-radius: --set {args.set!r}: expected scene_radius=R1,R2,... in metres (e.g. scene_radius=4,6,8)")
        return tune_scene_radius([float(v) for v in values], args.world_seed, Path(args.work), Path(args.out or "runs/tune/scene-radius"))
    if args.experiment == "registration":
        return _tune(args, None, None)
    mod, cls = EXPERIMENTS[args.experiment]
    return _tune(args, mod, cls)


def _tune(args: argparse.Namespace, mod, cls) -> Dict[str, Any]:
    from tasks.experiments.registration.profile import DEFAULT_REPS

    reg = mod is None
    if not reg:
        for name, choices in (("model", mod.MODELS), ("dataset", mod.DATASETS)):
            if getattr(args, name) is not None and getattr(args, name) not in choices:
                raise SystemExit(f"--{name} {getattr(args, name)!r}: {args.experiment} takes one of {list(choices)}")
    key, values = parse_setting(args.set)
    base = read_base(getattr(args, "base", None), key)
    seeds = parse_seeds(args.seeds)
    variant = "ep2t" if args.ep2t else "baseline"
    what = (f"{args.frameworks} rows {args.reps or ','.join(DEFAULT_REPS)}" if reg else
            f"{args.model or mod.MODELS[0]}, {args.dataset or mod.DATASETS[0]}, {variant}, {args.preset} preset")
    root = Path(args.out or f"runs/tune/{args.experiment}-" + (args.frameworks if reg else f"{args.dataset or mod.DATASETS[0]}-{args.model or mod.MODELS[0]}")
                + f"-{key}")
    scores: Dict[str, Dict[str, Dict[str, Dict]]] = {}  # value -> seed -> row -> selection record
    gates: Dict[str, Dict[str, Dict]] = {}  # generalisation pairs: value -> seed -> validation gate (or None)
    if reg:
        metric, higher = ("success", True) if args.frameworks == "lcd" else DEEPI2P_SCORES[args.score]
    else:
        metric, higher = cls.val_metric, cls.val_higher
    for value in values:
        label = json.dumps(value)
        for seed in seeds:
            out = root / f"{key}={label}" / f"seed{seed}"
            out.mkdir(parents=True, exist_ok=True)
            override = out / "override.json"
            override.write_text(json.dumps({**base, key: value}))
            print(f"\n=== {args.experiment}: {key} = {label}, training seed {seed} ({what}) ===")
            if reg:
                scores.setdefault(label, {})[str(seed)] = _train_registration(args, out, override, seed)
            else:
                scores.setdefault(label, {})[str(seed)], gates.setdefault(label, {})[str(seed)] = _train_pair(
                    args, mod, cls, out, override, seed, variant)
    # a run's score: the mean over its rows of their validation scores at the chosen epochs
    run_score = {v: {s: float(np.mean([r["value"] for r in rows.values()])) for s, rows in per.items()} for v, per in scores.items()}
    means = {v: float(np.mean(list(per.values()))) for v, per in run_score.items()}
    pick = (max if higher else min)(means, key=means.get)
    if base:
        what += ", with " + ", ".join(f"{k}={json.dumps(v)}" for k, v in base.items())
    lines = [f"tune {args.experiment} ({what}, world seed {args.world_seed}): {key} chosen on the validation split by {metric} "
             f"({'higher' if higher else 'lower'} is better; a run's score is the mean over its rows), "
             f"training seeds {','.join(map(str, seeds))}; no test split was read",
             "", f"| {key} | val {metric} (mean +- sd over seeds) | per seed and row (chosen epoch) |"
             + (" gate (val, chosen epoch) |" if gates else ""), "|---|---|---|" + ("---|" if gates else "")]
    for v, per in scores.items():
        vals = list(run_score[v].values())
        sd = float(np.std(vals, ddof=1)) if len(vals) > 1 else float("nan")
        each = "; ".join(f"seed {s}: " + ", ".join(f"{row} {r['value']:.4g} (epoch {r['epoch'] + 1})" for row, r in rows.items())
                         for s, rows in per.items())
        line = f"| {v}{' (best)' if v == pick else ''} | {means[v]:.4g} +- {sd:.2g} | {each} |"
        if gates:
            line += f" {gate_summary(gates[v])} |"
        lines.append(line)
    text = "\n".join(lines)
    print("\n" + text)
    (root / "tune.md").write_text(text + "\n")
    (root / "tune.json").write_text(json.dumps({"experiment": args.experiment, "key": key, "variant": variant, "metric": metric,
                                                "higher": higher, "seeds": seeds, "scores": scores, "means": means, "best": pick,
                                                **({"gates": gates} if gates else {}), "base": base, "split": "val"}, indent=2))
    print(f"written: {root}/tune.md, tune.json")
    return {"best": json.loads(pick), "means": means, "scores": scores}


def add_parser(sub) -> None:
    from tasks.experiments.registration.profile import DEFAULT_REPS

    p = sub.add_parser("tune", help="choose one preset setting on the validation split (no test split is read)")
    p.add_argument("experiment", choices=sorted(EXPERIMENTS) + ["registration", "scene-radius"],
                   help="scene-radius: DeepI2P's scene radius, from the validation windows' scene-point coverage (no training)")
    p.add_argument("--set", required=True, help="KEY=V1,V2,...: a preset field (as in --config) and the values to compare")
    p.add_argument("--base", type=Path, default=None,
                   help="JSON file of settings (as in --config) shared by every compared run, e.g. another setting already chosen")
    p.add_argument("--model", default=None)
    p.add_argument("--dataset", default=None)
    p.add_argument("--ep2t", action="store_true", help="tune the + EP2T variant (default: the baseline)")
    p.add_argument("--reps", default=None,
                   help=f"registration: the rows (representations) to train, e.g. gray,estat, or all (default: {','.join(DEFAULT_REPS)})")
    p.add_argument("--frameworks", default="lcd", help="registration: lcd or deepi2p (one: their scores differ)")
    p.add_argument("--score", choices=("select", "auc", "pose"), default="select",
                   help="registration, DeepI2P: 'select' scores a run by the validation loss that chose its epoch; 'auc' by the "
                        "validation frustum AUC at that epoch (needed when the setting changes the loss, e.g. deepi2p_alpha); "
                        "'pose' by the poses the pose stage solves from its labels on the validation windows "
                        "(mean of TE / 0.5 m + RE / 5 deg, each clipped at 10; lower is better)")
    p.add_argument("--preset", choices=common.PRESETS, default="cpu")
    p.add_argument("--seeds", default="0", help="training seeds (0,1 or 0-2)")
    p.add_argument("--world-seed", type=int, default=0)
    p.add_argument("--work", type=Path, default=None, help="where synthetic data is generated and reused (default runs/data; registration: runs/registration)")
    p.add_argument("--out", default=None)
    p.set_defaults(fn=tune)
