"""SE(3) for every part of the project: the registration frameworks, the dataset readers,
the E2P builder and the synthetic world all import these (one definition each).

Conventions: poses are ``[..., 4, 4]`` rigid transforms; ``T_cw`` maps world to camera
coordinates, so the camera centre in the world is ``C = -R^T t``; quaternions are
``(qx, qy, qz, qw)``. A registration succeeds when TE < ``SUCCESS_TE_M`` and RE <
``SUCCESS_RE_DEG`` (the paper's thresholds).
"""
from __future__ import annotations

import numpy as np

__all__ = ["SUCCESS_TE_M", "SUCCESS_RE_DEG", "invert", "camera_centre", "pose_errors", "rotation_to_quaternion",
           "quat_to_rot", "check_poses"]

SUCCESS_TE_M, SUCCESS_RE_DEG = 0.5, 5.0  # a registration succeeds when TE < 0.5 m and RE < 5 deg (the paper's)


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``[..., 4, 4]``."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def camera_centre(T_cw: np.ndarray) -> np.ndarray:
    """World coordinates ``[..., 3]`` of the camera centres of world->camera poses: ``-R^T t``."""
    return -np.einsum("...ji,...j->...i", T_cw[..., :3, :3], T_cw[..., :3, 3])


def pose_errors(T_gt: np.ndarray, T_pred: np.ndarray):
    """RE (deg, geodesic) and TE (m, between camera centres) of world->camera poses ``[..., 4, 4]``."""
    R = np.einsum("...ji,...jk->...ik", T_gt[..., :3, :3], T_pred[..., :3, :3])
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
    re = np.degrees(np.arccos(c))
    return re, np.linalg.norm(camera_centre(T_gt) - camera_centre(T_pred), axis=-1)


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` rotations -> ``[..., 4]`` unit quaternions (qx, qy, qz, qw), qw >= 0."""
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    out = np.empty((len(m), 4))
    for i, r in enumerate(m):
        tr = np.trace(r)
        if tr > 0:
            s = np.sqrt(tr + 1.0) * 2
            q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
            q = [0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
        elif r[1, 1] > r[2, 2]:
            s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
            q = [(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
        else:
            s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
            q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s]
        q = np.array(q)
        out[i] = q / np.linalg.norm(q) * (1 if q[3] >= 0 else -1)
    return out.reshape(*R.shape[:-2], 4)


def quat_to_rot(q: np.ndarray, where: str = "quaternions") -> np.ndarray:
    """``[..., 4]`` (qx, qy, qz, qw) -> ``[..., 3, 3]``; ValueError for a non-finite or zero quaternion."""
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    bad = ~(np.isfinite(norm[..., 0]) & (norm[..., 0] > 1e-9))
    if bad.any():
        i = int(np.flatnonzero(bad.reshape(-1))[0])
        raise ValueError(f"{where}: quaternion {i} is {q.reshape(-1, 4)[i].tolist()} (zero or not finite); "
                         "it encodes no rotation: fix or drop that pose")
    q = q / norm
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def check_poses(T: np.ndarray, where: str, tol: float = 1e-3) -> None:
    """ValueError unless every ``[P, 4, 4]`` pose is finite with a proper rotation (R^T R = I, det +1)."""
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{where}: poses have shape {T.shape}, expected [P, 4, 4]")
    finite = np.isfinite(T).all((1, 2))
    R = np.where(finite[:, None, None], T[:, :3, :3], np.eye(3))
    err = np.abs(np.einsum("pji,pjk->pik", R, R) - np.eye(3)).max((1, 2))
    bad = ~finite | (err > tol) | (np.linalg.det(R) < 0)
    if bad.any():
        i = int(np.argmax(bad))
        why = "is not finite" if not finite[i] else f"has a rotation block that is not a rotation (|R^T R - I| = {err[i]:.3g}, det {np.linalg.det(R[i]):.3g})"
        raise ValueError(f"{where}: pose {i} {why}; the ground truth is damaged: fix or drop that pose")
