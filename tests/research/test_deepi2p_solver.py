"""DeepI2P's pose stage: the batched robust LM agrees with scipy on the same objective, and
ground-truth labels give the pose in rotation and translation."""
from __future__ import annotations

import numpy as np
import pytest

from adapters.deepi2p.pose import cell_targets, label_residuals, refine_poses, robust_cost, update_pose
from adapters.deepi2p.solver import cell_error_scale, cell_labels, oriented_pose, solve_pose
from tasks.core.geometry import invert, pose_errors
from tasks.synthetic.geometry import look_at


def _scene(seed=0, n=1500):
    rng = np.random.default_rng(seed)
    # points on the walls of a 8 x 6 x 3 m room around the camera
    pts = np.concatenate([
        np.stack([np.full(n // 4, 4.0), rng.uniform(-3, 3, n // 4), rng.uniform(0, 3, n // 4)], 1),
        np.stack([np.full(n // 4, -4.0), rng.uniform(-3, 3, n // 4), rng.uniform(0, 3, n // 4)], 1),
        np.stack([rng.uniform(-4, 4, n // 4), np.full(n // 4, 3.0), rng.uniform(0, 3, n // 4)], 1),
        np.stack([rng.uniform(-4, 4, n // 4), np.full(n // 4, -3.0), rng.uniform(0, 3, n // 4)], 1),
    ])
    K = np.array([[120.0, 0, 64.0], [0, 120.0, 64.0], [0, 0, 1]])
    T_cw = invert(look_at(np.array([0.5, -0.4, 1.5]), np.array([4.0, 1.0, 1.2])))
    return pts, K, T_cw


def _labels(pts, T_cw, K):
    inside, cells = cell_labels(pts, T_cw, K, 128, 128)
    target, scale = cell_targets(cells, 128, 128)
    return inside, cells, target, scale


def test_jacobian_matches_finite_differences():
    from adapters.deepi2p.pose import _residuals_and_jacobian

    pts, K, T_cw = _scene()
    inside, _, target, scale = _labels(pts, T_cw, K)
    rng = np.random.default_rng(1)
    T0 = update_pose(T_cw[None], rng.normal(0, 0.05, (1, 6)))  # a few degrees and cm off
    w_in, w_out = inside * rng.uniform(0.5, 1, len(pts)), (~inside) * rng.uniform(0.5, 1, len(pts))
    i, o = w_in > 0, w_out > 0
    prior, sigma = np.array([0.2, -0.1, 1.4]), np.array([1.0, 1.0, 0.2])
    args = (pts[i], np.sqrt(w_in[i]), target[i], scale[i], pts[o], np.sqrt(w_out[o]), K, 128, 128, 16.0, prior, sigma, 0.1)
    r, J = _residuals_and_jacobian(T0, *args)
    # the batched residuals are the reference's (zero-weight terms left out cost nothing)
    ref = label_residuals(T0[0], pts, w_in, target, scale, w_out, K, 128, 128, prior=prior, prior_sigma=sigma)
    assert np.isclose(robust_cost(r[0]), robust_cost(ref), rtol=1e-12)
    eps, Jn = 1e-7, np.zeros_like(J[0])
    for k in range(6):
        d = np.zeros((1, 6))
        d[0, k] = eps
        Jn[:, k] = (_residuals_and_jacobian(update_pose(T0, d), *args)[0][0] - _residuals_and_jacobian(update_pose(T0, -d), *args)[0][0]) / (2 * eps)
    # hinge kinks make a handful of rows differ where a step crosses them; all others agree
    close = np.isclose(Jn, J[0], rtol=1e-4, atol=1e-5).all(1)
    assert close.mean() > 0.99, close.mean()


def test_batched_lm_agrees_with_scipy_on_the_same_objective():
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    pts, K, T_cw = _scene()
    inside, _, target, scale = _labels(pts, T_cw, K)
    w_in, w_out = inside.astype(float), (~inside).astype(float)
    prior = invert(T_cw)[:3, 3] + [0.3, -0.2, 0.05]
    starts = update_pose(np.repeat(T_cw[None], 3, 0), np.random.default_rng(2).normal(0, 0.06, (3, 6)))
    T, cost = refine_poses(starts, pts, w_in, target, scale, w_out, K, 128, 128, prior=prior, iterations=60)

    def to_pose(x):
        P = np.eye(4)
        P[:3, :3], P[:3, 3] = Rotation.from_rotvec(x[:3]).as_matrix(), x[3:]
        return P

    for m in range(3):
        x0 = np.concatenate([Rotation.from_matrix(starts[m, :3, :3]).as_rotvec(), starts[m, :3, 3]])
        res = least_squares(lambda x: label_residuals(to_pose(x), pts, w_in, target, scale, w_out, K, 128, 128, prior=prior),
                            x0, loss="huber", f_scale=1.0, xtol=1e-12, ftol=1e-12, gtol=1e-12)
        re, te = pose_errors(to_pose(res.x), T[m])
        assert re < 0.05 and te < 0.005, (m, re, te)
        assert np.isclose(cost[m], res.cost, rtol=1e-3), (cost[m], res.cost)  # scipy's cost is the same Huber sum
        assert np.isclose(cost[m], robust_cost(label_residuals(T[m], pts, w_in, target, scale, w_out, K, 128, 128, prior=prior)))


def test_gt_labels_give_the_pose_from_a_noisy_prior():
    """The inverse camera projection solves translation too: from a prior 0.45 m off, GT
    frustum and cell labels give the pose within 0.2 m and 2 deg."""
    pts, K, T_cw = _scene()
    inside, cells = cell_labels(pts, T_cw, K, 128, 128)
    C = invert(T_cw)[:3, 3]
    prior = C + np.array([0.35, -0.28, 0.04])
    T, _ = solve_pose(pts, np.where(inside, 0.95, 0.05), cells, K, 128, 128, prior, inside.mean(), pitches=(-0.1, 0.0, 0.1))
    re, te = pose_errors(T_cw, T)
    assert re < 2.0 and te < 0.2, (re, te)
    # the estimated centre moved from the prior towards the truth
    assert np.linalg.norm(invert(T)[:3, 3] - C) < 0.5 * np.linalg.norm(prior - C)


def test_frustum_labels_only_still_constrain_the_pose():
    # without cells (one huge scale: the cell terms vanish) the frustum labels alone keep the
    # pose consistent with them: it reproduces the labels
    pts, K, T_cw = _scene(1)
    inside, cells = cell_labels(pts, T_cw, K, 128, 128)
    prior = invert(T_cw)[:3, 3] + np.array([0.2, 0.1, 0.0])
    T, _ = solve_pose(pts, np.where(inside, 0.95, 0.05), cells, K, 128, 128, prior, inside.mean(), pitches=(-0.1, 0.0, 0.1),
                      cell_scale=1e6)
    again, _ = cell_labels(pts, T, K, 128, 128)
    assert (again == inside).mean() > 0.97


def test_cell_error_scale_of_exact_labels_is_the_within_cell_spread():
    pts, K, T_cw = _scene()
    inside, cells = cell_labels(pts, T_cw, K, 128, 128)
    scale = cell_error_scale([pts], [T_cw], [np.where(inside, 0.95, 0.05)], [cells], [K], 128, 128)
    assert np.allclose(scale, 16 / np.sqrt(12), rtol=0.15), scale
    with pytest.raises(ValueError, match="no point is both in view and labelled inside"):
        cell_error_scale([pts], [T_cw], [np.zeros(len(pts))], [cells], [K], 128, 128)


def test_refine_rejects_bad_input():
    pts, K, T_cw = _scene()
    inside, _, target, scale = _labels(pts, T_cw, K)
    with pytest.raises(ValueError, match="unconstrained"):
        refine_poses(T_cw[None], pts, np.zeros(len(pts)), target, scale, np.ones(len(pts)), K, 128, 128)
    with pytest.raises(ValueError, match="scale must be positive"):
        refine_poses(T_cw[None], pts, inside * 1.0, target, scale * 0, ~inside * 1.0, K, 128, 128)
    with pytest.raises(ValueError, match=r"pts \[N, 3\]"):
        refine_poses(T_cw[None], pts[:10], inside * 1.0, target, scale, ~inside * 1.0, K, 128, 128)


def test_orientation_search_finds_the_heading_from_cautious_probabilities():
    """A cautious classifier (p in 0.2-0.4 inside, 0.01-0.1 outside: no point reaches 0.5)
    still fixes the heading: the GT pose scores best, where a plain likelihood would prefer
    the pose that sees the fewest points."""
    from adapters.deepi2p.solver import frustum_score, search_orientation

    pts, K, _ = _scene(2)
    C = np.array([0.3, -0.2, 1.5])
    T_cw = oriented_pose(C, np.deg2rad(40.0), 0.0)
    assert np.allclose(-T_cw[:3, :3].T @ T_cw[:3, 3], C)  # the camera sits at C
    assert np.allclose(T_cw[:3, :3].T @ [0, 0, 1], [np.cos(np.deg2rad(40)), np.sin(np.deg2rad(40)), 0])  # looking along yaw 40
    inside, _ = cell_labels(pts, T_cw, K, 128, 128)
    rng = np.random.default_rng(0)
    p = np.where(inside, rng.uniform(0.2, 0.4, len(pts)), rng.uniform(0.01, 0.1, len(pts)))
    (T, score, tau), second = search_orientation(pts, p, K, 128, 128, C, inside.mean(), n_yaw=72, top=2)
    re, te = pose_errors(T_cw, T)
    assert re < 1e-6 and te < 1e-9  # 40 deg is on the 5-deg grid
    logit = np.log(p / (1 - p))
    assert np.isclose(score, frustum_score(pts, logit, T_cw, K, 128, 128, tau)) and score > second[1]
    # the vectorised search scores every candidate as the per-pose reference does
    every = search_orientation(pts, p, K, 128, 128, C, inside.mean(), n_yaw=24, top=10 ** 6)
    assert len(every) == 72
    assert np.allclose([c[1] for c in every], [frustum_score(pts, logit, c[0], K, 128, 128, tau) for c in every])
    # inverted probabilities turn the camera away
    (T_bad, _, _), = search_orientation(pts, 1 - p, K, 128, 128, C, inside.mean(), n_yaw=72)
    assert pose_errors(T_cw, T_bad)[0] > 30
    with pytest.raises(ValueError, match="inside_fraction"):
        search_orientation(pts, p, K, 128, 128, C, 0.0)


def test_oriented_rotations_match_euler_composition():
    from scipy.spatial.transform import Rotation

    from adapters.deepi2p.solver import _BASE, oriented_rotations

    yaw, pitch = np.array([0.0, 0.7, 2.9, 5.5]), np.array([0.0, -0.3, 0.2, 0.45])
    R = oriented_rotations(yaw, pitch)
    for k in range(4):
        ref = Rotation.from_euler("x", pitch[k]).as_matrix() @ _BASE @ Rotation.from_euler("z", yaw[k]).as_matrix().T
        assert np.allclose(R[k], ref, atol=1e-12)
