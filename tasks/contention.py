"""Busy cores at start-up: let OpenMP's idle threads sleep instead of spin.

Why: torch's CPU thread pool is OpenMP, whose waiting threads spin on a core for a while
before they sleep. Two jobs that each run several threads on a machine with as many cores
fight for them: on a 2-core machine two synthetic-data generators side by side (each renders
on 2 torch threads) took 724 s, against 50 s for one alone, and with
``OMP_WAIT_POLICY=PASSIVE`` (waiting threads sleep at once) the two took 91 s and wrote the
same events. The setting only changes how threads wait, never what they compute, but it
slows a job that has the cores to itself (one generator: 79 s against 69 s), so it is not
set always: :func:`sleep_if_busy` sets it when, at start-up, other processes already keep
the cores busy. OpenMP reads the variable once, when torch loads, so ``import tasks`` calls
this before torch is imported. A job that starts first and is joined later keeps its
policy; only the later one sees the busy cores. Setting ``OMP_WAIT_POLICY`` yourself
(``ACTIVE`` or ``PASSIVE``) turns the check off.

Linux only (the load is read from ``/proc/stat``); elsewhere nothing is changed. This module
imports neither numpy nor torch.
"""
from __future__ import annotations

import os
import sys
import time
from typing import Optional, Tuple

VARIABLE = "OMP_WAIT_POLICY"
# other processes using this many cores' worth of CPU count as "busy": one more multi-threaded
# job would then oversubscribe a small machine
BUSY_CORES = 0.5
_decision: Optional[str] = None  # the message of the last decision that set the variable


def _cpu_ticks() -> Optional[Tuple[int, int]]:
    """(busy, total) clock ticks of all CPUs since boot from ``/proc/stat``, or None."""
    try:
        with open("/proc/stat") as f:
            first = f.readline().split()
    except OSError:
        return None
    if not first or first[0] != "cpu":
        return None
    # user nice system idle iowait irq softirq steal (guest is counted in user already)
    values = [int(v) for v in first[1:9]]
    idle = values[3] + values[4]
    return sum(values) - idle, sum(values)


def others_cores(window_s: float = 0.25) -> Optional[float]:
    """Cores' worth of CPU that other processes used during ``window_s`` seconds (0 to the
    number of CPUs), or None where it cannot be read. This process sleeps meanwhile; its own
    CPU time in the window is subtracted."""
    start = _cpu_ticks()
    if start is None:
        return None
    own0, t0 = time.process_time(), time.monotonic()
    time.sleep(window_s)
    end = _cpu_ticks()
    own1, t1 = time.process_time(), time.monotonic()
    if end is None or end[1] <= start[1]:
        return None
    n_cpu = os.cpu_count() or 1
    busy_fraction = (end[0] - start[0]) / (end[1] - start[1])
    own_cores = (own1 - own0) / max(t1 - t0, 1e-9)
    return min(max(busy_fraction * n_cpu - own_cores, 0.0), float(n_cpu))


def sleep_if_busy(measure=others_cores, threshold: float = BUSY_CORES,
                  torch_loaded: Optional[bool] = None) -> Optional[str]:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` for this process and its children when other processes
    keep at least ``threshold`` cores busy. Does nothing when the variable is set already, when
    torch is loaded (too late: OpenMP has read it) or when the load cannot be measured.
    ``measure`` returns the other processes' cores and ``torch_loaded`` overrides the check of
    ``sys.modules`` (both for tests).
    Returns the message that says what was done, or None when nothing was."""
    global _decision
    if torch_loaded is None:
        torch_loaded = "torch" in sys.modules
    if VARIABLE in os.environ or torch_loaded:
        return None
    used = measure()
    if used is None or used < threshold:
        return None
    os.environ[VARIABLE] = "PASSIVE"
    _decision = (f"note: other processes keep {used:.1f} of {os.cpu_count()} cores busy; "
                 f"{VARIABLE}=PASSIVE set so that this job's threads sleep while they wait "
                 f"instead of spinning against the other job (results are unchanged; wall times "
                 f"are not comparable with a run alone; set {VARIABLE} yourself to skip this check)")
    return _decision


def decision() -> Optional[str]:
    """The message of the start-up decision, or None when the variable was not set by it."""
    return _decision


def wait_policy() -> str:
    """OpenMP's wait policy this process runs with, as recorded beside wall times
    (``"default"`` when nobody set it)."""
    return os.environ.get(VARIABLE, "default")
