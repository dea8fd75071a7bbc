"""Speed and memory benchmarks: reference and candidate in one process, ratios printed.

    python -m tasks.benchmark tensorize      # ep2t vs tonic, count image and voxel grid
    python -m tasks.benchmark ep2t           # EP2T fast path vs dense reference
    python -m tasks.benchmark synth          # event simulator throughput
    python -m tasks.benchmark frustum        # E2P frustum selection vs projection
    python -m tasks.benchmark gpu            # on a CUDA machine: CUDA tests, EP2T at B=1/8, bf16 steps
    python -m tasks.benchmark worlds --seeds 0-9   # synthetic registration worlds: queries, oracle, floor, ceiling
    python -m tasks.benchmark speeds --seeds 0-9   # flow / reconstruction sequences: image speed per world, drawn vs timed
    python -m tasks.benchmark contention     # two jobs on the same cores: libgomp's spin vs the short spin
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import List

from tasks.core.commands import add_commands


def main(argv: List[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tasks.benchmark", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="which", required=True)
    # every module of this folder with an add_parser is a benchmark
    add_commands(sub, Path(__file__).resolve().parent)
    args = parser.parse_args(argv)
    args.fn(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
