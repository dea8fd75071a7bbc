"""LCD's evaluation: retrieval of every test query against the training gallery, with the
chosen epoch's weights, and the same retrieval on the challenging validation flight for its gate."""
from __future__ import annotations

import time
from typing import Any, Dict, List, Optional

import numpy as np

from tasks.experiments.registration.lcd import describe
from tasks.experiments.registration.metrics import cross_condition_match, retrieval_metrics

__all__ = ["evaluate_lcd"]


def evaluate_lcd(model, items: Dict[str, List[Dict]], test_splits: List[str], g_pose: np.ndarray, prof, official: bool,
                 g_desc: Optional[np.ndarray] = None, val_challenging: bool = False) -> Dict[str, Any]:
    """Per test split: the retrieval metrics (per-query values) of ``model`` (an
    :class:`~tasks.experiments.registration.lcd.LCDModel`) against the gallery ``items["train"]``
    (poses ``g_pose [G, 4, 4]``; its descriptors ``g_desc [G, D]`` when the epoch selection
    kept them, else computed here). ``_figures``: the queries to draw with their top-1 pose;
    ``_val_challenging``: the metrics on ``items["val_challenging"]`` when ``val_challenging``
    (for the row's gate on that condition; no table reads it). ``official``: the official
    top-10-min protocol instead of the strict top-1 one."""
    res, figs, queries = {}, {}, {}
    if g_desc is None:
        g_desc, _ = describe(model, items["train"], prof, "3d")
    for split in test_splits + (["val_challenging"] if val_challenging else []):
        q_desc, t_q = describe(model, items[split], prof, "2d")
        q_pose = np.stack([it["T_cw"] for it in items[split]]).astype(np.float64)
        queries[split] = (q_desc, q_pose)
        m = retrieval_metrics(q_desc, g_desc, q_pose, g_pose, official=official)
        t0 = time.perf_counter()
        nearest = ((q_desc[:, None] - g_desc[None]) ** 2).sum(-1).argmin(1)
        m["ms_per_query"] = 1e3 * (t_q + (time.perf_counter() - t0) / max(len(q_desc), 1))
        res[split] = m
        # figures: the map with the GT and the predicted (top-1 gallery) pose, first and middle query
        figs[split] = [(qi, g_pose[nearest[qi]]) for qi in sorted({0, len(q_desc) // 2})]
    if "test_challenging" in queries and "test" in queries:
        res["test_challenging"].update(cross_condition_match(*queries["test_challenging"], *queries["test"]))
    if val_challenging:
        res["_val_challenging"] = res.pop("val_challenging")
        figs.pop("val_challenging")
    res["_figures"] = figs
    return res
