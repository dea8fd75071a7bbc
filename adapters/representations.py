"""The baselines' native input representations as modules ``EventBatch -> [B, C, H, W]``
(so :class:`adapters.inject.Injected` can put EP2T's grid beside them)."""
from __future__ import annotations

import torch
from torch import Tensor, nn

from ep2t import EventBatch
from ep2t.tensorize import count_image, stack_by_count, stack_by_time, timestamp_image, voxel_grid

__all__ = ["CountTimestamp", "EventStack", "VoxelGrid"]


class CountTimestamp(nn.Module):
    """EV-FlowNet's 4 channels: positive count, negative count, positive latest timestamp,
    negative latest timestamp (timestamps relative to the window start over its span, in
    [0, 1]; counts raw)."""

    out_channels = 4

    def forward(self, batch: EventBatch) -> Tensor:
        c = count_image(batch)  # [B, 2 (neg, pos), H, W]
        t = timestamp_image(batch)
        return torch.cat([c[:, 1:2], c[:, 0:1], t[:, 1:2], t[:, 0:1]], 1)


class EventStack(nn.Module):
    """E-cGAN's stacks: SBT (``mode="time"``: equal time slices) or SBN (``"count"``: equal
    event counts), each frame pos minus neg, scaled by the sample's max ``|value|``: ``[B, frames, H, W]``."""

    def __init__(self, frames: int = 3, mode: str = "time") -> None:
        super().__init__()
        if mode not in ("time", "count"):
            raise ValueError(f"mode={mode!r} must be 'time' (SBT) or 'count' (SBN)")
        self.frames, self.mode, self.out_channels = frames, mode, frames

    def forward(self, batch: EventBatch) -> Tensor:
        x = (stack_by_time if self.mode == "time" else stack_by_count)(batch, self.frames)
        return x / x.abs().amax((1, 2, 3), keepdim=True).clamp_min(1e-6)


class VoxelGrid(nn.Module):
    """BTEB's input: a ``bins``-bin bilinear voxel grid with polarities summed (signed), ``[B, bins, H, W]``."""

    def __init__(self, bins: int = 5) -> None:
        super().__init__()
        self.bins, self.out_channels = bins, bins

    def forward(self, batch: EventBatch) -> Tensor:
        v = voxel_grid(batch, self.bins)  # [B, 2 * bins, H, W]: neg bins, then pos bins
        return v[:, self.bins :] - v[:, : self.bins]
