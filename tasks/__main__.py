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
    python -m tasks evidence table                         # docs/evidence.md from results/evidence/*.json.gz
"""
from __future__ import annotations

import argparse
import sys
from typing import List, Optional


def build_parser() -> argparse.ArgumentParser:
    """The command line of every ``python -m tasks`` command (parsing only: no work)."""
    parser = argparse.ArgumentParser(prog="python -m tasks", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("benchmark", help="speed and memory benchmarks (same as python -m tasks.benchmark)")
    bench.add_argument("rest", nargs=argparse.REMAINDER)
    bench.set_defaults(fn=None)
    from .data.cli import add_parser as add_e2p
    from .generalisation.flow import add_parser as add_flow
    from .generalisation.recognition import add_parser as add_recognition
    from .generalisation.reconstruction import add_parser as add_reconstruction
    from .generalisation.suite import add_parser as add_generalisation
    from .generalisation.tune import add_parser as add_tune
    from .demo import add_parser as add_demo
    from .kernel_trace import add_parser as add_kernel_trace
    from .power import add_parser as add_power
    from .evidence import add_parser as add_evidence
    from .registration import add_parser as add_registration
    from .synthetic.cli import add_parser as add_synth

    add_synth(sub)
    add_demo(sub)
    add_e2p(sub)
    add_registration(sub)
    add_flow(sub)
    add_reconstruction(sub)
    add_recognition(sub)
    add_generalisation(sub)
    add_tune(sub)
    add_kernel_trace(sub)
    add_power(sub)
    add_evidence(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    from .contention import decision
    from .malloc import keep_freed_memory

    keep_freed_memory()  # freed blocks are reused, not faulted in afresh (tasks.malloc): the same results, faster

    if decision():  # said once, before the work, so that a slow run's cause is on screen
        print(decision(), file=sys.stderr)
    if args.command == "benchmark":
        from .benchmark import main as bench_main

        return bench_main(args.rest)
    from .checkpoint import CheckpointError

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
