"""Experiments, dataset readers, the synthetic event world, benchmarks and CLIs."""
# First, before anything loads numpy or torch: one CPU instruction set for their kernels, so
# that synthetic data and training give the same bits on every x86-64 machine (see tasks.runtime.isa),
# and OpenMP threads that spin only briefly while they wait, not at all when other jobs already
# keep the cores busy (see tasks.runtime.contention; OpenMP reads both once, when torch loads).
from tasks.runtime.contention import sleep_if_busy as _sleep_if_busy
from tasks.runtime.contention import spin_briefly as _spin_briefly
from tasks.runtime.isa import pin_process as _pin_process

_pin_process()
_sleep_if_busy()
_spin_briefly()  # after the busy check: a PASSIVE policy needs no spin count
