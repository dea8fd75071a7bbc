"""Every metric of the experiments, per sample, with its protocol.

Each function scores one sample (a flow frame, an image, a pose, a classification) or a
vector of them, so that experiments keep per-sample arrays for paired comparisons
(:mod:`tasks.eval.stats`); the experiment's table value is the mean over samples.

* optical flow (the EV-FlowNet protocol): :func:`flow_metrics`: AEE over valid pixels (an
  event in the window, GT finite and non-zero) and the outlier share (endpoint error > 3 px);
* image reconstruction (the E2VID protocol): :func:`image_metrics`: MSE on [0, 1] and SSIM
  (``skimage.metrics.structural_similarity``, ``data_range=1``); :func:`affine_align` for
  methods defined up to offset and scale; LPIPS lives in ``tasks.eval.lpips_metric``
  (it needs local AlexNet weights);
* registration: :func:`pose_errors_and_success`: RE (deg, geodesic) and TE (m, between camera
  centres) of world->camera poses, success = TE < 0.5 m and RE < 5 deg; :func:`roc_auc` for
  DeepI2P's in-frustum classification (threshold-free);
* recognition: :func:`top1_correct`: 1 where the predicted class is the label.
"""
from __future__ import annotations

from typing import Dict, Tuple

import numpy as np

from tasks.core.geometry import SUCCESS_RE_DEG, SUCCESS_TE_M, pose_errors


def flow_metrics(pred: np.ndarray, gt: np.ndarray, event_mask: np.ndarray) -> Tuple[float, float, int]:
    """AEE and outlier fraction (EE > 3 px) over valid pixels of one frame; ``pred``/``gt`` ``[2, h, w]``."""
    valid = event_mask & np.isfinite(gt).all(0) & (np.linalg.norm(np.nan_to_num(gt), axis=0) > 0)
    if not valid.any():
        return float("nan"), float("nan"), 0
    ee = np.linalg.norm(pred - np.nan_to_num(gt), axis=0)[valid]
    return float(ee.mean()), float((ee > 3).mean()), int(valid.sum())


def affine_align(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``pred [h, w]`` mapped by the least-squares ``a * pred + b`` (``a >= 0``) onto ``target``,
    clipped to [0, 1].

    For methods defined up to offset and scale (BTEB sees only brightness changes, and its
    scale follows the assumed contrast threshold): two numbers per frame, fitted the same way
    for the model and for its mean-image reference. The scale's sign is not free: the events'
    polarity fixes which way brightness changed, so an inverted image (what a reversed flow
    produces) is a wrong reconstruction, not the right one up to scale. Where the free fit's
    ``a`` is negative, the best ``a >= 0`` is ``a = 0`` and the frame's mean."""
    A = np.stack([pred.ravel(), np.ones(pred.size)], 1).astype(np.float64)
    y = target.ravel().astype(np.float64)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    if coef[0] < 0:  # the constrained optimum lies on a = 0 (the least squares are convex in (a, b))
        coef = np.array([0.0, y.mean()])
    return np.clip((A @ coef).reshape(pred.shape), 0, 1).astype(np.float32)


def image_metrics(pred: np.ndarray, target: np.ndarray) -> Tuple[float, float]:
    """MSE and SSIM of two ``[h, w]`` images in [0, 1]."""
    from skimage.metrics import structural_similarity

    pred = np.clip(pred, 0, 1).astype(np.float64)
    target = target.astype(np.float64)
    return float(((pred - target) ** 2).mean()), float(structural_similarity(pred, target, data_range=1.0))


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve of ``scores [N]`` for bool ``labels [N]`` (Mann-Whitney U, ties
    counted half): 0.5 = no ranking ability, 1 = every inside point scored above every outside
    one. Unlike accuracy it is not fooled by the ~90 % of points outside the frustum. NaN
    when one class is absent or a score is NaN."""
    labels = np.asarray(labels, bool)
    n1, n0 = int(labels.sum()), int((~labels).sum())
    if n1 == 0 or n0 == 0 or np.isnan(scores).any():
        return float("nan")
    r = average_ranks(scores)
    return float((r[labels].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def average_ranks(x: np.ndarray) -> np.ndarray:
    """float64 ranks ``[N]`` of ``x [N]`` from 1, ties given the mean of the ranks they span
    (``scipy.stats.rankdata``'s default, to the bit: every rank is an integer or a half).

    numpy only, so that the registration job needs no scipy (`pip install -e '.[registration]'`)."""
    x = np.asarray(x).ravel()
    order = np.argsort(x, kind="mergesort")
    s = x[order]
    first = np.r_[True, s[1:] != s[:-1]] if len(s) else np.zeros(0, bool)  # a new value starts a tie group
    starts = np.flatnonzero(first)
    ends = np.r_[starts[1:], len(s)]  # one past each group's last position
    mean_rank = (starts + 1 + ends) / 2.0  # the mean of the 1-based ranks starts + 1 ... ends
    ranks = np.empty(len(s), np.float64)
    ranks[order] = np.repeat(mean_rank, ends - starts)
    return ranks


def pose_success(re: np.ndarray, te: np.ndarray, te_thr: float = SUCCESS_TE_M, re_thr: float = SUCCESS_RE_DEG) -> np.ndarray:
    """Bool, same shape as ``re`` / ``te``: the registration success rule, TE < ``te_thr`` and RE < ``re_thr``."""
    return (te < te_thr) & (re < re_thr)


def pose_errors_and_success(T_gt: np.ndarray, T_pred: np.ndarray, te_thr: float = SUCCESS_TE_M,
                            re_thr: float = SUCCESS_RE_DEG) -> Dict[str, np.ndarray]:
    """Per pose of ``T_gt, T_pred [N, 4, 4]`` (world->camera): ``RE`` (deg), ``TE`` (m) and
    ``success`` (1.0 where :func:`pose_success`), each ``[N]``."""
    re, te = pose_errors(T_gt, T_pred)
    return {"RE": re, "TE": te, "success": pose_success(re, te, te_thr, re_thr).astype(np.float64)}


def top1_correct(pred: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """``[N]`` 1.0 where the predicted class equals the label (top-1 accuracy is the mean)."""
    pred, labels = np.asarray(pred), np.asarray(labels)
    if pred.shape != labels.shape:
        raise ValueError(f"predictions {pred.shape} and labels {labels.shape} differ in shape")
    return (pred == labels).astype(np.float64)
