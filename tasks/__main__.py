"""``python -m tasks <command>``: the experiments and tools of the project.

Commands are added as the experiments land; ``python -m tasks --help`` lists them.
"""
from __future__ import annotations

import argparse
import sys
from typing import List, Optional


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tasks", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("benchmark", help="speed and memory benchmarks (same as python -m tasks.benchmark)")
    bench.add_argument("rest", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    if args.command == "benchmark":
        from .benchmark import main as bench_main

        return bench_main(args.rest)
    return 2


if __name__ == "__main__":
    sys.exit(main())
