"""Rendering views of a scene: irradiance, depth and surface points per pixel; GT flow."""
from __future__ import annotations

from typing import ContextManager, Dict, List, Optional

import numpy as np
import torch

from tasks.core.geometry import invert

from tasks.runtime.parallel import pinned_threads
from tasks.synthetic.geometry import Pinhole, apply_linear
from tasks.synthetic.scene import Scene


# The intra-op thread count every render and LiDAR scan runs with, whatever the machine has.
# Why fixed: torch splits an elementwise op over its threads, and its vectorised sin/tanh/
# sigmoid give the last elements of a thread's chunk (the scalar tail) a result one bit off
# the vector lanes' one; the chunks' borders move with the thread count, so a 346x260 render
# differed in a pixel between 1 and 2 threads, and the event simulator turns such a bit into
# different events. 2 is the count of the 2-core machines the published synthetic worlds were
# generated on, so their files are reproduced on machines with any number of cores.
RENDER_THREADS = 2

# Pixels added on every side of a box's projected bounding rectangle before its rays are
# culled (``Renderer._box_pixels``): far more than float32 rounding of a ray or a slab test
# can move a hit (2 px is about 0.5 deg), so the culled render equals the full one.
CULL_MARGIN_PX = 2.0
# Hits need t > 1e-4 along unit rays (Scene.intersect), so a hit lies deeper than 1e-4 times
# the smallest z share of a pixel ray (the image corners'); culling clips the boxes at half that
# depth. Any positive depth below the shallowest hit is safe; a smaller one only widens a rectangle.
MIN_HIT_T = 1e-4
# The twelve edges of a box whose corners are numbered 4 x + 2 y + z (0: lo, 1: hi per axis).
_BOX_EDGES = [(i, i | bit) for i in range(8) for bit in (1, 2, 4) if not i & bit]


def render_threads(n: int = RENDER_THREADS) -> ContextManager[None]:
    """Run the block with ``n`` torch intra-op threads, then restore the caller's count."""
    return pinned_threads(n)


class Renderer:
    """Casts one ray per pixel through ``camera`` for poses ``T_wc``.

    ``render(T_wc)`` -> dict of numpy float32 arrays: ``irradiance`` ``[H, W]`` (linear,
    walls ~0.1-1, emitters up to ~1000), ``depth`` ``[H, W]`` (camera z, metres) and
    ``points`` ``[H, W, 3]`` (world). On the CPU it runs with :data:`RENDER_THREADS`
    threads, so a pose renders to the same bits on every machine. ``cull`` tests each box
    only against the rays of its projected bounding rectangle (the same bits, faster);
    ``cull=False`` is the plain reference that tests every ray against every box.
    """

    def __init__(self, scene: Scene, camera: Pinhole, device: str = "cpu", cull: bool = True) -> None:
        self.scene, self.camera, self.device, self.cull = scene, camera, torch.device(device), cull
        rays = camera.rays().reshape(-1, 3)
        self._rays = torch.from_numpy(rays).float().to(self.device)
        self._near_z = 0.5 * MIN_HIT_T * float((1.0 / np.linalg.norm(rays, axis=1)).min())  # see MIN_HIT_T

    def _box_pixels(self, T_wc: np.ndarray) -> List[Optional[torch.Tensor]]:
        """Per box of the scene, the flat indices ``[M]`` of the pixels whose rays may hit it.

        Why: a box covers a small part of the view, and the slab test on the other rays is
        wasted. A ray that hits a box (at ``t > 1e-4``, as :meth:`Scene.intersect` requires)
        enters it at a point in front of the camera (camera z above ``self._near_z``: see :data:`MIN_HIT_T`), so its
        pixel lies in the projection of the box's part in front of that plane: the convex hull
        of the projected corners in front and of the points where the box's edges cross the
        plane. The pixels of that hull's bounding rectangle, widened by
        :data:`CULL_MARGIN_PX`, therefore hold every ray that hits the box, and the render
        keeps its bits (an empty tensor: the box is behind the camera or out of the image).
        """
        T = np.asarray(T_wc, dtype=np.float64)
        cam, out = self.camera, []
        none = torch.empty(0, dtype=torch.long, device=self.device)  # no candidate pixel
        for box in self.scene.boxes:
            corners = np.array([[x, y, z] for x in (box.lo[0], box.hi[0]) for y in (box.lo[1], box.hi[1])
                                for z in (box.lo[2], box.hi[2])], dtype=np.float64)
            pc = (corners - T[:3, 3]) @ T[:3, :3]  # world -> camera (R^T (X - t), as rows)
            z, near = pc[:, 2], self._near_z
            front = [pc[z >= near]]
            for i, j in _BOX_EDGES:  # an edge crossing the near plane adds its crossing point
                if (z[i] - near) * (z[j] - near) < 0:
                    front.append((pc[i] + (near - z[i]) / (z[j] - z[i]) * (pc[j] - pc[i]))[None])
            pts = np.concatenate(front)
            if len(pts) == 0:  # wholly behind the camera
                out.append(none)
                continue
            uv = np.stack([cam.fx * pts[:, 0] / pts[:, 2] + cam.cx, cam.fy * pts[:, 1] / pts[:, 2] + cam.cy], 1)
            lo = np.floor(uv.min(0) - CULL_MARGIN_PX)
            hi = np.ceil(uv.max(0) + CULL_MARGIN_PX)
            u0, v0 = int(max(lo[0], 0)), int(max(lo[1], 0))
            u1, v1 = int(min(hi[0], cam.width - 1)), int(min(hi[1], cam.height - 1))
            if u0 > u1 or v0 > v1:  # wholly outside the image
                out.append(none)
                continue
            rows = torch.arange(v0, v1 + 1, device=self.device)
            cols = torch.arange(u0, u1 + 1, device=self.device)
            out.append((rows[:, None] * cam.width + cols[None, :]).reshape(-1))
        return out

    def render(self, T_wc: np.ndarray) -> Dict[str, np.ndarray]:
        with render_threads():
            return self._render(T_wc)

    def _render(self, T_wc: np.ndarray) -> Dict[str, np.ndarray]:
        T = torch.from_numpy(np.asarray(T_wc, dtype=np.float64)).float().to(self.device)
        R, t = T[:3, :3], T[:3, 3]
        dirs_w = apply_linear(self._rays, R)  # rays rotated into the world (not @: see apply_linear)
        norm = dirs_w.norm(dim=1, keepdim=True)
        hit = self.scene.intersect(t.expand_as(dirs_w), dirs_w / norm, candidates=self._box_pixels(T_wc) if self.cull else None)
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
