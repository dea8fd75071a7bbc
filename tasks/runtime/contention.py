"""How OpenMP's idle threads wait: briefly spinning, then sleeping; at once asleep when the
cores are already busy at start-up.

Why: torch's CPU thread pool on Linux is GNU OpenMP (libgomp), whose waiting threads spin on
a core before they sleep: 300,000 spins, a few milliseconds, unless told otherwise. Two jobs
that each run several threads on a machine with as many cores fight for them, each spinning
on the core the other one needs, and both slow down many times over. Two measures, both changing only how threads wait, never what they compute:

- :func:`spin_briefly` (always): ``GOMP_SPINCOUNT=1000``, the short spin libgomp itself uses
  once a process has more threads than cores, so that a job started on idle cores yields to
  one that joins it later;
- :func:`sleep_if_busy` (when other processes already keep half a core or more busy at
  start-up): ``OMP_WAIT_POLICY=PASSIVE``, no spinning at all.

``python -m tasks.benchmark contention`` measures both (two synthetic-data generators alone and
side by side, with and without each measure; the events are identical in every run). OpenMP reads both variables once,
when torch loads, so ``import tasks`` calls these before torch is imported. Setting
``OMP_WAIT_POLICY`` yourself turns both off (an empty value too, which libgomp reads as unset,
with a warning); setting ``GOMP_SPINCOUNT`` yourself keeps your spin count
(``GOMP_SPINCOUNT=300000`` is libgomp's own wait). Values this module set are marked
(``EP2T_GOMP_SPINCOUNT``) so that a child process that inherits them can tell them from a user's.

Linux only (the load is read from ``/proc/stat``); elsewhere the busy check changes nothing,
and OpenMP runtimes other than libgomp ignore ``GOMP_SPINCOUNT``. This module imports neither
numpy nor torch.
"""
from __future__ import annotations

import os
import sys
import time
from typing import Optional, Tuple

VARIABLE = "OMP_WAIT_POLICY"
SPIN_VARIABLE = "GOMP_SPINCOUNT"
# libgomp's spin count for a process with more threads than cores (ACTIVE policy): long enough
# for back-to-back parallel regions, short enough to give a shared core away within microseconds
SHORT_SPIN = "1000"
# the value this module put in GOMP_SPINCOUNT (inherited by children along with it)
_OURS = "EP2T_GOMP_SPINCOUNT"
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
    if SPIN_VARIABLE not in os.environ or _spin_is_ours():
        # libgomp lets GOMP_SPINCOUNT override PASSIVE's zero spins: a short spin inherited
        # from a parent that ran `import tasks` would otherwise survive here
        os.environ[SPIN_VARIABLE] = os.environ[_OURS] = "0"
    _decision = (f"note: other processes keep {used:.1f} of {os.cpu_count()} cores busy; "
                 f"{VARIABLE}=PASSIVE set so that this job's threads sleep while they wait "
                 f"instead of spinning against the other job (results are unchanged; wall times "
                 f"are not comparable with a run alone; set {VARIABLE} yourself to skip this check)")
    return _decision


def _spin_is_ours() -> bool:
    """Whether ``GOMP_SPINCOUNT`` holds the value this module (here or in a parent) set."""
    return SPIN_VARIABLE in os.environ and os.environ.get(_OURS) == os.environ[SPIN_VARIABLE]


def spin_briefly(torch_loaded: Optional[bool] = None) -> Optional[str]:
    """Set ``GOMP_SPINCOUNT`` to :data:`SHORT_SPIN` for this process and its children, unless
    ``OMP_WAIT_POLICY`` is set (by the user or by :func:`sleep_if_busy`), the user set
    ``GOMP_SPINCOUNT``, or torch is loaded already (too late). Returns the value set, or None."""
    if torch_loaded is None:
        torch_loaded = "torch" in sys.modules
    if torch_loaded or VARIABLE in os.environ or (SPIN_VARIABLE in os.environ and not _spin_is_ours()):
        return None
    os.environ[SPIN_VARIABLE] = os.environ[_OURS] = SHORT_SPIN
    return SHORT_SPIN


def decision() -> Optional[str]:
    """The message of the start-up decision, or None when the variable was not set by it."""
    return _decision


def wait_policy() -> str:
    """How this process's OpenMP threads wait, as recorded beside wall times: the policy
    (``"default"`` when nobody set it), then the spin count when one is set, e.g.
    ``"default, GOMP_SPINCOUNT=1000"`` or ``"PASSIVE, GOMP_SPINCOUNT=0"``."""
    policy = os.environ.get(VARIABLE, "default")
    if SPIN_VARIABLE in os.environ:
        return f"{policy}, {SPIN_VARIABLE}={os.environ[SPIN_VARIABLE]}"
    return policy
