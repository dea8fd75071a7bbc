"""The registration rows' input representations, as native representations of
:class:`adapters.inject.Injected` (the mechanism the Table 3 baselines use).

A row of the registration tables is a representation of the query window: the grayscale
frame, E-Statistic or EP2T (with parts switched off in the ablation). Each is a module
``E2P batch -> [B, C, H, W]`` (:class:`RowInput`) that LCD's image branch (PatchNet) or
DeepI2P's network reads through ``Injected(row_input, backbone)``, exactly as EV-FlowNet reads
its count/timestamp image; injecting EP2T as extra channels on top of any row is then the same
call as for the baselines (``Injected(row_input, backbone, ep2t)``). The one row without a grid,
"EP2T w/o TR" (EP2T's point features pooled into a descriptor, no tensorisation), reads its
input through :class:`PointFeatureInput`.

E2P batch keys read (``tasks.experiments.registration.lcd.collate_lcd``): ``frame`` ``[B, 1, H, W]`` in
[0, 1], ``events_full`` (all the window's events, ``EventBatch``) and ``events`` (EP2T's random
subset, ``EventBatch``).
"""
from __future__ import annotations

import copy
from typing import Dict, Optional, Tuple

from torch import Tensor, nn

from tasks.core.seeding import seeded
from ep2t import EP2T, EP2TConfig, EStatistic

from tasks.experiments.registration.profile import ABLATION_FLAGS, Profile

__all__ = ["PointFeatureInput", "RowInput", "row_input"]

class RowInput(nn.Module):
    """``batch -> [B, C, H, W]``: ``tensoriser(batch[key])``, or ``batch[key]`` itself for the
    frame (``tensoriser=None``). ``out_channels``: ``C``. ``frozen``: the tensoriser is a fixed,
    already trained module (no gradients, kept in eval mode by ``train()``)."""

    def __init__(self, key: str, channels: int, tensoriser: Optional[nn.Module] = None, frozen: bool = False) -> None:
        super().__init__()
        self.key, self.out_channels, self.tensoriser, self.frozen = key, channels, tensoriser, frozen
        if frozen and tensoriser is not None:
            tensoriser.requires_grad_(False).eval()

    def train(self, mode: bool = True) -> "RowInput":
        super().train(mode)
        if self.frozen and self.tensoriser is not None:  # a fixed tensoriser keeps its batch-norm statistics
            self.tensoriser.eval()
        return self

    def forward(self, batch: Dict) -> Tensor:
        x = batch[self.key]
        return x if self.tensoriser is None else self.tensoriser(x)


class PointFeatureInput(nn.Module):
    """``batch -> (features [B, N, C], mask [B, N])``: EP2T's per-event features of ``batch["events"]``."""

    key = "events"

    def __init__(self, ep2t: nn.Module) -> None:
        super().__init__()
        self.tensoriser = ep2t

    def forward(self, batch: Dict) -> Tuple[Tensor, Tensor]:
        ev = batch[self.key]
        return self.tensoriser.point_features(ev), ev.mask


def row_input(rep: str, prof: Profile, seed: int = 0, frozen_ep2t: Optional[nn.Module] = None) -> nn.Module:
    """The input module of row ``rep`` (``gray``, ``estat``, ``ep2t``, an ablation, ``ep2t_wo_tr``).

    A new EP2T draws from the ``(seed, "ep2t")`` stream (``tasks.core.seeding``), so every row's
    other parts start as they would without it. ``frozen_ep2t``: use a copy of this trained EP2T
    as a fixed tensoriser instead of a new one (DeepI2P reading LCD's EP2T)."""
    if rep == "gray":
        return RowInput("frame", 1)
    if rep == "estat":  # E-Statistic counts every event of the window; EP2T reads its random subset
        return RowInput("events_full", 13, EStatistic())
    if not rep.startswith("ep2t"):
        raise ValueError(f"unknown representation {rep!r}")
    if frozen_ep2t is not None:
        ep2t = copy.deepcopy(frozen_ep2t)
    else:
        with seeded(seed, "ep2t"):
            ep2t = EP2T(EP2TConfig(centres=prof.centres, k=prof.k, **ABLATION_FLAGS.get(rep, {})))
    if rep == "ep2t_wo_tr":
        return PointFeatureInput(ep2t)
    return RowInput("events", ep2t.out_channels, ep2t, frozen=frozen_ep2t is not None)
