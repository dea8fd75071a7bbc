"""What a result file (a benchmark's, a diagnostic's) records besides its figures: the commit,
the machine and the library's source digest (so that a report can tell a current figure from a
stale one)."""
from __future__ import annotations

import ast
import hashlib
import platform
import subprocess
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]

__all__ = ["ep2t_digest", "provenance"]


def _code_of(source: str) -> str:
    """A module's code without its comments and docstrings (a documentation edit keeps a figure current)."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant) \
                and isinstance(body[0].value.value, str):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree)


def ep2t_digest(root: Path = ROOT) -> str:
    """SHA-1 (12 hex digits) of the library's code, ``ep2t/*.py`` in name order without comments
    and docstrings: a figure recorded with another digest was measured on other code."""
    h = hashlib.sha1()
    for path in sorted((root / "ep2t").glob("*.py")):
        h.update(path.name.encode() + b"\n" + _code_of(path.read_text(encoding="utf-8")).encode())
    return h.hexdigest()[:12]


def provenance(device: str) -> dict:
    """``commit``, ``ep2t_digest``, ``machine`` and ``torch`` fields of a result file."""
    commit = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
    return {"commit": commit or "unknown", "ep2t_digest": ep2t_digest(),
            "machine": {"cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads(), "device": device},
            "torch": torch.__version__}
