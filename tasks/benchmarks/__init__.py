"""Speed and memory benchmarks (``python -m tasks.benchmark ...``)."""
