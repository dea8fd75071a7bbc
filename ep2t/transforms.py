"""tonic-style transforms: frozen dataclasses, callable on one tonic structured array.

They compose with ``tonic.transforms.Compose`` (which only calls them in turn) and need
no tonic import themselves::

    from tonic.transforms import Compose, Denoise
    from ep2t.transforms import ToEventBatch, ToEStatistic
    t = Compose([Denoise(filter_time=10000), ToEStatistic(sensor_size=(346, 260, 2))])
    grid = t(events)            # float32 [13, H, W]
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Tuple

import numpy as np
from torch import Tensor

from .events import EventBatch, sample_events
from .estatistic import EStatistic
from .tensorize import count_image, voxel_grid

__all__ = ["ToEventBatch", "SampleEvents", "ToEStatistic", "ToCountImage", "ToVoxelGrid", "ToSplitVoxelGrid"]


@dataclasses.dataclass(frozen=True)
class SampleEvents:
    """Keep ``n`` distinct events of a structured array (all if fewer), in time order.

    ``mode``: ``"random"`` (``seed``) or ``"uniform"``. Never duplicates events.
    """

    n: int
    mode: str = "random"
    seed: Optional[int] = None

    def __call__(self, events: np.ndarray) -> np.ndarray:
        return events[sample_events(len(events), self.n, self.mode, self.seed)]


@dataclasses.dataclass(frozen=True)
class ToEventBatch:
    """Structured array (x, y, t[us], p) -> :class:`EventBatch` of one sample.

    ``max_events`` pads to a fixed length (the mask marks padding); ``sort`` sorts
    unsorted streams instead of raising.
    """

    sensor_size: Tuple[int, int, int]
    max_events: Optional[int] = None
    sort: bool = False

    def __call__(self, events: np.ndarray) -> EventBatch:
        return EventBatch.from_tonic(events, self.sensor_size, sort=self.sort, max_events=self.max_events)


def _batch(events, sensor_size) -> EventBatch:
    return events if isinstance(events, EventBatch) else EventBatch.from_tonic(events, sensor_size)


@dataclasses.dataclass(frozen=True)
class ToEStatistic:
    """Structured array or one-sample EventBatch -> float32 ``[13, H, W]`` E-Statistic."""

    sensor_size: Tuple[int, int, int]
    frames: int = 3
    bins: int = 3
    stacking: str = "time"

    def __call__(self, events) -> Tensor:
        return EStatistic(self.frames, self.bins, self.stacking)(_batch(events, self.sensor_size))[0]


@dataclasses.dataclass(frozen=True)
class ToCountImage:
    """Structured array -> float32 ``[2, H, W]`` count image (``[neg, pos]``)."""

    sensor_size: Tuple[int, int, int]

    def __call__(self, events) -> Tensor:
        return count_image(_batch(events, self.sensor_size))[0]


@dataclasses.dataclass(frozen=True)
class ToVoxelGrid:
    """Structured array -> float32 ``[n_time_bins, 1, H, W]``, as ``tonic.transforms.ToVoxelGrid``.

    tonic's layout and arithmetic: one signed channel per bin (``pos - neg``), time scaled by
    ``n_time_bins`` (the ``"tonic"`` scaling of :func:`ep2t.voxel_grid`: the last event's
    mass falls off the grid, as in tonic). Unlike tonic, bool polarity keeps its sign. For
    one grid per polarity use :class:`ToSplitVoxelGrid`.
    """

    sensor_size: Tuple[int, int, int]
    n_time_bins: int

    def __call__(self, events) -> Tensor:
        v = voxel_grid(_batch(events, self.sensor_size), self.n_time_bins, scaling="tonic")[0]
        return (v[self.n_time_bins :] - v[: self.n_time_bins]).unsqueeze(1)


@dataclasses.dataclass(frozen=True)
class ToSplitVoxelGrid:
    """Structured array -> float32 ``[2 * bins, H, W]`` per-polarity voxel grid (``[neg..., pos...]``,
    see :func:`ep2t.voxel_grid`; ``scaling="bilinear"`` keeps every event's mass)."""

    sensor_size: Tuple[int, int, int]
    bins: int = 3
    scaling: str = "bilinear"

    def __call__(self, events) -> Tensor:
        return voxel_grid(_batch(events, self.sensor_size), self.bins, scaling=self.scaling)[0]
