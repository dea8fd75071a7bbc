"""``python -m tasks <command>``: the experiments and tools of the project.

    python -m tasks registration                           # E2P registration benchmark (LCD rows): the README's main job
    python -m tasks flow train --model evflownet           # optical flow, baseline vs + EP2T
    python -m tasks reconstruction train --model cgan      # event-to-image reconstruction
    python -m tasks recognition train --dataset ncaltech101  # EST object recognition
    python -m tasks generalisation                         # all six (baseline, + EP2T) pairs, one table
    python -m tasks tune flow --set dt_weight=true,false   # choose a preset setting on the validation split
    python -m tasks demo                                   # one synthetic second end to end (figures)
    python -m tasks synth --preset e2p --out data/e2p      # synthetic data
    python -m tasks e2p-build --data data/e2p --out data/e2p_cache   # E2P caches
    python -m tasks benchmark tensorize                    # = python -m tasks.benchmark ...
    python -m tasks kernel-trace --out trace.json          # per-operation SHA-1s of one training step (machine A/B)
    python -m tasks power runs/registration/DIR            # seeds / test samples needed for the paper's effects
    python -m tasks report                                 # every generated document (docs/results.md, ...) from results/
"""
from __future__ import annotations

import argparse
import sys
from typing import List, Optional

from tasks.core.commands import add_commands


def build_parser() -> argparse.ArgumentParser:
    """The command line of every ``python -m tasks`` command (parsing only: no work)."""
    parser = argparse.ArgumentParser(prog="python -m tasks", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("benchmark", help="speed and memory benchmarks (same as python -m tasks.benchmark)")
    bench.add_argument("rest", nargs=argparse.REMAINDER)
    bench.set_defaults(fn=None)
    # every module under tasks/ (benchmarks apart) with an add_parser is a command
    add_commands(sub, exclude=("benchmarks",))
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    from tasks.runtime.contention import decision
    from tasks.runtime.malloc import keep_freed_memory

    keep_freed_memory()  # freed blocks are reused, not faulted in afresh (tasks.runtime.malloc): the same results, faster

    if decision():  # said once, before the work, so that a slow run's cause is on screen
        print(decision(), file=sys.stderr)
    if args.command == "benchmark":
        from tasks.benchmarks.cli import main as bench_main

        return bench_main(args.rest)
    from tasks.core.checkpoint import CheckpointError

    try:
        args.fn(args)
    except CheckpointError as e:  # a damaged state file: its message says which and how to recover
        raise SystemExit(str(e)) from None
    return 0


def cli(argv: Optional[List[str]] = None) -> int:
    """The shell's entry point: :func:`main`, with a bad input's error (``ValueError``,
    ``FileNotFoundError``, ``KeyError``) printed as one line, without the traceback, unless
    ``--debug`` is given (anywhere on the command line)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    try:
        return main(argv)
    except (ValueError, FileNotFoundError, KeyError) as e:
        if debug:
            raise
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"python -m tasks: error: {msg} (--debug shows where)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli())
