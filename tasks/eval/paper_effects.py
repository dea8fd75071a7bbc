"""The paper's effects, relative to the compared-against variant, and each experiment's primary
metrics: what a comparison's power and verdict are measured against (:mod:`tasks.eval.stats`).

A relative effect is ``paper(B) / paper(A) - 1`` from the paper's tables (E2PNet, NeurIPS 2023):
``-0.274`` means the paper's B is 27.4 % below its A. ``None`` where the paper reports no such
comparison or the same value for both (an effect of zero is no size to detect).

- Registration, Table 1 (MVSEC-E2P) and Table 2 (the ablations, LCD): mean RE and TE.
- Flow, Table 3 (MVSEC): AEE and outliers of one frame interval, taken as dt = 1; dt = 4 has no
  paper figure.
- Reconstruction, Table 3 (cGAN on MVSEC, BTEB on ECD): MSE, SSIM, LPIPS, the same relative
  effect for every test sequence of the synthetic world.
- Recognition, Table 3 (EST on N-Cars, N-Caltech101): top-1 accuracy.
"""
from __future__ import annotations

from typing import Dict, Optional, Tuple

# the experiments' primary metrics: the paper's own (every other metric is exploratory)
REGISTRATION_PRIMARY = ("RE", "TE")
GENERALISATION_PRIMARY = ("AEE", "MSE", "SSIM", "LPIPS", "accuracy")


def _rel(b: float, a: float) -> float:
    return b / a - 1.0


# Table 1, MVSEC-E2P (RE deg, TE m) per framework and representation, and Table 2 (LCD)
_TABLE1 = {
    "DeepI2P": {"gray": (7.922, 0.370), "estat": (6.748, 0.250), "ep2t": (5.127, 0.164), "ep2t_wo_tr": (6.021, 0.721)},
    "LCD": {"gray": (6.335, 1.347), "estat": (4.968, 1.297), "ep2t": (3.606, 0.821), "ep2t_wo_tr": (4.422, 0.768),
            "ep2t_nosep": (3.710, 0.824), "ep2t_nosta": (3.922, 0.913), "ep2t_nolafp": (4.878, 1.232), "ep2t_none": (4.968, 1.297)},
}


def registration_effect(framework: str, b: str, a: str, metric: str) -> Optional[float]:
    """The paper's relative effect of representation ``b`` against ``a`` on ``metric`` (RE, TE)
    in ``framework`` (LCD, DeepI2P); ``None`` where the paper has no such pair."""
    table = _TABLE1.get(framework, {})
    if metric not in REGISTRATION_PRIMARY or b not in table or a not in table:
        return None
    i = REGISTRATION_PRIMARY.index(metric)
    return _rel(table[b][i], table[a][i])


# Table 3: (baseline, + EP2T) per (experiment, model, dataset or None, metric key)
_TABLE3: Dict[Tuple[str, str, Optional[str], str], Tuple[float, float]] = {
    ("flow", "evflownet", None, "dt1/AEE"): (0.478, 0.462),
    ("flow", "cgan", None, "dt1/AEE"): (0.34, 0.30),
    ("flow", "evflownet", None, "dt1/outlier_pct"): (0.03, 0.03),
    ("flow", "cgan", None, "dt1/outlier_pct"): (0.06, 0.005),
    ("reconstruction", "cgan", None, "MSE"): (0.479, 0.476),
    ("reconstruction", "cgan", None, "SSIM"): (0.431, 0.460),
    ("reconstruction", "cgan", None, "LPIPS"): (0.450, 0.435),
    ("reconstruction", "bteb", None, "MSE"): (0.20, 0.16),
    ("reconstruction", "bteb", None, "SSIM"): (0.32, 0.32),
    ("reconstruction", "bteb", None, "LPIPS"): (0.46, 0.42),
    ("recognition", "est", "ncars", "accuracy"): (0.746, 0.771),
    ("recognition", "est", "ncaltech101", "accuracy"): (0.949, 0.957),
}


def generalisation_effect(experiment: str, model: str, dataset: str, key: str) -> Optional[float]:
    """The paper's relative effect of + EP2T on a generalisation row: ``experiment`` as the row
    names it (``flow dt=1``, ``reconstruction test``, ``recognition``), ``key`` its per-sample
    array (``dt1/AEE``, ``test/MSE``, ``test/accuracy``)."""
    kind = experiment.split()[0]
    metric = key if kind == "flow" else key.split("/")[-1]
    pair = _TABLE3.get((kind, model, dataset if kind == "recognition" else None, metric))
    if pair is None or pair[0] == pair[1]:
        return None
    return _rel(pair[1], pair[0])


def generalisation_primary(key: str) -> bool:
    """Whether a generalisation row's metric (its per-sample ``key``) is one of the paper's own."""
    return key.split("/")[-1] in GENERALISATION_PRIMARY
