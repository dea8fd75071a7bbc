"""E2P registration as an :class:`tasks.core.experiment.Experiment`: the variants are the rows of
the two tables, ``lcd:<rep>`` (retrieval) and ``deepi2p:<rep>`` (classification + pose solve).

Data: a synthetic world checked to be a fair benchmark (``tasks.experiments.worlds``; redrawn
if not) or an E2P cache folder (``--data``). Every LCD row trains on the same training windows,
keeps the epoch of best validation retrieval success (``val.h5``: the world's fifth flight;
``tasks.experiments.registration.selection``), then describes the gallery (training windows'
point clouds) and the test queries; every DeepI2P row trains, keeps the epoch of lowest
validation loss, is calibrated on validation windows and solves each test query's pose. The
test splits are read once, at the end. Without a validation split each row keeps its last epoch
and the pose stage is calibrated on training windows it did not train on (the output says so). The report adds the no-learning references (random retrieval, the
position prior, the nearest training camera, the pose stage on GT labels) and writes
``metrics.json`` (per-query values), ``table.md``, ``config.json`` and figures.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import torch
from torch import nn

from tasks.core import outlock
from tasks.core.geometry import pose_errors
from tasks.runtime import contention, isa
from tasks.data.e2p import E2PDataset, Split, map_from_scans
from tasks.data.mvsec import MVSECSequence
from tasks.core.checkpoint import load_checkpoint, load_weights
from tasks.core.engine import Dist, EngineConfig, TaskSpec
from tasks.core.experiment import Experiment, Stage, VariantRun
from tasks.runtime.progress import progress
from tasks.data.fingerprint import data_fingerprint, files_fingerprint
from tasks.experiments.worlds import build_kwargs, describe_checks, prepare_world, split_checks
from tasks.experiments.registration.deepi2p import DeepI2PModel, collate_deepi2p, deepi2p_step
from tasks.experiments.registration.selection import EpochSelection, deepi2p_val_loss, lcd_val_success
from tasks.experiments.registration.lcd import LCDModel, collate_lcd, lcd_step
from tasks.eval.gates import retrieval_gate
from tasks.experiments.registration.lcd_eval import evaluate_lcd
from tasks.experiments.registration.metrics import CHALLENGING_GATE, reference_metrics, row_gate
from tasks.experiments.registration.pose import calibrate_pose_stage, eval_pose_stage, gt_labeller, network_labeller, pose_stage_context, training_subset
from tasks.experiments.registration.profile import DEEPI2P_REPS, DEFAULT_FRAMEWORKS, DEFAULT_REPS, LABELS, Profile, with_overrides
from tasks.experiments.registration.options import describe_gates, describe_selection, parse_frameworks, parse_reps, read_json_config, split_sequences
from tasks.experiments.registration.report import NOTES, NOTES_DEEPI2P, format_deepi2p_table, format_table, projection_figure

GT_LABELS = "deepi2p:gt_labels"  # the side job of the DeepI2P table's "GT frustum + cell labels" row


class RegistrationExperiment(Experiment):
    """LCD and DeepI2P rows on one world (see the module docstring). ``args``: the options of
    ``python -m tasks registration`` (``profile``, ``data`` or ``work``, ``out``, ``reps``,
    ``epochs``, ``protocol``, ``ablation``, ``seed``, ``train_seed``, ``frameworks``, ``amp``)."""

    name = "registration"

    # one torch thread per row on a CPU, rows in a pool of workers (tasks.runtime.parallel):
    variant_threads = 1  # a row's numbers do not depend on the core count

    def __init__(self, args: argparse.Namespace, worker: bool = False) -> None:
        """``worker``: re-created in a worker process (:meth:`factory`): the data is ready, and
        the parent writes ``config.json`` and prints the notes."""
        self.args = args
        prof = Profile.get(args.profile)
        if getattr(args, "config", None) is not None:  # a JSON file of profile fields
            prof = with_overrides(prof, read_json_config(Path(args.config)), f"--config {args.config}")
        if args.epochs is not None:
            prof.epochs = args.epochs
        bounds = {k: v for k in ("min_queries", "min_oracle") if (v := getattr(args, k, None)) is not None}
        if bounds:
            prof.world_bounds = dataclasses.replace(prof.world_bounds, **bounds)
        self.prof = prof
        ablation = getattr(args, "ablation", False)
        reps = parse_reps(getattr(args, "reps", None), ablation)
        # checked before any data is generated: a misspelt framework must not cost a world's generation
        self.frameworks = frameworks = parse_frameworks(getattr(args, "frameworks", None))
        self.dist = dist = Dist()
        if dist.distributed and not args.out:
            raise SystemExit("under torchrun pass --out DIR (every process must use the same folder)")
        self.out = out = Path(args.out) if args.out else Path("runs/registration") / time.strftime("%Y%m%d-%H%M%S")
        out.mkdir(parents=True, exist_ok=True)
        if dist.main and not worker:  # claimed before the world is generated: a second run stops at once
            outlock.hold(out, "python -m tasks registration")
        self.t_start = time.perf_counter()
        self.world = world = None
        if args.data:
            cache = Path(args.data)
        else:  # a synthetic world, checked to be a well-posed benchmark (redrawn if not); rank 0 generates it
            if not dist.main:
                dist.barrier()
            world = prepare_world(prof.world_name, args.seed, Path(args.work), prof.seconds, build_kwargs(prof), prof.world_bounds,
                                  generate=dist.main and not worker)
            if dist.main:
                dist.barrier()  # the data is ready for the other ranks
            cache = world.cache
        self.world = world
        splits = {s: E2PDataset(cache / f"{s}.h5") for s in ("train", "val", "val_challenging", "test", "test_challenging")
                  if (cache / f"{s}.h5").exists()}
        if "train" not in splits or "test" not in splits:
            raise SystemExit(f"{cache}: needs train.h5 and test.h5 (build with python -m tasks e2p-build)")
        self.items = {s: ds.all_items() for s, ds in splits.items()}
        self.test_splits = [s for s in self.items if s not in ("train", "val", "val_challenging")]
        self.val = self.items.get("val")
        # the challenging validation flight: only the rows' gates on that condition read it
        self.val_challenging = self.items.get("val_challenging") if self.val else None
        if not self.val and dist.main and not worker:
            print(f"note: {cache} has no val.h5: every row keeps its last epoch and DeepI2P's pose stage is calibrated on training "
                  "windows it did not train on (build a validation split with python -m tasks e2p-build --split val=SEQ)")
        # the world (synthetic data) follows --seed; initialisation and sampling follow --train-seed
        self.tseed = args.seed if getattr(args, "train_seed", None) is None else args.train_seed
        # a generated world: its events' digests; a --data cache: the bytes of the split files read
        self.fingerprint = data_fingerprint(world.raw) if world else files_fingerprint(cache, [cache / f"{s}.h5" for s in splits])
        self.config = {"profile": dataclasses.asdict(prof), "representations": reps, "seed": args.seed, "train_seed": self.tseed, "data": str(cache),
                       "data_fingerprint": self.fingerprint, "world_attempt": world.attempt if world else None,
                       "world_checks": world.checks if world else split_checks(cache) if (cache / "manifest.json").exists() else None,
                       "protocol": args.protocol, "label": f"{prof.name} profile, synthetic data" if not args.data else prof.name,
                       "selection_split": "val" if self.val else "none (last epoch)", "splits": split_sequences(cache, list(self.items))}
        if not worker:
            (out / "config.json").write_text(json.dumps(self.config, indent=2))
        self.train_items = training_subset(self.items["train"], prof)
        self.d_reps = [r for r in reps if r in DEEPI2P_REPS] if "deepi2p" in frameworks and not ablation else []
        self.reps = reps if "lcd" in frameworks else []
        self.g_pose = np.stack([it["T_cw"] for it in self.items["train"]]).astype(np.float64)
        self.val_refs = reference_metrics(self.val, self.g_pose, args.seed) if self.val else None  # for the rows' gates
        self.val_refs_challenging = reference_metrics(self.val_challenging, self.g_pose, args.seed) if self.val_challenging else None
        self.lcd_ep2t = None  # the LCD-trained EP2T, reused by DeepI2P when prof.deepi2p_ep2t == "lcd"
        self.pose_context = None  # computed before the first DeepI2P row
        self.world_maps: Dict[str, Any] = {}
        self.selections: Dict[str, EpochSelection] = {}  # per variant, when there is a validation split
        self.bar = None
        self.workers = 1  # rows at a time (set by tasks.experiments.registration.run)

    # --- rows in worker processes (tasks.runtime.parallel) ----------------------------------------
    def factory(self):
        """This experiment re-created in a worker: its options without the command's callback,
        and this run's output folder (a default one is named by the time it was made)."""
        args = argparse.Namespace(**{k: v for k, v in vars(self.args).items() if not callable(v)})
        args.out = str(self.out)
        return functools.partial(RegistrationExperiment, args, worker=True)

    def requires(self, variant: str) -> List[str]:
        """DeepI2P + EP2T reads LCD's trained EP2T (frozen) in the quick profile."""
        if variant == "deepi2p:ep2t" and self.prof.deepi2p_ep2t == "lcd" and "ep2t" in self.reps:
            return ["lcd:ep2t"]
        return []

    def cost(self, variant: str) -> float:
        """Training steps, EP2T rows counted twice (an EP2T step costs about two grid steps),
        DeepI2P's pose stage as three epochs."""
        framework, rep = variant.split(":")
        epochs = self.prof.epochs if framework == "lcd" else self.prof.deepi2p_epochs + 3
        return epochs * (2.0 if rep.startswith("ep2t") else 1.0)

    def progress_bar(self):
        return self.bar

    def side_jobs(self) -> List[str]:
        """The pose stage on GT labels (the DeepI2P table's ceiling row): it reads the data alone,
        so a worker with no row to start runs it."""
        return [GT_LABELS] if self.d_reps and self._prior_splits() else []

    def run_side_job(self, name: str) -> Dict[str, Dict[str, Any]]:
        """``GT_LABELS``: per test split with a position prior, the pose stage's metrics on the
        ground-truth labels, calibrated like a trained row's (on the validation windows)."""
        if name != GT_LABELS:
            return super().run_side_job(name)
        inside_fraction, pitches, calib = self._pose_context()
        cal = calibrate_pose_stage(gt_labeller, calib, self.items["train"], self.prof, inside_fraction, pitches)
        return {s: eval_pose_stage(gt_labeller, self.items[s], self.prof, cal)[0] for s in self._prior_splits()}

    def _prior_splits(self) -> List[str]:  # test splits whose queries carry a position prior
        return [s for s in self.test_splits if self.items[s] and "scene_prior" in self.items[s][0]]

    def attach_progress(self, bar) -> None:
        self.bar = bar

    def _trained_lcd_ep2t(self) -> nn.Module:
        """LCD's trained EP2T with the weights its row kept (chosen on validation, else the
        last epoch's), read from that row's files: the row ran in another worker."""
        model = LCDModel("ep2t", self.prof, self.tseed)
        best = self.out / "ep2t.best.pt"
        if self.val and best.exists():
            model.load_state_dict(load_weights(best))
        else:
            model.load_state_dict(load_checkpoint(self.out / "ep2t.ckpt")["models"]["lcd"])
        return model.eval().ep2t

    # --- the protocol -------------------------------------------------------------------
    def variants(self) -> List[str]:
        return [f"lcd:{r}" for r in self.reps] + [f"deepi2p:{r}" for r in self.d_reps]

    @contextlib.contextmanager
    def session(self):
        """One progress bar over every row's training steps (the stages advance it)."""
        prof = self.prof
        total = (len(self.reps) * prof.epochs + len(self.d_reps) * prof.deepi2p_epochs) * (len(self.train_items) // prof.batch)
        with progress(total, "registration", unit="step", disable=not self.dist.main) as self.bar:
            yield self.bar

    def build(self, variant: str) -> Dict[str, nn.Module]:
        framework, rep = variant.split(":")
        if framework == "lcd":
            torch.manual_seed(self.tseed)
            model = LCDModel(rep, self.prof, self.tseed)
            if rep == "ep2t":
                self.lcd_ep2t = model.ep2t  # trained in place by its stage, before any DeepI2P row is built
            return {"lcd": model}
        self._pose_context()
        frozen = None
        if rep == "ep2t" and self.prof.deepi2p_ep2t == "lcd":
            frozen = self.lcd_ep2t if self.lcd_ep2t is not None or "ep2t" not in self.reps else self._trained_lcd_ep2t()
        torch.manual_seed(self.tseed)
        if rep == "ep2t" and self.prof.deepi2p_ep2t == "lcd" and frozen is None:
            print("DeepI2P + EP2T: no LCD-trained EP2T in this run (ep2t not among the LCD representations): training it jointly")
        return {"deepi2p": DeepI2PModel(rep, self.prof, frozen, self.tseed)}

    def _pose_context(self):
        """The pose stage's calibration windows, pitch grid and in-view share (no random draw)."""
        if self.pose_context is None:
            self.pose_context = pose_stage_context(self.items["train"], self.train_items, self.prof, self.val)
        return self.pose_context

    def init_digest(self, variant: str, models: Dict[str, nn.Module]) -> Dict[str, str]:
        return next(iter(models.values())).init_sha256

    def stages(self, variant: str, models: Dict[str, nn.Module]) -> List[Stage]:
        framework, rep = variant.split(":")
        prof, seed, (key, model) = self.prof, self.tseed, next(iter(models.items()))
        if framework == "lcd":
            opt = torch.optim.Adam(model.parameters(), lr=prof.lr)
            # cosine decay: the last epochs move the model little, whatever a noisy trajectory did
            scheds = {"lcd": torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(prof.epochs, 1))}
            step, collate = functools.partial(lcd_step, same_place=prof.same_place, mining=prof.mining), functools.partial(collate_lcd, grid=prof.grid)
            epochs, ckpt, tag, desc = prof.epochs, self.out / f"{rep}.ckpt", "registration", f"registration {rep}"
        else:
            opt = torch.optim.Adam([q for q in model.parameters() if q.requires_grad], lr=prof.lr)
            # prof.deepi2p_schedule: chosen on validation (results/tune/registration-deepi2p-schedule.json)
            scheds = {"deepi2p": torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(prof.deepi2p_epochs, 1))} if prof.deepi2p_schedule == "cosine" else {}
            # prof.deepi2p_fusion, deepi2p_point_features, deepi2p_alpha: results/tune/registration-deepi2p-network.json
            step, collate = functools.partial(deepi2p_step, alpha=prof.focal_alpha), collate_deepi2p(prof)
            epochs, ckpt, tag, desc = prof.deepi2p_epochs, self.out / f"deepi2p_{rep}.ckpt", "registration-deepi2p", f"deepi2p {rep}"
        on_epoch_end = None
        if self.val:  # the epoch to evaluate, chosen on the validation split
            memo = None
            if framework == "lcd":
                memo = {}  # the gallery's descriptors of the kept epoch (reused by _evaluate_lcd)
                score, metric, higher, every = functools.partial(lcd_val_success, model, self.val, self.items["train"], prof, memo=memo), "success", True, prof.val_every
            else:
                score, metric, higher, every = functools.partial(deepi2p_val_loss, model, self.val, prof, collate), "loss", False, prof.deepi2p_val_every
            sel = self.selections[variant] = EpochSelection(ckpt.with_suffix(""), model, score, metric, higher, every, epochs, ckpt, memo=memo)
            on_epoch_end = sel if self.dist.main else None
        spec = TaskSpec({key: model}, {key: opt}, step, Split(self.train_items, prof, seed, True), collate, schedulers=scheds,
                        # the data's fingerprint (or, for a world from an older generator, its folder): a
                        # checkpoint trained on other data is refused, never resumed into this run's rows
                        config={"experiment": tag, "rep": rep, "seed": seed, "profile": dataclasses.asdict(prof),
                                **({"data_fingerprint": self.fingerprint} if self.fingerprint else {"data": self.config["data"]})},
                        on_epoch_end=on_epoch_end)
        return [Stage("train", spec, EngineConfig(epochs=epochs, batch=prof.batch, seed=seed, amp=self.args.amp), ckpt, desc=desc, bar=self.bar)]

    def select(self, variant: str, models: Dict[str, nn.Module]) -> None:
        """The epoch chosen on the validation split (the last one without a validation split).
        An LCD EP2T that DeepI2P reads frozen is this module, so it reads the chosen weights too."""
        sel = self.selections.get(variant)
        if sel is not None:
            sel.load()

    def evaluate(self, variant: str, models: Dict[str, nn.Module]) -> Dict[str, Any]:
        """Per test split: the row's metrics (per-query values); ``_figures``: queries to draw; ``gate``."""
        framework, rep = variant.split(":")
        sel = self.selections.get(variant)
        res = self._evaluate_lcd(models["lcd"], sel) if framework == "lcd" else self._evaluate_deepi2p(models["deepi2p"])
        res["selected"] = sel.chosen() if sel is not None else None
        if self.val:  # the row's gate on the validation flight
            res["gate"] = row_gate(framework, self.val_refs, res["selected"], res.pop("_val_pose", None))
        challenging = res.pop("_val_challenging", None)
        if challenging is not None and res["gate"] is not None:  # and on the challenging one (LCD)
            res["gate_challenging"] = retrieval_gate(challenging["success"], self.val_refs_challenging["random"]["success"],
                                                     "val_challenging")
        return res

    def _evaluate_lcd(self, model: LCDModel, sel: Optional[EpochSelection] = None) -> Dict[str, Any]:
        """``sel``: the row's epoch selection; the gallery's descriptors computed when the chosen
        epoch was scored are reused (the same weights: the same bits), else computed here."""
        return evaluate_lcd(model, self.items, self.test_splits, self.g_pose, self.prof, self.args.protocol == "official-top10-min",
                            sel.kept("gallery_3d") if sel is not None else None, bool(self.val_challenging))

    def _pose_stage_of(self, model: DeepI2PModel):
        """A trained DeepI2P row's labeller and its pose-stage calibration (on the calibration
        windows of :attr:`pose_context`: the validation flight's when there is one)."""
        inside_fraction, pitches, calib = self._pose_context()
        labeller = network_labeller(model, self.prof, self.args.seed)
        return labeller, calibrate_pose_stage(labeller, calib, self.items["train"], self.prof, inside_fraction, pitches)

    def deepi2p_val_pose(self, model: DeepI2PModel) -> Dict[str, Any]:
        """The pose stage's metrics (success %, RE, TE, per-query values) on every validation
        window, calibrated as for the test splits. The calibration windows are validation
        windows too, so the score shares them; it does so alike for every setting compared."""
        if not self.val:
            raise ValueError("deepi2p_val_pose: this data has no validation split")
        labeller, cal = self._pose_stage_of(model)
        return eval_pose_stage(labeller, self.val, self.prof, cal)[0]

    def _evaluate_deepi2p(self, model: DeepI2PModel) -> Dict[str, Any]:
        """Per test split, and on the validation windows (``_val_pose``, for the gate): one calibration."""
        labeller, cal = self._pose_stage_of(model)
        res, figs = {}, {}
        if self.val:
            res["_val_pose"] = eval_pose_stage(labeller, self.val, self.prof, cal)[0]
        for split in self.test_splits:
            m, T_pred = eval_pose_stage(labeller, self.items[split], self.prof, cal)
            res[split] = {**m, "ep2t_frozen": model.ep2t_frozen}  # the EP2T row's label says "frozen from LCD"
            qi = len(self.items[split]) // 2
            figs[split] = [(qi, T_pred[qi])]
        res["_figures"] = figs
        return res

    def figures(self, variant: str, result: Dict[str, Any]) -> None:
        """The map points projected with the GT and the predicted pose over the event image."""
        if not self.world:
            return
        framework, rep = variant.split(":")
        for split, picks in result["_figures"].items():
            seq = self.items[split][0]["seq"]
            if seq not in self.world_maps:
                self.world_maps[seq] = map_from_scans(MVSECSequence(self.world.raw / f"{seq}_data.hdf5"))
            for qi, T in picks:
                item = self.items[split][qi]
                re, te = pose_errors(item["T_cw"].astype(np.float64), T)
                name = f"fig_{split}_{rep}_{qi}.png" if framework == "lcd" else f"fig_{split}_deepi2p_{rep}_{qi}.png"
                title = LABELS[rep] if framework == "lcd" else f"DeepI2P + {LABELS[rep]}"
                projection_figure(self.out / name, item, T, self.world_maps[seq], f"{title} | {split} query {qi}: RE {re:.1f} deg, TE {te:.2f} m")

    def report(self, runs: Dict[str, VariantRun]) -> Dict[str, Any]:
        args = self.args
        results: Dict[str, Dict[str, Dict]] = {s: {} for s in self.test_splits}
        results_d: Dict[str, Dict[str, Dict]] = {s: {} for s in self.test_splits}
        init_sha: Dict[str, Dict[str, Dict[str, str]]] = {"lcd": {}, "deepi2p": {}}  # initial shared parameters per row
        gates = {v: r.result.get("gate") for v, r in runs.items()}  # each row's gate on the validation flight
        # and on the challenging validation flight (LCD rows), which gates the test_challenging comparisons
        gates.update({f"{v}{CHALLENGING_GATE}": r.result["gate_challenging"] for v, r in runs.items() if r.result.get("gate_challenging")})
        selected: Dict[str, Any] = {}  # per row: the epoch chosen on the validation split
        for v, r in runs.items():
            framework, rep = v.split(":")
            init_sha[framework][rep] = r.init_digest
            selected[v] = r.result.get("selected")
            for split in self.test_splits:
                (results if framework == "lcd" else results_d)[split][rep] = r.result[split]
        gt_rows = self.side_result(GT_LABELS) if GT_LABELS in self.side_jobs() else {}
        for split in self.test_splits:
            refs = reference_metrics(self.items[split], self.g_pose, args.seed)
            if self.reps:
                results[split]["random"] = refs["random"]
                x = next((m for m in results[split].values() if "xcond_random" in m), None)
                if x is not None:  # a random pick among the normal-split queries
                    results[split]["random"]["xcond_success"] = x["xcond_random"]
            if self.d_reps and "prior" in refs:
                results_d[split]["gt_labels"] = gt_rows[split]
                results_d[split]["prior"] = refs["prior"]
                results_d[split]["nearest_camera"] = refs["nearest_camera"]
        table = format_table(results, args.protocol == "official-top10-min") if self.reps else ""
        if self.d_reps:
            frozen = any(r.get("ep2t", {}).get("ep2t_frozen", False) for r in results_d.values())
            table += "\n" + format_deepi2p_table(results_d, ep2t_frozen_from_lcd=frozen)
        table += NOTES + (NOTES_DEEPI2P if self.d_reps else "")
        if self.reps and "ep2t_wo_tr" not in self.reps and not getattr(args, "ablation", False):
            table += (f"\n\nEP2T w/o TR (Table 1's point-based row: EP2T's point features, no tensorisation) was not run "
                      f"(--reps {','.join(self.reps)}; the default is {','.join(DEFAULT_REPS)}): add --reps all for it")
        if "deepi2p" not in self.frameworks and not getattr(args, "ablation", False):
            table += (f"\n\nDeepI2P (Table 1's second framework) was not run (--frameworks {','.join(self.frameworks)}; the default is "
                      f"{DEFAULT_FRAMEWORKS}): add --frameworks lcd,deepi2p for its table")
        wall = time.perf_counter() - self.t_start
        out, config, world = self.out, self.config, self.world
        cpu = isa.state()
        # torch threads per row (training's last bits depend on it), rows at a time, how OpenMP threads
        # waited (PASSIVE when other jobs kept the cores busy: wall_s not comparable), the kernels' ISA
        threads = self.variant_threads if self.dist.device.type == "cpu" else torch.get_num_threads()
        (out / "metrics.json").write_text(json.dumps({
            "results": results, "results_deepi2p": results_d, "backbone_init_sha256": init_sha,
            "selection_split": config["selection_split"], "selected": selected, "gates": gates, "wall_s": wall, "config": config,
            "torch_threads": threads, "workers": self.workers, "omp_wait_policy": contention.wait_policy(), "cpu": cpu}, indent=2))
        (out / "table.md").write_text(table + "\n")
        print(f"\nE2P registration, {config['label']}: {len(self.train_items)} training samples, {len(self.items['train'])} in the gallery, "
              + ", ".join(f"{len(self.items[s])} {s} queries" for s in results) + f"; {wall:.0f} s in all"
              + (f"; data fingerprint {self.fingerprint}" if self.fingerprint else "") + f"; {isa.describe(cpu)}"
              + (f"\nworld seed {args.seed}" + (f" (redraw {world.attempt})" if world and world.attempt else "") + ": "
                 + describe_checks(config["world_checks"]) if config["world_checks"] else "")
              + "\n" + describe_selection(selected, config["splits"].get("val"), len(self.val or ())) + describe_gates(gates))
        print(table)
        print(f"\nwritten: {out}/metrics.json, table.md, config.json, fig_*.png")
        return {"results": results, "results_deepi2p": results_d, "gates": gates, "out": str(out)}
