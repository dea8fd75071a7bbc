"""DeepI2P's pose stage as the benchmark runs it: labellers (ground truth or a network),
the per-labeller calibration on validation windows (training windows not trained on when
there is no validation split) and the evaluation."""
from __future__ import annotations

import dataclasses
import time
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch

from adapters.deepi2p.solver import camera_pitch, cell_error_scale, solve_pose
from tasks.core.geometry import SUCCESS_RE_DEG, SUCCESS_TE_M, pose_errors

from tasks.experiments.registration.deepi2p import CELL_GRID, DeepI2PModel, collate_deepi2p, scene_labels_of
from tasks.data.e2p import Split
from tasks.core.engine import to_device
from tasks.eval.metrics import roc_auc
from tasks.experiments.registration.metrics import pose_metrics
from tasks.experiments.registration.profile import Profile


def pitch_grid(T_cw: np.ndarray, n: int) -> Tuple[float, ...]:
    """``n`` pitches (rad) evenly spread between the 5th and 95th percentile of the pitches of
    the cameras ``T_cw [N, 4, 4]`` (the training split): the search's pitch grid. The
    synthetic flights look ~18 deg down (0-27); a fixed grid around level missed them."""

    lo, hi = np.quantile([camera_pitch(T) for T in T_cw], [0.05, 0.95])
    return tuple(float(p) for p in np.linspace(lo, hi, n)) if n > 1 else (float((lo + hi) / 2),)


@dataclasses.dataclass
class PoseCalibration:
    """What the pose stage knows about one labeller (a trained network, or the ground truth),
    measured without the test splits (:func:`calibrate_pose_stage`): the pixel scale of its
    cell errors and the weight of its labels against the prior (on validation windows), and
    the prior's noise (on the training windows)."""

    cell_scale: np.ndarray  # [2] px (u, v)
    label_weight: float
    prior_sigma: np.ndarray  # [3] m, per world axis
    inside_fraction: float  # training share of scene points in view (the search's tau)
    pitches: Tuple[float, ...]  # the search's pitch grid (pitch_grid)


def _pose_stage(it: Dict, prob: np.ndarray, cell: np.ndarray, prof: Profile, cal: PoseCalibration) -> np.ndarray:
    """One query's ``T_cw`` from per-point ``prob [P]`` (p inside) and ``cell [P]`` (argmax
    cell): :func:`adapters.deepi2p.solver.solve_pose` (orientation search at the prior, then
    robust LM in rotation and translation) with the labeller's calibration ``cal``."""

    crop = it["frame"].shape[0]
    T, _ = solve_pose(it["scene_points"].astype(np.float64), prob, cell, it["K"].astype(np.float64), crop, crop,
                      it["scene_prior"].astype(np.float64), cal.inside_fraction, cal.pitches, CELL_GRID, n_yaw=prof.solver_yaw,
                      starts=prof.solver_starts, iterations=prof.solver_iterations, cell_scale=cal.cell_scale,
                      label_weight=cal.label_weight, prior_sigma=cal.prior_sigma)
    return T


def gt_labeller(items: List[Dict]) -> Tuple[np.ndarray, np.ndarray]:
    """The ground-truth labels as a labeller: ``(p [N, P]`` 0.95 inside / 0.05 outside, ``cell [N, P])``."""
    labels = [scene_labels_of(it) for it in items]
    return np.stack([np.where(l[0], 0.95, 0.05) for l in labels]), np.stack([np.maximum(l[1], 0) for l in labels])


def network_labeller(model: "DeepI2PModel", prof: Profile, seed: int = 0):
    """A trained DeepI2P network as a labeller: ``items -> (p [N, P], cell [N, P])``."""

    @torch.no_grad()
    def fn(items: List[Dict]) -> Tuple[np.ndarray, np.ndarray]:
        model.eval()
        ds, dev = Split(items, prof, seed, False), next(model.parameters()).device
        probs, cells = [], []
        for s in range(0, len(items), prof.batch):
            b = to_device(collate_deepi2p(prof)([ds[i] for i in range(s, min(s + prof.batch, len(items)))]), dev)
            fr, cl = model(b)
            probs.append(fr.float().softmax(-1)[..., 1].cpu().numpy().astype(np.float64))
            cells.append(cl.argmax(-1).cpu().numpy())
        return np.concatenate(probs), np.concatenate(cells)

    return fn


def pose_stage_context(train: List[Dict], trained_on: List[Dict], prof: Profile,
                       val: Optional[List[Dict]] = None) -> Tuple[float, Tuple[float, ...], List[Dict]]:
    """What the pose stage takes from the data it may see: the share of scene points in view
    over the windows trained on (the search's ``inside_fraction``), the search's pitch grid
    (:func:`pitch_grid` of their cameras) and the calibration windows: ``prof.solver_calib``
    of the validation windows ``val`` (evenly spread), or without a validation split,
    training windows not trained on (:func:`calibration_items`)."""
    inside_fraction = float(np.mean([scene_labels_of(it)[0].mean() for it in trained_on]))
    pitches = pitch_grid(np.stack([it["T_cw"] for it in trained_on]).astype(np.float64), prof.solver_pitches)
    calib = evenly(val, prof.solver_calib) if val else calibration_items(train, trained_on, prof.solver_calib)
    return inside_fraction, pitches, calib


def evenly(items: List[Dict], n: int) -> List[Dict]:
    """Up to ``n`` of ``items``, evenly spread (all of them when there are at most ``n``)."""
    return [items[i] for i in np.unique(np.linspace(0, len(items) - 1, min(n, len(items))).round().astype(int))]


def training_subset(train: List[Dict], prof: Profile) -> List[Dict]:
    """The training windows the networks train on: ``prof.max_train`` of them evenly spread (all when 0)."""
    if prof.max_train and len(train) > prof.max_train:
        return [train[i] for i in np.linspace(0, len(train) - 1, prof.max_train).round().astype(int)]
    return list(train)


def calibration_items(train: List[Dict], trained_on: List[Dict], n: int) -> List[Dict]:
    """Up to ``n`` training-split windows the networks did not train on (evenly spread), for
    calibrating the pose stage; the training windows themselves when every one was used."""
    used = {id(it) for it in trained_on}
    return evenly([it for it in train if id(it) not in used] or list(trained_on), n)


def pose_error_score(re: np.ndarray, te: np.ndarray) -> float:
    """Mean over queries of ``TE / 0.5 m + RE / 5 deg``, each term clipped at 10 (lower is
    better). In the success thresholds' units, so it ranks poses that all miss the thresholds,
    which a success rate cannot; the clip stops a few lost queries from dominating."""
    return float((np.minimum(np.asarray(te) / SUCCESS_TE_M, 10) + np.minimum(np.asarray(re) / SUCCESS_RE_DEG, 10)).mean())


def calibrate_pose_stage(labeller, calib: List[Dict], train: List[Dict], prof: Profile, inside_fraction: float,
                         pitches: Tuple[float, ...]) -> PoseCalibration:
    """Measure the pose stage's settings for one labeller (never on a test split):

    * ``prior_sigma``: the RMS offset of the position prior from the true camera centre, per
      axis, over the training windows (what a user knows of their GPS / odometry);
    * ``cell_scale``: :func:`adapters.deepi2p.solver.cell_error_scale` of the labeller on ``calib``
      (one cell width when no calibration point is both in view and labelled inside);
    * ``label_weight``: of ``prof.solver_weights``, the one whose poses on ``calib`` have the
      lowest mean of ``TE / 0.5 m + RE / 5 deg`` (each clipped at 10: the success thresholds'
      units); ties keep the first (the largest weight)."""

    C = np.stack([-it["T_cw"][:3, :3].T.astype(np.float64) @ it["T_cw"][:3, 3] for it in train])
    prior_sigma = np.sqrt(((np.stack([it["scene_prior"] for it in train]).astype(np.float64) - C) ** 2).mean(0))
    prior_sigma = np.maximum(prior_sigma, 1e-3)
    prob, cell = labeller(calib)
    crop = calib[0]["frame"].shape[0]
    try:
        scale = cell_error_scale([it["scene_points"] for it in calib], [it["T_cw"].astype(np.float64) for it in calib], prob, cell,
                                 [it["K"].astype(np.float64) for it in calib], crop, crop, CELL_GRID)
    except ValueError:  # no calibration point both in view and labelled inside: nothing to measure, one cell width
        scale = np.array([crop / CELL_GRID[0], crop / CELL_GRID[1]], np.float64)
    best, best_err = None, np.inf
    for w in prof.solver_weights:
        cal = PoseCalibration(scale, float(w), prior_sigma, inside_fraction, pitches)
        T = np.stack([_pose_stage(it, prob[j], cell[j], prof, cal) for j, it in enumerate(calib)])
        re, te = pose_errors(np.stack([it["T_cw"] for it in calib]).astype(np.float64), T)
        err = pose_error_score(re, te)
        if err < best_err:
            best, best_err = cal, err
    return best


def eval_pose_stage(labeller, items: List[Dict], prof: Profile, cal: PoseCalibration) -> Tuple[Dict[str, float], np.ndarray]:
    """Labels of every query -> pose by :func:`_pose_stage` -> metrics over all queries (and
    ``T_pred [N, 4, 4]``); with the calibration in the metrics."""
    t0 = time.perf_counter()
    prob, cell = labeller(items)
    T_pred = np.stack([_pose_stage(it, prob[j], cell[j], prof, cal) for j, it in enumerate(items)])
    m = pose_metrics(items, T_pred)
    labels = np.stack([scene_labels_of(it)[0] for it in items])
    ps = m["per_sample"]
    m.update({"pose_error": pose_error_score(ps["RE"], ps["TE"]), "frustum_acc": float(((prob >= 0.5) == labels).mean()), "frustum_auc": roc_auc(prob.ravel(), labels.ravel()),
              "label_weight": cal.label_weight, "cell_scale_px": [float(x) for x in cal.cell_scale],
              "prior_sigma_m": [float(x) for x in cal.prior_sigma], "ms_per_query": 1e3 * (time.perf_counter() - t0) / max(len(items), 1)})
    return m, T_pred
