"""Procedural indoor scenes and a vectorised ray caster (torch, CPU or GPU).

A scene is a room (the inside of an axis-aligned box) with axis-aligned boxes in it. The
albedo is a function of the world position only (3-D value noise at a few octaves, plus
high-contrast stripes), so every view of a surface point sees the same texture. Shading
is Lambertian from a ceiling light plus ambient; optional emitters ("windows" and lamps)
on the walls are 100-1000x brighter than the walls, for high dynamic range.
"""
from __future__ import annotations

import dataclasses
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from tasks.synthetic.geometry import apply_linear, column_sum


@dataclasses.dataclass
class Box:
    lo: np.ndarray
    hi: np.ndarray
    albedo: float = 1.0


@dataclasses.dataclass
class Emitter:
    """An axis-aligned rectangle on a room wall: ``axis`` and ``side`` pick the wall,
    ``lo``/``hi`` bound the rectangle in world coordinates (the wall axis ignored)."""

    axis: int
    side: int
    lo: np.ndarray
    hi: np.ndarray
    radiance: float


@dataclasses.dataclass
class Scene:
    room_lo: np.ndarray
    room_hi: np.ndarray
    boxes: List[Box]
    emitters: List[Emitter]
    light: np.ndarray
    seed: int
    stripe_contrast: float = 0.35
    stripe_sharpness: float = 3.0
    patch_level: float = 0.6

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed + 7919)
        # a band-limited random field: plane waves at three scales (0.7, 1.5 and 4 cycles/m)
        freqs = np.repeat([0.7, 1.5, 4.0], 4)
        dirs = rng.normal(size=(len(freqs), 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        self._waves = torch.from_numpy((dirs * freqs[:, None] * 2 * np.pi).astype(np.float32))
        self._phase = torch.from_numpy(rng.uniform(0, 2 * np.pi, len(freqs)).astype(np.float32))
        self._amp = torch.from_numpy((np.repeat([0.5, 0.3, 0.2], 4) / 4 * 2).astype(np.float32))

    # ------------------------------------------------------------------ construction
    @staticmethod
    def room(seed: int = 0, size: Tuple[float, float, float] = (8.0, 6.0, 3.0), n_boxes: int = 6, hdr: bool = False) -> "Scene":
        """A room of ``size`` metres with ``n_boxes`` boxes; layout drawn from ``seed``."""
        rng = np.random.default_rng(seed)
        lo = np.array([-size[0] / 2, -size[1] / 2, 0.0])
        hi = np.array([size[0] / 2, size[1] / 2, size[2]])
        boxes = []
        for _ in range(n_boxes):
            dims = rng.uniform([0.4, 0.4, 0.3], [1.2, 1.2, 1.6])
            # boxes stand on the floor near the walls, leaving the middle free to fly
            side = rng.integers(4)
            cx = rng.uniform(lo[0] + 0.8, hi[0] - 0.8)
            cy = rng.uniform(lo[1] + 0.8, hi[1] - 0.8)
            if side == 0:
                cx = lo[0] + dims[0] / 2 + 0.1
            elif side == 1:
                cx = hi[0] - dims[0] / 2 - 0.1
            elif side == 2:
                cy = lo[1] + dims[1] / 2 + 0.1
            else:
                cy = hi[1] - dims[1] / 2 - 0.1
            c = np.array([cx, cy, dims[2] / 2])
            boxes.append(Box(c - dims / 2, c + dims / 2, float(rng.uniform(0.5, 1.0))))
        emitters = []
        if hdr:
            for _ in range(2):
                axis, side = int(rng.integers(2)), int(rng.integers(2))
                a = 1 - axis
                centre = rng.uniform(lo[a] + 1.5, hi[a] - 1.5)
                elo, ehi = lo.copy(), hi.copy()
                elo[a], ehi[a] = centre - 0.6, centre + 0.6
                elo[2], ehi[2] = 1.0, 2.2
                emitters.append(Emitter(axis, side, elo, ehi, float(rng.uniform(100, 1000))))
        light = np.array([0.0, 0.0, size[2] - 0.05])
        return Scene(lo, hi, boxes, emitters, light, seed)

    def free_space(self, margin: float = 0.8) -> Tuple[np.ndarray, np.ndarray]:
        """A box of camera positions away from walls, floor, ceiling and boxes' tops."""
        top = max([b.hi[2] for b in self.boxes], default=0.0)
        lo = self.room_lo + margin
        hi = self.room_hi - margin
        lo[2] = max(lo[2], min(top + 0.3, hi[2] - 0.2))
        return lo, hi

    # ------------------------------------------------------------------ texture
    def albedo(self, p: Tensor) -> Tensor:
        """Albedo in (0, 1] at world points ``p`` ``[R, 3]`` (a function of position only).

        Mostly plain walls with gentle shading variation, and textured patches (posters,
        clutter: high-contrast stripes) over about a quarter of the surface, as indoor
        scenes are: most pixels see little texture, edges are where events come from.
        """
        w = self._waves.to(p.device)
        # sin(p w^T + phase) * amp, in place (the same operations in the same order): the
        # [R, 12] wave arrays are the largest a render makes
        waves = apply_linear(p, w)
        waves += self._phase.to(p.device)
        waves.sin_().mul_(self._amp.to(p.device))
        field = waves.sum(1)  # ~[-1, 1]
        patch = torch.sigmoid(10 * (waves[:, 4:8].sum(1) * 2 - self.patch_level))  # ~25% of the area
        stripes = 0.5 + 0.5 * torch.tanh(self.stripe_sharpness * torch.sin(p[:, 0] * 9.0 + p[:, 1] * 6.0 + p[:, 2] * 7.5 + 2 * field))
        return (0.45 + 0.06 * field + patch * self.stripe_contrast * (stripes - 0.5)).clamp(0.03, 1.0)

    # ------------------------------------------------------------------ ray casting
    def intersect(self, origins: Tensor, dirs: Tensor, candidates: Optional[Sequence[Optional[Tensor]]] = None) -> Dict[str, Tensor]:
        """First hit of rays (float32 ``[R, 3]`` each) with the room and boxes.

        Returns ``t`` (ray parameter, metres along unit rays), ``point`` ``[R, 3]``,
        ``normal`` ``[R, 3]`` (facing the ray), ``box_albedo`` ``[R]`` and ``radiance``
        ``[R]`` (emission, 0 where none).

        ``candidates`` (optional, one entry per box in ``self.boxes``): int64 indices ``[M_k]``
        of the rays that may hit box ``k`` (``None``: every ray). A culling hint only: the slab
        test then runs on those rays alone, with the same operations on the same values, so
        the result is bit-for-bit the one without it provided no ray outside ``candidates[k]``
        hits box ``k`` (:meth:`tasks.synthetic.render.Renderer` lists the pixels of each box's
        projected bounding rectangle, with a margin).
        """
        dev, dt = origins.device, dirs.dtype
        inv = 1.0 / torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
        # one origin for every ray (a camera or LiDAR centre) keeps the slab terms small; an
        # origin expanded over the rays (stride 0, as the renderer and the LiDAR pass it) is
        # one by construction, which spares comparing every row
        same = (origins.stride(0) == 0 or bool((origins == origins[:1]).all())) if len(origins) else True
        o = origins[:1] if same else origins
        lo = torch.as_tensor(self.room_lo, dtype=dt, device=dev)
        hi = torch.as_tensor(self.room_hi, dtype=dt, device=dev)
        t_hit, axis = torch.maximum((lo - o) * inv, (hi - o) * inv).min(dim=1)  # leaving the room
        albedo = torch.ones_like(t_hit)
        if candidates is not None and len(candidates) != len(self.boxes):
            raise ValueError(f"candidates has {len(candidates)} entries for {len(self.boxes)} boxes: give one per box (None: every ray)")
        for k, box in enumerate(self.boxes):
            idx = None if candidates is None else candidates[k]
            if idx is not None and idx.numel() == 0:
                continue  # no ray can reach this box
            # the rays tested against this box: all, or the candidates (an exact subset: see above)
            inv_k, o_k = (inv, o) if idx is None else (inv[idx], o if same else o[idx])
            a = (torch.as_tensor(box.lo, dtype=dt, device=dev) - o_k) * inv_k
            b = (torch.as_tensor(box.hi, dtype=dt, device=dev) - o_k) * inv_k
            tnear, ax = torch.minimum(a, b).max(dim=1)
            tout = torch.maximum(a, b).amin(dim=1)
            t_k, axis_k, albedo_k = (t_hit, axis, albedo) if idx is None else (t_hit[idx], axis[idx], albedo[idx])
            hit = (tnear <= tout) & (tnear > 1e-4) & (tnear < t_k)
            new = torch.where(hit, tnear, t_k), torch.where(hit, ax, axis_k), torch.where(hit, box.albedo, albedo_k)
            if idx is None:
                t_hit, axis, albedo = new
            else:
                t_hit[idx], axis[idx], albedo[idx] = new
        # the face normal faces the ray along the hit axis
        normal = torch.zeros_like(dirs).scatter_(1, axis[:, None], -torch.sign(dirs.gather(1, axis[:, None])))
        point = origins + dirs * t_hit[:, None]
        radiance = torch.zeros_like(t_hit)
        for e in self.emitters:
            wall = self.room_lo[e.axis] if e.side == 0 else self.room_hi[e.axis]
            on_wall = (point[:, e.axis] - wall).abs() < 1e-3
            inside = on_wall
            for a in range(3):
                if a != e.axis:
                    inside = inside & (point[:, a] >= e.lo[a]) & (point[:, a] <= e.hi[a])
            radiance = torch.where(inside, torch.full_like(radiance, e.radiance), radiance)
        return {"t": t_hit, "point": point, "normal": normal, "box_albedo": albedo, "radiance": radiance}

    def shade(self, hit: Dict[str, Tensor]) -> Tensor:
        """Scene radiance ``[R]`` at the hits (view-independent: Lambert + ambient + emission)."""
        light = torch.as_tensor(self.light, dtype=hit["point"].dtype, device=hit["point"].device)
        to_l = light - hit["point"]
        dist2 = column_sum(to_l * to_l).clamp_min(0.25)
        lambert = (column_sum(to_l * hit["normal"]) / dist2.sqrt()).clamp_min(0)
        light_term = 0.35 + 0.65 * lambert * (4.0 / dist2).clamp(max=1.0)
        diffuse = self.albedo(hit["point"]) * hit["box_albedo"] * light_term
        return torch.where(hit["radiance"] > 0, hit["radiance"], diffuse)

    def sample_surface(self, rng: np.random.Generator, density: float = 400.0) -> np.ndarray:
        """Dense map: float32 ``[P, 3]`` points uniform on every visible surface (per m^2)."""
        faces = []
        for lo, hi, inside in [(self.room_lo, self.room_hi, True)] + [(b.lo, b.hi, False) for b in self.boxes]:
            for axis in range(3):
                for side in (0, 1):
                    if not inside and axis == 2 and side == 0:
                        continue  # box bottoms rest on the floor
                    faces.append((lo, hi, axis, side))
        pts = []
        for lo, hi, axis, side in faces:
            others = [a for a in range(3) if a != axis]
            area = (hi[others[0]] - lo[others[0]]) * (hi[others[1]] - lo[others[1]])
            n = max(1, int(area * density))
            p = np.empty((n, 3))
            for a in others:
                p[:, a] = rng.uniform(lo[a], hi[a], n)
            p[:, axis] = lo[axis] if side == 0 else hi[axis]
            pts.append(p)
        pts = np.concatenate(pts)
        # drop points hidden inside boxes (room faces covered by a box, box faces touching)
        keep = np.ones(len(pts), bool)
        for b in self.boxes:
            keep &= ~np.all((pts > b.lo + 1e-6) & (pts < b.hi - 1e-6), axis=1)
        return pts[keep].astype(np.float32)
