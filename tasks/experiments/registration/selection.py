"""Model selection on the validation split (a flight of its own, never a test split).

During training, after every ``every``-th epoch and after the last, a row's score on the
validation windows is measured; the best epoch's weights are kept (atomically) and loaded
before the test splits are read, once:

* LCD: the success rate of top-1 retrieval (validation queries against the training gallery,
  the table's own metric; :func:`lcd_val_success`);
* DeepI2P: its training loss (frustum + cell classification) on the validation windows
  (:func:`deepi2p_val_loss`; the pose stage is too slow to run every few epochs).
  :func:`deepi2p_val_auc` (frustum AUC) scores a chosen epoch independently of the loss's
  weights, to compare runs trained with different losses.

Scoring changes no training draw: every training step reseeds from ``(seed, epoch, step)``
and the windows' event subsets are functions of ``(seed, epoch, index)``, so a run with
validation trains exactly the weights of a run without it.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import numpy as np
import torch
from torch import nn

from adapters.deepi2p.network import deepi2p_loss

from tasks.core.best_epoch import BestEpoch
from tasks.core.checkpoint import load_weights
from tasks.core.engine import to_device
from tasks.eval.metrics import roc_auc
from tasks.data.e2p import Split
from tasks.experiments.registration.lcd import LCDModel, describe
from tasks.experiments.registration.metrics import retrieval_metrics
from tasks.experiments.registration.profile import Profile


class EpochSelection:
    """Best-epoch bookkeeping of one row: ``<stem>.best.pt`` (the model's weights) and
    ``<stem>.best.json`` (``{metric, value, epoch, split: "val"}``), kept by
    :class:`tasks.core.best_epoch.BestEpoch`.

    Used as the engine's ``on_epoch_end``: scores the model with ``score()`` when ``epoch`` is
    due (every ``every`` epochs, and the last of ``epochs``). ``higher``: a higher score is
    better. A tie goes to the later epoch (the learning rate has decayed further; the last
    epoch is kept unless an earlier one is strictly better). A fresh training run (no
    checkpoint ``ckpt`` yet) first forgets an earlier run's selection; a resumed one keeps it."""

    def __init__(self, stem: Path, model: nn.Module, score: Callable[[], float], metric: str, higher: bool,
                 every: int, epochs: int, ckpt: Path, memo: Optional[Dict[str, Any]] = None) -> None:
        self.best = BestEpoch(Path(f"{stem}.best.pt"), Path(f"{stem}.best.json"), metric, higher, ties_to_later=True)
        self.weights, self.record = self.best.weights, self.best.record
        self.model, self.score, self.metric, self.higher = model, score, metric, higher
        self.every, self.epochs = max(int(every), 1), epochs
        # ``memo``: a dict that ``score()`` fills with what it computed (lcd_val_success: the
        # gallery's 3D descriptors); the fill of the kept epoch is held, see :meth:`kept`
        self.memo, self._kept_memo = memo, None
        if not Path(ckpt).exists():
            self.best.forget()

    def due(self, epoch: int) -> bool:
        return (epoch + 1) % self.every == 0 or epoch + 1 == self.epochs

    def __call__(self, epoch: int) -> Dict[str, float]:
        if not self.due(epoch):
            return {}
        if self.memo is not None:
            self.memo.clear()  # only this scoring's values can be held for this epoch
        value = float(self.score())
        kept = self.best.offer(epoch, value, lambda: {k: v.detach().cpu() for k, v in self.model.state_dict().items()})
        if kept and self.memo is not None:
            self._kept_memo = {"epoch": int(epoch), **self.memo}
        self.model.train()
        return {f"val_{self.metric}": value}

    def chosen(self) -> Optional[Dict]:
        """The selection so far (``None`` before the first validation)."""
        return self.best.chosen()

    def kept(self, key: str) -> Optional[Any]:
        """``memo[key]`` as scoring the chosen epoch left it, or ``None`` when that epoch was not
        scored by this object (a resumed run's choice from before the interruption) or left no
        such value. The kept weights are the weights that were scored, so a value computed
        from them alone (the gallery's descriptors) equals a recomputation after :meth:`load`,
        to the bit (tested); the test evaluation reuses it instead of describing the gallery again."""
        rec, m = self.chosen(), self._kept_memo
        if rec is None or m is None or m["epoch"] != rec["epoch"]:
            return None
        return m.get(key)

    def load(self) -> Optional[Dict]:
        """Load the chosen weights into the model; returns the record (``None``: nothing chosen)."""
        rec = self.chosen()
        if rec is not None:
            self.model.load_state_dict(load_weights(self.weights))
        return rec


def lcd_val_success(model: LCDModel, val: List[Dict], gallery: List[Dict], prof: Profile,
                    memo: Optional[Dict[str, Any]] = None) -> float:
    """Share of validation windows whose top-1 training window (2D query descriptor against
    the gallery's 3D descriptors) is within both success thresholds. ``memo``: receives the
    gallery's descriptors ``[G, 256]`` under ``"gallery_3d"`` (the test evaluation's gallery
    is the same training windows: :meth:`EpochSelection.kept`)."""
    g_desc, _ = describe(model, gallery, prof, "3d")
    if memo is not None:
        memo["gallery_3d"] = g_desc
    q_desc, _ = describe(model, val, prof, "2d")
    g_pose = np.stack([it["T_cw"] for it in gallery]).astype(np.float64)
    q_pose = np.stack([it["T_cw"] for it in val]).astype(np.float64)
    return retrieval_metrics(q_desc, g_desc, q_pose, g_pose)["success"]


def _val_batches(model: nn.Module, val: List[Dict], prof: Profile, collate):
    """The validation windows in batches (eval mode, their evaluation event subsets), each
    with the model's ``(frustum, cells)`` outputs: ``(batch, frustum, cells)``."""
    model.eval()
    ds, dev = Split(val, prof, 0, False), next(model.parameters()).device
    for s in range(0, len(val), prof.batch):
        b = to_device(collate([ds[i] for i in range(s, min(s + prof.batch, len(val)))]), dev)
        fr, cells = model(b)
        yield b, fr.float(), cells.float()


@torch.no_grad()
def deepi2p_val_loss(model: nn.Module, val: List[Dict], prof: Profile, collate) -> float:
    """DeepI2P's training loss (frustum + cell classification), averaged over the validation
    windows (in eval mode, their evaluation event subsets)."""
    total = 0.0
    for b, fr, cells in _val_batches(model, val, prof, collate):
        total += float(deepi2p_loss(fr, cells, b["inside"], b["cell"], prof.focal_alpha)) * len(b["inside"])
    return total / max(len(val), 1)


@torch.no_grad()
def deepi2p_val_auc(model: nn.Module, val: List[Dict], prof: Profile, collate) -> float:
    """ROC AUC of DeepI2P's in-frustum probability over every scene point of the validation
    windows (pooled; in eval mode). Unlike the loss it does not depend on the loss's
    weights, so runs trained with different focal weights can be compared by it."""
    probs, labels = [], []
    for b, fr, _ in _val_batches(model, val, prof, collate):
        probs.append(torch.softmax(fr, -1)[..., 1].cpu().numpy().ravel())
        labels.append(b["inside"].cpu().numpy().ravel())
    return roc_auc(np.concatenate(probs), np.concatenate(labels))
