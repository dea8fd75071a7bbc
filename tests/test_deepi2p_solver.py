"""DeepI2P's pose solver recovers the pose from ground-truth frustum labels."""
from __future__ import annotations

import numpy as np
import pytest

from adapters.deepi2p_solver import cell_labels, solve_pose
from tasks.registration import pose_errors
from tasks.synthetic.geometry import invert, look_at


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


def test_solver_recovers_pose_from_gt_labels_and_cells():
    pts, K, T_cw = _scene()
    inside, cells = cell_labels(pts, T_cw, K, 128, 128)
    assert 100 < inside.sum() < len(pts) - 100
    from scipy.spatial.transform import Rotation

    from adapters.deepi2p_solver import _residuals

    x_gt = np.concatenate([Rotation.from_matrix(T_cw[:3, :3]).as_rotvec(), T_cw[:3, 3]])
    assert np.abs(_residuals(x_gt, pts, inside, K, 128, 128, cells, (8, 8))).max() < 1e-6  # GT costs nothing
    T, cost = solve_pose(pts, inside, K, 128, 128, cells=cells, n_yaw=8, n_trans=2)
    re, te = pose_errors(T_cw, T)
    assert re < 1.0 and te < 0.1, (re, te)


def test_solver_from_frustum_labels_only_is_label_consistent():
    # frustum labels alone leave the pose ambiguous here (many poses see the same wall
    # patch); what the solver must deliver is a pose that reproduces the labels
    pts, K, T_cw = _scene(1)
    inside, _ = cell_labels(pts, T_cw, K, 128, 128)
    T, _ = solve_pose(pts, inside, K, 128, 128, n_yaw=8, n_trans=2)
    again, _ = cell_labels(pts, T, K, 128, 128)
    assert (again == inside).mean() > 0.97


def test_solver_rejects_empty_labels():
    pts, K, _ = _scene()
    with pytest.raises(ValueError, match="no point is labelled inside"):
        solve_pose(pts, np.zeros(len(pts), bool), K, 128, 128)


def test_solver_with_prior_and_pruned_restarts():
    """The fast setting of the quick profile: restarts at a position prior 0.35 m off, only the
    3 best-initialised refined, at most 100 evaluations each; within the success threshold."""
    from tasks.synthetic.geometry import invert

    pts, K, T_cw = _scene()
    inside, cells = cell_labels(pts, T_cw, K, 128, 128)
    prior = invert(T_cw)[:3, 3] + np.array([0.3, -0.2, 0.05])
    T, _ = solve_pose(pts, inside, K, 128, 128, cells=cells, n_yaw=12, n_trans=2, prior=prior, refine_top=3, max_nfev=100)
    re, te = pose_errors(T_cw, T)
    assert re < 5.0 and te < 0.3, (re, te)


def test_orientation_search_finds_the_heading_from_cautious_probabilities():
    """A cautious classifier (p in 0.2-0.4 inside, 0.01-0.1 outside: no point reaches 0.5)
    still fixes the heading: the GT pose scores best, where a plain likelihood would prefer
    the pose that sees the fewest points."""
    from adapters.deepi2p_solver import frustum_score, oriented_pose, search_orientation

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


def test_solver_refines_from_given_starts():
    from adapters.deepi2p_solver import oriented_pose

    pts, K, T_cw = _scene()
    inside, cells = cell_labels(pts, T_cw, K, 128, 128)
    C = -T_cw[:3, :3].T @ T_cw[:3, 3]
    fwd = T_cw[:3, :3].T @ [0, 0, 1]
    start = oriented_pose(C + [0.2, 0.1, 0.0], np.arctan2(fwd[1], fwd[0]) + np.deg2rad(8))  # 8 deg and 0.22 m off
    T, _ = solve_pose(pts, inside, K, 128, 128, cells=cells, init=[start], max_nfev=200)
    re, te = pose_errors(T_cw, T)
    assert re < 2.0 and te < 0.15, (re, te)
