"""``python -m tasks.benchmark contention``: two jobs on the same cores, before and after the
short OpenMP spin (:mod:`tasks.runtime.contention`).

Each job is the e2p generator (``python -m tasks synth --preset e2p``), a child process that
renders on 2 torch threads. The runs, in this order:

- alone, ``libgomp spin``: ``GOMP_SPINCOUNT=300000``, libgomp's own wait when nothing is set,
  as before the short spin existed;
- alone, ``short spin``: the environment as ``import tasks`` leaves it on idle cores
  (``GOMP_SPINCOUNT=1000``);
- (the two alone runs repeated ``--repeats`` times, interleaved, so that a slow period of the
  host hits both);
- side by side, ``before``: the first job with libgomp's spin, the second started ``--stagger``
  seconds later with ``OMP_WAIT_POLICY=PASSIVE`` (what the busy check gives it);
- side by side, ``after``: both with the environment ``import tasks`` chooses (the first: short
  spin; the second: PASSIVE, by the busy check).

It prints each run's wall time, each pair's finish against the two alone runs back to back,
and whether every run wrote the same events (the wait policy must never change results).
Run it alone on the machine: the point is the two jobs' fight for the cores.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from statistics import mean
from typing import Dict, List, Optional, Tuple

from tasks.runtime import contention
from tasks.benchmarks.timing import format_table

ROOT = Path(__file__).resolve().parents[2]
_WAIT_VARS = (contention.VARIABLE, contention.SPIN_VARIABLE, contention._OURS)


# libgomp's spin count when neither OMP_WAIT_POLICY nor GOMP_SPINCOUNT is set
LIBGOMP_SPIN = "300000"


def job_env(setting: Optional[str]) -> Dict[str, str]:
    """This process's environment without the wait variables this process inherited or set,
    then one setting: ``"libgomp"`` (``GOMP_SPINCOUNT=300000``: libgomp's own wait, which
    ``import tasks`` keeps as the user's), ``"PASSIVE"`` (``OMP_WAIT_POLICY=PASSIVE``) or None
    (whatever the child's ``import tasks`` decides)."""
    env = {k: v for k, v in os.environ.items() if k not in _WAIT_VARS}
    if setting == "libgomp":
        env[contention.SPIN_VARIABLE] = LIBGOMP_SPIN
    elif setting == "PASSIVE":
        env[contention.VARIABLE] = "PASSIVE"
    elif setting is not None:
        raise ValueError(f"unknown wait setting {setting!r}: use 'libgomp', 'PASSIVE' or None")
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _start(out: Path, setting: Optional[str], duration: float, tiny: bool) -> Tuple[subprocess.Popen, float]:
    cmd = [sys.executable, "-m", "tasks", "synth", "--preset", "e2p", "--out", str(out)]
    cmd += ["--tiny"] if tiny else ["--duration", str(duration)]
    log = open(out.with_suffix(".log"), "w")
    proc = subprocess.Popen(cmd, env=job_env(setting), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    log.close()
    return proc, time.perf_counter()


def _finish(proc: subprocess.Popen, t0: float, out: Path) -> float:
    if proc.wait() != 0:
        raise SystemExit(f"contention benchmark: a generator failed (exit code {proc.returncode}); "
                         f"its output is in {out.with_suffix('.log')}")
    return time.perf_counter() - t0


def events_digest(out: Path) -> str:
    """The SHA-1s of every sequence's events in a generator's manifest, joined."""
    manifest = json.loads((out / "manifest.json").read_text())
    return " ".join(seq["events_sha1"] for seq in manifest["sequences"].values())


def pair_summary(first_s: float, second_s: float, stagger_s: float, alone_s: float) -> Dict[str, float]:
    """A side-by-side pair's finish (the later of the two, from the first job's start) and
    its ratio to running the two one after the other (``2 * alone_s``)."""
    finish = max(first_s, stagger_s + second_s)
    return {"finish_s": finish, "vs_back_to_back": finish / (2.0 * alone_s)}


def bench_contention(args: argparse.Namespace) -> List[Dict[str, object]]:
    rows: List[Dict[str, object]] = []
    digests = set()
    alone: Dict[str, List[float]] = {"libgomp spin": [], "short spin": []}
    with tempfile.TemporaryDirectory(prefix="ep2t-contention-") as tmp:
        tmp_dir = Path(tmp)

        def run_alone(label: str, setting: Optional[str], i: int) -> None:
            out = tmp_dir / f"alone-{label.replace(' ', '-')}-{i}"
            proc, t0 = _start(out, setting, args.duration, args.tiny)
            wall = _finish(proc, t0, out)
            alone[label].append(wall)
            digests.add(events_digest(out))
            rows.append({"run": f"alone, {label} ({i + 1})", "job": "-", "wall s": f"{wall:.1f}", "finish s": "-",
                         "finish / back to back": "-"})

        for i in range(args.repeats):
            run_alone("libgomp spin", "libgomp", i)
            run_alone("short spin", None, i)
        for label, (first_setting, second_setting), ref in (("before", ("libgomp", "PASSIVE"), "libgomp spin"),
                                                          ("after", (None, None), "short spin")):
            out_a, out_b = tmp_dir / f"pair-{label}-a", tmp_dir / f"pair-{label}-b"
            proc_a, t_a = _start(out_a, first_setting, args.duration, args.tiny)
            time.sleep(args.stagger)
            proc_b, t_b = _start(out_b, second_setting, args.duration, args.tiny)
            wall_b = _finish(proc_b, t_b, out_b)
            wall_a = _finish(proc_a, t_a, out_a)
            digests.update((events_digest(out_a), events_digest(out_b)))
            summary = pair_summary(wall_a, wall_b, t_b - t_a, mean(alone[ref]))
            for job, wall in (("first", wall_a), ("second", wall_b)):
                rows.append({"run": f"side by side, {label}", "job": job, "wall s": f"{wall:.1f}",
                             "finish s": f"{summary['finish_s']:.1f}" if job == "first" else "",
                             "finish / back to back": f"{summary['vs_back_to_back']:.2f}" if job == "first" else ""})
    size = "--tiny" if args.tiny else f"{args.duration:g} s flights"
    print(f"contention benchmark: e2p generator ({size}) on {os.cpu_count()} cores; the second job of a pair "
          f"starts {args.stagger:g} s after the first; back to back = twice the mean alone time of the first "
          f"job's setting; alone means: libgomp spin {mean(alone['libgomp spin']):.1f} s, "
          f"short spin {mean(alone['short spin']):.1f} s")
    print(format_table(rows, list(rows[0].keys())))
    print(f"events identical in all {2 * args.repeats + 4} runs: {'yes' if len(digests) == 1 else 'NO'}")
    if len(digests) != 1:
        raise SystemExit("contention benchmark: the wait policy changed the generated events")
    return rows


def add_parser(sub) -> None:
    p = sub.add_parser("contention", help="two jobs on the same cores: libgomp's spin vs the short spin")
    p.add_argument("--duration", type=float, default=1.0, help="seconds per flight (default 1)")
    p.add_argument("--tiny", action="store_true", help="the generator's seconds-long miniature (a smoke run)")
    p.add_argument("--repeats", type=int, default=2, help="alone runs per setting (default 2)")
    p.add_argument("--stagger", type=float, default=5.0, help="seconds between the two starts of a pair (default 5)")
    p.set_defaults(fn=bench_contention)
