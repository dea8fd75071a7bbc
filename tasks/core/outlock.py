"""One run per output folder: an exclusive advisory lock on ``<out>/.lock``.

Two runs started into the same ``--out`` would mix their checkpoints, weights and logs (one
run's ``metrics.json`` over the other's ``best.pt``). :func:`hold` takes an exclusive
``flock`` on the folder's lock file for the rest of the process, or stops with a message
naming the holder. The kernel releases the lock when its process ends, however it ends, so a
lock file left by a killed run does not block the next one. Re-entrant within a process (the
registration job claims its folder early and the runner again). Where ``fcntl`` is missing
(Windows) no lock is taken.
"""
from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Dict, IO

try:
    import fcntl
except ImportError:  # not POSIX
    fcntl = None  # type: ignore[assignment]

_HELD: Dict[str, IO] = {}


def hold(folder, what: str = "") -> None:
    """Claim ``folder`` for this process (created if missing) until the process ends or
    :func:`release`; ``SystemExit`` if another live process holds it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    key = str(folder.resolve())
    if key in _HELD or fcntl is None:
        return
    f = open(folder / ".lock", "a+")
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise SystemExit(f"{folder}: another run is writing there ({holder}); wait for it to end or pass another --out") from None
    f.seek(0)
    f.truncate()
    f.write(f"pid {os.getpid()} on {socket.gethostname()}" + (f": {what}" if what else "") + "\n")
    f.flush()
    _HELD[key] = f


def release(folder) -> None:
    """Give up this process's claim on ``folder`` (a no-op if it holds none)."""
    f = _HELD.pop(str(Path(folder).resolve()), None)
    if f is not None:
        f.truncate(0)
        fcntl.flock(f.fileno(), fcntl.LOCK_UN)
        f.close()
