"""Training checkpoints: written atomically (a crash leaves the old file or the new one, never
half of one), checked on load (a truncated file or a flipped byte is a clear error, never a
half-loaded model). Used by :mod:`tasks.core.engine` and by the experiments' best-epoch files."""
from __future__ import annotations

import errno
import json
import os
import shutil
import zipfile
from pathlib import Path
from typing import Any, Dict

import torch


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used (truncated, corrupt, or from another configuration)."""


def save_atomic(obj: Any, path: Path) -> None:
    """``torch.save`` to ``path.partial``, fsync, rename: a crash never leaves half a file; a
    failed write (a full disk) removes the partial file and says why (:func:`write_failed`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
    except (OSError, RuntimeError) as e:  # torch reports a short write as RuntimeError ("unexpected pos ...")
        raise write_failed(path, tmp, e) from None
    os.replace(tmp, path)


def write_failed(path: Path, tmp: Path, err: BaseException) -> OSError:
    """The error for a write of ``path`` (through ``tmp``) that failed with ``err``: ``tmp``
    removed, the previous ``path`` untouched, and a full disk named as such."""
    tmp.unlink(missing_ok=True)
    try:
        free = shutil.disk_usage(path.parent).free
    except OSError:
        free = -1
    full = (isinstance(err, OSError) and err.errno == errno.ENOSPC) or 0 <= free < 64 * 2 ** 20
    if full:
        return OSError(errno.ENOSPC, f"{path}: no space left on the device ({max(free, 0) / 2 ** 20:.0f} MiB free); the "
                                     "previous file is intact and the partial one removed: free some space, then rerun "
                                     "(training resumes from the last checkpoint)")
    return OSError(getattr(err, "errno", None) or errno.EIO, f"{path}: writing failed ({type(err).__name__}: "
                                                             f"{str(err)[:200]}); the previous file is intact")


def read_json(path: Path, what: str = "state file") -> Any:
    """A JSON file the runs write (best epoch, metrics, manifests); a corrupt one names itself
    and how to recover instead of a bare ``JSONDecodeError``."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: this {what} is corrupt ({type(e).__name__}: {str(e)[:100]}); delete it (and the "
                              "files written with it) to recompute it, or restore a copy") from None


def verify_zip(path: Path) -> None:
    """Check every member's CRC-32 of a ``torch.save`` file (a zip archive): ``torch.load``
    does not, so a flipped byte inside a weight would load silently."""
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise CheckpointError(f"{path}: checkpoint is truncated or corrupt (not a whole zip archive: {e}); "
                              "delete it to start over, or restore a copy") from None
    if bad is not None:
        raise CheckpointError(f"{path}: checkpoint is corrupt (CRC mismatch in '{bad}'); delete it to start over, "
                              "or restore a copy")


def load_weights(path: Path) -> Any:
    """A weights file written by :func:`save_atomic` (a best epoch's state dicts), its CRC-32s
    checked first: a flipped byte is :class:`CheckpointError`, never a silently changed tensor."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: weights file missing; rerun the training that writes it")
    verify_zip(path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a whole zip whose content torch cannot read
        raise CheckpointError(f"{path}: weights file unreadable ({type(e).__name__}: {str(e)[:120]}); "
                              "delete it and rerun the training that writes it") from None


def load_checkpoint(path: Path) -> Dict[str, Any]:
    """Load a checkpoint written by :func:`save_atomic`; a damaged file raises :class:`CheckpointError`."""
    path = Path(path)
    if path.is_file():
        verify_zip(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises RuntimeError/EOFError/pickle errors on truncation
        raise CheckpointError(f"{path}: checkpoint is truncated or corrupt ({type(e).__name__}: {str(e)[:120]}); "
                              "delete it to start over, or restore a copy") from None
    if not isinstance(state, dict) or state.get("format") != "ep2t-train-v1":
        raise CheckpointError(f"{path}: not an ep2t training checkpoint (format {state.get('format') if isinstance(state, dict) else type(state)})")
    return state
