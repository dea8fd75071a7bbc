"""DeepI2P's pose stage (Li & Lee, CVPR 2021): SE(3) from per-point frustum and cell labels.

:func:`solve_pose` is the inverse camera projection: starting from the best orientations of
an exhaustive search at a position prior (:func:`search_orientation`), a robust batched
Levenberg-Marquardt (:mod:`adapters.deepi2p.pose`) solves rotation and translation so that
the points labelled inside project into the image and into their labelled cells, the points
labelled outside project outside, and the camera stays near the prior (a weak term).

:func:`search_orientation` alone gives a heading even from a classifier too weak to label
any point inside with p >= 0.5: every orientation on a grid at the prior, scored by the
classifier's log-odds over the points it would see (vectorised; :func:`frustum_score` is the
per-pose reference).

The classification network that predicts the labels is :mod:`adapters.deepi2p.network`.
"""
from __future__ import annotations

from typing import List, Sequence, Tuple

import numpy as np


def _in_view(X: np.ndarray, K: np.ndarray, width: int, height: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame points ``X [..., 3]`` -> (inside the frustum [...], u [...], v [...]);
    u, v are meaningful only where inside (points at z <= 0.1 m are never inside)."""
    z = X[..., 2]
    front = z > 0.1
    zs = np.where(front, z, 1.0)
    u = K[0, 0] * X[..., 0] / zs + K[0, 2]
    v = K[1, 1] * X[..., 1] / zs + K[1, 2]
    return front & (u >= 0) & (u < width) & (v >= 0) & (v < height), u, v


def cell_labels(pts: np.ndarray, T_cw: np.ndarray, K: np.ndarray, width: int, height: int, grid=(8, 8)) -> Tuple[np.ndarray, np.ndarray]:
    """Ground-truth labels: bool ``[N]`` inside the frustum and int ``[N]`` cell index (-1 outside)."""
    inside, u, v = _in_view(pts @ T_cw[:3, :3].T + T_cw[:3, 3], K, width, height)
    cx = np.clip((u / width * grid[0]).astype(int), 0, grid[0] - 1)
    cy = np.clip((v / height * grid[1]).astype(int), 0, grid[1] - 1)
    return inside, np.where(inside, cy * grid[0] + cx, -1)


# world->camera rotation of a camera at yaw 0: z forward along world +x (horizontal), y down (world z up)
_BASE = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def oriented_rotations(yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """World->camera rotations ``[M, 3, 3]`` of cameras looking along ``yaw [M]`` (about world
    z), tilted by ``pitch [M]`` (about their own x axis; positive looks down)."""
    yaw, pitch = np.broadcast_arrays(np.asarray(yaw, np.float64), np.asarray(pitch, np.float64))
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    one, zero = np.ones_like(yaw), np.zeros_like(yaw)
    Rx = np.stack([one, zero, zero, zero, cp, -sp, zero, sp, cp], -1).reshape(-1, 3, 3)
    Rz_t = np.stack([cy, sy, zero, -sy, cy, zero, zero, zero, one], -1).reshape(-1, 3, 3)  # Rz(yaw) transposed
    return Rx @ _BASE @ Rz_t


def oriented_pose(position: np.ndarray, yaw: float, pitch: float = 0.0) -> np.ndarray:
    """``T_cw`` of a camera at world ``position`` looking along ``yaw`` (about world z), tilted
    by ``pitch`` (about its own x axis; positive looks down)."""
    R = oriented_rotations(np.array([yaw]), np.array([pitch]))[0]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ np.asarray(position, np.float64)
    return T


def camera_pitch(T_cw: np.ndarray) -> float:
    """The pitch of a camera (rad, positive looking down, as in :func:`oriented_pose`): the
    elevation of its optical axis below the horizontal (world z up)."""
    forward = np.asarray(T_cw, np.float64)[:3, :3][2]  # camera z axis in world coordinates
    return float(np.arcsin(np.clip(-forward[2], -1.0, 1.0)))


def log_odds(p_inside: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """``log(p / (1 - p))`` of probabilities clipped to ``[eps, 1 - eps]``."""
    p = np.clip(np.asarray(p_inside, np.float64), eps, 1 - eps)
    return np.log(p) - np.log1p(-p)


def frustum_score(pts: np.ndarray, logit: np.ndarray, T_cw: np.ndarray, K: np.ndarray, width: int, height: int, tau: float) -> float:
    """How well a pose's frustum agrees with per-point ``logit [N]`` (log-odds of "inside"):
    the sum of ``logit - tau`` over the points the pose puts inside the frustum.

    This is the log-likelihood ratio of the pose against "every point outside" for a
    classifier whose log-odds are shifted by ``-tau``; a per-query ``tau`` (see
    :func:`search_orientation`) makes it indifferent to how confident the classifier is."""
    inside, _ = cell_labels(pts, T_cw, K, width, height)
    return float((np.asarray(logit, np.float64)[inside] - tau).sum())


def search_orientation(pts: np.ndarray, p_inside: np.ndarray, K: np.ndarray, width: int, height: int, position: np.ndarray,
                       inside_fraction: float, n_yaw: int = 72, pitches: Sequence[float] = (-0.2, 0.0, 0.2),
                       top: int = 1) -> List[Tuple[np.ndarray, float, float]]:
    """Exhaustive orientation search at a known ``position`` (a position prior): the ``top``
    of ``n_yaw x len(pitches)`` orientations with the highest :func:`frustum_score`, best
    first, as ``(T_cw, score, tau)``.

    ``tau`` is about the ``1 - f`` quantile of the query's log-odds (``f = inside_fraction``: the
    share of points inside the frustum in training, ~0.1), so a pose gains by covering the
    query's most likely ``f`` of the points and loses by covering the others. Precisely it is
    the midpoint of the ``1 - 1.5 f`` and ``1 - 0.5 f`` quantiles: with confident, tied
    log-odds (e.g. ground-truth labels) a plain quantile lands on one of the tied values,
    which then counts for nothing, and the search prefers to cover no point at all whenever
    the query has more inside points than ``f``; the midpoint falls between the ties.
    A plain likelihood would not do: a cautious classifier (every p < 0.5) makes "look at as
    few points as possible" the most likely pose. Unlike thresholded labels this uses the
    whole ranking, so it gives a heading even when no point reaches p = 0.5."""
    if not 0 < inside_fraction < 1:
        raise ValueError(f"inside_fraction must be in (0, 1), got {inside_fraction}")
    logit = log_odds(p_inside)
    tau = float(np.quantile(logit, [max(0.0, 1 - 1.5 * inside_fraction), 1 - 0.5 * inside_fraction]).mean())
    yaw, pitch = np.meshgrid(np.linspace(0, 2 * np.pi, n_yaw, endpoint=False), np.asarray(pitches, np.float64), indexing="ij")
    poses = np.tile(np.eye(4), (yaw.size, 1, 1))
    poses[:, :3, :3] = oriented_rotations(yaw.ravel(), pitch.ravel())  # yaw-major, as the loop over yaw then pitch
    poses[:, :3, 3] = -poses[:, :3, :3] @ np.asarray(position, np.float64)
    # all candidate poses at once: camera coordinates [M, N, 3]
    X = np.asarray(pts, np.float64) @ poses[:, :3, :3].transpose(0, 2, 1) + poses[:, None, :3, 3]
    inside, _, _ = _in_view(X, K, width, height)
    scores = (inside * (logit - tau)).sum(1)
    order = np.argsort(-scores, kind="stable")[:top]
    return [(poses[i], float(scores[i]), tau) for i in order]


def solve_pose(pts: np.ndarray, p_inside: np.ndarray, cells: np.ndarray, K: np.ndarray, width: int, height: int, prior: np.ndarray,
               inside_fraction: float, pitches: Sequence[float] = (0.0,), grid=(8, 8), n_yaw: int = 72, starts: int = 4,
               iterations: int = 15, cell_scale=None, label_weight: float = 1.0, prior_sigma=(0.5, 0.5, 0.1)) -> Tuple[np.ndarray, float]:
    """DeepI2P's inverse camera projection from per-point labels: ``(T_cw [4, 4], cost)``.

    1. :func:`search_orientation` at the position ``prior`` gives the ``starts`` best
       orientations (the classifier's ranking, ``p_inside [N]``);
    2. :func:`adapters.deepi2p.pose.refine_poses` refines all of them at once in rotation
       *and* translation: points with ``p >= 0.5`` should project into their labelled
       ``cells [N]`` (weight ``p``), the others outside the image (weight ``1 - p``), the
       camera centre near the prior (``prior_sigma`` m per axis, the prior's noise); the end
       pose of lowest robust cost wins.

    ``cell_scale`` (px, scalar or per axis): how far a labelled point's projection typically
    lies from its cell's centre; ``None`` = exact labels (cell size / sqrt(12)). A noisy
    classifier's scale is wider (measure it, e.g. :func:`cell_error_scale`). ``label_weight``
    scales every label term against the prior (< 1 when the labels' errors are correlated,
    so that they count as fewer independent observations than there are points)."""
    from adapters.deepi2p.pose import cell_targets, refine_poses

    p = np.asarray(p_inside, np.float64)
    cands = search_orientation(pts, p, K, width, height, prior, inside_fraction, n_yaw=n_yaw, pitches=pitches, top=starts)
    target, scale = cell_targets(cells, width, height, grid)
    if cell_scale is not None:
        scale = np.broadcast_to(np.asarray(cell_scale, np.float64), scale.shape)
    chosen = p >= 0.5
    w_in, w_out = label_weight * np.where(chosen, p, 0.0), label_weight * np.where(chosen, 0.0, 1 - p)
    T, cost = refine_poses(np.stack([c[0] for c in cands]), pts, w_in, target, scale, w_out, K, width, height, grid,
                           prior=prior, prior_sigma=prior_sigma, iterations=iterations)
    best = int(np.argmin(cost))
    return T[best], float(cost[best])


def cell_error_scale(pts: Sequence[np.ndarray], T_cw: Sequence[np.ndarray], p_inside: Sequence[np.ndarray], cells: Sequence[np.ndarray],
                     K: Sequence[np.ndarray], width: int, height: int, grid=(8, 8)) -> np.ndarray:
    """Root-mean-square pixel offset ``[2]`` (u, v) between the true projections of the points
    that are in view and labelled inside (``p >= 0.5``) and the centres of their labelled cells,
    over samples with known poses: the ``cell_scale`` of :func:`solve_pose` for that labeller.
    Exact labels give about cell size / sqrt(12)."""
    from adapters.deepi2p.pose import cell_targets

    err = []
    for P, T, p, c, k in zip(pts, T_cw, p_inside, cells, K):
        seen, u, v = _in_view(np.asarray(P, np.float64) @ T[:3, :3].T + T[:3, 3], k, width, height)
        sel = seen & (np.asarray(p) >= 0.5)
        target, _ = cell_targets(np.asarray(c)[sel], width, height, grid)
        err.append(np.stack([u[sel], v[sel]], 1) - target)
    err = np.concatenate(err) if err else np.zeros((0, 2))
    if len(err) == 0:
        raise ValueError("cell_error_scale: no point is both in view and labelled inside in these samples")
    return np.sqrt((err ** 2).mean(0))
