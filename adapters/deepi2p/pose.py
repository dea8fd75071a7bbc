"""DeepI2P's inverse camera projection: ``T_cw`` from per-point labels by robust, batched
Levenberg-Marquardt over SE(3), many starts at once.

The labels are the classifier's (or the ground truth's): for each world point a weight of
"inside the frustum" ``w_in``, its coarse image cell, and a weight of "outside" ``w_out``.
The pose minimises a robust (Huber, threshold 1) sum over these residuals, each measured in
a unit in which 1 is a typical error (a target's standard deviation, or the cell width
``s = width / grid[0]``), so that one threshold fits every term:

* **inside**, per point, weight ``sqrt(w_in)``: ``(u - u_t) / sigma_u`` and ``(v - v_t) / sigma_v``,
  the offset of its projection from its target pixel (a labelled cell's centre, the
  maximum-likelihood point when the projection is uniform in the cell) in units of the
  target's standard deviation (:func:`cell_targets`); its distance
  outside the image rectangle over ``s``; and ``f (z_min - z) / s`` when it lies behind the
  near plane (its projection uses ``z_min`` there, so the terms stay finite);
* **outside**, weight ``sqrt(w_out)``: the distance to the nearest image border over ``s``
  when the point projects *into* the image (0 when it projects outside or lies behind);
* **prior** (optional): ``(C - prior) / sigma`` for the camera centre ``C = -R^T t``, a weak
  pull towards a position prior (GPS-like); the translation is estimated, not fixed.

:func:`label_residuals` computes them for one pose, plainly: the reference objective.
:func:`refine_poses` minimises it from ``M`` starts in one set of array operations (an
analytic Jacobian, IRLS weights for the Huber loss, a Marquardt damping per start) and is
tested against ``scipy.optimize.least_squares`` on the same residuals.

Poses update on the left: ``T <- [exp(phi) | rho] T`` for ``delta = (rho, phi)``, so a
camera point moves by ``rho + phi x X`` to first order.
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from tasks.core.geometry import camera_centre

__all__ = ["cell_targets", "label_residuals", "refine_poses", "robust_cost", "update_pose"]


def cell_targets(cells: np.ndarray, width: int, height: int, grid: Tuple[int, int] = (8, 8)) -> Tuple[np.ndarray, np.ndarray]:
    """Hard cell labels ``cells [N]`` (row-major over ``grid = (gx, gy)``; negative = none) ->
    ``(target [N, 2], scale [N, 2])`` in pixels: the cell centre and the standard deviation of
    a projection uniform in the cell (cell size / sqrt(12))."""
    gx, gy = grid
    cells = np.maximum(np.asarray(cells, np.int64), 0)
    target = np.stack([(cells % gx + 0.5) * width / gx, (cells // gx + 0.5) * height / gy], -1)
    return target, np.broadcast_to(np.array([width / gx, height / gy]) / np.sqrt(12.0), target.shape).copy()


def label_residuals(T_cw: np.ndarray, pts: np.ndarray, w_in: np.ndarray, target: np.ndarray, scale: np.ndarray, w_out: np.ndarray,
                    K: np.ndarray, width: int, height: int, grid: Tuple[int, int] = (8, 8), prior: Optional[np.ndarray] = None,
                    prior_sigma=(1.0, 1.0, 0.2), z_min: float = 0.1) -> np.ndarray:
    """Residuals ``[5 N (+ 3)]`` of one pose ``T_cw [4, 4]`` (see the module docstring): per
    point ``(du, dv, behind, off image, outside)``, then the prior's three when ``prior`` is given.

    ``pts [N, 3]`` world points, ``w_in``, ``w_out [N]`` non-negative weights, ``target``,
    ``scale [N, 2]`` the pixel each inside point should project to and its standard deviation
    (:func:`cell_targets`; ignored where ``w_in = 0``)."""
    s = width / grid[0]
    X = np.asarray(pts, np.float64) @ T_cw[:3, :3].T + T_cw[:3, 3]
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    zc = np.maximum(z, z_min)
    u, v = K[0, 0] * x / zc + K[0, 2], K[1, 1] * y / zc + K[1, 2]
    a, b = np.sqrt(w_in), np.sqrt(w_out)
    behind = K[0, 0] * np.maximum(z_min - z, 0.0) / s
    border = np.minimum(np.minimum(u, width - u), np.minimum(v, height - v))
    seen = (z > z_min) & (border > 0)
    outside = np.where(seen, border, 0.0) / s
    du, dv = (u - target[:, 0]) / scale[:, 0], (v - target[:, 1]) / scale[:, 1]
    off_image = np.maximum(0, -u) + np.maximum(0, u - width) + np.maximum(0, -v) + np.maximum(0, v - height)
    r = np.stack([a * du, a * dv, a * behind, a * off_image / s, b * outside], 1).ravel()
    if prior is None:
        return r
    C = camera_centre(T_cw)
    return np.concatenate([r, (C - prior) / np.asarray(prior_sigma, np.float64)])


def robust_cost(r: np.ndarray) -> np.ndarray:
    """Huber cost (threshold 1) summed over the last axis: ``r^2 / 2`` for ``|r| <= 1``, else
    ``|r| - 1/2`` (``scipy.optimize.least_squares(loss="huber")``'s cost)."""
    a = np.abs(r)
    return np.where(a <= 1, 0.5 * r * r, a - 0.5).sum(-1)


def _rodrigues(phi: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[M, 3, 3]`` of rotation vectors ``phi [M, 3]``."""
    theta = np.linalg.norm(phi, axis=-1)[:, None, None]
    k = phi / np.maximum(theta[:, :, 0], 1e-12)
    Kx = np.zeros(phi.shape[:-1] + (3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx = Kx - Kx.transpose(0, 2, 1)
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx


def update_pose(T: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """``[exp(phi) | rho] @ T`` for poses ``T [M, 4, 4]`` and steps ``delta [M, 6] = (rho, phi)``."""
    Rd = _rodrigues(delta[:, 3:])
    out = T.copy()
    out[:, :3, :3] = Rd @ T[:, :3, :3]
    out[:, :3, 3] = (Rd @ T[:, :3, 3, None])[..., 0] + delta[:, :3]
    return out


def _project(T, pts, K, z_min):
    """Camera points ``X [M, N, 3]``, projections ``u, v [M, N]`` (depth clamped at ``z_min``),
    ``front [M, N]`` and ``d(u, v)/dX [M, N, 2, 3]`` (no depth term where it is clamped)."""
    X = pts @ T[:, :3, :3].transpose(0, 2, 1) + T[:, None, :3, 3]
    x, y, z = X[..., 0], X[..., 1], X[..., 2]
    front = z > z_min
    zc = np.where(front, z, z_min)
    fx, fy = K[0, 0], K[1, 1]
    u, v = fx * x / zc + K[0, 2], fy * y / zc + K[1, 2]
    dp = np.zeros(X.shape[:2] + (2, 3))
    dp[..., 0, 0], dp[..., 1, 1] = fx / zc, fy / zc
    dp[..., 0, 2] = np.where(front, -fx * x / zc ** 2, 0.0)
    dp[..., 1, 2] = np.where(front, -fy * y / zc ** 2, 0.0)
    return X, u, v, front, dp


def _residuals_and_jacobian(T, p_in, a, target, scale, p_out, b, K, width, height, s, prior, sigma, z_min):
    """Batched residuals ``[M, R]`` and their Jacobian ``[M, R, 6]`` w.r.t. ``delta``: the
    inside terms of the points ``p_in`` (weights ``a = sqrt(w_in)``), the outside terms of the
    points ``p_out`` (``b = sqrt(w_out)``), the prior. Points of zero weight are left out by
    the caller; they add nothing to the cost."""
    M = len(T)
    rows, jacs = [], []
    # dX/d(rho, phi) = [I | -[X]x]: dr/drho = dr/dX and dr/dphi = X x dr/dX
    if len(p_in):
        X, u, v, front, dp = _project(T, p_in, K, z_min)
        behind = np.where(front, 0.0, K[0, 0] * (z_min - X[..., 2]) / s)
        d_behind = np.zeros(X.shape)
        d_behind[..., 2] = np.where(front, 0.0, -K[0, 0] / s)
        # the distance outside the image rectangle, per axis (a hinge on each side)
        lo_u, hi_u, lo_v, hi_v = -u > 0, u - width > 0, -v > 0, v - height > 0
        off_image = np.maximum(0, -u) + np.maximum(0, u - width) + np.maximum(0, -v) + np.maximum(0, v - height)
        d_off = ((hi_u * 1.0 - lo_u)[..., None] * dp[..., 0, :] + (hi_v * 1.0 - lo_v)[..., None] * dp[..., 1, :]) / s
        r = np.stack([a * (u - target[:, 0]) / scale[:, 0], a * (v - target[:, 1]) / scale[:, 1], a * behind, a * off_image / s], -1)
        dX = np.concatenate([dp / scale[:, :, None], d_behind[..., None, :], d_off[..., None, :]], -2) * a[:, None, None]  # [M, Ni, 4, 3]
        rows.append(r.reshape(M, -1))
        jacs.append(np.concatenate([dX, np.cross(X[:, :, None, :], dX)], -1).reshape(M, -1, 6))
    if len(p_out):
        X, u, v, front, dp = _project(T, p_out, K, z_min)
        cand = np.stack([u, width - u, v, height - v], -1)  # distances to the four borders
        which = cand.argmin(-1)
        border = np.take_along_axis(cand, which[..., None], -1)[..., 0]
        seen = front & (border > 0)
        sign = np.where(which % 2 == 0, 1.0, -1.0) * (b * seen) / s
        dX = np.where((which < 2)[..., None], dp[..., 0, :], dp[..., 1, :]) * sign[..., None]  # [M, No, 3]
        rows.append(b * np.where(seen, border, 0.0) / s)
        jacs.append(np.concatenate([dX, np.cross(X, dX)], -1))
    if prior is not None:
        R = T[:, :3, :3]
        C = camera_centre(T)
        rows.append((C - prior) / sigma)
        Jp = np.zeros((M, 3, 6))
        Jp[:, :, :3] = -R.transpose(0, 2, 1) / sigma[:, None]  # dC/drho = -R^T; dC/dphi = 0 to first order
        jacs.append(Jp)
    return np.concatenate(rows, 1), np.concatenate(jacs, 1)


def refine_poses(T0: np.ndarray, pts: np.ndarray, w_in: np.ndarray, target: np.ndarray, scale: np.ndarray, w_out: np.ndarray,
                 K: np.ndarray, width: int, height: int, grid: Tuple[int, int] = (8, 8), prior: Optional[np.ndarray] = None,
                 prior_sigma=(1.0, 1.0, 0.2), iterations: int = 30, z_min: float = 0.1) -> Tuple[np.ndarray, np.ndarray]:
    """Robust LM from every start ``T0 [M, 4, 4]`` at once -> ``(T [M, 4, 4], cost [M])``,
    the Huber cost (:func:`robust_cost`) of :func:`label_residuals` at each end pose.

    Each iteration solves ``(J^T W J + lambda diag(J^T W J)) delta = -J^T W r`` per start with
    the Huber IRLS weights ``W`` (1 inside the threshold, ``1/|r|`` beyond); a step that
    lowers the cost is taken and ``lambda`` shrinks, otherwise it is refused and ``lambda``
    grows. ``iterations`` caps the work: a query costs ``M x iterations`` evaluations over
    the points, as arrays, with no Python loop over points or starts."""
    pts = np.asarray(pts, np.float64)
    a, b = np.sqrt(np.asarray(w_in, np.float64)), np.sqrt(np.asarray(w_out, np.float64))
    target, scale = np.asarray(target, np.float64), np.asarray(scale, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not (len(a) == len(b) == len(target) == len(scale) == len(pts)):
        raise ValueError(f"refine_poses: pts [N, 3], w_in, w_out [N], target, scale [N, 2] needed, got {pts.shape}, {a.shape}, "
                         f"{b.shape}, {target.shape}, {scale.shape}")
    if not (scale > 0).all():
        raise ValueError("refine_poses: every scale must be positive")
    s = width / grid[0]
    sigma = np.asarray(prior_sigma, np.float64)
    prior = None if prior is None else np.asarray(prior, np.float64)
    if prior is None and not (a > 0).any():
        raise ValueError("refine_poses: no point has an inside weight and there is no prior; the pose is unconstrained")
    i, o = a > 0, b > 0  # zero-weight terms cost nothing: leave them out
    args = (pts[i], a[i], target[i], scale[i], pts[o], b[o], np.asarray(K, np.float64), width, height, s, prior, sigma, z_min)
    T = np.array(T0, np.float64, copy=True)
    r, J = _residuals_and_jacobian(T, *args)
    cost = robust_cost(r)
    lam = np.full(len(T), 1e-3)
    for _ in range(iterations):
        w = np.where(np.abs(r) <= 1, 1.0, 1.0 / np.maximum(np.abs(r), 1e-12))
        JW = J * w[..., None]
        JWt = JW.transpose(0, 2, 1)
        H = JWt @ J  # [M, 6, 6]
        g = (JWt @ r[..., None])[..., 0]
        D = np.diagonal(H, axis1=1, axis2=2) + 1e-9
        step = -np.linalg.solve(H + lam[:, None, None] * (D[:, :, None] * np.eye(6)), g[..., None])[..., 0]
        T_new = update_pose(T, step)
        r_new, J_new = _residuals_and_jacobian(T_new, *args)
        cost_new = robust_cost(r_new)
        better = cost_new < cost
        T[better], r[better], J[better], cost[better] = T_new[better], r_new[better], J_new[better], cost_new[better]
        lam = np.where(better, np.maximum(lam / 3, 1e-7), np.minimum(lam * 4, 1e7))
    return T, cost
