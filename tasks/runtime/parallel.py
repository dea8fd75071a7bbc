"""Variants of one experiment trained side by side, in processes of a fixed torch thread count
each (:attr:`tasks.core.experiment.Experiment.variant_threads`: one per registration row, ``--threads``
per generalisation variant).

Why: the models of the quick profiles are small (batch 8, 64x64 grids), so a second torch
thread speeds a training step up by far less than 2x; two variants in two one-thread
processes do almost twice the work of one variant on two threads.
A fixed thread count per variant also makes training independent of the core count: the
same seed gives the same weights on a laptop and on a 64-core server (same CPU
family and torch build), in any number of workers, in or out of process.

:func:`run_parallel` is :func:`tasks.core.experiment.run` with a pool of ``workers`` spawned
processes. Each worker re-creates the experiment with :meth:`Experiment.factory` (data
already prepared by the parent), then builds, trains, selects, evaluates and draws the
variants it is given, and sends back their :class:`tasks.core.experiment.VariantRun`. The
parent keeps the progress bar (the workers send their steps), schedules the variants
(a variant starts only when the variants it :meth:`~Experiment.requires` are done; among
the ready ones, the longest remaining chain of :meth:`~Experiment.cost` first), hands a
worker that has no variant ready to start one of the experiment's side jobs
(:meth:`~Experiment.side_jobs`: work from the data alone, such as a reference row, which would
otherwise run after the last variant, in the parent) and calls :meth:`Experiment.report`
once, with the variants in :meth:`Experiment.variants` order and the side jobs' values in
``exp.side_results``.

A worker's error stops the run with its message and traceback; an interruption stops every
worker (checkpoints are atomic: a rerun with the same ``--out`` resumes). A worker also ends
as soon as its parent process does, however the parent ended (a ``kill`` or an out-of-memory
kill runs none of the parent's clean-up): no orphan keeps training and holding a core.
"""
from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue
import threading
import traceback
from typing import Any, Callable, Dict, Iterator, List, Optional

import torch

# the environment of a worker process: its BLAS and OpenMP pools read these at import
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def auto_workers(n_variants: int, device: torch.device, distributed: bool, threads: int = 1) -> int:
    """The default pool size: as many workers as the cores hold at ``threads`` torch threads
    each, at most one per variant, on a CPU; 1 (in process) on a GPU (its variants share one
    device) or under ``torchrun``."""
    if distributed or device.type != "cpu":
        return 1
    return max(1, min(available_cores() // threads, n_variants))


@contextlib.contextmanager
def pinned_threads(n: Optional[int]) -> Iterator[None]:
    """torch's intra-op thread count set to ``n`` inside the block, restored after
    (``None``: left as it is)."""
    if n is None:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


@contextlib.contextmanager
def _child_environment(threads: Optional[int]) -> Iterator[None]:
    """``OMP_NUM_THREADS`` and friends set to ``threads`` while workers are spawned (they
    inherit the environment), restored after."""
    if threads is None:
        yield
        return
    old = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: str(threads) for k in _THREAD_VARS})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class _BarProxy:
    """The part of a progress bar a worker's training calls (``update``, ``set_postfix``),
    forwarded to the parent's bar through ``out``."""

    def __init__(self, out) -> None:
        self.out, self.n, self.total = out, 0, None

    def update(self, n: float = 1) -> None:
        self.n += n
        self.out.put(("progress", n, None))

    def set_postfix(self, **kw: Any) -> None:
        self.out.put(("progress", 0, kw))

    def close(self) -> None:
        pass


def exit_with_parent() -> None:
    """End this process when its parent process ends: a daemon thread waits on the parent's
    sentinel (readable once the parent has exited, whatever ended it) and exits at once. A
    checkpoint being written is lost, never half-written: they are written atomically."""
    parent = mp.parent_process()
    if parent is None:
        return

    def watch() -> None:
        parent.join()  # returns when the parent process has exited
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def _worker(factory: Callable[[], Any], run_variant: Callable[[Any, str], Any], todo, out, threads: Optional[int]) -> None:
    """A worker's loop: re-create the experiment, then run each job taken from ``todo``
    (``None`` ends the loop): ``("variant", v)`` with ``run_variant(exp, v)``, putting
    ``("done", v, VariantRun)`` on ``out``, or ``("side", name)`` with ``exp.run_side_job(name)``,
    putting ``("side", name, value)``; a failure puts ``("error", what, text)``. It ends with
    its parent (:func:`exit_with_parent`)."""
    exit_with_parent()
    from tasks.runtime.malloc import keep_freed_memory

    keep_freed_memory()  # as in the parent (tasks.runtime.malloc)
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        exp = factory()
        exp.attach_progress(_BarProxy(out))
    except BaseException as e:  # noqa: BLE001 - every failure is reported to the parent
        out.put(("error", None, _describe(e)))
        return
    while True:
        try:
            job = todo.get()
        except KeyboardInterrupt:
            return
        if job is None:
            return
        kind, name = job
        try:
            if kind == "variant":
                out.put(("done", name, run_variant(exp, name)))
            else:
                out.put(("side", name, exp.run_side_job(name)))
        except KeyboardInterrupt:
            return
        except BaseException as e:  # noqa: BLE001
            out.put(("error", f"variant {name}" if kind == "variant" else f"side job {name}", _describe(e)))
            return


def _describe(e: BaseException) -> str:
    if isinstance(e, SystemExit):
        return str(e)
    return "".join(traceback.format_exception(type(e), e, e.__traceback__)).rstrip()


def chain_priority(variants: List[str], requires: Callable[[str], List[str]], cost: Callable[[str], float]) -> Dict[str, float]:
    """Per variant: its cost plus the costliest chain of variants that wait for it (the
    classic list-scheduling priority: start the critical path first)."""
    waiting = {v: [w for w in variants if v in requires(w)] for v in variants}
    memo: Dict[str, float] = {}

    def prio(v: str, seen=()) -> float:
        if v in seen:
            raise ValueError(f"variants require each other in a cycle: {' -> '.join(seen + (v,))}")
        if v not in memo:
            memo[v] = cost(v) + max((prio(w, seen + (v,)) for w in waiting[v]), default=0.0)
        return memo[v]

    return {v: prio(v) for v in variants}


def run_parallel(exp, workers: int, run_variant: Callable[[Any, str], Any]) -> Dict[str, Any]:
    """:func:`tasks.core.experiment.run` over a pool of ``workers`` processes (see the module
    docstring), each running ``run_variant(exp, variant)`` (:func:`tasks.core.experiment.run_variant`);
    returns :meth:`Experiment.report`'s value."""
    variants = exp.variants()
    requires = {v: [r for r in exp.requires(v) if r in variants] for v in variants}
    prio = chain_priority(variants, lambda v: requires[v], exp.cost)
    ctx = mp.get_context("spawn")  # no fork: torch's thread pools do not survive one
    todo, out = ctx.Queue(), ctx.Queue()
    threads = exp.variant_threads
    with _child_environment(threads):
        procs = [ctx.Process(target=_worker, args=(exp.factory(), run_variant, todo, out, threads), daemon=True, name=f"variant-worker-{i}")
                 for i in range(min(workers, len(variants)))]
        for p in procs:
            p.start()
    runs: Dict[str, Any] = {}
    pending, running = list(variants), set()
    sides: Dict[str, Any] = {}
    side_pending, side_running = list(exp.side_jobs()), set()
    try:
        with exp.session():
            bar = exp.progress_bar()
            while pending or running or side_pending or side_running:
                ready = [v for v in pending if all(r in runs for r in requires[v])]
                while ready and len(running) + len(side_running) < len(procs):
                    v = max(ready, key=lambda w: (prio[w], -variants.index(w)))
                    ready.remove(v)
                    pending.remove(v)
                    running.add(v)
                    todo.put(("variant", v))
                # a worker still free has no variant to start: it takes a side job. That delays
                # no variant: one becomes ready only when a worker finishes, and that worker is free
                while side_pending and len(running) + len(side_running) < len(procs):
                    j = side_pending.pop(0)
                    side_running.add(j)
                    todo.put(("side", j))
                try:
                    kind, v, payload = out.get(timeout=2.0)
                except queue.Empty:
                    dead = [p for p in procs if not p.is_alive()]
                    if dead:
                        raise SystemExit(f"{exp.name}: worker process {dead[0].name} died (exit code {dead[0].exitcode}) while "
                                         f"running {sorted(running | side_running)}; rerun with the same --out to resume from its checkpoints")
                    continue
                if kind == "progress":  # ("progress", steps, postfix or None)
                    if bar is not None and v:
                        bar.update(v)
                    if bar is not None and payload:
                        bar.set_postfix(**payload)
                    continue
                if kind == "error":
                    raise SystemExit(f"{exp.name}: {v or '(worker start-up)'} failed in a worker process:\n{payload}")
                if kind == "side":
                    sides[v] = payload
                    side_running.discard(v)
                    continue
                runs[v] = payload
                running.discard(v)
        for _ in procs:
            todo.put(None)
        for p in procs:
            p.join(timeout=30)
        exp.side_results = sides
        return exp.report({v: runs[v] for v in variants})
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=10)
        todo.close()
        out.close()
        # Wait for this process's feeder thread of ``todo`` to end (it writes a few short names,
        # so the pipe never fills and this cannot block). The thread holds two of the queue's
        # named semaphores (its write lock and size count): left running past this function's
        # return, it would free them itself, on a daemon thread, which an exiting interpreter
        # can stop between unlinking a semaphore and telling the resource tracker; the tracker
        # then warns of a "leaked semaphore" at shutdown (seen once at the end of a main job).
        todo.join_thread()
        out.join_thread()  # this process never puts on ``out``: no thread, returns at once
