"""Progress for long work: a tqdm bar on a terminal, plain lines in a log.

tqdm switches itself off when stderr is not a terminal (``disable=None``), which left
minutes of data generation or training silent in CI logs and batch jobs. :func:`progress`
keeps the bar on a terminal and otherwise prints one plain line to stderr at most every
``interval`` seconds (and once at the end)::

    registration: 120/480 step (25%), 95 s elapsed, 1.26 step/s, about 286 s left

The returned object has the part of tqdm's interface the project uses: ``update(n)``,
``set_postfix(**kw)``, ``close()``, ``n``, ``total`` and use as a context manager.
"""
from __future__ import annotations

import os
import sys
import time
from typing import Any, Optional

from tqdm import tqdm

# seconds between plain lines; EP2T_PROGRESS_INTERVAL overrides it (the tests use a small one)
DEFAULT_INTERVAL = 30.0


class PlainProgress:
    """tqdm-like counter that writes a plain status line every ``interval`` seconds."""

    def __init__(self, total: Optional[float], desc: str, unit: str = "it", initial: float = 0,
                 interval: Optional[float] = None, stream=None, fmt: str = "{:g}") -> None:
        self.total, self.desc, self.unit, self.n = total, desc, unit, initial
        self.interval = float(os.environ.get("EP2T_PROGRESS_INTERVAL", DEFAULT_INTERVAL)) if interval is None else interval
        self.stream = stream if stream is not None else sys.stderr
        self.fmt = fmt
        self._start = self._last = time.monotonic()
        self._initial = initial
        self._postfix = ""
        self._closed = False

    def line(self) -> str:
        el = time.monotonic() - self._start
        done = self.fmt.format(self.n)
        rate = (self.n - self._initial) / el if el > 0 else 0.0
        parts = [f"{self.desc}: {done}/{self.fmt.format(self.total)} {self.unit}" if self.total else f"{self.desc}: {done} {self.unit}"]
        if self.total:
            parts[0] += f" ({100.0 * self.n / self.total:.0f}%)"
        parts.append(f"{el:.0f} s elapsed")
        parts.append(f"{rate:.3g} {self.unit}/s")
        if self.total and rate > 0 and self.n < self.total:
            parts.append(f"about {(self.total - self.n) / rate:.0f} s left")
        if self._postfix:
            parts.append(self._postfix)
        return ", ".join(parts)

    def _emit(self) -> None:
        print(self.line(), file=self.stream, flush=True)
        self._last = time.monotonic()

    def update(self, n: float = 1) -> None:
        self.n += n
        if time.monotonic() - self._last >= self.interval:
            self._emit()

    def set_postfix(self, **kw: Any) -> None:
        self._postfix = " ".join(f"{k}={v}" for k, v in kw.items())

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._emit()

    def __enter__(self) -> "PlainProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def progress(total: Optional[float], desc: str, unit: str = "it", initial: float = 0, disable: bool = False,
             leave: bool = True, bar_format: Optional[str] = None, fmt: str = "{:g}"):
    """A tqdm bar when stderr is a terminal, else a :class:`PlainProgress` (``disable``: neither)."""
    if disable:
        return tqdm(total=total, disable=True)
    if sys.stderr.isatty():
        return tqdm(total=total, initial=initial, desc=desc, unit=unit, leave=leave, bar_format=bar_format)
    return PlainProgress(total, desc, unit, initial, fmt=fmt)
