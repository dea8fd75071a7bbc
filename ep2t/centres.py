"""The uniform grid of aggregation centres that Local Aggregation and Feature Propagation share."""
from __future__ import annotations

import dataclasses
from typing import List, Optional, Tuple

import torch
from torch import Tensor

__all__ = ["CentreGrid"]


@dataclasses.dataclass(frozen=True)
class CentreGrid:
    """A uniform ``nx x ny x nt`` grid of aggregation centres in normalised space.

    Args:
        shape: ``(nx, ny, nt)``; the paper uses ``(30, 30, 5)`` = 4500 centres.
        margin: per-axis distance from 0 and 1 of the outermost centres. ``None`` places
            centres at cell centres, ``(i + 0.5) / n`` (a margin of half a spacing).

    Centre ``m`` has grid index ``(ix, iy, it)`` with ``m = (it * ny + iy) * nx + ix``.
    """

    shape: Tuple[int, int, int] = (30, 30, 5)
    margin: Optional[Tuple[float, float, float]] = None

    def __post_init__(self) -> None:
        if len(self.shape) != 3 or any(int(n) < 1 for n in self.shape):
            raise ValueError(f"CentreGrid.shape must be three positive ints, got {self.shape}")
        if self.margin is not None and (len(self.margin) != 3 or any(not 0 <= m <= 0.5 for m in self.margin)):
            raise ValueError(f"CentreGrid.margin must be three floats in [0, 0.5], got {self.margin}")

    @property
    def num_centres(self) -> int:
        nx, ny, nt = self.shape
        return nx * ny * nt

    def axes(self, device=None, dtype=torch.float32) -> List[Tensor]:
        """Per-axis centre coordinates ``[nx]``, ``[ny]``, ``[nt]``."""
        out = []
        for i, n in enumerate(self.shape):
            if self.margin is None:
                out.append((torch.arange(n, device=device, dtype=torch.float64) + 0.5).div(n).to(dtype))
            else:
                m = self.margin[i]
                ax = torch.linspace(m, 1 - m, n, device=device, dtype=torch.float64) if n > 1 else torch.full((1,), 0.5, device=device, dtype=torch.float64)
                out.append(ax.to(dtype))
        return out

    def coords(self, device=None, dtype=torch.float32) -> Tensor:
        """``[M, 3]`` centre coordinates (x, y, t), ordered as documented above."""
        xs, ys, ts = self.axes(device, dtype)
        t, y, x = torch.meshgrid(ts, ys, xs, indexing="ij")
        return torch.stack([x.reshape(-1), y.reshape(-1), t.reshape(-1)], dim=1)

