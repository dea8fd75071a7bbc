"""Argument types with domains for the command lines: a bad value stops the parser (one line,
before any work), naming the flag's expected domain; :func:`check_override` does the same for
the fields of a ``--config`` file."""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, Dict


def _number(text: str, kind: type, domain: str):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'} ({domain})") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not finite ({domain})")
    return value


def _bounded(kind: type, low: float, strict: bool, what: str):
    """An argument type: a ``kind`` number above ``low`` (``strict``) or at least ``low``."""
    domain = f"expected {what}"

    def parse(text: str):
        v = _number(text, kind, domain)
        if v < low or (strict and v == low):
            why = f"not above {low:g}" if strict else ("negative" if low == 0 else f"below {low:g}")
            raise argparse.ArgumentTypeError(f"{v:g} is {why} ({domain})")
        return v

    return parse


positive_int = _bounded(int, 1, False, "an integer >= 1")  # epochs, batch sizes, workers, window sizes
nonnegative_int = _bounded(int, 0, False, "an integer >= 0")  # seeds; 0 as "off" where a flag documents it
positive_float = _bounded(float, 0, True, "a number > 0")  # durations, sizes
nonnegative_float = _bounded(float, 0, False, "a number >= 0")  # filters whose 0 means off


def fraction(text: str) -> float:
    """A number in [0, 1] (shares)."""
    v = _number(text, float, "expected a share in [0, 1]")
    if not 0 <= v <= 1:
        raise argparse.ArgumentTypeError(f"{v:g} is outside [0, 1] (expected a share)")
    return v


def check_override(where: str, default: Any, value: Any, annotation: str = "") -> None:
    """A config override must have its field's type; a field whose preset value is a positive
    count or size (epochs, batch, crop, input size, ...) takes only positive integers. A field
    declared loosely (``annotation`` naming object, Any, Optional or Union) is left to its
    dataclass's own checks."""
    if any(w in str(annotation) for w in ("object", "Any", "Optional", "Union", "None", "|")):
        return
    def kind(x):
        return "bool" if isinstance(x, bool) else "int" if isinstance(x, int) else "number" if isinstance(x, float) else \
            "str" if isinstance(x, str) else "list" if isinstance(x, (list, tuple)) else type(x).__name__

    want, got = kind(default), kind(value)
    if default is None or want == got or (want == "number" and got == "int"):
        if want == "int" and default > 0 and value < 1:
            raise SystemExit(f"{where} is {value}; expected a positive integer (the preset has {default})")
        if want == "number" and not math.isfinite(value):
            raise SystemExit(f"{where} is {value}; expected a finite number")
        return
    raise SystemExit(f"{where} is {value!r} ({got}); expected {'an' if want == 'int' else 'a'} {want} like the preset's {default!r}")


def read_json_object(path: Path, flag: str, what: str) -> Dict[str, Any]:
    """The JSON object in ``path``, given as ``flag``, or a one-line error naming the flag and the
    problem (missing file, not JSON, not an object of ``what``)."""
    path = Path(path)
    if not path.is_file():
        raise SystemExit(f"{flag} {path}: file not found")
    try:
        obj = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SystemExit(f"{flag} {path}: not valid JSON ({e})") from None
    if not isinstance(obj, dict):
        raise SystemExit(f"{flag} {path}: expected a JSON object of {what}")
    return obj
