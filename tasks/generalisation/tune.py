"""``python -m tasks tune flow|reconstruction|recognition --set KEY=V1,V2 [--seeds 0,1] ...``:
choose one preset setting on the validation split, without reading a test split.

For every value and training seed, one variant (the baseline unless ``--ep2t``) is trained
with ``{KEY: value}`` as its ``--config`` override, into ``<out>/<KEY>=<value>/seed<S>/``; the
score is the one that selects its epoch (the validation split's, e.g. flow's AEE averaged over
the dts), at the chosen epoch. Only the training stages and the per-epoch validation of the
experiment protocol run: its ``evaluate`` (the test split) never does. Prints one row per
value, mean +- sd over seeds, and names the best mean; ``tune.json`` keeps every score.
Rerunning the same command resumes or reuses finished runs (the engine's checkpoints).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Dict, List

import numpy as np

from ..experiment import _train_stage
from ..stats import parse_seeds
from . import common, flow, recognition, reconstruction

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


def tune(args: argparse.Namespace) -> Dict[str, Any]:
    mod, cls = EXPERIMENTS[args.experiment]
    for name, choices in (("model", mod.MODELS), ("dataset", mod.DATASETS)):
        if getattr(args, name) is not None and getattr(args, name) not in choices:
            raise SystemExit(f"--{name} {getattr(args, name)!r}: {args.experiment} takes one of {list(choices)}")
    key, values = parse_setting(args.set)
    seeds = parse_seeds(args.seeds)
    variant = "ep2t" if args.ep2t else "baseline"
    root = Path(args.out or f"runs/tune/{args.experiment}-{args.dataset or mod.DATASETS[0]}-{args.model or mod.MODELS[0]}-{key}")
    scores: Dict[str, Dict[str, Dict]] = {}
    metric, higher = cls.val_metric, cls.val_higher
    for value in values:
        label = json.dumps(value)
        for seed in seeds:
            out = root / f"{key}={label}" / f"seed{seed}"
            out.mkdir(parents=True, exist_ok=True)
            override = out / "override.json"
            override.write_text(json.dumps({key: value}))
            over = dict(preset=args.preset, seed=seed, world_seed=args.world_seed, work=Path(args.work), out=out, config=override,
                        variant=variant, **({"model": args.model} if args.model else {}), **({"dataset": args.dataset} if args.dataset else {}))
            a = common.options(mod.MODELS, mod.DATASETS, mod.EXTRA_DEFAULTS, **over)
            exp = cls(a)  # refuses an unknown KEY (the preset's --config check)
            if not exp.has_validation():
                raise SystemExit(f"{args.experiment}: no validation split for these options; nothing to choose on")
            try:
                print(f"\n=== {args.experiment}: {key} = {label}, training seed {seed} ({variant}) ===")
                models = exp.build(variant)
                for st in exp.stages(variant, models):
                    _train_stage(st, exp.dist)
            finally:
                exp.dist.close()
            best = json.loads((out / variant / "best.json").read_text())
            scores.setdefault(label, {})[str(seed)] = best
    means = {v: float(np.mean([b["value"] for b in per.values()])) for v, per in scores.items()}
    pick = (max if higher else min)(means, key=means.get)
    lines = [f"tune {args.experiment} ({args.model or mod.MODELS[0]}, {args.dataset or mod.DATASETS[0]}, {variant}, {args.preset} preset, "
             f"world seed {args.world_seed}): {key} chosen on the validation split by {metric} ({'higher' if higher else 'lower'} is better), "
             f"training seeds {','.join(map(str, seeds))}; no test split was read",
             "", f"| {key} | val {metric} (mean +- sd) | per seed (chosen epoch) |", "|---|---|---|"]
    for v, per in scores.items():
        vals = [b["value"] for b in per.values()]
        sd = float(np.std(vals, ddof=1)) if len(vals) > 1 else float("nan")
        each = ", ".join(f"{s}: {b['value']:.4g} (epoch {b['epoch'] + 1})" for s, b in per.items())
        lines.append(f"| {v}{' (best)' if v == pick else ''} | {means[v]:.4g} +- {sd:.2g} | {each} |")
    text = "\n".join(lines)
    print("\n" + text)
    (root / "tune.md").write_text(text + "\n")
    (root / "tune.json").write_text(json.dumps({"experiment": args.experiment, "key": key, "variant": variant, "metric": metric,
                                                "higher": higher, "seeds": seeds, "scores": scores, "means": means, "best": pick,
                                                "split": "val"}, indent=2))
    print(f"written: {root}/tune.md, tune.json")
    return {"best": json.loads(pick), "means": means, "scores": scores}


def add_parser(sub) -> None:
    p = sub.add_parser("tune", help="choose one preset setting on the validation split (no test split is read)")
    p.add_argument("experiment", choices=sorted(EXPERIMENTS))
    p.add_argument("--set", required=True, help="KEY=V1,V2,...: a preset field (as in --config) and the values to compare")
    p.add_argument("--model", default=None)
    p.add_argument("--dataset", default=None)
    p.add_argument("--ep2t", action="store_true", help="tune the + EP2T variant (default: the baseline)")
    p.add_argument("--preset", choices=common.PRESETS, default="cpu")
    p.add_argument("--seeds", default="0", help="training seeds (0,1 or 0-2)")
    p.add_argument("--world-seed", type=int, default=0)
    p.add_argument("--work", type=Path, default=Path("runs/data"))
    p.add_argument("--out", default=None)
    p.set_defaults(fn=tune)
