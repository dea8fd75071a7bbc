"""Rendering views of a scene: irradiance, depth and surface points per pixel; GT flow."""
from __future__ import annotations

from typing import ContextManager, Dict

import numpy as np
import torch

from adapters.geometry import invert

from ..parallel import pinned_threads
from .geometry import Pinhole, apply_linear
from .scene import Scene


# The intra-op thread count every render and LiDAR scan runs with, whatever the machine has.
# Why fixed: torch splits an elementwise op over its threads, and its vectorised sin/tanh/
# sigmoid give the last elements of a thread's chunk (the scalar tail) a result one bit off
# the vector lanes' one; the chunks' borders move with the thread count, so a 346x260 render
# differed in a pixel between 1 and 2 threads, and the event simulator turns such a bit into
# different events. 2 is the count of the 2-core machines the published synthetic worlds were
# generated on, so their files are reproduced on machines with any number of cores.
RENDER_THREADS = 2


def render_threads(n: int = RENDER_THREADS) -> ContextManager[None]:
    """Run the block with ``n`` torch intra-op threads, then restore the caller's count."""
    return pinned_threads(n)


class Renderer:
    """Casts one ray per pixel through ``camera`` for poses ``T_wc``.

    ``render(T_wc)`` -> dict of numpy float32 arrays: ``irradiance`` ``[H, W]`` (linear,
    walls ~0.1-1, emitters up to ~1000), ``depth`` ``[H, W]`` (camera z, metres) and
    ``points`` ``[H, W, 3]`` (world). On the CPU it runs with :data:`RENDER_THREADS`
    threads, so a pose renders to the same bits on every machine.
    """

    def __init__(self, scene: Scene, camera: Pinhole, device: str = "cpu") -> None:
        self.scene, self.camera, self.device = scene, camera, torch.device(device)
        self._rays = torch.from_numpy(camera.rays().reshape(-1, 3)).float().to(self.device)

    def render(self, T_wc: np.ndarray) -> Dict[str, np.ndarray]:
        with render_threads():
            return self._render(T_wc)

    def _render(self, T_wc: np.ndarray) -> Dict[str, np.ndarray]:
        T = torch.from_numpy(np.asarray(T_wc, dtype=np.float64)).float().to(self.device)
        R, t = T[:3, :3], T[:3, 3]
        dirs_w = apply_linear(self._rays, R)  # rays rotated into the world (not @: see apply_linear)
        norm = dirs_w.norm(dim=1, keepdim=True)
        hit = self.scene.intersect(t.expand_as(dirs_w), dirs_w / norm)
        irr = self.scene.shade(hit)
        depth = hit["t"] / norm[:, 0]  # ray length -> camera z (rays have z = 1)
        h, w = self.camera.height, self.camera.width
        return {
            "irradiance": irr.reshape(h, w).cpu().numpy(),
            "depth": depth.reshape(h, w).cpu().numpy(),
            "points": hit["point"].reshape(h, w, 3).cpu().numpy(),
        }


def flow_from_depth(camera: Pinhole, depth0: np.ndarray, T_wc0: np.ndarray, T_wc1: np.ndarray) -> np.ndarray:
    """Optical flow ``[2, H, W]`` (pixels) from view 0 to view 1 of a static scene.

    Each pixel of view 0 is lifted with its depth, moved by the relative pose and
    projected into view 1: ``flow = project(T_c1w T_wc0 X) - (u, v)``.
    """
    h, w = depth0.shape
    X = camera.rays() * depth0[..., None]  # camera-0 points
    T = invert(T_wc1) @ T_wc0
    X1 = X @ T[:3, :3].T + T[:3, 3]
    uv1, _ = camera.project(X1)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([uv1[..., 0] - u, uv1[..., 1] - v]).astype(np.float32)
