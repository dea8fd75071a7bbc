"""One CPU instruction set for numpy's and torch's kernels, so that results are bit-identical
on every x86-64 machine with AVX2.

Why: numpy and torch choose their elementwise and BLAS kernels at run time from the CPU.
On an AVX-512 machine numpy's float64 ``log``/``sin``/``cos`` run AVX-512 loops and torch's
vectorised ``sin``/``tanh`` split their work into 16-lane blocks instead of 8, so some
values come out one bit off the AVX2 machine's. The event simulator turns such a bit into
different events: world 0's six E2P flights (data v7), generated from the same code and seed, had the
same event counts but a different SHA-1 for every flight on an AVX-512 machine (data
fingerprint ``9fe79b68c8cc``) than on AVX2 machines (``27002c059176``). Capping both
libraries at AVX2 (:data:`PINNED_ENV`) on the AVX-512 machine reproduced ``27002c059176``.
The caps matter for training on an AVX2 machine too: there MKL still picks its own code path,
and unpinned, one product of EP2T's weight head came out in other bits (``MKL_CBWR`` alone
restored them); pinned, an AVX2 and an AVX-512 machine train the registration rows bit for bit
alike (``python -m tasks kernel-trace`` checks one training step).

The caps are environment variables that the libraries read once, when they are loaded, so
they must be set before ``numpy`` or ``torch`` is imported: :func:`pin_process` does it, and
``import tasks`` calls it first thing (so ``python -m tasks ...`` and the test suite run
pinned). A process that imported numpy or torch before ``tasks`` is not pinned;
:func:`tasks.synthetic.cli.run_preset` then generates its data in a pinned child process.

Set ``EP2T_NATIVE_CPU=1`` to keep the machine's own instruction set (faster kernels on some
CPUs, data and training bits then match only machines of the same kind). Machines
that are not x86-64 with AVX2 and FMA (ARM, old x86) cannot be pinned: their data may differ
in the last bits from the published worlds, and the data fingerprint says so. This module
imports neither numpy nor torch until :func:`state` is called.
"""
from __future__ import annotations

import os
import platform
import sys
from typing import Dict, Optional

# numpy's dispatch targets above AVX2 (names of numpy >= 1.22; names a numpy build does not
# know or the CPU does not have are ignored)
_NUMPY_ABOVE_AVX2 = ("X86_V4 AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL "
                     "AVX512_ICL AVX512_SPR AVX512FP16")

PINNED_ENV: Dict[str, str] = {
    "ATEN_CPU_CAPABILITY": "avx2",                # torch's own kernels (elementwise, reductions)
    "NPY_DISABLE_CPU_FEATURES": _NUMPY_ABOVE_AVX2,  # numpy's dispatched loops
    "OPENBLAS_CORETYPE": "Haswell",               # numpy's BLAS (matmul of poses, flow)
    "MKL_CBWR": "AVX2",                           # torch's BLAS: MKL's bitwise-reproducible mode
    "ONEDNN_MAX_CPU_ISA": "AVX2",                 # torch's CPU convolutions
}
OPT_OUT = "EP2T_NATIVE_CPU"
_CHILD = "EP2T_PINNED_CHILD"  # set in a child started by run_preset (no second child from it)


def opted_out() -> bool:
    """Whether the user asked for the machine's own instruction set (``EP2T_NATIVE_CPU=1``)."""
    return os.environ.get(OPT_OUT, "").strip().lower() not in ("", "0", "false", "no")


def cpu_flags() -> Optional[set]:
    """The CPU's feature flags from ``/proc/cpuinfo`` (Linux), or None where unreadable."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        return None
    return None


def pinnable() -> bool:
    """Whether this machine can run the pinned kernels: x86-64 with AVX2 and FMA (checked on
    Linux; elsewhere the flags are not read and nothing is pinned)."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    flags = cpu_flags()
    return flags is not None and {"avx2", "fma"} <= flags


def pin_process() -> bool:
    """Set :data:`PINNED_ENV` in ``os.environ`` for this process and its children.

    Only takes effect before numpy and torch are loaded; does nothing on a machine that is not
    :func:`pinnable` or when the user opted out. A variable the user set already is kept.
    Returns whether the variables were set now (False when too late, opted out or not pinnable)."""
    if opted_out() or not pinnable() or "numpy" in sys.modules or "torch" in sys.modules:
        return False
    for key, value in PINNED_ENV.items():
        os.environ.setdefault(key, value)
    return True


def child_env() -> Dict[str, str]:
    """The environment of a pinned child process: this one's, with :data:`PINNED_ENV` forced."""
    env = dict(os.environ)
    env.update(PINNED_ENV)
    env[_CHILD] = "1"
    return env


def in_pinned_child() -> bool:
    """Whether this process was started by :func:`child_env`'s caller as a pinned child."""
    return os.environ.get(_CHILD) == "1"


def numpy_targets():
    """numpy's dispatch targets that are active in this process (e.g. ``['X86_V3']``)."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:  # numpy 1.x
        from numpy.core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    return [t for t in __cpu_dispatch__ if __cpu_features__.get(t)]


def state() -> Dict:
    """What this process runs: torch's CPU capability, numpy's active dispatch targets, the
    BLAS/DNN caps in the environment and whether all of it is the pinned set (``pinned``)."""
    import torch
    capability = torch.backends.cpu.get_cpu_capability()
    targets = numpy_targets()
    numpy_ok = not any("512" in t or t == "X86_V4" for t in targets)
    # the BLAS/DNN libraries report no dispatch state: their caps are checked in the environment
    env_ok = all(os.environ.get(k) == PINNED_ENV[k] for k in ("OPENBLAS_CORETYPE", "MKL_CBWR", "ONEDNN_MAX_CPU_ISA"))
    return {"torch_cpu_capability": capability, "numpy_dispatch": targets,
            "pinned": capability == "AVX2" and numpy_ok and env_ok, "native_requested": opted_out()}


def is_pinned() -> bool:
    """Whether numpy and torch in this process run the pinned (AVX2) kernels."""
    return bool(state()["pinned"])


def describe(st: Optional[Dict] = None) -> str:
    """One phrase for a summary line, e.g. ``CPU kernels AVX2 (pinned)``."""
    st = st or state()
    return f"CPU kernels {st['torch_cpu_capability']}" + (" (pinned)" if st["pinned"] else " (not pinned: bits match only this instruction set)")
