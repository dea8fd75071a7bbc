"""Experiments, dataset readers, the synthetic event world, benchmarks and CLIs."""
# First, before anything loads numpy or torch: one CPU instruction set for their kernels, so
# that synthetic data and training give the same bits on every x86-64 machine (see tasks.isa),
# and, when other jobs already keep the cores busy, OpenMP threads that sleep while they wait
# (see tasks.contention; OpenMP reads its policy once, when torch loads).
from .contention import sleep_if_busy as _sleep_if_busy
from .isa import pin_process as _pin_process

_pin_process()
_sleep_if_busy()
