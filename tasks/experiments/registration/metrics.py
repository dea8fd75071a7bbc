"""Registration metrics, per query: LCD retrieval (strict top-1 pose, Recall@k, the oracle,
the authors' lenient top-10-min figure), cross-condition matching and the trivial
references (random retrieval, the position prior with a random heading)."""
from __future__ import annotations

from typing import Dict, List, Optional

import numpy as np

from adapters.deepi2p.solver import oriented_pose
from tasks.core.geometry import SUCCESS_RE_DEG, SUCCESS_TE_M, camera_centre, pose_errors

from tasks.data.e2p import retrieval_oracle
from tasks.eval.gates import pose_gate, retrieval_gate
from tasks.eval.metrics import pose_errors_and_success, pose_success


def retrieval_metrics(q_desc: np.ndarray, g_desc: np.ndarray, q_pose: np.ndarray, g_pose: np.ndarray,
                      te_thr: float = SUCCESS_TE_M, re_thr: float = SUCCESS_RE_DEG, official: bool = False) -> Dict[str, float]:
    d = ((q_desc[:, None, :] - g_desc[None]) ** 2).sum(-1)
    order = np.argsort(d, axis=1, kind="stable")
    re, te = pose_errors(q_pose[:, None], g_pose[order[:, :10]])  # [Q, 10]
    ok = pose_success(re, te, te_thr, re_thr)
    out = {"RE_mean": float(re[:, 0].mean()), "RE_median": float(np.median(re[:, 0])),
           "TE_mean": float(te[:, 0].mean()), "TE_median": float(np.median(te[:, 0])),
           "success": float(ok[:, 0].mean()), "R@1": float(ok[:, :1].any(1).mean()),
           "R@5": float(ok[:, :5].any(1).mean()), "R@10": float(ok[:, :10].any(1).mean()), "queries": int(len(q_desc)),
           "per_sample": _per_query(re[:, 0], te[:, 0], ok[:, 0])}
    # retrieval collapse ("hubs"): how many different gallery samples the queries' top-1 hits
    out["distinct_top1"] = int(len(np.unique(order[:, 0])))
    # the best any retrieval could do: some gallery pose within the thresholds
    out["oracle_success"] = retrieval_oracle(q_pose, g_pose, te_thr, re_thr)
    if official:
        out["official_top10_min_RE"] = float(re.min(1).mean())
        out["official_top10_min_TE"] = float(te.min(1).mean())
    return out


# ---------------------------------------------------------------- models
def cross_condition_match(q_desc: np.ndarray, q_pose: np.ndarray, ref_desc: np.ndarray, ref_pose: np.ndarray,
                          te_thr: float = SUCCESS_TE_M, re_thr: float = SUCCESS_RE_DEG) -> Dict[str, float]:
    """Does a representation look the same under other conditions? For each query (e.g. a
    challenging-flight window) take the nearest *reference query* (e.g. a normal-flight window)
    in the 2D descriptor space; ``xcond_success`` = share whose poses agree within the
    thresholds. No point cloud is involved: this separates "the 2D branch is
    condition-invariant" from "the 2D-3D alignment works". ``xcond_oracle``: share with
    any agreeing reference; ``xcond_random``: the expected share for a random pick."""
    nn_idx = ((q_desc[:, None, :] - ref_desc[None]) ** 2).sum(-1).argmin(1)
    re_all, te_all = pose_errors(q_pose[:, None], ref_pose[None])
    ok_all = pose_success(re_all, te_all, te_thr, re_thr)  # [queries, references]
    return {"xcond_success": float(ok_all[np.arange(len(q_desc)), nn_idx].mean()), "xcond_oracle": float(ok_all.any(1).mean()),
            "xcond_random": float(ok_all.mean())}


def reference_metrics(q_items: List[Dict], g_pose: np.ndarray, seed: int = 0) -> Dict[str, Dict[str, float]]:
    """Trivial references: uniformly random retrieval (exact expectation over the gallery);
    for DeepI2P's inputs without any learning, the position prior with a random heading
    (``prior``) and the position prior with the orientation of the training camera nearest to
    it (``nearest_camera``: flights that revisit a path also revisit its orientations)."""
    q_pose = np.stack([it["T_cw"] for it in q_items]).astype(np.float64)
    re, te = pose_errors(q_pose[:, None], g_pose[None])
    ok = pose_success(re, te)
    rnd = {"RE_mean": float(re.mean()), "RE_median": float(np.median(re)), "TE_mean": float(te.mean()), "TE_median": float(np.median(te)),
           "success": float(ok.mean()), "R@1": float(ok.mean()),
           "R@5": float((1 - (1 - ok.mean(1)) ** 5).mean()), "R@10": float((1 - (1 - ok.mean(1)) ** 10).mean()),
           "oracle_success": float(ok.any(1).mean()), "queries": len(q_items), "ms_per_query": 0.0}
    out = {"random": rnd}
    if "scene_prior" in q_items[0]:

        rng = np.random.default_rng(seed)
        T = np.stack([oriented_pose(it["scene_prior"], rng.uniform(0, 2 * np.pi)) for it in q_items])
        out["prior"] = {**pose_metrics(q_items, T), "ms_per_query": 0.0}
        priors = np.stack([it["scene_prior"] for it in q_items]).astype(np.float64)  # [Q, 3]
        nearest = np.linalg.norm(priors[:, None] - camera_centre(g_pose)[None], axis=-1).argmin(1)  # [Q]
        R = g_pose[nearest, :3, :3]
        T = np.tile(np.eye(4), (len(q_items), 1, 1))
        T[:, :3, :3] = R
        T[:, :3, 3] = -np.einsum("qij,qj->qi", R, priors)  # that orientation, at the prior
        out["nearest_camera"] = {**pose_metrics(q_items, T), "ms_per_query": 0.0}
    return out


def pose_metrics(items: List[Dict], T_pred: np.ndarray) -> Dict[str, float]:
    """RE/TE mean and median and the success rate of ``T_pred [N, 4, 4]`` against the items' GT."""
    T_gt = np.stack([it["T_cw"] for it in items]).astype(np.float64)
    e = pose_errors_and_success(T_gt, T_pred)
    re, te = e["RE"], e["TE"]
    return {"RE_mean": float(re.mean()), "RE_median": float(np.median(re)), "TE_mean": float(te.mean()), "TE_median": float(np.median(te)),
            "success": float(e["success"].mean()), "queries": len(items), "per_sample": _per_query(re, te, e["success"])}


def _per_query(re: np.ndarray, te: np.ndarray, ok: np.ndarray) -> Dict[str, List[float]]:
    """Per query, in order (for paired comparisons over training seeds): success (0/1), RE, TE."""
    return {"success": np.asarray(ok, float).tolist(), "RE": np.asarray(re, float).tolist(), "TE": np.asarray(te, float).tolist()}


# the key suffix of a row's gate on the challenging validation flight (``"lcd:estat@val_challenging"``)
CHALLENGING_GATE = "@val_challenging"


def row_gate(framework: str, refs: Dict[str, Dict[str, float]], selected: Optional[Dict],
             val_pose: Optional[Dict[str, float]]) -> Optional[Dict]:
    """A row's gate on the validation flight (:mod:`tasks.eval.gates`): LCD's kept epoch's
    retrieval success against random retrieval's (``refs``: :func:`reference_metrics` of the
    validation windows); DeepI2P's median TE (``val_pose``: its pose stage's validation
    metrics) against the position prior's. ``None`` where the run cannot measure it."""
    if framework == "lcd":
        if not selected or selected.get("metric") != "success":
            return None
        return retrieval_gate(selected["value"], refs["random"]["success"])
    if "prior" not in refs or val_pose is None:
        return None
    return pose_gate(val_pose["TE_median"], refs["prior"]["TE_median"])
