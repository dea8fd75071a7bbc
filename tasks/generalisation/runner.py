"""Train/evaluate loop of one generalisation experiment for the baseline and + EP2T variants,
and ``python -m tasks generalisation`` (all six pairs on the synthetic defaults, one table).

Output folder (``runs/<experiment>/<dataset>-<model>-<preset>/``)::

    config.json, table.md, metrics.json          # both variants, Table 3 layout
    <stage>.ckpt                                 # a stage shared by both variants (BTEB flow)
    baseline/ | ep2t/                            # per variant
        last.ckpt (atomic, exact resume), log.jsonl, metrics.json, figures (*.png)
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from typing import Any, Callable, Dict, List, Optional, Tuple

import torch

from ..checkpoint import CheckpointError, load_checkpoint, save_atomic
from ..engine import Dist, TaskSpec, fit
from . import common


@dataclasses.dataclass
class Stage:
    """One training stage: which models it trains (their optimisers/schedulers), the step, data, epochs."""

    name: str
    models: List[str]
    step: Callable
    dataset: Any
    collate: Callable
    epochs: Optional[int] = None  # None: the config's epochs
    # the stage's models are the same in both variants (e.g. BTEB's flow network, which does
    # not take EP2T): trained once, checkpointed in the experiment folder, reused by the other
    shared: bool = False


def _public(res: Dict) -> Dict:
    return {k: v for k, v in res.items() if not k.startswith("_")}


def best_on_validation(score: Callable[[Dict[str, torch.nn.Module]], float], higher: bool, metric: str,
                       keep: Tuple[str, ...] = ("net",)) -> Tuple[Callable, Callable]:
    """``(on_epoch_end, select)`` for :func:`run_experiment`: epoch selection on the validation split.

    After every training epoch ``score(models)`` (on validation, never test) is compared with the
    best so far; the best epoch's weights of the models in ``keep`` go to ``<variant>/best.pt``
    (atomic) and ``best.json`` (``{metric, "value", "epoch"}``); ``select`` loads them before the
    test evaluation, which therefore reads the test split once, at the end. A fresh training run
    (no checkpoint in the variant folder) first forgets an earlier run's selection."""
    def on_epoch_end(models, vdir):
        if not list(vdir.glob("*.ckpt")):
            for f in ("best.pt", "best.json"):
                (vdir / f).unlink(missing_ok=True)

        def fn(epoch: int) -> Dict[str, float]:
            value = float(score(models))
            best = vdir / "best.json"
            old = json.loads(best.read_text())["value"] if best.exists() else None
            if old is None or (value > old if higher else value < old):
                save_atomic({k: {n: t.detach().cpu() for n, t in models[k].state_dict().items()} for k in keep}, vdir / "best.pt")
                common.write_json(best, {"metric": metric, "value": value, "epoch": epoch, "split": "val"})
            for m in models.values():
                m.train()
            return {f"val_{metric}": value}

        return fn

    def select(models, vdir) -> None:
        if (vdir / "best.pt").exists():
            state = torch.load(vdir / "best.pt", map_location="cpu", weights_only=True)
            for k, sd in state.items():
                models[k].load_state_dict(sd)

    return on_epoch_end, select


def run_key(name: str, args: argparse.Namespace, cfg: Any) -> Dict[str, Any]:
    """What a variant's results depend on besides the variant: a stored result is shown beside
    this run's only when its key is equal (see :func:`merge_results`)."""
    return {"experiment": name, "model": args.model, "dataset": args.dataset, "data": str(args.data) if args.data else f"synthetic:{args.work}",
            "seed": args.seed, "world_seed": getattr(args, "world_seed", None), "cfg": json.loads(json.dumps(dataclasses.asdict(cfg), default=str))}


def merge_results(stored: Dict[str, Dict], current: Dict[str, Dict], key: Dict[str, Any],
                  log: Callable[[str], None] = print) -> Dict[str, Dict]:
    """This run's variants, plus the stored ones (from an earlier run in the same folder) whose
    ``run_key`` equals ``key``. A stored variant with another key is dropped, naming the
    difference: a 2-epoch seed-1 run is never printed beside a 12-epoch seed-0 baseline."""
    merged = dict(current)
    for v, res in stored.items():
        if v in current:
            continue
        old = res.get("run_key")
        if old == key:
            merged[v] = res
            continue
        diff = "no run key (older run)" if old is None else ", ".join(
            f"{k}: stored {old.get(k)!r} vs now {key[k]!r}" for k in key if old.get(k) != key[k] and k != "cfg")
        if old is not None and old.get("cfg") != key["cfg"]:
            cfg_diff = [f"{k}={old['cfg'].get(k)!r} vs {v2!r}" for k, v2 in key["cfg"].items() if old["cfg"].get(k) != v2]
            diff = ", ".join(filter(None, [diff, "cfg " + "; ".join(cfg_diff)]))
        log(f"note: the stored '{v}' results are not shown ({diff}); rerun that variant with these options to compare")
    return merged


def run_experiment(name: str, args: argparse.Namespace, cfg: Any, train_ds, test_ds, collate: Callable, build: Callable,
                   optimisers: Callable, step: Optional[Callable], evaluate: Callable, rows: Callable, figures: Callable,
                   stages: Optional[Callable] = None, on_epoch_end: Optional[Callable] = None, select: Optional[Callable] = None) -> Dict:
    """Run ``args.action`` (train then evaluate, or evaluate) for each variant and print Table 3 rows.

    ``build(variant) -> models``; ``optimisers(models) -> (opts, scheds)``; ``stages(models) -> [Stage]``
    (default: one stage with ``step`` on ``train_ds``); ``on_epoch_end(models, vdir) -> fn(epoch)``
    (validation; runs on rank 0); ``select(models, vdir)`` loads the selected weights before
    evaluation (e.g. best validation); ``evaluate(models) -> dict``.
    """
    out = common.out_dir(args, name)
    dist = Dist(args.device)
    t_all = time.perf_counter()
    results: Dict[str, Dict] = {}
    train_info: Dict[str, Dict] = {}
    try:
        for v in common.variants(args):
            vdir = out / v
            torch.manual_seed(args.seed)
            models = build(v)
            init_sha = common.shared_init_digest(models)  # before any training step
            opts, scheds = optimisers(models)
            stage_list = stages(models) if stages is not None else [Stage("train", list(models), step, train_ds, collate)]
            t0 = time.perf_counter()
            for st in stage_list:
                ckpt = (out if st.shared else vdir) / (f"{st.name}.ckpt" if len(stage_list) > 1 else "last.ckpt")
                ecfg = common.engine_config(cfg, args)
                if st.epochs is not None:
                    ecfg = dataclasses.replace(ecfg, epochs=st.epochs)
                spec = TaskSpec({k: models[k] for k in st.models}, {k: opts[k] for k in st.models}, st.step, st.dataset, st.collate,
                                {k: scheds[k] for k in st.models if k in scheds},
                                config={"experiment": name, "model": args.model, "variant": "shared" if st.shared else v, "dataset": args.dataset,
                                        "stage": st.name, "seed": args.seed, "cfg": dataclasses.asdict(cfg)},
                                # validation selects the variant's own models, not a stage both variants share
                                on_epoch_end=on_epoch_end(models, vdir) if on_epoch_end is not None and not st.shared else None)
                if args.action == "train":
                    if dist.main:
                        vdir.mkdir(parents=True, exist_ok=True)
                    dist.barrier()
                    info = fit(spec, ecfg, ckpt, dist, desc=f"{name} {args.model} {v} {st.name}", log=vdir / "log.jsonl" if dist.main else None)
                    train_info[f"{v}/{st.name}"] = {"steps_this_run": info["steps"], "resumed_from": info["resumed_from"],
                                                   "final": info["history"][-1] if info["history"] else {}}
                else:
                    if not ckpt.exists():
                        raise SystemExit(f"{ckpt}: no checkpoint; run '{name} train' with the same options first")
                    state = load_checkpoint(ckpt)
                    if state["epoch"] < ecfg.epochs:
                        print(f"note: {ckpt} is from epoch {state['epoch']} of {ecfg.epochs} (training was interrupted)")
                    for k in st.models:
                        models[k].load_state_dict(state["models"][k])
            train_s = time.perf_counter() - t0
            if not dist.main:
                continue
            for m in models.values():
                m.to(dist.device).eval()
            if select is not None:
                select(models, vdir)
            res = evaluate(models)
            res["train_wall_s"] = round(train_s, 1)
            res["backbone_init_sha256"] = init_sha
            res["run_key"] = run_key(name, args, cfg)
            best = vdir / "best.json"
            res["selection_split"] = "val" if best.exists() else "none (last epoch)"
            if best.exists():
                res["selected"] = json.loads(best.read_text())
            res["parameters"] = {k: common.param_count(m) for k, m in models.items()}
            figures(vdir, v, res, args)
            common.write_json(vdir / "metrics.json", _public(res))
            results[v] = _public(res)
        if not dist.main:
            return {}
        table_rows = rows(args, results)
        label = getattr(cfg, "label", args.preset)
        table = common.table3(table_rows)
        head = f"{name}: {args.model} on {args.dataset} ({label}); seed {args.seed}; {time.perf_counter() - t_all:.0f} s"
        common.write_json(out / "config.json", {"experiment": name, "args": vars(args), "cfg": dataclasses.asdict(cfg)})
        prev = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
        merged = merge_results(prev.get("results", {}), results, run_key(name, args, cfg))
        common.write_json(out / "metrics.json", {"results": merged, "rows": rows(args, merged), "train": train_info, "label": label})
        (out / "table.md").write_text(head + "\n\n" + common.table3(rows(args, merged)) + "\n")
        print("\n" + head)
        print(table)
        print(f"written: {out}/table.md, metrics.json; per variant: */metrics.json, */*.png, */last.ckpt")
        return {"rows": table_rows, "results": results, "out": str(out)}
    except CheckpointError as e:
        raise SystemExit(str(e)) from None
    finally:
        dist.close()
