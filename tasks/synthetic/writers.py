"""Writers to the real dataset layouts (MVSEC, VECtor, ECD, N-Caltech101, N-Cars).

Every writer writes to a temporary name and renames when done, so a partial file is never
mistaken for a complete one.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, Sequence

import numpy as np

from tasks.core.geometry import rotation_to_quaternion

from tasks.synthetic.geometry import Pinhole

MVSEC_T0 = 1_506_117_000.0  # ROS-epoch seconds, like MVSEC's indoor_flying recordings
VECTOR_T0_US = 1_643_000_000_000_000  # microseconds


def _atomic(path: Path):
    """Context: yields a temporary path next to ``path``; renamed to ``path`` on success."""

    class _Ctx:
        def __enter__(self):
            path.parent.mkdir(parents=True, exist_ok=True)
            self.tmp = path.with_name(path.name + ".partial")
            return self.tmp

        def __exit__(self, exc_type, exc, tb):
            if exc_type is None:
                os.replace(self.tmp, path)
            elif self.tmp.exists():
                self.tmp.unlink()
            return False

    return _Ctx()


def _img_opts(a: np.ndarray) -> Dict:
    """One chunk per image, LZF-compressed (fast, lossless, readable by every h5py)."""
    if a.ndim < 3 or len(a) == 0:
        return {}
    return {"chunks": (1,) + tuple(a.shape[1:]), "compression": "lzf"}


def write_kalibr_yaml(path: Path, camera: Pinhole, T_cam_lidar: np.ndarray) -> None:
    """Kalibr-style calibration (``cam0``: intrinsics, distortion, resolution, T_cam_lidar)."""
    rows = "\n".join("  - [" + ", ".join(f"{v:.9f}" for v in r) + "]" for r in T_cam_lidar)
    text = (
        "cam0:\n"
        "  T_cam_lidar:\n" + rows + "\n"
        "  camera_model: pinhole\n"
        "  distortion_coeffs: [0.0, 0.0, 0.0, 0.0]\n"
        "  distortion_model: equidistant\n"
        f"  intrinsics: [{camera.fx}, {camera.fy}, {camera.cx}, {camera.cy}]\n"
        f"  resolution: [{camera.width}, {camera.height}]\n"
    )
    with _atomic(path) as tmp:
        tmp.write_text(text)


def write_mvsec(
    out: Path,
    seq: str,
    events: np.ndarray,
    frames: np.ndarray,
    frame_ts: np.ndarray,
    poses_wc: np.ndarray,
    pose_ts: np.ndarray,
    depth: np.ndarray,
    depth_ts: np.ndarray,
    flow: np.ndarray,
    flow_ts: np.ndarray,
    scans: Sequence[np.ndarray],
    scan_ts: np.ndarray,
    camera: Pinhole,
    T_cam_lidar: np.ndarray,
    t0: float = MVSEC_T0,
) -> Dict[str, Path]:
    """MVSEC HDF5 release layout: ``<seq>_data.hdf5``, ``<seq>_gt.hdf5``, calibration yaml.

    ``events``: structured (x, y, t seconds from 0, p -1/+1); times are shifted by ``t0``
    to ROS-epoch seconds. ``poses_wc``: camera-to-world (MVSEC's ``davis/left/pose``).
    ``flow[i]``: pixel displacement from ``flow_ts[i]`` to ``flow_ts[i + 1]``.
    """
    import h5py

    out = Path(out)
    data_path, gt_path = out / f"{seq}_data.hdf5", out / f"{seq}_gt.hdf5"
    ev = np.stack([events["x"].astype(np.float64), events["y"].astype(np.float64), events["t"] + t0,
                   events["p"].astype(np.float64)], 1)
    with _atomic(data_path) as tmp, h5py.File(tmp, "w") as f:
        g = f.create_group("davis/left")
        g.create_dataset("events", data=ev, chunks=(min(len(ev), 65536) or 1, 4))
        g.create_dataset("image_raw", data=frames, dtype=np.uint8, **_img_opts(frames))
        g.create_dataset("image_raw_ts", data=frame_ts + t0)
        g.create_dataset("image_raw_event_inds", data=np.searchsorted(ev[:, 2], frame_ts + t0) - 1)
        g.create_dataset("imu", data=np.zeros((0, 6)))
        g.create_dataset("imu_ts", data=np.zeros(0))
        maxpts = max((len(s) for s in scans), default=0)
        vel = np.full((len(scans), maxpts, 4), np.nan, np.float32)
        for i, s in enumerate(scans):
            vel[i, : len(s)] = s
        f.create_dataset("velodyne/scans", data=vel)
        f.create_dataset("velodyne/scans_ts", data=scan_ts + t0)
    with _atomic(gt_path) as tmp, h5py.File(tmp, "w") as f:
        g = f.create_group("davis/left")
        g.create_dataset("pose", data=poses_wc)
        g.create_dataset("pose_ts", data=pose_ts + t0)
        g.create_dataset("odometry", data=poses_wc)
        g.create_dataset("odometry_ts", data=pose_ts + t0)
        g.create_dataset("depth_image_raw", data=depth.astype(np.float32), **_img_opts(depth))
        g.create_dataset("depth_image_raw_ts", data=depth_ts + t0)
        # no lens distortion here: the rectified depth is the raw one (an HDF5 hard link, no copy)
        g["depth_image_rect"] = g["depth_image_raw"]
        g["depth_image_rect_ts"] = g["depth_image_raw_ts"]
        g.create_dataset("flow_dist", data=flow.astype(np.float32), **_img_opts(flow))
        g.create_dataset("flow_dist_ts", data=flow_ts + t0)
    calib = out / f"camchain-imucam-{seq.split('_')[0]}.yaml"
    write_kalibr_yaml(calib, camera, T_cam_lidar)
    return {"data": data_path, "gt": gt_path, "calib": calib}


def write_ecd(out: Path, events: np.ndarray, frames: np.ndarray, frame_ts: np.ndarray, poses_wc: np.ndarray,
              pose_ts: np.ndarray, camera: Pinhole) -> Path:
    """ECD sequence folder: events.txt (t x y p, p 0/1), images.txt + images/, groundtruth.txt, calib.txt."""
    from PIL import Image

    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    for i, fr in enumerate(frames):
        Image.fromarray(fr).save(out / "images" / f"frame_{i:08d}.png")
    with _atomic(out / "images.txt") as tmp:
        tmp.write_text("".join(f"{t:.9f} images/frame_{i:08d}.png\n" for i, t in enumerate(frame_ts)))
    with _atomic(out / "events.txt") as tmp:
        np.savetxt(tmp, np.stack([events["t"], events["x"], events["y"], (events["p"] > 0).astype(int)], 1),
                   fmt=["%.9f", "%d", "%d", "%d"])
    q = rotation_to_quaternion(poses_wc[:, :3, :3])
    gt = np.concatenate([pose_ts[:, None], poses_wc[:, :3, 3], q], 1)
    with _atomic(out / "groundtruth.txt") as tmp:
        np.savetxt(tmp, gt, fmt="%.9f")
    with _atomic(out / "calib.txt") as tmp:
        tmp.write_text(f"{camera.fx} {camera.fy} {camera.cx} {camera.cy} 0 0 0 0 0\n")
    (out / "imu.txt").write_text("")
    return out


def write_vector(out: Path, seq: str, events: np.ndarray, poses_wl: np.ndarray, pose_ts: np.ndarray,
                 dense_map: np.ndarray, camera: Pinhole, T_cam_lidar: np.ndarray, t_offset_us: int = VECTOR_T0_US) -> Dict[str, Path]:
    """VECtor-style: events h5 (us, 0/1 polarity, ms_to_idx, t_offset), gt.txt, calibration, .pcd map."""
    import h5py

    out = Path(out)
    t_us = np.round(events["t"] * 1e6).astype(np.int64)
    ev_path = out / f"{seq}1.synced.left_event.hdf5"
    with _atomic(ev_path) as tmp, h5py.File(tmp, "w") as f:
        f.create_dataset("events/x", data=events["x"].astype(np.uint16))
        f.create_dataset("events/y", data=events["y"].astype(np.uint16))
        f.create_dataset("events/t", data=t_us)
        f.create_dataset("events/p", data=(events["p"] > 0).astype(np.uint8))
        n_ms = int(t_us[-1] // 1000) + 1 if len(t_us) else 0
        f.create_dataset("ms_to_idx", data=np.searchsorted(t_us, np.arange(n_ms) * 1000).astype(np.uint64))
        f.create_dataset("t_offset", data=np.int64(t_offset_us))
    q = rotation_to_quaternion(poses_wl[:, :3, :3])
    gt = np.concatenate([(pose_ts + t_offset_us * 1e-6)[:, None], poses_wl[:, :3, 3], q], 1)
    gt_path = out / f"{seq}1.synced.gt.txt"
    with _atomic(gt_path) as tmp:
        with open(tmp, "w") as fh:
            fh.write("# synthetic VECtor-style ground truth (LiDAR/body pose in the map frame)\n")
            fh.write("# timestamp[s] x y z qx qy qz qw\n")
            np.savetxt(fh, gt, fmt="%.9f")
    with _atomic(out / "left_event_camera_intrinsic_results.yaml") as tmp:
        tmp.write_text(f"camera_matrix:\n  data: [{camera.fx}, 0.0, {camera.cx}, 0.0, {camera.fy}, {camera.cy}, 0.0, 0.0, 1.0]\n"
                       f"distortion_coefficients:\n  data: [0.0, 0.0, 0.0, 0.0, 0.0]\nimage_width: {camera.width}\nimage_height: {camera.height}\n")
    rows = "\n".join("    - [" + ", ".join(f"{v:.9f}" for v in r) + "]" for r in T_cam_lidar)
    with _atomic(out / "camera_lidar_extrinsic_results.yaml") as tmp:
        tmp.write_text("cam0:\n  T_cam_lidar:\n" + rows + "\n")
    pcd = out / f"{seq}.pcd"
    write_pcd(pcd, dense_map)
    return {"events": ev_path, "gt": gt_path, "map": pcd}


def write_pcd(path: Path, points: np.ndarray) -> None:
    """ASCII PCD v0.7 of float32 ``[P, 3]`` points."""
    header = (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
              f"WIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\nDATA ascii\n")
    with _atomic(Path(path)) as tmp:
        with open(tmp, "w") as fh:
            fh.write(header)
            np.savetxt(fh, points, fmt="%.5f")


def write_ncaltech_bin(path: Path, x: np.ndarray, y: np.ndarray, t_us: np.ndarray, p: np.ndarray) -> None:
    """N-Caltech101 ATIS ``.bin``: 5 bytes per event (x, y, pol<<7 | t[22:16], t[15:8], t[7:0]).

    Timestamps must fit in 23 bits (8.4 s; samples last ~0.3 s), so no overflow records are written.
    """
    t_us = np.asarray(t_us, dtype=np.int64)
    if len(t_us) and (t_us.min() < 0 or t_us.max() >= 2**23):
        raise ValueError("N-Caltech101 timestamps must lie in [0, 2**23) microseconds")
    if len(x) and (x.max() > 255 or y.max() > 239):
        raise ValueError("N-Caltech101 coordinates must fit x <= 255, y <= 239 (y = 240 marks overflow)")
    raw = np.zeros((len(t_us), 5), np.uint8)
    raw[:, 0], raw[:, 1] = x, y
    raw[:, 2] = ((np.asarray(p) > 0).astype(np.uint8) << 7) | ((t_us >> 16) & 0x7F).astype(np.uint8)
    raw[:, 3] = (t_us >> 8) & 0xFF
    raw[:, 4] = t_us & 0xFF
    with _atomic(Path(path)) as tmp:
        tmp.write_bytes(raw.tobytes())


def write_ncars_dat(path: Path, x: np.ndarray, y: np.ndarray, t_us: np.ndarray, p: np.ndarray) -> None:
    """Prophesee ``.dat`` (N-Cars): '%' header, event type 0 and size 8, then (uint32 t, uint32 addr)."""
    addr = (np.asarray(x, np.uint32) & 0x3FFF) | ((np.asarray(y, np.uint32) & 0x3FFF) << 14) | ((np.asarray(p) > 0).astype(np.uint32) << 28)
    rec = np.empty(len(addr), dtype=[("t", "<u4"), ("a", "<u4")])
    rec["t"], rec["a"] = np.asarray(t_us, np.uint32), addr
    with _atomic(Path(path)) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(b"% Data file containing CD events.\n% Version 2\n% synthetic ep2t N-Cars-like sample\n")
            fh.write(bytes([0, 8]))
            fh.write(rec.tobytes())
