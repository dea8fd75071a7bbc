"""E2P dataset construction (paper Sec. 3.3), its HDF5 cache, Dataset and collate.

A sample is one FEN window of events (default 20000) with the ground-truth camera pose
at the window's middle time, a 256x256 crop (intrinsics shifted; random for training,
the MVSEC centre crop for evaluation), the grayscale frame nearest in time with the same
crop, and the map points inside the crop's viewing frustum, sampled to a fixed count.

Conventions: ``T_cw`` maps world to camera coordinates; points are stored in
the world frame; events as float32 (x, y in crop pixels, t seconds from the window start,
p in {-1, +1}).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ep2t import sample_events
from tasks.core.engine import derive_seed
from tasks.core.geometry import SUCCESS_RE_DEG, SUCCESS_TE_M, camera_centre, invert, pose_errors

from tasks.eval.figures import pyplot, save
from tasks.data.common import require_file
from tasks.data.windows import crop_window


def retrieval_oracle(q_pose: np.ndarray, g_pose: np.ndarray, te_thr: float = SUCCESS_TE_M, re_thr: float = SUCCESS_RE_DEG,
                     chunk: int = 256) -> float:
    """Share of queries ``q_pose [Q, 4, 4]`` for which some gallery pose ``g_pose [G, 4, 4]``
    meets both thresholds (by default the success ones): the best any retrieval could do."""
    hits = []
    for a in range(0, len(q_pose), chunk):
        re, te = pose_errors(q_pose[a : a + chunk, None], g_pose[None])
        hits.append(((te < te_thr) & (re < re_thr)).any(1))
    return float(np.concatenate(hits).mean()) if hits else float("nan")


# ---------------------------------------------------------------- frustum selection
def frustum_planes(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Inward normals ``[4, 3]`` of the side planes through the camera centre and the
    corners of the image rectangle ``[-0.5, W - 0.5] x [-0.5, H - 0.5]`` (camera frame)."""
    Kinv = np.linalg.inv(K)
    c = np.array([[-0.5, -0.5, 1], [width - 0.5, -0.5, 1], [width - 0.5, height - 0.5, 1], [-0.5, height - 0.5, 1]])
    rays = c @ Kinv.T
    n = np.cross(rays, np.roll(rays, -1, axis=0))  # consecutive corners, clockwise in the image
    centre = np.array([(width - 1) / 2, (height - 1) / 2, 1.0]) @ Kinv.T
    return n * np.sign(n @ centre)[:, None]


def frustum_mask(points_cam: np.ndarray, K: np.ndarray, width: int, height: int, near: float = 0.1, far: float = 50.0) -> np.ndarray:
    """bool ``[P]``: points (camera frame ``[P, 3]``) inside the viewing frustum.

    The four side planes pass through the camera centre and the image corners; for a
    pinhole without skew their half-spaces are ``x >= a z``, ``x <= b z``, ``y >= c z``,
    ``y <= d z`` with ``a = (-0.5 - cx) / fx`` and so on (the normals of
    :func:`frustum_planes`, written per axis), plus the near/far limits: multiplies and
    compares only, no division and no projection.
    """
    if abs(K[0, 1]) > 1e-12:
        n = frustum_planes(K, width, height)  # skewed intrinsics: the general plane test
        z = points_cam[:, 2]
        return (z >= near) & (z <= far) & ((points_cam @ n.T) >= 0).all(1)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x, y, z = points_cam[:, 0], points_cam[:, 1], points_cam[:, 2]
    m = (z >= near) & (z <= far)
    m &= x >= ((-0.5 - cx) / fx) * z
    m &= x <= ((width - 0.5 - cx) / fx) * z
    m &= y >= ((-0.5 - cy) / fy) * z
    m &= y <= ((height - 0.5 - cy) / fy) * z
    return m


def frustum_mask_naive(points_cam: np.ndarray, K: np.ndarray, width: int, height: int, near: float = 0.1, far: float = 50.0) -> np.ndarray:
    """Reference: project every point and keep those landing on the image."""
    out = np.zeros(len(points_cam), bool)
    for i, (x, y, z) in enumerate(points_cam):
        if z < near or z > far:
            continue
        u = K[0, 0] * x / z + K[0, 2]
        v = K[1, 1] * y / z + K[1, 2]
        out[i] = (-0.5 <= u <= width - 0.5) and (-0.5 <= v <= height - 0.5)
    return out


def frustum_mask_projection(points_cam: np.ndarray, K: np.ndarray, width: int, height: int, near: float = 0.1, far: float = 50.0) -> np.ndarray:
    """Naive projection, vectorised (the fair speed baseline for :func:`frustum_mask`)."""
    z = points_cam[:, 2]
    ok = (z >= near) & (z <= far)
    zs = np.where(ok, z, 1.0)
    u = K[0, 0] * points_cam[:, 0] / zs + K[0, 2]
    v = K[1, 1] * points_cam[:, 1] / zs + K[1, 2]
    return ok & (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the first) per ``voxel``-sized cell of ``points`` ``[N, 3]``, in input order.

    The three cell indices are packed into one int64 (mixed radix over their ranges): a 1-D
    ``np.unique`` is much faster than the row-wise ``axis=0`` one and, the packing being
    one-to-one, it keeps the same first point of every cell (:func:`voxel_downsample_reference`; tested). Ranges too wide to
    pack take the reference."""
    if len(points) == 0 or voxel <= 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    lo = keys.min(0)
    span = [int(v) for v in keys.max(0) - lo + 1]
    if span[0] * span[1] * span[2] >= 2**62:
        return voxel_downsample_reference(points, voxel)
    k = keys - lo
    flat = (k[:, 0] * span[1] + k[:, 1]) * span[2] + k[:, 2]
    _, first = np.unique(flat, return_index=True)  # return_index: a stable sort, the first occurrence
    return points[np.sort(first)]


def voxel_downsample_reference(points: np.ndarray, voxel: float) -> np.ndarray:
    """:func:`voxel_downsample` by a row-wise ``np.unique`` on the cell indices (the reference)."""
    if len(points) == 0 or voxel <= 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def map_from_scans(seq, voxel: float = 0.05) -> np.ndarray:
    """World-frame map from an MVSEC sequence's LiDAR scans and GT poses (float32 ``[M, 3]``)."""
    if seq.calib is None or "T_cam_lidar" not in seq.calib:
        raise KeyError(f"{seq.data_path}: calibration with cam0.T_cam_lidar needed to place LiDAR scans; pass calib=")
    T_cl = seq.calib["T_cam_lidar"]
    scans, ts = seq.scans()
    pts = []
    for i, t in enumerate(ts):
        if t < seq.poses.ts[0] or t > seq.poses.ts[-1]:
            continue
        s = seq.scan(i)[:, :3].astype(np.float64)
        T = seq.pose(t) @ T_cl
        pts.append(s @ T[:3, :3].T + T[:3, 3])
    if not pts:
        raise ValueError(f"{seq.data_path}: no LiDAR scan inside the pose time range")
    return voxel_downsample(np.concatenate(pts), voxel).astype(np.float32)


# ---------------------------------------------------------------- building samples
def build_samples(seq, world_map: np.ndarray, fen: int = 20000, crop: int = 256, n_points: int = 4096,
                  mode: str = "eval", seed: int = 0, max_windows: Optional[int] = None, near: float = 0.1,
                  far: float = 50.0, skip_empty: bool = False, progress=None, stride: Optional[int] = None,
                  scene_points: int = 1024, scene_radius: float = 6.0, prior_noise: float = 0.5) -> List[Dict]:
    """E2P samples of one sequence (list of dicts of numpy arrays), see the module docstring.

    ``stride`` (events between window starts, default ``fen``) < ``fen`` gives overlapping
    windows, e.g. a denser retrieval gallery.

    For registration by classification (DeepI2P) each sample also holds ``scene_points``
    (``[scene_points, 3]`` world points, inside *and* outside the frustum): the map within
    ``scene_radius`` m of ``scene_prior``, a position prior = the camera centre plus Gaussian
    noise (``prior_noise`` m horizontally, a fifth of it vertically), as a coarse GPS/odometry
    fix would give. ``scene_points=0`` leaves them out. The radius must reach what the camera
    sees from the true position, or the faced wall lies beyond it and the window has no
    scene point in view (``tasks.experiments.registration.scene_radius`` measures this per radius).
    """
    from ep2t import fen_windows


    if mode not in ("train", "eval"):
        raise ValueError(f"mode={mode!r} must be 'train' (random crops) or 'eval' (centre crop)")
    rng = np.random.default_rng(seed)
    # the prior and the scene points draw from their own stream: changing DeepI2P's scene
    # settings must not change the crops and map points every other method sees
    rng_scene = np.random.default_rng([seed, 1])
    K = seq.calib["K"]
    W, H = seq.calib["resolution"]
    if W < crop or H < crop:
        raise ValueError(f"{seq.data_path}: sensor {W}x{H} smaller than the {crop}x{crop} crop")
    frames, frame_ts = seq.frames()
    t_all = seq.times()
    wins = fen_windows(t_all, fen, stride=stride)
    t_lo, t_hi = seq.poses.ts[0], seq.poses.ts[-1]
    idx = [w for w in range(len(wins)) if t_lo <= (wins.t_start[w] + wins.t_end[w]) / 2 <= t_hi]
    if max_windows is not None and len(idx) > max_windows:
        idx = [idx[i] for i in np.linspace(0, len(idx) - 1, max_windows).round().astype(int)]
    out = []
    for w in idx:
        ev = seq.events(int(wins.start[w]), int(wins.stop[w]))
        t_mid = float((wins.t_start[w] + wins.t_end[w]) / 2)
        if mode == "eval":
            x0, y0 = (W - crop) // 2, (H - crop) // 2  # 45, 2 on MVSEC: the EV-FlowNet crop
        else:
            x0, y0 = int(rng.integers(0, W - crop + 1)), int(rng.integers(0, H - crop + 1))
        events = crop_window(ev, float(wins.t_start[w]), x0, y0, crop, crop)
        Kc = K.copy()
        Kc[0, 2] -= x0
        Kc[1, 2] -= y0
        T_cw = invert(seq.pose(t_mid))
        pc = world_map.astype(np.float64) @ T_cw[:3, :3].T + T_cw[:3, 3]
        sel = np.nonzero(frustum_mask(pc, Kc, crop, crop, near, far))[0]
        if len(sel) == 0:
            if skip_empty:
                continue
            raise ValueError(f"{seq.data_path}: empty frustum at t={t_mid:.6f} (no map point in view); "
                             "check the map and poses, or pass skip_empty=True")
        pick = rng.choice(sel, n_points, replace=len(sel) < n_points)
        fi = int(np.argmin(np.abs(frame_ts - t_mid)))
        extra = {}
        if scene_points:
            C = camera_centre(T_cw)
            prior = C + rng_scene.normal(0, prior_noise, 3) * np.array([1.0, 1.0, 0.2])
            near_idx = np.nonzero(np.linalg.norm(world_map - prior, axis=1) < scene_radius)[0]
            if len(near_idx) == 0:
                near_idx = np.argsort(np.linalg.norm(world_map - prior, axis=1))[:scene_points]
            sp = rng_scene.choice(near_idx, scene_points, replace=len(near_idx) < scene_points)
            extra = {"scene_points": world_map[sp].astype(np.float32), "scene_prior": prior.astype(np.float32)}
        out.append({**extra, "events": events, "frame": np.asarray(frames[fi])[y0 : y0 + crop, x0 : x0 + crop],
                    "points": world_map[pick].astype(np.float32), "T_cw": T_cw.astype(np.float32),
                    "K": Kc.astype(np.float32), "crop": np.array([x0, y0], np.int32), "t": t_mid,
                    "frame_dt": float(frame_ts[fi] - t_mid), "seq": seq.name, "n_in_frustum": len(sel)})
        if progress:
            progress(1)
    return out


# ---------------------------------------------------------------- the cache
def check_build_id(path: Path, file_id) -> None:
    """Refuse a split whose build id differs from its folder's ``manifest.json`` (see E2PDataset)."""
    manifest = path.parent / "manifest.json"
    if not manifest.is_file():
        raise ValueError(f"{path}: no manifest.json beside it: the build that wrote this folder did not finish; "
                         "rebuild it with python -m tasks e2p-build (or read a lone file with standalone=True)")
    try:
        want = json.loads(manifest.read_text()).get("build_id")
    except (OSError, ValueError) as e:
        raise ValueError(f"{manifest}: unreadable manifest ({e}); rebuild the cache") from None
    if isinstance(file_id, bytes):
        file_id = file_id.decode()
    if want is None or file_id != want:
        raise ValueError(f"{path}: written by build {file_id!r}, but {manifest} is build {want!r}: the folder mixes "
                         "two builds (an interrupted rebuild); rebuild it")


def write_cache(path, samples: Sequence[Dict], attrs: Optional[Dict] = None) -> Path:
    """All samples of a split in one HDF5 file, written to ``<path>.partial`` then renamed."""
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    lens = np.array([len(s["events"]) for s in samples], np.int64)
    with h5py.File(tmp, "w") as f:
        f.create_dataset("events", data=np.concatenate([s["events"] for s in samples]) if samples else np.zeros((0, 4), np.float32))
        f.create_dataset("event_offsets", data=np.concatenate([[0], np.cumsum(lens)]))
        for k in ("frame", "points", "T_cw", "K", "crop", "scene_points", "scene_prior"):
            if k in ("scene_points", "scene_prior") and not (samples and k in samples[0]):
                continue  # optional (DeepI2P)
            f.create_dataset(k, data=np.stack([s[k] for s in samples]) if samples else np.zeros((0,)))
        for k in ("t", "frame_dt", "n_in_frustum"):
            f.create_dataset(k, data=np.array([s[k] for s in samples]))
        f.create_dataset("seq", data=np.array([s["seq"] for s in samples], dtype="S64"))
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
        f.attrs["complete"] = True
    os.replace(tmp, path)
    return path


class E2PDataset(torch.utils.data.Dataset):
    """Samples of an E2P cache file; items are dicts of numpy arrays (see ``build_samples``).

    A split written by a build (``python -m tasks e2p-build``) carries the build's id, and so
    does the folder's ``manifest.json``, which the build removes first and writes last: a
    split is read only when both ids agree, so a folder left half-rebuilt (new ``train.h5``,
    old ``test.h5``, no manifest or an old one) is refused, never mixed. ``standalone=True``
    reads a file written by :func:`write_cache` on its own, outside any build.
    """

    def __init__(self, path, standalone: bool = False) -> None:
        import h5py

        self.path = require_file(path, "E2P cache", "build it with: python -m tasks e2p-build")
        try:
            f = h5py.File(self.path, "r")
        except OSError as e:
            raise ValueError(f"{self.path}: not a readable HDF5 file ({e}); delete it and rebuild") from None
        with f:
            if not f.attrs.get("complete", False):
                raise ValueError(f"{self.path}: incomplete cache (interrupted build); delete it and rebuild")
            self._n = int(f["t"].shape[0])
            self.attrs = dict(f.attrs)
        if not standalone:
            check_build_id(self.path, self.attrs.get("build_id"))
        self._f = None

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> Dict:
        import h5py

        if self._f is None:  # opened lazily, once per worker process
            self._f = h5py.File(self.path, "r")
        return _item(self._f, i)

    def all_items(self) -> List[Dict]:
        """``[self[i] for i in range(len(self))]``, the same dicts with the same arrays, read
        with one HDF5 read per dataset instead of one per item and key (a split of 836
        windows: about 3 s fewer, in every process that loads it). ``events`` are views into
        the one events array read."""
        import h5py

        with h5py.File(self.path, "r") as f:
            cols = {k: f[k][:] for k in _COLUMNS if k in f}
        return [_item(cols, i) for i in range(self._n)]


# the datasets an item is read from (scene_points and scene_prior are optional: DeepI2P's)
_COLUMNS = ("event_offsets", "events", "frame", "points", "T_cw", "K", "crop", "t", "seq", "scene_points", "scene_prior")


def _item(src, i: int) -> Dict:
    """Item ``i`` of a cache from ``src``: the open HDF5 file, or its datasets read whole
    (name -> array); both index alike."""
    a, b = src["event_offsets"][i], src["event_offsets"][i + 1]
    item = {"events": src["events"][a:b], "frame": src["frame"][i], "points": src["points"][i], "T_cw": src["T_cw"][i],
            "K": src["K"][i], "crop": src["crop"][i], "t": float(src["t"][i]), "seq": src["seq"][i].decode()}
    if "scene_points" in src:
        item["scene_points"], item["scene_prior"] = src["scene_points"][i], src["scene_prior"][i]
    return item


def e2p_events(events: Sequence[np.ndarray], size: Tuple[int, int]):
    """EventBatch of E2P window events (``[n, 4]`` x, y, t s from the window start, p) on a ``size`` (H, W) crop."""
    from ep2t import EventBatch

    return EventBatch.from_samples(list(events), size[0], size[1], columns="xytp", time_unit="s", t0=[0.0] * len(events))


def collate_e2p(items: List[Dict]) -> Dict:
    """EventBatch (crop-sized sensor) + stacked tensors: frame ``[B, 1, H, W]`` in [0, 1],
    points ``[B, P, 3]``, T_cw ``[B, 4, 4]``, K ``[B, 3, 3]``."""
    size = items[0]["frame"].shape
    return {"events": e2p_events([it["events"] for it in items], size),
            "frame": torch.from_numpy(np.stack([it["frame"] for it in items])).float().div(255).unsqueeze(1),
            "points": torch.from_numpy(np.stack([it["points"] for it in items])),
            "T_cw": torch.from_numpy(np.stack([it["T_cw"] for it in items])),
            "K": torch.from_numpy(np.stack([it["K"] for it in items])),
            "t": torch.tensor([it["t"] for it in items], dtype=torch.float64), "seq": [it["seq"] for it in items]}


def sample_figure(path, samples: Sequence[Dict], title: str = "") -> None:
    """Per sample: event image, frame, frustum points projected with the GT pose over the frame."""
    plt = pyplot()

    n = len(samples)
    fig, ax = plt.subplots(n, 3, figsize=(10, 3.3 * n), squeeze=False)
    for r, s in enumerate(samples):
        h, w = s["frame"].shape
        img = np.zeros((h, w))
        e = s["events"]
        np.add.at(img, (e[:, 1].astype(int), e[:, 0].astype(int)), e[:, 3])
        v = max(1.0, np.abs(img).max() / 2)
        ax[r, 0].imshow(img, cmap="bwr", vmin=-v, vmax=v)
        ax[r, 0].set_title(f"{s['seq']} t={s['t']:.2f}: {len(e)} events")
        ax[r, 1].imshow(s["frame"], cmap="gray", vmin=0, vmax=255)
        ax[r, 1].set_title("frame (same crop)")
        pc = s["points"].astype(np.float64) @ s["T_cw"][:3, :3].T + s["T_cw"][:3, 3]
        uv = pc[:, :2] / pc[:, 2:3] * np.array([s["K"][0, 0], s["K"][1, 1]]) + s["K"][:2, 2]
        ax[r, 2].imshow(s["frame"], cmap="gray", vmin=0, vmax=255)
        ax[r, 2].scatter(uv[:, 0], uv[:, 1], c=pc[:, 2], s=0.5, cmap="jet")
        ax[r, 2].set_xlim(0, w)
        ax[r, 2].set_ylim(h, 0)
        ax[r, 2].set_title(f"{len(s['points'])} frustum points, GT pose")
        for a in ax[r]:
            a.axis("off")
    fig.suptitle(title)
    save(fig, path, dpi=70)


class Split(torch.utils.data.Dataset):
    """E2P samples plus, per item, the random subset of events EP2T sees: a pure function of
    ``(seed, epoch, index)`` (``set_epoch``), so training resumes exactly and evaluation is
    deterministic (``train=False`` uses epoch -1). ``prof``: the registration profile
    (``ep2t_points``)."""

    def __init__(self, items: List[Dict], prof, seed: int, train: bool) -> None:
        self.items, self.prof, self.seed, self.train, self.epoch = items, prof, seed, train, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> Dict:


        it = self.items[i]
        pick = sample_events(len(it["events"]), self.prof.ep2t_points, "random", derive_seed(self.seed, self.epoch if self.train else -1, i, "reg") % (1 << 31))
        return dict(it, events_sub=it["events"][pick])
