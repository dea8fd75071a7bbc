"""DeepI2P's pose stage (Li & Lee, CVPR 2021): SE(3) from per-point frustum labels.

Given world points, a per-point label "inside the camera frustum" and optionally the
coarse image cell of each inside point, find ``T_cw`` by robust least squares over
SE(3) (rotation vector + translation; ``scipy.optimize.least_squares`` with a Cauchy
loss), restarted from many initial poses; the lowest final cost wins. Residuals, in
pixels:

* an inside-labelled point pays its distance outside the image rectangle, plus a
  penalty for being behind the camera;
* an outside-labelled point pays its distance to the nearest border when it projects
  inside (0 when it projects outside or lies behind);
* with cell labels, an inside point also pays its distance outside its labelled cell.

At the true pose every residual is zero (tested).

With a position prior and a classifier too weak to label any point inside with p >= 0.5,
:func:`search_orientation` gives the heading instead: every orientation on a grid at the
prior, scored by the classifier's log-odds over the points it would see (vectorised;
:func:`frustum_score` is the per-pose reference). Its best poses can seed ``solve_pose(init=...)``.

The classification network that predicts the labels is :mod:`adapters.deepi2p`.
"""
from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import numpy as np


def _pose(x: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
    T[:3, 3] = x[3:]
    return T


def _residuals(x, pts, inside, K, width, height, cells, grid, z_min=0.1) -> np.ndarray:
    T = _pose(x)
    X = pts @ T[:3, :3].T + T[:3, 3]
    z = X[:, 2]
    zs = np.where(z > z_min, z, z_min)
    u = K[0, 0] * X[:, 0] / zs + K[0, 2]
    v = K[1, 1] * X[:, 1] / zs + K[1, 2]
    out_dist = np.maximum(0, -u) + np.maximum(0, u - width) + np.maximum(0, -v) + np.maximum(0, v - height)
    behind = np.maximum(0, z_min - z) * K[0, 0]
    in_rect = (u >= 0) & (u <= width) & (v >= 0) & (v <= height) & (z > z_min)
    border = np.minimum.reduce([u, width - u, v, height - v])
    r = np.where(inside, out_dist + behind, np.where(in_rect, border, 0.0))
    if cells is None:
        return r
    gx, gy = grid
    u0 = (cells % gx) * width / gx
    v0 = (cells // gx) * height / gy
    du = np.maximum(0, u0 - u) + np.maximum(0, u - (u0 + width / gx))
    dv = np.maximum(0, v0 - v) + np.maximum(0, v - (v0 + height / gy))
    cell_r = np.where(inside, du + dv, 0.0)  # distance outside the labelled cell (0 inside it)
    return np.concatenate([r, cell_r])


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


def oriented_pose(position: np.ndarray, yaw: float, pitch: float = 0.0) -> np.ndarray:
    """``T_cw`` of a camera at world ``position`` looking along ``yaw`` (about world z), tilted
    by ``pitch`` (about its own x axis; positive looks down)."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("x", pitch).as_matrix() @ _BASE @ Rotation.from_euler("z", yaw).as_matrix().T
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
    poses = np.stack([oriented_pose(position, yaw, pitch) for yaw in np.linspace(0, 2 * np.pi, n_yaw, endpoint=False) for pitch in pitches])
    # all candidate poses at once: camera coordinates [M, N, 3]
    X = np.asarray(pts, np.float64) @ poses[:, :3, :3].transpose(0, 2, 1) + poses[:, None, :3, 3]
    inside, _, _ = _in_view(X, K, width, height)
    scores = (inside * (logit - tau)).sum(1)
    order = np.argsort(-scores, kind="stable")[:top]
    return [(poses[i], float(scores[i]), tau) for i in order]


def solve_pose(pts: np.ndarray, inside: np.ndarray, K: np.ndarray, width: int, height: int,
               cells: Optional[np.ndarray] = None, grid=(8, 8), n_yaw: int = 12, n_trans: int = 3,
               seed: int = 0, f_scale: float = 10.0, prior: Optional[np.ndarray] = None, refine_top: Optional[int] = None,
               max_points: Optional[int] = None, max_nfev: int = 200, init: Optional[Sequence[np.ndarray]] = None) -> Tuple[np.ndarray, float]:
    """``T_cw`` (4x4) and its final cost from labels; restarts over yaw (about the world z
    axis, a camera looking horizontally) and translations.

    Without ``prior`` the camera centres are placed behind the labelled-inside points;
    with a position ``prior`` (e.g. GPS/odometry) every restart starts there. ``refine_top``
    optimises only the restarts with the lowest initial cost (the others are dropped after
    one cost evaluation); ``max_points`` solves on a random subset of the points. Both trade
    a little robustness for a large speed-up; the defaults optimise every restart on all points.
    ``init``: start poses ``T_cw`` to use instead of the yaw x translation restarts (e.g. from
    :func:`search_orientation`).
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    if inside.sum() == 0:
        raise ValueError("solve_pose: no point is labelled inside the frustum; the pose is unconstrained")
    if max_points is not None and len(pts) > max_points:
        keep = rng.choice(len(pts), max_points, replace=False)
        pts, inside = pts[keep], inside[keep]
        cells = cells[keep] if cells is not None else None
        if inside.sum() == 0:
            raise ValueError("solve_pose: no point is labelled inside the frustum in the subset; raise max_points")
    centre = pts[inside].mean(0)
    starts = [] if init is None else [np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]]) for T in init]
    for yaw in np.linspace(0, 2 * np.pi, n_yaw if init is None else 0, endpoint=False):
        R = _BASE @ Rotation.from_euler("z", yaw).as_matrix().T  # camera looking along (cos yaw, sin yaw, 0)
        fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        for k in range(n_trans):
            if prior is not None:
                C = np.asarray(prior, np.float64) + (rng.normal(0, 0.25, 3) * [1, 1, 0.2] if k else 0.0)
            else:
                dist = np.linalg.norm(pts[inside] - centre, axis=1).mean() * (1.0 + k)
                C = centre - fwd * dist + rng.normal(0, 0.1, 3)  # camera centre behind the seen points
            starts.append(np.concatenate([Rotation.from_matrix(R).as_rotvec(), -R @ C]))
    args = (pts, inside, K, width, height, cells, grid)
    if refine_top is not None and refine_top < len(starts):
        cost0 = [np.sum(np.log1p((_residuals(x, *args) / f_scale) ** 2)) for x in starts]
        starts = [starts[i] for i in np.argsort(cost0)[:refine_top]]
    best, best_cost = None, np.inf
    for x0 in starts:
        res = least_squares(_residuals, x0, loss="cauchy", f_scale=f_scale, max_nfev=max_nfev, args=args)
        if res.cost < best_cost:
            best, best_cost = res.x, res.cost
    return _pose(best), float(best_cost)
