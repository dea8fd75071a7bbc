"""The A/B pair experiment of Table 3: a baseline and the same baseline + EP2T, as an
:class:`tasks.core.experiment.Experiment` that flow, reconstruction and recognition subclass.

Output folder (``runs/<experiment>/<dataset>-<model>-<preset>/``)::

    config.json, table.md, metrics.json          # both variants, Table 3 layout
    <stage>.ckpt, <stage>.log.jsonl              # a stage shared by both variants (BTEB flow)
    <stage>.best.pt, <stage>.best.json           # its epoch chosen on validation, where it chooses one
    baseline/ | ep2t/                            # per variant
        last.ckpt (atomic, exact resume), log.jsonl, metrics.json, figures (*.png)
        best.pt, best.json                       # the epoch chosen on the validation split
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple, Union

import torch
from torch import nn

from tasks.runtime import contention, isa
from tasks.core.best_epoch import BestEpoch
from tasks.core.checkpoint import load_weights, read_json
from tasks.core.engine import Dist, TaskSpec, planned_steps
from tasks.eval.gates import describe_gate
from tasks.core.experiment import Experiment, Stage, VariantRun
from tasks.core.experiment import run as run_experiment
from tasks.runtime.parallel import auto_workers
from tasks.runtime.progress import progress
from tasks.data.fingerprint import data_fingerprint
from tasks.experiments.generalisation import common
from tasks.experiments.generalisation.run_key import merge_results, run_key

__all__ = ["PairExperiment", "Training", "merge_results", "run_key", "run_pair", "pair_workers"]


@dataclasses.dataclass
class Training:
    """One training stage of a pair experiment: which models it trains, the step, data, epochs."""

    name: str
    models: List[str]
    step: Callable
    dataset: Any
    collate: Callable
    epochs: Optional[int] = None  # None: the config's epochs
    # the stage's models are the same in both variants (e.g. BTEB's flow network, which does
    # not take EP2T): trained once, checkpointed in the experiment folder, reused by the other
    shared: bool = False
    # a shared stage's own epoch selection: ``validate(models)``, the validation score (lower is
    # better, named ``val_metric``); the best epoch's weights are what the next stage reads
    validate: Optional[Callable[[Dict[str, nn.Module]], float]] = None
    val_metric: str = ""


def pair_workers(args: argparse.Namespace, n_variants: int, threads: int, device: torch.device, distributed: bool) -> int:
    """How many variants train at once (``--workers``; default: as many as the cores hold at
    ``threads`` torch threads each, at most ``n_variants``; 1 on a GPU or under ``torchrun``).
    The numbers do not depend on it: every variant trains on ``threads`` threads either way."""
    n = getattr(args, "workers", None)
    if n is not None:
        if n < 1:
            raise SystemExit(f"--workers {n}: give a positive number of worker processes (1: in this process)")
        return int(n)
    return auto_workers(n_variants, device, distributed, threads)


def _cpu_states(models: Dict[str, nn.Module], names) -> Dict[str, Dict[str, torch.Tensor]]:
    """The named models' weights, detached on the CPU (what a validation choice keeps)."""
    return {k: {n: t.detach().cpu() for n, t in models[k].state_dict().items()} for k in names}


def _worker_experiment(cls: type, args: argparse.Namespace, fingerprint: Optional[str]) -> "PairExperiment":
    """``cls(args)`` in a worker process, with the parent's data fingerprint (real data is not
    hashed again)."""
    exp = cls(args)
    exp.__dict__["fingerprint"] = fingerprint  # fills the cached_property
    return exp


class PairExperiment(Experiment):
    """Baseline vs baseline + EP2T on one model and dataset.

    A subclass sets ``name`` and implements :meth:`make_models`, :meth:`training`,
    :meth:`test` and :meth:`rows` (optionally :meth:`optimisers`, :meth:`draw` and
    :meth:`validate`). Model selection: when :meth:`validate` gives a score (on the
    validation split, never test), the best epoch's weights of ``selected_models`` go to
    ``<variant>/best.pt`` and are evaluated; otherwise the last epoch is.
    """

    val_metric: str = ""  # the validation score's name (``val_<metric>`` in log.jsonl)
    val_higher: bool = False
    # a second validation score, lower is better, that breaks ties of the first (``validate``
    # then returns both); "" when the first score is fine-grained enough to rarely tie
    val_tie_metric: str = ""
    selected_models: Tuple[str, ...] = ("net",)

    def __init__(self, args: argparse.Namespace, cfg: Any) -> None:
        self.args, self.cfg, self.action = args, cfg, args.action
        self.dist = Dist(args.device)
        self.out = Path(common.out_dir(args, self.name))
        self.t_start = time.perf_counter()
        self.data_root: Optional[Path] = None  # the folder the subclass reads (set in its __init__)
        # real data: the files (or folders) read under data_root, which the fingerprint covers
        # (None: all of data_root); generated data is identified by its manifest instead
        self.data_files: Optional[List[Path]] = None
        # torch threads per variant on a CPU (tasks.core.experiment.run pins them): the numbers do not
        # depend on the machine's core count
        self.variant_threads = common.variant_threads(args)
        self.workers = pair_workers(args, len(common.variants(args)), self.variant_threads, self.dist.device, self.dist.distributed)
        self.bar: Any = None  # one progress bar over both variants' steps when they train side by side
        # figures behind the last validation score that log.jsonl keeps beside it (``val_<name>``),
        # for reading an epoch's choice afterwards; :meth:`validate` may fill it, nothing selects on it
        self.val_details: Dict[str, float] = {}
        self.shared_selected: Dict[str, Dict[str, Any]] = {}  # a shared stage's epoch chosen on validation (its best.json)

    # --- what a subclass provides -----------------------------------------------------
    def make_models(self, with_ep2t: bool) -> Dict[str, nn.Module]:
        raise NotImplementedError

    def training(self, models: Dict[str, nn.Module]) -> List[Training]:
        raise NotImplementedError

    def optimisers(self, models: Dict[str, nn.Module]):
        """``(optimisers, schedulers)`` per model name (default: Adam, StepLR)."""
        return common.adam_optimisers(models, self.cfg.lr, self.cfg.epochs)

    def validate(self, models: Dict[str, nn.Module]) -> Union[None, float, Tuple[float, float]]:
        """The validation score of the current weights, or ``None`` (no validation split); with
        ``val_tie_metric`` set, the pair ``(score, tie-break score)``."""
        return None

    def selection_rule(self) -> Optional[str]:
        """The epoch selection rule, in words, where ties are broken by a second score (it is
        part of the checkpoint config and the run key, so a run chosen by another rule is never
        resumed or merged); ``None`` for the plain rule."""
        if not self.val_tie_metric:
            return None
        return (f"val {self.val_metric} ({'higher' if self.val_higher else 'lower'} is better); "
                f"ties: lower val {self.val_tie_metric}, then the earlier epoch")

    def has_validation(self) -> bool:
        return False

    def gate(self, models: Dict[str, nn.Module]) -> Optional[Dict[str, Any]]:
        """Has this variant learned the task? Its validation figure against the experiment's
        trivial reference (:mod:`tasks.eval.gates`), for the epoch it keeps; ``None``: no gate."""
        return None

    @functools.cached_property
    def fingerprint(self) -> Optional[str]:
        """The data's fingerprint (read once, after the subclass has set ``data_root``): part of
        every checkpoint's config and of the run key, so that nothing trained or measured on
        other data is resumed or shown."""
        return data_fingerprint(self.data_root, self.data_files) if self.data_root is not None else None

    def key(self) -> Dict[str, Any]:
        """This run's :func:`run_key`."""
        return run_key(self.name, self.args, self.cfg, self.selection_rule(), self.fingerprint)

    def test(self, models: Dict[str, nn.Module]) -> Dict[str, Any]:
        raise NotImplementedError

    def rows(self, results: Dict[str, Dict]) -> List[Dict]:
        raise NotImplementedError

    def draw(self, vdir: Path, variant: str, result: Dict[str, Any]) -> None:
        """Figures into the variant's folder (default: none)."""

    def shares_a_stage(self) -> bool:
        """Whether a :class:`Training` stage is shared by both variants (trained once, by the
        baseline, before + EP2T reads it; default: no)."""
        return False

    # --- variants side by side (tasks.runtime.parallel, --workers) ---------------------------------
    def factory(self) -> Callable[[], "PairExperiment"]:
        """This experiment re-created in a worker: its options without the command's callback,
        this run's output folder and its data fingerprint."""
        args = argparse.Namespace(**{k: v for k, v in vars(self.args).items() if not callable(v)})
        args.out = self.out
        return functools.partial(_worker_experiment, type(self), args, self.fingerprint)

    def requires(self, variant: str) -> List[str]:
        """+ EP2T waits for the baseline when they share a stage (two processes must not train it)."""
        return ["baseline"] if variant == "ep2t" and self.shares_a_stage() else []

    def cost(self, variant: str) -> float:
        return 2.0 if variant == "ep2t" else 1.0  # an EP2T step costs more: start it first

    def session(self):
        """With several workers, one progress bar over both variants' planned steps (the
        workers' stages advance it); in process, each stage shows its own."""
        if self.workers <= 1 or len(self.variants()) < 2:
            return super().session()
        return self._one_bar()

    @contextlib.contextmanager
    def _one_bar(self):
        total = sum(self._planned_steps(v) for v in self.variants())
        with progress(total, f"{self.name} {self.args.model}", unit="step", disable=not self.dist.main) as self.bar:
            yield self.bar

    def _planned_steps(self, variant: str) -> int:
        """Training steps of every stage of ``variant`` (a shared stage counted in both: the
        second variant's resume advances the bar by its steps)."""
        with torch.random.fork_rng(devices=[]):  # models built only to list the stages; the RNG is left as it was
            plan = self.training(self.build(variant))
        return sum(planned_steps(len(tr.dataset), self._engine_config(tr)) for tr in plan)

    def _engine_config(self, tr: Training):
        """The engine's options for one stage: the preset's, with the stage's own epochs."""
        ecfg = common.engine_config(self.cfg, self.args)
        return ecfg if tr.epochs is None else dataclasses.replace(ecfg, epochs=tr.epochs)

    def progress_bar(self) -> Any:
        return self.bar

    def attach_progress(self, bar: Any) -> None:
        self.bar = bar

    # --- the protocol -------------------------------------------------------------------
    def variants(self) -> List[str]:
        return common.variants(self.args)

    def build(self, variant: str) -> Dict[str, nn.Module]:
        torch.manual_seed(self.args.seed)
        return self.make_models(variant == "ep2t")

    def init_digest(self, variant: str, models: Dict[str, nn.Module]) -> str:
        return common.shared_init_digest(models)

    def stages(self, variant: str, models: Dict[str, nn.Module]) -> List[Stage]:
        vdir = self.out / variant
        opts, scheds = self.optimisers(models)
        plan = self.training(models)
        rule = self.selection_rule()
        out = []
        for tr in plan:
            ckpt = (self.out if tr.shared else vdir) / (f"{tr.name}.ckpt" if len(plan) > 1 else "last.ckpt")
            ecfg = self._engine_config(tr)
            a = self.args
            spec = TaskSpec({k: models[k] for k in tr.models}, {k: opts[k] for k in tr.models}, tr.step, tr.dataset, tr.collate,
                            {k: scheds[k] for k in tr.models if k in scheds},
                            config={"experiment": self.name, "model": a.model, "variant": "shared" if tr.shared else variant, "dataset": a.dataset,
                                    "stage": tr.name, "seed": a.seed, "data_fingerprint": self.fingerprint, "cfg": dataclasses.asdict(self.cfg),
                                    **({"selection": rule} if rule else {}),
                                    # another thread count resumes to other bits than the default's
                                    **common.threads_override(a)},
                            # validation selects the variant's own models, not a stage both variants share
                            on_epoch_end=self._on_epoch_end(models, vdir) if self.has_validation() and not tr.shared else None)
            after = None
            if tr.shared and tr.validate is not None:
                spec.on_epoch_end, after = self._shared_selection(tr, {k: models[k] for k in tr.models}, ckpt)
            # each log file is rewritten from its stage's checkpoint when the stage starts: a shared
            # stage logs beside its checkpoint, so that the variant's next stage does not erase it
            log = self.out / f"{tr.name}.log.jsonl" if tr.shared else vdir / "log.jsonl"
            out.append(Stage(tr.name, spec, ecfg, ckpt, desc=f"{self.name} {a.model} {variant} {tr.name}", log=log,
                             bar=self.bar, shared=tr.shared, after=after))
        return out

    def _shared_selection(self, tr: Training, models: Dict[str, nn.Module], ckpt: Path):
        """``(on_epoch_end, after)`` of a shared stage choosing its own epoch by ``tr.validate``
        (``<stage>.best.pt`` / ``.best.json`` in the experiment folder; a fresh stage forgets an
        earlier run's); once trained, resumed or loaded, the stage's models take those weights."""
        best = BestEpoch(self.out / f"{tr.name}.best.pt", self.out / f"{tr.name}.best.json", tr.val_metric, higher=False, ties_to_later=False)
        if not ckpt.exists():
            best.forget()

        def on_epoch_end(epoch: int) -> Dict[str, float]:
            value = float(tr.validate(models))
            best.offer(epoch, value, lambda: _cpu_states(models, list(models)))
            for m in models.values():
                m.train()
            return {f"val_{tr.name}_{tr.val_metric}": value}

        def after() -> None:
            if best.chosen() is None:
                raise SystemExit(f"{best.record}: the '{tr.name}' stage has no epoch chosen on validation; train it again ('train', same options)")
            for k, sd in load_weights(best.weights).items():
                models[k].load_state_dict(sd)
            self.shared_selected[tr.name] = best.chosen()

        return on_epoch_end, after

    def _on_epoch_end(self, models: Dict[str, nn.Module], vdir: Path) -> Callable[[int], Dict[str, float]]:
        """After every epoch: the validation score; the best epoch's weights to ``best.pt``
        (atomic) and ``best.json`` (``{metric, value, epoch, split}``). A fresh training run (no
        checkpoint in the variant folder) first forgets an earlier run's selection."""
        best = self._best(vdir)
        if not list(vdir.glob("*.ckpt")):
            best.forget()

        def fn(epoch: int) -> Dict[str, float]:
            score = self.validate(models)
            value, tie = (float(score[0]), float(score[1])) if self.val_tie_metric else (float(score), None)
            best.offer(epoch, value, lambda: _cpu_states(models, self.selected_models), tie=tie)
            for m in models.values():
                m.train()
            extra = {f"val_{k}": float(v) for k, v in self.val_details.items()}
            return {f"val_{self.val_metric}": value, **({f"val_{self.val_tie_metric}": tie} if tie is not None else {}), **extra}

        return fn

    def _best(self, vdir: Path) -> BestEpoch:
        """The variant's chosen epoch: ``best.pt`` (the selected models' weights) and ``best.json``."""
        return BestEpoch(vdir / "best.pt", vdir / "best.json", self.val_metric, self.val_higher, ties_to_later=False,
                         tie_metric=self.val_tie_metric or None)

    def select(self, variant: str, models: Dict[str, nn.Module]) -> None:
        best = self._best(self.out / variant)
        if best.chosen() is not None:
            state = load_weights(best.weights)
            for k, sd in state.items():
                models[k].load_state_dict(sd)

    def device(self, models: Dict[str, nn.Module]) -> torch.device:
        return next(models["net"].parameters()).device

    def evaluate(self, variant: str, models: Dict[str, nn.Module]) -> Dict[str, Any]:
        res = self.test(models)
        if self.has_validation():  # the baseline gate, on the validation split (never test)
            g = self.gate(models)
            if g is not None:
                res["gate"] = g
        chosen = self._best(self.out / variant).chosen()
        res["selection_split"] = "val" if chosen is not None else "none (last epoch)"
        if chosen is not None:
            res["selected"] = chosen
        for stage, rec in self.shared_selected.items():
            res[f"selected_{stage}"] = rec
        res["parameters"] = {k: common.param_count(m) for k, m in models.items()}
        res["run_key"] = self.key()
        return res

    def figures(self, variant: str, result: Dict[str, Any]) -> None:
        self.draw(self.out / variant, variant, result)

    def report(self, runs: Dict[str, VariantRun]) -> Dict[str, Any]:
        results: Dict[str, Dict] = {}
        for v, r in runs.items():
            results[v] = dict(r.result, train_wall_s=r.train_wall_s, backbone_init_sha256=r.init_digest, cpu=isa.state(),
                              torch_threads=self.thread_pin() or torch.get_num_threads(),
                              omp_wait_policy=contention.wait_policy())  # wall times depend on it
            common.write_json(self.out / v / "metrics.json", results[v])
        train_info = {f"{v}/{st}": info for v, r in runs.items() for st, info in r.train.items()}
        args, cfg, out = self.args, self.cfg, self.out
        table_rows = self.rows(results)
        label = getattr(cfg, "label", args.preset)
        fp = self.fingerprint
        head = (f"{self.name}: {args.model} on {args.dataset} ({label}); seed {args.seed}; {time.perf_counter() - self.t_start:.0f} s"
                + (f"; data fingerprint {fp}" if fp else ""))
        common.write_json(out / "config.json", {"experiment": self.name, "args": vars(args), "cfg": dataclasses.asdict(cfg)})
        prev = read_json(out / "metrics.json", "metrics file") if (out / "metrics.json").exists() else {}
        merged = merge_results(prev.get("results", {}), results, self.key())
        common.write_json(out / "metrics.json", {"results": merged, "rows": self.rows(merged), "train": train_info, "label": label})
        (out / "table.md").write_text(head + "\n\n" + common.table3(self.rows(merged)) + "\n")
        print("\n" + head)
        print(common.table3(table_rows))
        for v, r in results.items():
            if r.get("gate"):
                print(describe_gate(v, r["gate"]))
        print(f"written: {out}/table.md, metrics.json; per variant: */metrics.json, */*.png, */last.ckpt")
        return {"rows": table_rows, "results": results, "out": str(out)}


def run_pair(exp: PairExperiment) -> Dict[str, Any]:
    """:func:`tasks.core.experiment.run` with the experiment's ``--workers`` (variants side by side)."""
    return run_experiment(exp, exp.workers)
