"""``python -m tasks generalisation``: all six (baseline, + EP2T) pairs of Table 3, one table.

Each experiment runs in this process (:func:`tasks.core.experiment.run` on its ``Experiment``)
with the options ``python -m tasks flow|reconstruction|recognition train ...`` would have
(built by ``common.options``, no command line); the rows come back as values, not read back
from disk.

The suite takes hours with three seeds on 2 cores, so it may be interrupted (Ctrl-C or
SIGTERM) and rerun: every experiment resumes from its checkpoints. ``<out>/wall.json``
records each invocation's seconds per experiment, interrupted ones included, and the table's
wall time is their sum up to the invocation that finished the experiment (with the number
of parts), so a resumed suite still reports what its results cost. ``--pairs`` runs a subset
(e.g. ``--pairs flow/cgan,recognition/ncars``), in the suite's order, into the same folders;
its table goes to ``<out>/table.<pairs>.md`` (:func:`table_name`), so that ``<out>/table.md``
is only ever written by a run of all six pairs. Such a run after subsets reads the finished
pairs back from their checkpoints (seconds per seed: every experiment resumes, and the engine
refuses a checkpoint written for another config, seed or data fingerprint) and trains only
what is missing.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import signal
import threading
import time
from pathlib import Path
from typing import Dict, Iterator, List

from tasks.core.checkpoint import read_json
from tasks.experiments.generalisation import common, flow, recognition, reconstruction, seeds
from tasks.experiments.generalisation.seeds import run_seeds

EXPERIMENTS = {"flow": flow, "reconstruction": reconstruction, "recognition": recognition}
PAIRS = [("flow", "evflownet", "synthetic"), ("flow", "cgan", "synthetic"), ("reconstruction", "cgan", "synthetic"),
         ("reconstruction", "bteb", "synthetic"), ("recognition", "est", "ncaltech101"), ("recognition", "est", "ncars")]


def pair_name(pair) -> str:
    """``("recognition", "est", "ncars") -> "recognition/ncars"``; ``flow/evflownet`` etc. for
    the synthetic-data pairs (the model is what tells them apart)."""
    exp, model, dataset = pair
    return f"{exp}/{model if dataset == 'synthetic' else dataset}"


def select_pairs(spec) -> List[tuple]:
    """The pairs named by ``--pairs`` (comma-separated :func:`pair_name` values), in the
    suite's order; all six for ``None``. An unknown name is refused, listing the known ones."""
    if not spec:
        return list(PAIRS)
    names = [n.strip() for n in spec.split(",") if n.strip()]
    known = [pair_name(p) for p in PAIRS]
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise SystemExit(f"--pairs {spec!r}: unknown {bad or 'empty list'}; choose from {','.join(known)}")
    return [p for p in PAIRS if pair_name(p) in names]


def table_name(pairs, chosen: bool) -> str:
    """The table's file name: ``table.md`` for all six pairs, and for a ``--pairs`` subset
    ``table.<names>.md`` (e.g. ``table.flow-cgan+recognition-ncars.md``), so that a subset never
    overwrites the six-pair table with fewer rows."""
    if not chosen:
        return "table.md"
    return "table." + "+".join(pair_name(q).replace("/", "-") for q in pairs) + ".md"


def experiment_args(name: str, **over) -> argparse.Namespace:
    """The options of ``python -m tasks <name> train`` with ``over`` set, built in process."""
    mod = EXPERIMENTS[name]
    return common.options(mod.MODELS, mod.DATASETS, mod.EXTRA_DEFAULTS, **over)


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt meanwhile, so an interrupted part is still recorded."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


class WallLog:
    """``<dest>/wall.json``: per experiment key, the seconds of every invocation that worked on
    it, ``[{"s": seconds, "finished": bool}, ...]`` (see the module docstring)."""

    def __init__(self, dest: Path) -> None:
        self.path = Path(dest) / "wall.json"
        self.parts: Dict[str, List[Dict]] = read_json(self.path, "wall-time log") if self.path.exists() else {}

    def add(self, key: str, seconds: float, finished: bool) -> None:
        self.parts.setdefault(key, []).append({"s": round(seconds, 1), "finished": finished})
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".partial")
        tmp.write_text(json.dumps(self.parts, indent=1))
        tmp.replace(self.path)

    def cost(self, key: str) -> tuple:
        """``(seconds, parts)`` up to and including the first invocation that finished ``key``."""
        parts = self.parts.get(key, [])
        done = next((i for i, p in enumerate(parts) if p["finished"]), len(parts) - 1)
        return sum(p["s"] for p in parts[:done + 1]), done + 1


def run_all(args: argparse.Namespace) -> Dict:
    rows: List[Dict] = []
    walls: List[str] = []
    t0 = time.perf_counter()
    dest = Path(args.out or "runs/generalisation")
    log = WallLog(dest)
    pairs = select_pairs(getattr(args, "pairs", None))  # refuses an unknown name before anything runs
    for exp, model, dataset in pairs:
        t_pair = time.perf_counter()
        a = experiment_args(exp, model=model, dataset=dataset, preset=args.preset, seed=args.seed, seeds=args.seeds, work=Path(args.work),
                            world_seed=args.world_seed, threads=getattr(args, "threads", None),
                            workers=getattr(args, "workers", None),
                            out=Path(args.out) / exp / f"{dataset}-{model}" if args.out else None)
        key = f"{exp}/{model}/{dataset}/{args.preset}/" + (f"seeds {args.seeds}" if args.seeds else f"seed {args.seed}") + f"/world {args.world_seed}"
        over = common.threads_override(a)
        if over:  # another thread count's wall time is not summed with the default's
            key += f"/threads {over['threads']}"
        print(f"\n=== {exp} {model} on {dataset} ===")
        try:
            with _sigterm_as_interrupt():
                rows += run_seeds(EXPERIMENTS[exp].run, a, exp)["rows"]
        except KeyboardInterrupt:
            log.add(key, time.perf_counter() - t_pair, False)
            print(f"\ninterrupted: {exp} {model} on {dataset} after {time.perf_counter() - t_pair:.0f} s (recorded in {log.path}); "
                  "rerun the same command to resume from the checkpoints")
            raise
        now = time.perf_counter() - t_pair
        log.add(key, now, True)
        cost, parts = log.cost(key)
        walls.append(f"| {exp} | {model} | {dataset} | {cost:.0f} | {parts} | {now:.0f} |")
    table = seeds.table(rows) if args.seeds else common.table3(rows)
    table += ("\n\nwall time per experiment (both variants; synthetic data generation included where it was not cached yet; "
              "an experiment resumed after an interruption sums its parts, the interrupted ones included)\n"
              "| experiment | model | dataset | wall s | parts | this invocation s |\n|---|---|---|---|---|---|\n" + "\n".join(walls))
    dest.mkdir(parents=True, exist_ok=True)
    chosen = len(pairs) < len(PAIRS)  # --pairs naming all six is the whole suite
    which = f"training seeds {args.seeds}" if args.seeds else f"seed {args.seed}"
    if chosen:
        which += ", pairs " + ",".join(pair_name(q) for q in pairs)
    written = dest / table_name(pairs, chosen)
    written.write_text(f"generalisation, {args.preset} preset, {which}, world seed {args.world_seed}, {time.perf_counter() - t0:.0f} s\n\n"
                       + table + "\n")
    print(f"\n{'the chosen' if chosen else 'all'} generalisation experiments ({args.preset} preset, {which}, "
          f"{time.perf_counter() - t0:.0f} s):")
    print(table)
    print(f"written: {written}" + (f" (the six-pair {dest / 'table.md'} comes from a run without --pairs; it rereads the "
                                   "finished pairs from their checkpoints)" if chosen else ""))
    return {"rows": rows}


def add_parser(sub) -> None:
    p = sub.add_parser("generalisation", help="train/evaluate all six (baseline, + EP2T) pairs on synthetic data; one table")
    p.add_argument("--preset", choices=common.PRESETS, default="cpu")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--seeds", default=None, help="several training seeds (0,1,2): spread, paired CI and verdict per metric")
    p.add_argument("--world-seed", type=int, default=0, help="the synthetic data's seed")
    p.add_argument("--threads", type=int, default=None,
                   help=f"torch threads per variant on a CPU (default {common.VARIANT_THREADS}, whatever the core count)")
    p.add_argument("--workers", type=int, default=None,
                   help="variants side by side (default: as many as the cores hold at --threads each, at most 2)")
    p.add_argument("--pairs", default=None, help="a subset, comma-separated, in the suite's order: " + ",".join(pair_name(q) for q in PAIRS))
    p.add_argument("--out", default=None)
    p.add_argument("--work", type=Path, default=Path("runs/data"))
    p.set_defaults(fn=run_all)
