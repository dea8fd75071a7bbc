"""glibc's ``malloc`` told to keep freed blocks for reuse instead of handing them back to the OS.

Why: the project's processes allocate and free large short-lived arrays at a high rate. A
346x260 render makes about twenty tensors of 0.4 to 4.3 MB (rays, slab terms, texture waves)
and frees them when it returns; glibc serves such blocks with fresh ``mmap`` calls (above its
mmap threshold) or hands the top of its heap back to the OS (above its trim threshold), so
the next render touches new pages, each of which the kernel must fault in and zero: about
2,000 page faults and 5-9 ms of system time per render of about 50 ms on a 2-core CPU. With
the mmap threshold at its maximum (32 MiB on 64-bit glibc) and the trim threshold out of
reach, freed blocks stay in the heap and the next render reuses them (a few dozen faults per
render at most; ``python -m tasks.benchmark synth`` prints both).

Nothing computed changes: where a block lies changes no arithmetic (torch aligns every block
to 64 bytes either way), so renders and training steps give the same bits. What changes is
that a process keeps the memory of its peak until it ends instead of returning it while it
runs. :func:`keep_freed_memory` is applied by the project's own processes (``python -m
tasks``, its sequence and variant workers); code importing ``tasks`` as a library is left as
it is unless it calls it. ``EP2T_MALLOC_DEFAULTS=1`` leaves glibc's defaults everywhere.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

# mallopt() parameters (glibc's malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
# the largest mmap threshold glibc accepts on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX: 4 MiB * sizeof(long))
MMAP_THRESHOLD_MAX = 32 * 1024 * 1024
TRIM_THRESHOLD = 2**31 - 1  # the largest int: the heap's top is never handed back

_applied = [False]


def keep_freed_memory() -> bool:
    """Set glibc's mmap and trim thresholds as above, once per process; returns whether they are
    set (``False`` off glibc, e.g. on macOS, Windows or musl, or with ``EP2T_MALLOC_DEFAULTS=1``)."""
    if _applied[0]:
        return True
    if os.environ.get("EP2T_MALLOC_DEFAULTS") == "1" or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # no C library of that name, or one without mallopt (musl)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # mallopt returns 1 on success; setting either threshold also turns off glibc's dynamic
    # raising of the mmap threshold, hence both
    ok = mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX) == 1 and mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    _applied[0] = ok
    return ok
