"""The one experiment protocol of the house, and the one runner that drives it.

Every experiment (optical flow, reconstruction, recognition, E2P registration) is an
:class:`Experiment`. It names the *variants* it compares (baseline / + EP2T; grayscale /
E-Statistic / EP2T ... in registration), builds each variant's models from fixed random
streams (the parts two variants share start bit-identical), hands ``tasks.core.engine`` its
training stages, evaluates the trained models on its test splits (read once, at the end,
as per-sample metric arrays so that seeds and samples can be resampled) and reports
(tables, figures, ``metrics.json``). :func:`run` is the loop every command line calls, in
process (``python -m tasks flow|reconstruction|recognition|registration|generalisation``)::

    with exp.session():
        for variant in exp.variants():
            models = exp.build(variant)                    # seeded per part
            digest = exp.init_digest(variant, models)      # before any training step
            for stage in exp.stages(variant, models):      # fit (train) or load (eval)
                ...
            exp.select(variant, models)                    # the validation split's choice
            result = exp.evaluate(variant, models)         # the test splits, per sample
            exp.figures(variant, result)
        return exp.report({variant: VariantRun, ...})

With ``workers > 1`` (:mod:`tasks.runtime.parallel`) the variants run side by side in spawned
processes, each re-creating the experiment (:meth:`Experiment.factory`) and running
:func:`run_variant`; a variant that reads another's trained weights names it in
:meth:`Experiment.requires`. Work the report needs from the data alone
(:meth:`Experiment.side_jobs`) runs there too, on a worker with no variant to start. An
experiment that sets :attr:`Experiment.variant_threads` trains every variant with that many
torch threads on a CPU, in process or not, so that its numbers do not depend on the number
of workers or cores.
"""
from __future__ import annotations

import contextlib
import dataclasses
import time
from pathlib import Path
from typing import Any, Callable, ContextManager, Dict, List, Optional

from torch import nn

from tasks.core import outlock
from tasks.core.checkpoint import CheckpointError, load_checkpoint
from tasks.core.engine import Dist, EngineConfig, TaskSpec, check_task_config, fit
from tasks.runtime.parallel import pinned_threads

__all__ = ["Experiment", "Stage", "VariantRun", "run", "run_variant"]


@dataclasses.dataclass
class Stage:
    """One training stage of a variant: what the engine trains, how long, and where it checkpoints.

    ``spec``: the engine's task (models, optimisers, step, data); ``engine``: epochs, batch,
    seed, autocast; ``ckpt``: the checkpoint file (atomic, exact resume); ``log``: the
    per-epoch ``log.jsonl`` (or ``None``); ``bar``: an outer progress bar to advance instead
    of the stage's own; ``shared``: the stage's models are the same in every variant (trained
    once, its checkpoint reused by the others); ``after``: called once the stage's weights are
    trained or loaded, before the next stage (e.g. to load the epoch a shared stage chose on
    validation)."""

    name: str
    spec: TaskSpec
    engine: EngineConfig
    ckpt: Path
    desc: str = "train"
    log: Optional[Path] = None
    bar: Any = None
    shared: bool = False
    after: Optional[Callable[[], None]] = None


@dataclasses.dataclass
class VariantRun:
    """What the runner hands :meth:`Experiment.report` per variant."""

    result: Dict[str, Any]  # Experiment.evaluate's value, private ("_") keys removed
    init_digest: Any  # Experiment.init_digest's value
    train: Dict[str, Dict] = dataclasses.field(default_factory=dict)  # per stage: steps, resume point, last epoch's log
    train_wall_s: float = 0.0


class Experiment:
    """The protocol (subclasses override the methods; the defaults are the common case).

    ``name``: the experiment's name (output folders, checkpoints' configs); ``action``:
    ``"train"`` (train, resuming from the stage checkpoints, then evaluate) or ``"eval"``
    (load the stage checkpoints, evaluate); ``dist``: the process group (``torchrun``: every
    rank trains, rank 0 evaluates and reports)."""

    name: str = "experiment"
    action: str = "train"
    dist: Dist

    def variants(self) -> List[str]:
        raise NotImplementedError

    def build(self, variant: str) -> Dict[str, nn.Module]:
        """The variant's models, named, on the CPU, before any training."""
        raise NotImplementedError

    def init_digest(self, variant: str, models: Dict[str, nn.Module]) -> Any:
        """A SHA-256 (or a dict of them) of the initial parameters the variants share."""
        raise NotImplementedError

    def stages(self, variant: str, models: Dict[str, nn.Module]) -> List[Stage]:
        raise NotImplementedError

    def select(self, variant: str, models: Dict[str, nn.Module]) -> None:
        """Load the weights chosen on the validation split (default: keep the last epoch's)."""

    def evaluate(self, variant: str, models: Dict[str, nn.Module]) -> Dict[str, Any]:
        """Metrics on the test splits, with per-sample arrays; keys starting with ``_`` are for
        :meth:`figures` only and are not stored."""
        raise NotImplementedError

    def figures(self, variant: str, result: Dict[str, Any]) -> None:
        """Figures of one variant from :meth:`evaluate`'s value (default: none)."""

    def report(self, runs: Dict[str, VariantRun]) -> Dict[str, Any]:
        """Tables, ``metrics.json`` and the printed summary; returns what callers use (rows, results)."""
        raise NotImplementedError

    def session(self) -> ContextManager:
        """A context around the whole run (e.g. one progress bar over every variant's steps)."""
        return contextlib.nullcontext()

    # --- running variants in other processes (tasks.runtime.parallel) ----------------------------
    # torch threads per variant on a CPU (None: torch's default, and only in-process runs)
    variant_threads: Optional[int] = None

    def thread_pin(self) -> Optional[int]:
        """The torch thread count a variant runs with: :attr:`variant_threads` on a CPU outside
        ``torchrun``, else ``None`` (torch's own count)."""
        if self.dist.device.type == "cpu" and not self.dist.distributed:
            return self.variant_threads
        return None

    def factory(self) -> Optional[Callable[[], "Experiment"]]:
        """A picklable callable that re-creates this experiment in a worker process, on the
        data this one prepared (``None``: variants run in process only)."""
        return None

    def requires(self, variant: str) -> List[str]:
        """The variants whose trained weights ``variant`` reads (they run first)."""
        return []

    def cost(self, variant: str) -> float:
        """A relative estimate of ``variant``'s run time, to start the longest chains first."""
        return 1.0

    def side_jobs(self) -> List[str]:
        """Named work the report needs that trains nothing and reads no variant's weights (a
        reference row computed from the data alone). Default: none. :meth:`report` reads each
        with :meth:`side_result`; a worker pool runs them on a worker that has no variant
        ready to start, in process they run when the report asks."""
        return []

    def run_side_job(self, name: str) -> Any:
        """Compute side job ``name`` (a picklable value: a worker sends it to the parent)."""
        raise KeyError(f"{self.name}: no side job {name!r}")

    def side_result(self, name: str) -> Any:
        """Side job ``name``'s value: the one a worker computed, else computed now."""
        done = self.__dict__.setdefault("side_results", {})
        if name not in done:
            done[name] = self.run_side_job(name)
        return done[name]

    def progress_bar(self) -> Any:
        """The outer progress bar inside :meth:`session` (``None``: none), which a worker's
        steps advance."""
        return None

    def attach_progress(self, bar: Any) -> None:
        """In a worker: the bar (a proxy of the parent's) the training stages advance."""


def _load_stage(st: Stage) -> None:
    """``eval``: the stage's trained weights from its checkpoint."""
    if not st.ckpt.exists():
        raise SystemExit(f"{st.ckpt}: no checkpoint; run the experiment with 'train' and the same options first")
    state = load_checkpoint(st.ckpt)
    check_task_config(state, st.spec.config, st.ckpt, "evaluate")  # another seed's or data's weights are not these
    if state["epoch"] < st.engine.epochs:
        print(f"note: {st.ckpt} is from epoch {state['epoch']} of {st.engine.epochs} (training was interrupted)")
    for k, m in st.spec.models.items():
        m.load_state_dict(state["models"][k])


def train_stage(st: Stage, dist: Dist) -> Dict[str, Any]:
    if dist.main:
        st.ckpt.parent.mkdir(parents=True, exist_ok=True)
        if st.log is not None:
            st.log.parent.mkdir(parents=True, exist_ok=True)
    dist.barrier()
    info = fit(st.spec, st.engine, st.ckpt, dist, desc=st.desc, log=st.log if dist.main else None, bar=st.bar)
    return {"steps_this_run": info["steps"], "resumed_from": info["resumed_from"], "final": info["history"][-1] if info["history"] else {}}


def public(result: Dict[str, Any]) -> Dict[str, Any]:
    """``result`` without its private (``_``) keys."""
    return {k: v for k, v in result.items() if not k.startswith("_")}


def run_variant(exp: Experiment, v: str) -> Optional[VariantRun]:
    """Build, train (or load), select, evaluate and draw one variant; ``None`` on the
    non-main ranks of a distributed run (they only train)."""
    dist = exp.dist
    models = exp.build(v)
    digest = exp.init_digest(v, models)  # before any training step
    t0 = time.perf_counter()
    train: Dict[str, Dict] = {}
    for st in exp.stages(v, models):
        if exp.action == "train":
            train[st.name] = train_stage(st, dist)
        else:
            _load_stage(st)
        if st.after is not None:
            st.after()
    wall = time.perf_counter() - t0
    if not dist.main:
        return None
    for m in models.values():
        m.to(dist.device).eval()
    exp.select(v, models)
    result = exp.evaluate(v, models)
    exp.figures(v, result)
    return VariantRun(public(result), digest, train, round(wall, 1))


def run(exp: Experiment, workers: int = 1) -> Dict[str, Any]:
    """Drive ``exp`` through every variant (see the module docstring), in process or, with
    ``workers > 1`` and an experiment that has a :meth:`Experiment.factory`, in a pool of
    worker processes; returns ``exp.report``'s value on rank 0 and ``{}`` on the other ranks."""
    dist = exp.dist
    threads = exp.thread_pin()
    if dist.main and getattr(exp, "out", None) is not None:
        outlock.hold(exp.out, f"python -m tasks {exp.name}")  # one run per output folder
    try:
        if workers > 1 and not dist.distributed and exp.factory() is not None:
            from tasks.runtime.parallel import run_parallel

            return run_parallel(exp, workers, run_variant)
        runs: Dict[str, VariantRun] = {}
        with exp.session():
            for v in exp.variants():
                with pinned_threads(threads):
                    r = run_variant(exp, v)
                if r is not None:
                    runs[v] = r
            return exp.report(runs) if dist.main else {}
    except CheckpointError as e:
        raise SystemExit(str(e)) from None
    finally:
        dist.close()
        if getattr(exp, "out", None) is not None:
            outlock.release(exp.out)  # the folder is free for the next run (resume, eval)
