"""Experiments, dataset readers, the synthetic event world, benchmarks and CLIs."""
