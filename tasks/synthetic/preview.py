"""A recorded sequence at a glance: events beside the frame, the depth and the LiDAR scan."""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional

import numpy as np

from tasks.eval.figures import pyplot, save
from tasks.synthetic.geometry import Pinhole
from tasks.synthetic.sensors import T_CAM_LIDAR

__all__ = ["sequence_figure"]


def sequence_figure(path: Path, rec: Dict, camera: Pinhole, scene_map: Optional[np.ndarray] = None, title: str = "") -> None:
    """Events as an image beside the frame, the depth and the LiDAR points projected."""
    plt = pyplot()

    i = len(rec["frame_ts"]) // 2
    t = rec["frame_ts"][i]
    ev = rec["events"]
    sel = (ev["t"] >= t - 0.01) & (ev["t"] < t + 0.01)
    img = np.zeros((camera.height, camera.width))
    np.add.at(img, (ev["y"][sel], ev["x"][sel]), ev["p"][sel])
    fig, ax = plt.subplots(1, 4, figsize=(16, 3.4))
    ax[0].imshow(rec["frames"][i], cmap="gray", vmin=0, vmax=255)
    ax[0].set_title(f"frame t={t:.2f}s")
    v = max(1, np.abs(img).max() / 2)
    ax[1].imshow(img, cmap="bwr", vmin=-v, vmax=v)
    ax[1].set_title(f"events +-10 ms ({sel.sum()}), red=ON")
    ax[2].imshow(rec["depth"][i], cmap="viridis")
    ax[2].set_title("depth (m)")
    ax[3].imshow(rec["frames"][i], cmap="gray", vmin=0, vmax=255)
    j = int(np.argmin(np.abs(rec["scan_ts"] - t))) if len(rec["scans"]) else None
    if j is not None:
        pts = rec["scans"][j][:, :3]
        pc = pts @ T_CAM_LIDAR[:3, :3].T + T_CAM_LIDAR[:3, 3]
        uv, z = camera.project(pc)
        ok = (z > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
        ax[3].scatter(uv[ok, 0], uv[ok, 1], c=z[ok], s=1, cmap="jet")
        ax[3].set_title("LiDAR scan projected")
    for a in ax:
        a.axis("off")
    fig.suptitle(title)
    save(fig, path, dpi=80)
