"""Experiments, dataset readers, the synthetic event world, benchmarks and CLIs."""
# First, before anything loads numpy or torch: one CPU instruction set for their kernels, so
# that synthetic data and training give the same bits on every x86-64 machine (see tasks.isa).
from .isa import pin_process as _pin_process

_pin_process()
