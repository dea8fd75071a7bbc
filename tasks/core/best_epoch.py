"""The best epoch so far of one training run, chosen by a validation score and kept on disk.

Two files per run: the weights (``torch.save`` of whatever state the caller hands over) and a
JSON record ``{"metric", "value", "epoch", "split": "val"}`` (plus ``"tie_metric"`` and
``"tie_value"`` when the run breaks ties by a second validation score). The weights are written first
and the record second, each atomically, so a record always names weights that exist, and
:meth:`BestEpoch.chosen` reads a record only when both files are there: an interruption
between the two writes leaves the previous choice (its record, with the new weights not
yet named) or the new one, never a record pointing at missing weights.

Used by the generalisation runner (one pair of files per variant) and by registration's
per-row :class:`tasks.experiments.registration.selection.EpochSelection`.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Callable, Dict, Optional

from tasks.core.checkpoint import read_json, save_atomic

__all__ = ["BestEpoch"]


class BestEpoch:
    """``weights`` and ``record`` paths; ``metric`` names the score; ``higher``: a higher score
    is better. ``tie_metric``: the name of a second validation score, lower is better (a
    validation loss), that decides between epochs with an equal main score; it matters for a
    coarse score such as the accuracy on a small validation split, which often saturates
    (several epochs at 1.0). ``ties_to_later``: when no tie-break score decides (none given,
    or the two are equal too), an equal score replaces the kept epoch (registration: the
    learning rate has decayed further by then) or does not (the generalisation runner)."""

    def __init__(self, weights: Path, record: Path, metric: str, higher: bool, ties_to_later: bool,
                 tie_metric: Optional[str] = None) -> None:
        self.weights, self.record = Path(weights), Path(record)
        self.metric, self.higher, self.ties_to_later = metric, bool(higher), bool(ties_to_later)
        self.tie_metric = tie_metric

    def forget(self) -> None:
        """Drop an earlier run's choice (a fresh training run starts without one)."""
        self.weights.unlink(missing_ok=True)
        self.record.unlink(missing_ok=True)

    def improves(self, value: float, tie: Optional[float] = None) -> bool:
        """Whether ``value`` (with tie-break score ``tie``, lower is better) would replace the
        kept choice (always, when there is none). A NaN score never replaces a real one."""
        old = self.chosen()
        if old is None:
            return True
        if value == old["value"]:
            old_tie = old.get("tie_value")
            if tie is not None and old_tie is not None and tie != old_tie:
                if math.isnan(old_tie):
                    return not math.isnan(tie)
                return tie < old_tie  # False for a NaN tie-break score as well
            return self.ties_to_later
        return value > old["value"] if self.higher else value < old["value"]

    def offer(self, epoch: int, value: float, state: Callable[[], Any], tie: Optional[float] = None) -> bool:
        """Keep ``epoch`` if ``value`` (ties broken by ``tie``, see :meth:`improves`) improves
        on the kept choice: ``state()`` (called only then) is saved as the weights, then the
        record. Returns whether it was kept."""
        value = float(value)
        tie = None if tie is None else float(tie)
        if tie is not None and self.tie_metric is None:
            raise ValueError(f"BestEpoch for {self.metric!r} was built without tie_metric; pass tie_metric= to use a tie-break score")
        if not self.improves(value, tie):
            return False
        save_atomic(state(), self.weights)
        rec = {"metric": self.metric, "value": value, "epoch": int(epoch), "split": "val"}
        if tie is not None:
            rec.update(tie_metric=self.tie_metric, tie_value=tie)
        tmp = self.record.with_name(self.record.name + ".partial")
        tmp.write_text(json.dumps(rec))
        os.replace(tmp, self.record)
        return True

    def chosen(self) -> Optional[Dict[str, Any]]:
        """The kept record (``None`` before the first validation, or when either file is missing)."""
        if not (self.record.exists() and self.weights.exists()):
            return None
        return read_json(self.record, "best-epoch record")
