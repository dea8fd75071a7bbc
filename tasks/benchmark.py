"""``python -m tasks.benchmark ...``: the benchmarks' command line (they live in ``tasks.benchmarks``)."""
import sys

from tasks.benchmarks.cli import main

if __name__ == "__main__":
    sys.exit(main())
