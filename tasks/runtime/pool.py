"""Independent jobs (a world's flights, the E2P windows of its sequences) on a pool of spawned
worker processes that can be reused from one stage to the next, with a channel for progress.

Why one pool for both stages: a spawned worker pays for its imports (numpy, torch, h5py:
seconds on a 2-core machine) once, and the E2P build after the flights then starts on
workers that are already warm. Why a channel: a worker's job cannot update the parent's
progress bar; it sends messages (:func:`send_to_parent`) that :meth:`JobPool.map` hands to
the parent's ``on_message`` while it waits. Outside a pool (:func:`run_jobs` with ``pool=None``)
the same calls reach ``on_message`` directly, so a job is written once for both cases.

Jobs must be pure functions of their argument (seeded, no shared state): their results are
then the same bits in process, in any worker and in any order, and :meth:`JobPool.map`
returns them in the order of the jobs. Workers end with their parent process
(:func:`tasks.runtime.parallel.exit_with_parent`); they inherit its environment, so numpy and torch
load in them with the same kernels (:mod:`tasks.runtime.isa`).
"""
from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Callable, Iterator, List, Optional, Sequence

_CHANNEL = None  # in a pool worker: the queue to the parent (set by _init_worker)
_LOCAL: Optional[Callable[[Any], None]] = None  # in process: the caller's on_message (run_jobs)


def _init_worker(channel) -> None:
    from tasks.runtime.parallel import exit_with_parent

    global _CHANNEL
    exit_with_parent()
    _CHANNEL = channel


def send_to_parent(message: Any) -> None:
    """From inside a job: hand ``message`` (picklable) to the ``on_message`` of the
    :meth:`JobPool.map` or :func:`run_jobs` call running the job; dropped when there is none."""
    if _CHANNEL is not None:
        _CHANNEL.put(message)
    elif _LOCAL is not None:
        _LOCAL(message)


# the workers' environment: numpy's BLAS (OpenBLAS) on one thread each. N one-thread workers
# fill N cores; a BLAS pool in each would spin against the other workers. numpy
# reads the variable when it loads, so it is set in this process's environment while the pool
# lives (workers are spawned on demand); a variable the user set is kept. The results do not
# depend on it (products are split by rows, never along the summed dimension; the E2P caches
# are tested to be the same bits).
_WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1"}


class JobPool:
    """``workers`` spawned processes (:func:`job_pool` makes one and shuts it down)."""

    def __init__(self, workers: int) -> None:
        ctx = mp.get_context("spawn")  # no fork: torch's thread pools do not survive one
        self._env = {k: v for k, v in _WORKER_ENV.items() if k not in os.environ}
        os.environ.update(self._env)
        self._channel = ctx.Queue()
        self._executor = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                             initargs=(self._channel,))

    def map(self, fn: Callable[[Any], Any], jobs: Sequence[Any], on_message: Optional[Callable[[Any], None]] = None) -> List[Any]:
        """``[fn(j) for j in jobs]``, the jobs spread over the workers. Messages the jobs send
        go to ``on_message`` (in this process) while they run. A job's exception is raised
        here, with the worker's traceback attached (``__cause__``), as soon as it is known: the
        jobs not started are cancelled, those running finish in the background (the pool
        waits for them when it shuts down), and their messages may reach a later call's
        ``on_message``."""
        futures = [self._executor.submit(fn, j) for j in jobs]
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            self._drain(on_message)
            for f in done:
                if f.exception() is not None:
                    for g in pending:
                        g.cancel()  # jobs not started yet; running ones end with the pool
                    raise f.exception()
        self._drain(on_message, linger=0.05)  # a worker's last messages may trail its result by a moment
        return [f.result() for f in futures]

    def _drain(self, on_message: Optional[Callable[[Any], None]], linger: float = 0.0) -> None:
        while True:
            try:
                msg = self._channel.get(timeout=linger) if linger else self._channel.get_nowait()
            except queue.Empty:
                return
            if on_message is not None:
                on_message(msg)

    def shutdown(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)
        self._channel.close()
        self._channel.join_thread()
        for k in self._env:
            os.environ.pop(k, None)


@contextlib.contextmanager
def job_pool(workers: int) -> Iterator[Optional[JobPool]]:
    """A :class:`JobPool` of ``workers`` processes for the block, or ``None`` (jobs run in
    process) when ``workers <= 1``."""
    if workers <= 1:
        yield None
        return
    pool = JobPool(workers)
    try:
        yield pool
    finally:
        pool.shutdown()


def run_jobs(fn: Callable[[Any], Any], jobs: Sequence[Any], pool: Optional[JobPool] = None,
             on_message: Optional[Callable[[Any], None]] = None) -> List[Any]:
    """``[fn(j) for j in jobs]`` on ``pool``, or in this process, in order, when ``pool`` is
    ``None``; either way the jobs' :func:`send_to_parent` messages reach ``on_message``."""
    if pool is not None:
        return pool.map(fn, jobs, on_message)
    global _LOCAL
    old, _LOCAL = _LOCAL, on_message
    try:
        return [fn(j) for j in jobs]
    finally:
        _LOCAL = old
