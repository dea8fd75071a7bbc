"""One short hex string per data folder: equal fingerprints, bit-identical data.

A run records it (``metrics.json``, the summary line) and stores it with its checkpoints and
results, so that a result or a checkpoint made from other data (another generator version,
another instruction set, a regenerated folder, another download) is never resumed or shown
beside this run's.

* Generated sequence presets (``e2p``, ``flow``, ``recon``): the manifest's ``events_sha1`` of
  every sequence, hashed in name order (nothing is read but ``manifest.json``).
* Generated ``recognition`` data: its manifest lists no sequences; the SHA-1 of every sample
  file (``*.bin``, ``*.dat``) in path order, with its relative path (45 MB at the full size: a
  fraction of a second). Files the experiments write beside the data (e.g. the shape oracle's
  cached ``ceiling_*.json``) are not data and are left out.
* Real data (a folder without ``manifest.json``): the SHA-1 of every file the experiment reads
  (``files``; default: every file under the folder), each with its path relative to the folder,
  so a copied or moved folder keeps its fingerprint. Every byte is read once per process (about
  1 GB/s; a progress bar above 256 MiB): a multi-GB MVSEC sequence costs seconds per run.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Tuple

__all__ = ["data_fingerprint", "files_fingerprint"]

SAMPLE_SUFFIXES = (".bin", ".dat")
CHUNK = 8 << 20
SHOW_PROGRESS_BYTES = 256 << 20
# the experiments' own files beside real data: never part of the data's identity
SIDECAR_PREFIXES = ("ceiling_",)

# (resolved path, size, mtime_ns) -> SHA-1 digest: a file is read once per process even when
# several experiments (training seeds, pairs) fingerprint the same data. Within one process a
# rewrite is seen through its new size or modification time; a new process reads every byte.
_DIGESTS: Dict[Tuple[str, int, int], bytes] = {}


def data_fingerprint(root: Path, files: Optional[Iterable[Path]] = None) -> Optional[str]:
    """12 hex digits for the data under ``root`` (see the module docstring).

    ``files``: for real data, the files (or folders) the experiment reads; ignored for generated
    data, whose manifest identifies it. ``None`` when a manifest records no ``events_sha1``
    (an older generator) or no data file is found.
    """
    root = Path(root)
    manifest_path = root / "manifest.json"
    if not manifest_path.exists():
        return files_fingerprint(root, [root] if files is None else files)
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, ValueError):
        return None
    seqs = manifest.get("sequences") or {}
    if seqs:
        try:
            parts = [f"{name}:{seqs[name]['events_sha1']}" for name in sorted(seqs)]
        except (KeyError, TypeError):
            return None
        return hashlib.sha1(",".join(parts).encode()).hexdigest()[:12]
    samples = sorted(p for p in root.rglob("*") if p.suffix in SAMPLE_SUFFIXES and p.is_file())
    return _hash_files(root, samples)


def files_fingerprint(root: Path, paths: Iterable[Path]) -> Optional[str]:
    """12 hex digits over the bytes of ``paths`` (files, or folders standing for every file
    under them except hidden ones and the experiments' ``ceiling_*.json``), each named by its
    path relative to ``root`` (by its name when outside ``root``); paths that do not exist are
    skipped (the reader reports them). ``None`` when no file is found."""
    root = Path(root)
    found = set()
    for p in map(Path, paths):
        if p.is_file():
            found.add(p)
        elif p.is_dir():
            found.update(f for f in p.rglob("*") if f.is_file() and not _skipped(f.relative_to(p)))
    return _hash_files(root, sorted(found, key=lambda f: _name(root, f)))


def _skipped(rel: Path) -> bool:
    return any(part.startswith(".") for part in rel.parts) or rel.name.startswith(SIDECAR_PREFIXES)


def _name(root: Path, f: Path) -> str:
    try:
        return f.relative_to(root).as_posix()
    except ValueError:
        return f.name


def _hash_files(root: Path, files: List[Path]) -> Optional[str]:
    if not files:
        return None
    total = sum(f.stat().st_size for f in files)
    bar = _progress(total, f"fingerprint of {root}") if total > SHOW_PROGRESS_BYTES else None
    h = hashlib.sha1()
    for f in files:
        h.update(_name(root, f).encode() + b"\0")
        h.update(_file_digest(f, bar))
    if bar is not None:
        bar.close()
    return h.hexdigest()[:12]


def _file_digest(f: Path, bar=None) -> bytes:
    st = f.stat()
    key = (str(f.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _DIGESTS:
        h = hashlib.sha1()
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(CHUNK), b""):
                h.update(block)
                if bar is not None:
                    bar.update(len(block) / 2**20)
        _DIGESTS[key] = h.digest()
    elif bar is not None:
        bar.update(st.st_size / 2**20)
    return _DIGESTS[key]


def _progress(total: int, desc: str):
    from tasks.runtime.progress import progress  # tqdm: imported only when a large file is read

    return progress(total / 2**20, desc, unit="MiB", fmt="{:.0f}")
