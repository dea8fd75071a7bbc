"""``python -m tasks registration``: the command line and the run that trains, evaluates and
reports every row (see the package docstring)."""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Dict

import numpy as np

from adapters.geometry import pose_errors

from ..data.e2p import E2PDataset, map_from_scans
from ..data.mvsec import MVSECSequence
from ..engine import Dist
from ..progress import progress
from ..worlds import build_kwargs, describe_checks, prepare_world, split_checks
from .deepi2p import train_deepi2p
from .lcd import describe, train_model
from .metrics import cross_condition_match, reference_metrics, retrieval_metrics
from .pose import calibrate_pose_stage, eval_pose_stage, gt_labeller, network_labeller, pose_stage_context, training_subset
from .profile import ABLATIONS, DEEPI2P_REPS, LABELS, REPRESENTATIONS, Profile
from .report import data_fingerprint, format_deepi2p_table, format_table, projection_figure
from .seeds import run_seeds


def run(args: argparse.Namespace) -> Dict:

    prof = Profile.get(args.profile)
    if args.epochs is not None:
        prof.epochs = args.epochs
    if getattr(args, "min_queries", None) is not None or getattr(args, "min_oracle", None) is not None:
        prof.world_bounds = dataclasses.replace(prof.world_bounds, **{k: v for k, v in (("min_queries", getattr(args, "min_queries", None)),
                                                                                       ("min_oracle", getattr(args, "min_oracle", None))) if v is not None})
    reps = args.reps.split(",") if args.reps else list(ABLATIONS if getattr(args, "ablation", False) else REPRESENTATIONS)
    bad = [r for r in reps if r not in LABELS]
    if bad:
        raise SystemExit(f"unknown representations {bad}; choose from {sorted(LABELS)}")

    dist = Dist()
    if dist.distributed and not args.out:
        raise SystemExit("under torchrun pass --out DIR (every process must use the same folder)")
    out = Path(args.out) if args.out else Path("runs/registration") / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    world = None
    if args.data:
        cache = Path(args.data)
    else:  # a synthetic world, checked to be a well-posed benchmark (redrawn if not); rank 0 generates it
        if not dist.main:
            dist.barrier()
        world = prepare_world(prof.name, args.seed, Path(args.work), prof.seconds, build_kwargs(prof), prof.world_bounds, generate=dist.main)
        if dist.main:
            dist.barrier()  # the data is ready for the other ranks
        cache = world.cache
    splits = {s: E2PDataset(cache / f"{s}.h5") for s in ("train", "test", "test_challenging") if (cache / f"{s}.h5").exists()}
    if "train" not in splits or "test" not in splits:
        raise SystemExit(f"{cache}: needs train.h5 and test.h5 (build with python -m tasks e2p-build)")
    items = {s: [ds[i] for i in range(len(ds))] for s, ds in splits.items()}
    # the world (synthetic data) follows --seed; initialisation and sampling follow --train-seed
    tseed = args.seed if getattr(args, "train_seed", None) is None else args.train_seed
    fingerprint = data_fingerprint(world.raw) if world else None
    config = {"profile": dataclasses.asdict(prof), "representations": reps, "seed": args.seed, "train_seed": tseed, "data": str(cache),
              "data_fingerprint": fingerprint, "world_attempt": world.attempt if world else None,
              "world_checks": world.checks if world else split_checks(cache) if (cache / "manifest.json").exists() else None,
              "protocol": args.protocol, "label": f"{prof.name} profile, synthetic data" if not args.data else prof.name}
    (out / "config.json").write_text(json.dumps(config, indent=2))
    results: Dict[str, Dict[str, Dict[str, float]]] = {s: {} for s in items if s != "train"}
    world_maps = {}
    train_items = training_subset(items["train"], prof)
    frameworks = args.frameworks.split(",") if getattr(args, "frameworks", None) else ["lcd", "deepi2p"]
    d_reps = [r for r in reps if r in DEEPI2P_REPS] if "deepi2p" in frameworks and not getattr(args, "ablation", False) else []
    if "lcd" not in frameworks:
        reps = []
    results_d: Dict[str, Dict[str, Dict[str, float]]] = {s: {} for s in results}
    total = (len(reps) * prof.epochs + len(d_reps) * prof.deepi2p_epochs) * (len(train_items) // prof.batch)
    with progress(total, "registration", unit="step", disable=not dist.main) as bar:
        lcd_ep2t = None  # the LCD-trained EP2T, reused by DeepI2P when prof.deepi2p_ep2t == "lcd"
        init_sha: Dict[str, Dict[str, Dict[str, str]]] = {"lcd": {}, "deepi2p": {}}  # initial shared parameters per row
        for rep in reps:
            model = train_model(rep, train_items, prof, tseed, out / f"{rep}.ckpt", bar, dist, args.amp)
            init_sha["lcd"][rep] = model.init_sha256
            if rep == "ep2t":
                lcd_ep2t = model.ep2t
            if not dist.main:
                continue
            g_desc, _ = describe(model, items["train"], prof, "3d")
            g_pose = np.stack([it["T_cw"] for it in items["train"]]).astype(np.float64)
            queries = {}  # split -> (2D descriptors, poses), for the cross-condition match below
            for split in results:
                q_desc, t_q = describe(model, items[split], prof, "2d")
                q_pose = np.stack([it["T_cw"] for it in items[split]]).astype(np.float64)
                queries[split] = (q_desc, q_pose)
                m = retrieval_metrics(q_desc, g_desc, q_pose, g_pose, official=args.protocol == "official-top10-min")
                t0 = time.perf_counter()
                ((q_desc[:, None] - g_desc[None]) ** 2).sum(-1).argmin(1)
                m["ms_per_query"] = 1e3 * (t_q + (time.perf_counter() - t0) / max(len(q_desc), 1))
                results[split][rep] = m
                # figures: the map with the GT and the predicted pose, first and middle query
                if world:
                    seq = items[split][0]["seq"]
                    if seq not in world_maps:
                        world_maps[seq] = map_from_scans(MVSECSequence(world.raw / f"{seq}_data.hdf5"))
                    d = ((q_desc[:, None] - g_desc[None]) ** 2).sum(-1).argmin(1)
                    for qi in sorted({0, len(q_desc) // 2}):
                        re, te = pose_errors(q_pose[qi], g_pose[d[qi]])
                        projection_figure(out / f"fig_{split}_{rep}_{qi}.png", items[split][qi], g_pose[d[qi]], world_maps[seq],
                                          f"{LABELS[rep]} | {split} query {qi}: RE {re:.1f} deg, TE {te:.2f} m")
            if "test_challenging" in queries and "test" in queries:
                results["test_challenging"][rep].update(cross_condition_match(*queries["test_challenging"], *queries["test"]))
        if d_reps:
            inside_fraction, pitches, calib = pose_stage_context(items["train"], train_items, prof)
        for rep in d_reps:
            frozen = lcd_ep2t if rep == "ep2t" and prof.deepi2p_ep2t == "lcd" else None
            if rep == "ep2t" and prof.deepi2p_ep2t == "lcd" and frozen is None:
                print("DeepI2P + EP2T: no LCD-trained EP2T in this run (ep2t not among the LCD representations): training it jointly")
            model = train_deepi2p(rep, train_items, prof, tseed, out / f"deepi2p_{rep}.ckpt", bar, dist, args.amp, frozen)
            init_sha["deepi2p"][rep] = model.init_sha256
            if not dist.main:
                continue
            labeller = network_labeller(model, prof, args.seed)
            cal = calibrate_pose_stage(labeller, calib, items["train"], prof, inside_fraction, pitches)
            for split in results_d:
                m, T_pred = eval_pose_stage(labeller, items[split], prof, cal)
                results_d[split][rep] = m
                if world:
                    seq = items[split][0]["seq"]
                    if seq not in world_maps:
                        world_maps[seq] = map_from_scans(MVSECSequence(world.raw / f"{seq}_data.hdf5"))
                    qi = len(items[split]) // 2
                    re, te = pose_errors(items[split][qi]["T_cw"].astype(np.float64), T_pred[qi])
                    projection_figure(out / f"fig_{split}_deepi2p_{rep}_{qi}.png", items[split][qi], T_pred[qi], world_maps[seq],
                                      f"DeepI2P + {LABELS[rep]} | {split} query {qi}: RE {re:.1f} deg, TE {te:.2f} m")
    g_pose_all = np.stack([it["T_cw"] for it in items["train"]]).astype(np.float64)
    gt_cal = calibrate_pose_stage(gt_labeller, calib, items["train"], prof, inside_fraction, pitches) if d_reps and dist.main else None
    for split in results:
        refs = reference_metrics(items[split], g_pose_all, args.seed)
        if reps:
            results[split]["random"] = refs["random"]
            x = next((m for m in results[split].values() if "xcond_random" in m), None)
            if x is not None:  # a random pick among the normal-split queries
                results[split]["random"]["xcond_success"] = x["xcond_random"]
        if d_reps and "prior" in refs:
            results_d[split]["gt_labels"] = eval_pose_stage(gt_labeller, items[split], prof, gt_cal)[0]
            results_d[split]["prior"] = refs["prior"]
            results_d[split]["nearest_camera"] = refs["nearest_camera"]
    if not dist.main:
        dist.close()
        return {}
    dist.close()
    table = format_table(results, args.protocol == "official-top10-min") if reps else ""
    if d_reps:
        table += "\n" + format_deepi2p_table(results_d, ep2t_frozen_from_lcd=prof.deepi2p_ep2t == "lcd")
    table += ("\n\noracle % = queries for which some gallery pose meets the joint threshold (the ceiling of retrieval);"
              " distinct top-1 = different gallery samples retrieved first over all queries (few = collapse onto 'hub' descriptors);"
              " 2D->2D % (challenging split) = challenging queries whose nearest normal-split query in the 2D descriptor space is within"
              " the success thresholds: does the representation look the same under the challenging conditions (no point cloud involved;"
              " random row: a random normal-split query);"
              " paper (real MVSEC-E2P, LCD): grayscale 6.335 deg / 1.347 m, E-Statistic 4.968 / 1.297, EP2T 3.606 / 0.821 (mean RE / TE);"
              " DeepI2P, mean RE only (its TE here is bound to the position prior): grayscale 7.922 deg, E-Statistic 6.748, EP2T 5.127")
    wall = time.perf_counter() - t_start
    (out / "metrics.json").write_text(json.dumps({"results": results, "results_deepi2p": results_d, "backbone_init_sha256": init_sha,
                                                      "wall_s": wall, "config": config}, indent=2))
    (out / "table.md").write_text(table + "\n")
    print(f"\nE2P registration, {config['label']}: {len(train_items)} training samples, {len(items['train'])} in the gallery, "
          + ", ".join(f"{len(items[s])} {s} queries" for s in results) + f"; {wall:.0f} s in all"
          + (f"; data fingerprint {fingerprint}" if fingerprint else "")
          + (f"\nworld seed {args.seed}" + (f" (redraw {world.attempt})" if world and world.attempt else "") + ": "
             + describe_checks(config["world_checks"]) if config["world_checks"] else ""))
    print(table)
    print(f"\nwritten: {out}/metrics.json, table.md, config.json, fig_*.png")
    return {"results": results, "results_deepi2p": results_d, "out": str(out)}


def add_parser(sub) -> None:
    p = sub.add_parser("registration", help="E2P registration benchmark (LCD; synthetic data by default)")
    p.add_argument("--profile", choices=["quick", "paper"], default="quick")
    p.add_argument("--data", default=None, help="an E2P cache folder (train.h5, test.h5[, test_challenging.h5]) instead of synthetic data")
    p.add_argument("--out", default=None)
    p.add_argument("--work", default="runs/registration", help="where synthetic data is generated and reused")
    p.add_argument("--reps", default=None, help=f"comma-separated subset of {','.join(REPRESENTATIONS)}")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--protocol", choices=["strict", "official-top10-min"], default="strict")
    p.add_argument("--ablation", action="store_true", help="the Table 2 layout: EP2T with parts switched off (LCD)")
    p.add_argument("--seed", "--world-seed", dest="seed", type=int, default=0,
                   help="the synthetic world's seed (and the training seed unless --train-seed / --seeds)")
    p.add_argument("--train-seed", type=int, default=None, help="initialisation / sampling seed on the same data (run-to-run spread)")
    p.add_argument("--seeds", default=None,
                   help="several training seeds (0,1,2 or 0-2) on the same world: mean +- sd per row, paired CIs and verdicts between rows")
    p.add_argument("--min-queries", type=int, default=None, help="refuse (and redraw) a synthetic world with fewer test queries per split (default 100)")
    p.add_argument("--min-oracle", type=float, default=None,
                   help="refuse (and redraw) a synthetic world whose retrieval oracle is below this share on a test split (default 0.5)")
    p.add_argument("--frameworks", default="lcd,deepi2p", help="lcd (retrieval), deepi2p (classification + pose solve), or both")
    p.add_argument("--amp", choices=["off", "bf16", "fp16"], default="off", help="autocast (bf16 on CPU, fp16/bf16 on CUDA)")
    p.set_defaults(fn=lambda a: run_seeds(run, a))
