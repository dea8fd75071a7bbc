"""The 13-channel E-Statistic: the hand-crafted tensorisers of :mod:`ep2t.tensorize` stacked
and max-normalised per sample, as one module."""
from __future__ import annotations

from typing import List, Optional, Tuple

import torch
from torch import Tensor, nn

from .events import EventBatch, require_batch
from .tensorize import (VOXEL_SCALINGS, check_count, count_image, stack_by_count, stack_by_time, timestamp_image,
                        voxel_grid)

__all__ = ["EStatistic"]


def _max_normalise(x: Tensor, eps: float = 1e-6) -> Tensor:
    """Divide each sample by its max |value| (1 for an all-zero sample); differentiable."""
    scale = x.abs().amax(dim=(1, 2, 3), keepdim=True)
    return x / scale.clamp_min(eps)


class EStatistic(nn.Module):
    """The hand-crafted 13-channel tensor: stacking 3 + voxel 6 + count 2 + time 2.

    Channel order (``channel_names``)::

        0-2   stack_by_time (or stack_by_count), frames 0..2, signed, / max|.| per sample
        3-5   voxel_grid negative, bins 0..2,              / max per sample (whole voxel block)
        6-8   voxel_grid positive, bins 0..2
        9-10  count_image [neg, pos],                      / max per sample
        11-12 timestamp_image [neg, pos], already in [0, 1]

    Normalisation: each block is divided by its per-sample maximum absolute value
    (an all-zero block stays zero). It is differentiable (the max carries gradient), so
    learned per-event ``values`` may scale freely. Disable with ``normalize=False``.

    Args:
        frames: stacking frames; bins: voxel time bins; stacking: ``"time"`` or ``"count"``;
        scaling: voxel time scaling (see :func:`voxel_grid`).
    """

    BLOCKS = ("stack", "voxel", "count", "time")

    def __init__(
        self,
        frames: int = 3,
        bins: int = 3,
        stacking: str = "time",
        scaling: str = "bilinear",
        normalize: bool = True,
        blocks: Tuple[str, ...] = BLOCKS,
    ) -> None:
        super().__init__()
        frames, bins = check_count(frames, "EStatistic: frames"), check_count(bins, "EStatistic: bins")
        if stacking not in ("time", "count"):
            raise ValueError(f"stacking={stacking!r} must be 'time' or 'count'")
        if scaling not in VOXEL_SCALINGS:
            raise ValueError(f"scaling={scaling!r} must be one of {VOXEL_SCALINGS}")
        bad = [b for b in blocks if b not in self.BLOCKS]
        if bad:
            raise ValueError(f"blocks {bad} not in {self.BLOCKS}")
        self.frames, self.bins, self.stacking, self.scaling, self.normalize = frames, bins, stacking, scaling, normalize
        self.blocks = tuple(blocks)

    def block_channels(self, name: str) -> int:
        return {"stack": self.frames, "voxel": 2 * self.bins, "count": 2, "time": 2}[name]

    @property
    def out_channels(self) -> int:
        return sum(self.block_channels(b) for b in self.blocks)

    def block_names(self, name: str) -> List[str]:
        s = "sbt" if self.stacking == "time" else "sbn"
        return {
            "stack": [f"{s}{i}" for i in range(self.frames)],
            "voxel": [f"voxel_{pol}{i}" for pol in ("neg", "pos") for i in range(self.bins)],
            "count": ["count_neg", "count_pos"],
            "time": ["time_neg", "time_pos"],
        }[name]

    @property
    def channel_names(self) -> List[str]:
        return [n for b in self.blocks for n in self.block_names(b)]

    def block(self, name: str, batch: EventBatch, values: Optional[Tensor] = None) -> Tensor:
        """One block ``[B, C_block, H, W]``, normalised as documented."""
        if name == "stack":
            fn = stack_by_time if self.stacking == "time" else stack_by_count
            out = fn(batch, self.frames, values)
        elif name == "voxel":
            out = voxel_grid(batch, self.bins, values, self.scaling)
        elif name == "count":
            out = count_image(batch, values)
        else:
            return timestamp_image(batch, values)  # already in [0, 1]
        return _max_normalise(out) if self.normalize else out

    def forward(self, batch: EventBatch, values: Optional[Tensor] = None) -> Tensor:
        """``[B, 13, H, W]`` (for the defaults); ``values``: optional ``[B, N]`` weights."""
        require_batch(batch, "EStatistic")
        return torch.cat([self.block(b, batch, values) for b in self.blocks], dim=1)

    def extra_repr(self) -> str:
        return f"frames={self.frames}, bins={self.bins}, stacking={self.stacking!r}, scaling={self.scaling!r}, normalize={self.normalize}, blocks={self.blocks}"
