"""In-process timing and memory helpers shared by the benchmarks: medians after a warm-up, device-synchronised."""
from __future__ import annotations

import gc
import statistics
import threading
import time
from typing import Callable, Dict, List

import torch


def _sync(device: torch.device | None) -> None:
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize(device)


def median_time(fn: Callable[[], object], repeats: int = 5, warmup: int = 1, device: torch.device | None = None) -> float:
    """Median wall time of ``fn()`` in seconds after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    _sync(device)
    times: List[float] = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096


class _RssSampler:
    """Samples the process RSS in a thread; ``peak`` is the largest value seen."""

    def __init__(self, period: float = 0.002) -> None:
        self.period, self.peak, self._stop = period, _rss_bytes(), threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            time.sleep(self.period)

    def __enter__(self) -> "_RssSampler":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes())


def peak_memory(fn: Callable[[], object], device: torch.device | None = None) -> int:
    """Peak memory increase in bytes during one call of ``fn()``.

    CUDA: ``torch.cuda.max_memory_allocated`` above the allocation before the call.
    CPU: peak RSS (sampled every 2 ms, plus the final value) above the RSS before the
    call, with freed memory given back first so earlier calls do not hide the peak.
    """
    gc.collect()
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        fn()
        torch.cuda.synchronize(device)
        return torch.cuda.max_memory_allocated(device) - base
    try:  # return freed heap pages to the OS so the baseline RSS is honest
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except OSError:
        pass
    base = _rss_bytes()
    with _RssSampler() as s:
        fn()
    return max(0, s.peak - base)


def format_table(rows: List[Dict[str, object]], columns: List[str]) -> str:
    """A fixed-width text table of ``rows`` (dicts) in ``columns`` order."""
    cells = [[str(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) if cells else len(c) for i, c in enumerate(columns)]
    line = "  ".join(c.ljust(w) for c, w in zip(columns, widths))
    sep = "  ".join("-" * w for w in widths)
    body = ["  ".join(v.rjust(w) for v, w in zip(row, widths)) for row in cells]
    return "\n".join([line, sep, *body])
