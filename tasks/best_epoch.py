"""The best epoch so far of one training run, chosen by a validation score and kept on disk.

Two files per run: the weights (``torch.save`` of whatever state the caller hands over) and a
JSON record ``{"metric", "value", "epoch", "split": "val"}``. The weights are written first
and the record second, each atomically, so a record always names weights that exist, and
:meth:`BestEpoch.chosen` reads a record only when both files are there: an interruption
between the two writes leaves the previous choice (its record, with the new weights not
yet named) or the new one, never a record pointing at missing weights.

Used by the generalisation runner (one pair of files per variant) and by registration's
per-row :class:`tasks.registration.selection.EpochSelection`.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Callable, Dict, Optional

from .checkpoint import save_atomic

__all__ = ["BestEpoch"]


class BestEpoch:
    """``weights`` and ``record`` paths; ``metric`` names the score; ``higher``: a higher score
    is better. ``ties_to_later``: an equal score replaces the kept epoch (registration: the
    learning rate has decayed further by then) or does not (the generalisation runner, which
    has always kept the earlier epoch on a tie; changing it would change the epochs its
    earlier runs chose)."""

    def __init__(self, weights: Path, record: Path, metric: str, higher: bool, ties_to_later: bool) -> None:
        self.weights, self.record = Path(weights), Path(record)
        self.metric, self.higher, self.ties_to_later = metric, bool(higher), bool(ties_to_later)

    def forget(self) -> None:
        """Drop an earlier run's choice (a fresh training run starts without one)."""
        self.weights.unlink(missing_ok=True)
        self.record.unlink(missing_ok=True)

    def improves(self, value: float) -> bool:
        """Whether ``value`` would replace the kept choice (always, when there is none)."""
        old = self.chosen()
        if old is None:
            return True
        if value == old["value"]:
            return self.ties_to_later
        return value > old["value"] if self.higher else value < old["value"]

    def offer(self, epoch: int, value: float, state: Callable[[], Any]) -> bool:
        """Keep ``epoch`` if ``value`` improves on the kept choice: ``state()`` (called only
        then) is saved as the weights, then the record. Returns whether it was kept."""
        value = float(value)
        if not self.improves(value):
            return False
        save_atomic(state(), self.weights)
        tmp = self.record.with_name(self.record.name + ".partial")
        tmp.write_text(json.dumps({"metric": self.metric, "value": value, "epoch": int(epoch), "split": "val"}))
        os.replace(tmp, self.record)
        return True

    def chosen(self) -> Optional[Dict[str, Any]]:
        """The kept record (``None`` before the first validation, or when either file is missing)."""
        if not (self.record.exists() and self.weights.exists()):
            return None
        return json.loads(self.record.read_text())
