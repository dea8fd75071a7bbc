"""What a benchmark result file records besides its table: the commit, the machine and the
library's source digest (so that a report can tell a current figure from a stale one)."""
from __future__ import annotations

import hashlib
import platform
import subprocess
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]

__all__ = ["ep2t_digest", "provenance"]


def ep2t_digest(root: Path = ROOT) -> str:
    """SHA-1 (12 hex digits) of the library's sources, ``ep2t/*.py`` in name order: a figure
    recorded with another digest was measured on other code."""
    h = hashlib.sha1()
    for path in sorted((root / "ep2t").glob("*.py")):
        h.update(path.name.encode() + b"\n" + path.read_bytes())
    return h.hexdigest()[:12]


def provenance(device: str) -> dict:
    """``commit``, ``ep2t_digest``, ``machine`` and ``torch`` fields of a result file."""
    commit = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
    return {"commit": commit or "unknown", "ep2t_digest": ep2t_digest(),
            "machine": {"cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads(), "device": device},
            "torch": torch.__version__}
