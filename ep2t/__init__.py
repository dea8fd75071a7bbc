"""ep2t: Event-Points-to-Tensor.

Learned (EP2T, from E2PNet, NeurIPS 2023) and hand-crafted (E-Statistic) tensorisation of
event-camera streams into ``[B, C, H, W]`` grids. Depends on torch and numpy only.
"""
from . import pytree as _pytree  # noqa: F401  (registers EventBatch for compile and export)
from . import transforms
from .attention import STA, OffsetAttention
from .collate import EventCollate
from .events import EventBatch, Windows, fen_windows, fit_windows, sample_events, select_windows
from .inject import InjectedNetwork, inject
from .model import EP2T, EP2TConfig
from .neighbors import CentreGrid, centre_knn, event_centre_knn
from .estatistic import EStatistic
from .tensorize import (
    count_image,
    feature_image,
    normalized_time,
    stack_by_count,
    stack_by_time,
    timestamp_image,
    voxel_grid,
)

__version__ = "0.3.0"

__all__ = [
    "EP2T",
    "EP2TConfig",
    "STA",
    "OffsetAttention",
    "CentreGrid",
    "centre_knn",
    "event_centre_knn",
    "EventBatch",
    "EventCollate",
    "inject",
    "InjectedNetwork",
    "transforms",
    "Windows",
    "fen_windows",
    "fit_windows",
    "sample_events",
    "select_windows",
    "EStatistic",
    "count_image",
    "feature_image",
    "normalized_time",
    "stack_by_count",
    "stack_by_time",
    "timestamp_image",
    "voxel_grid",
    "__version__",
]
