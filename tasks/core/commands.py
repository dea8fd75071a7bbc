"""Commands register themselves: a module that defines a top-level ``add_parser(sub)`` is a
command of the command line that owns its folder.

``python -m tasks`` takes every such module under ``tasks/`` except ``tasks/benchmarks/``;
``python -m tasks.benchmark`` takes those under ``tasks/benchmarks/``. Adding an experiment
means writing its module with an ``add_parser``; no list is edited. Modules are found by
reading their source (nothing is imported to look), then imported in path order.
"""
from __future__ import annotations

import importlib
import re
from pathlib import Path
from typing import Iterable, List

__all__ = ["command_modules", "add_commands"]

TASKS = Path(__file__).resolve().parents[1]
_DEFINES = re.compile(r"^def add_parser\(", re.M)


def command_modules(folder: Path = TASKS, exclude: Iterable[str] = ()) -> List[str]:
    """Dotted names of the modules under ``folder`` (a folder of the ``tasks`` package) that
    define ``add_parser``, in path order; ``exclude``: sub-folders of ``folder`` left out."""
    skip = [folder / e for e in exclude]
    base = next(p for p in (folder, *folder.parents) if p.name == "tasks").parent  # the folder holding tasks/
    found = []
    for path in sorted(folder.rglob("*.py")):
        if any(s in path.parents for s in skip) or not _DEFINES.search(path.read_text(encoding="utf-8")):
            continue
        rel = path.relative_to(base).with_suffix("")
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        found.append(".".join(parts))
    return found


def add_commands(sub, folder: Path = TASKS, exclude: Iterable[str] = ()) -> List[str]:
    """Call every command module's ``add_parser(sub)``; returns the modules' names."""
    names = command_modules(folder, exclude)
    for name in names:
        importlib.import_module(name).add_parser(sub)
    return names
