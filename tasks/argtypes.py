"""Argument types with domains for the command lines: a bad value stops the parser (one line,
before any work), naming the flag's expected domain."""
from __future__ import annotations

import argparse
import math


def _number(text: str, kind: type, domain: str):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'} ({domain})") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not finite ({domain})")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1 (epochs, batch sizes, workers, window sizes)."""
    v = _number(text, int, "expected an integer >= 1")
    if v < 1:
        raise argparse.ArgumentTypeError(f"{v} is below 1 (expected an integer >= 1)")
    return v


def nonnegative_int(text: str) -> int:
    """An integer >= 0 (seeds; 0 as "off" where a flag documents it)."""
    v = _number(text, int, "expected an integer >= 0")
    if v < 0:
        raise argparse.ArgumentTypeError(f"{v} is negative (expected an integer >= 0)")
    return v


def positive_float(text: str) -> float:
    """A finite number > 0 (durations, sizes)."""
    v = _number(text, float, "expected a number > 0")
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{v:g} is not above 0 (expected a number > 0)")
    return v


def nonnegative_float(text: str) -> float:
    """A finite number >= 0 (filters whose 0 means off)."""
    v = _number(text, float, "expected a number >= 0")
    if v < 0:
        raise argparse.ArgumentTypeError(f"{v:g} is negative (expected a number >= 0)")
    return v


def fraction(text: str) -> float:
    """A number in [0, 1] (shares)."""
    v = _number(text, float, "expected a share in [0, 1]")
    if not 0 <= v <= 1:
        raise argparse.ArgumentTypeError(f"{v:g} is outside [0, 1] (expected a share)")
    return v
