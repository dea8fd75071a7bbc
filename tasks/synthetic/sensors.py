"""The frame camera (DAVIS APS-like) and the spinning LiDAR (VLP-16-like) of the rig."""
from __future__ import annotations

import dataclasses
from typing import Callable, Tuple

import numpy as np
import torch

from tasks.synthetic.geometry import apply_linear
from tasks.synthetic.render import render_threads
from tasks.synthetic.scene import Scene


@dataclasses.dataclass
class FrameCameraConfig:
    """Grayscale frames that are worse where real frame cameras are worse.

    Irradiance is averaged over ``exposure`` seconds (``n_sub`` renders: motion blur),
    scaled by ``gain``, limited to a dynamic range of ``dynamic_range_db`` below full
    scale (darker values sink into the noise floor, brighter ones clip at 1), passed
    through a gamma response, given read noise and quantised to 8 bits.
    """

    rate: float = 25.0
    exposure: float = 0.008
    n_sub: int = 3  # odd: the centre sample is at the frame time
    gain: float = 1.6
    dynamic_range_db: float = 55.0
    gamma: float = 1 / 2.2
    read_noise: float = 0.004


class FrameCamera:
    def __init__(self, config: FrameCameraConfig = FrameCameraConfig(), seed: int = 0) -> None:
        self.cfg, self.rng = config, np.random.default_rng(seed)

    def capture(self, render: Callable[[float], np.ndarray], t: float) -> np.ndarray:
        """uint8 ``[H, W]`` frame whose exposure is centred on ``t``."""
        c = self.cfg
        offs = (np.arange(c.n_sub) + 0.5) / c.n_sub - 0.5
        irr = np.mean([render(t + o * c.exposure) for o in offs], axis=0) * c.gain
        floor = 10 ** (-c.dynamic_range_db / 20)
        v = np.clip(irr, 0, 1)
        v = np.where(v < floor, 0.0, v)  # below the noise floor nothing is resolved
        v = v + self.rng.normal(0, c.read_noise, v.shape)
        v = np.clip(v, 0, 1) ** c.gamma
        return np.round(v * 255).astype(np.uint8)


# camera <- LiDAR: LiDAR axes x forward, y left, z up, mounted 10 cm above the camera
T_CAM_LIDAR = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.10], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


@dataclasses.dataclass
class LidarConfig:
    """VLP-16-like: 16 beams over +-15 degrees, ``azimuth_step`` degrees, 10 Hz."""

    beams: int = 16
    fov_deg: Tuple[float, float] = (-15.0, 15.0)
    azimuth_step: float = 0.4
    rate: float = 10.0
    min_range: float = 0.5
    max_range: float = 100.0
    range_noise: float = 0.01


class Lidar:
    """One full revolution per scan, taken at the scan time (no motion within a sweep)."""

    def __init__(self, scene: Scene, config: LidarConfig = LidarConfig(), T_cam_lidar: np.ndarray = T_CAM_LIDAR, seed: int = 0) -> None:
        self.scene, self.cfg, self.T_cam_lidar = scene, config, T_cam_lidar
        self.rng = np.random.default_rng(seed)
        el = np.radians(np.linspace(config.fov_deg[0], config.fov_deg[1], config.beams))
        az = np.radians(np.arange(0, 360, config.azimuth_step))
        E, A = np.meshgrid(el, az, indexing="ij")
        self.dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)

    def scan(self, T_wc: np.ndarray) -> np.ndarray:
        """float32 ``[P, 4]`` (x, y, z in the LiDAR frame, intensity) for camera pose ``T_wc``."""
        T_wl = T_wc @ self.T_cam_lidar
        d = torch.from_numpy(apply_linear(self.dirs, T_wl[:3, :3])).float()
        o = torch.from_numpy(T_wl[:3, 3]).float().expand_as(d)
        with render_threads():  # the same bits on every machine (see RENDER_THREADS)
            hit = self.scene.intersect(o, d)
            r = hit["t"].numpy().astype(np.float64) + self.rng.normal(0, self.cfg.range_noise, len(d))
            ok = (r > self.cfg.min_range) & (r < self.cfg.max_range)
            pts = self.dirs[ok] * r[ok, None]
            intensity = np.clip(self.scene.albedo(hit["point"][ok]).numpy(), 0, 1)
        return np.concatenate([pts, intensity[:, None]], 1).astype(np.float32)
