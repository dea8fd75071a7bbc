"""One short hex string per generated data folder: equal fingerprints, bit-identical events.

A run records it (``metrics.json``, the summary line) and stores it with its checkpoints and
results, so that a result or a checkpoint made from other data (another generator version,
another instruction set, a regenerated folder) is never resumed or shown beside this run's.

* Sequence presets (``e2p``, ``flow``, ``recon``): the manifest's ``events_sha1`` of every
  sequence, hashed in name order (nothing is read but ``manifest.json``).
* ``recognition``: its manifest lists no sequences; the SHA-1 of every sample file
  (``*.bin``, ``*.dat``) in path order, with its relative path (45 MB at the full size: a
  fraction of a second). Files the experiments write beside the data (e.g. the shape oracle's
  cached ``ceiling_*.json``) are not data and are left out.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Optional

__all__ = ["data_fingerprint"]

SAMPLE_SUFFIXES = (".bin", ".dat")


def data_fingerprint(root: Path) -> Optional[str]:
    """12 hex digits for the data under ``root`` (see the module docstring); ``None`` when
    ``root`` holds no manifest, or one from an older generator that records no ``events_sha1``."""
    root = Path(root)
    try:
        manifest = json.loads((root / "manifest.json").read_text())
    except (OSError, ValueError):
        return None
    seqs = manifest.get("sequences") or {}
    if seqs:
        try:
            parts = [f"{name}:{seqs[name]['events_sha1']}" for name in sorted(seqs)]
        except (KeyError, TypeError):
            return None
        return hashlib.sha1(",".join(parts).encode()).hexdigest()[:12]
    files = sorted(p for p in root.rglob("*") if p.suffix in SAMPLE_SUFFIXES and p.is_file())
    if not files:
        return None
    h = hashlib.sha1()
    for p in files:
        h.update(p.relative_to(root).as_posix().encode() + b"\0")
        h.update(hashlib.sha1(p.read_bytes()).digest())
    return h.hexdigest()[:12]
