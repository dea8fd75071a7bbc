"""What a registration run shows: the tables in the paper's layout and the projection figures."""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional

import numpy as np

from tasks.data.e2p import frustum_mask
from tasks.eval.figures import pyplot, save
from tasks.experiments.registration.profile import LABELS


NOTES = ("\n\noracle % = queries for which some gallery pose meets the joint threshold (the ceiling of retrieval);"
         " distinct top-1 = different gallery samples retrieved first over all queries (few = collapse onto 'hub' descriptors);"
         " 2D->2D % (challenging split) = challenging queries whose nearest normal-split query in the 2D descriptor space is within"
         " the success thresholds: does the representation look the same under the challenging conditions (no point cloud involved;"
         " random row: a random normal-split query);"
         " paper (real MVSEC-E2P, LCD): grayscale 6.335 deg / 1.347 m, E-Statistic 4.968 / 1.297, EP2T 3.606 / 0.821 (mean RE / TE)")
# the paper's DeepI2P figures, shown only beside a DeepI2P table
NOTES_DEEPI2P = "; DeepI2P, mean RE only (its TE here is bound to the position prior): grayscale 7.922 deg, E-Statistic 6.748, EP2T 5.127"


def projection_figure(path: Path, query: Dict, T_pred: np.ndarray, world_map: np.ndarray, title: str) -> None:
    plt = pyplot()


    h, w = query["frame"].shape
    img = np.zeros((h, w))
    e = query["events"]
    np.add.at(img, (e[:, 1].astype(int), e[:, 0].astype(int)), e[:, 3])
    fig, ax = plt.subplots(1, 2, figsize=(8, 4))
    for a, T, name in ((ax[0], query["T_cw"], "GT pose"), (ax[1], T_pred, "predicted pose")):
        pc = world_map.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        sel = frustum_mask(pc, query["K"].astype(np.float64), w, h)
        pc = pc[sel][:: max(1, sel.sum() // 3000)]
        uv = pc[:, :2] / pc[:, 2:3] * [query["K"][0, 0], query["K"][1, 1]] + query["K"][:2, 2]
        v = max(1.0, np.abs(img).max() / 2)
        a.imshow(img, cmap="gray_r", vmin=-v, vmax=v)
        a.scatter(uv[:, 0], uv[:, 1], c=pc[:, 2], s=0.4, cmap="jet", alpha=0.6)
        a.set_xlim(0, w)
        a.set_ylim(h, 0)
        a.set_title(name)
        a.axis("off")
    fig.suptitle(title, fontsize=9)
    save(fig, path, dpi=70)


def format_table(results: Dict[str, Dict[str, Dict[str, float]]], official: bool) -> str:
    cols = ["RE mean", "RE med", "TE mean", "TE med", "succ %", "R@1", "R@5", "R@10", "oracle %", "distinct top-1", "2D->2D %", "ms/query"]
    if official:
        cols += ["official top10-min RE", "TE"]
    lines = []
    for split, per_rep in results.items():
        lines.append(f"\n{split} split (LCD retrieval, strict protocol: top-1 pose, all queries; success = TE < 0.5 m and RE < 5 deg)")
        lines.append("| representation | " + " | ".join(cols) + " |")
        lines.append("|" + "---|" * (len(cols) + 1))
        for rep, m in per_rep.items():
            row = [f"{m['RE_mean']:.2f}", f"{m['RE_median']:.2f}", f"{m['TE_mean']:.3f}", f"{m['TE_median']:.3f}",
                   f"{100 * m['success']:.1f}", f"{100 * m['R@1']:.1f}", f"{100 * m['R@5']:.1f}", f"{100 * m['R@10']:.1f}",
                   f"{100 * m['oracle_success']:.1f}", f"{m['distinct_top1']} / {m['queries']}" if "distinct_top1" in m else "-",
                   f"{100 * m['xcond_success']:.1f}" if "xcond_success" in m else "-", f"{m['ms_per_query']:.1f}"]
            if official:
                row += [f"{m['official_top10_min_RE']:.2f}", f"{m['official_top10_min_TE']:.3f}"] if "official_top10_min_RE" in m else ["-", "-"]
            lines.append(f"| {LABELS[rep]} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def _te_cell(m: Dict[str, float], key: str, prior: Optional[Dict[str, float]]) -> str:
    """TE, marked "= prior" when the pose stage did not solve the position: its median TE is
    not 10 % below the position prior's (then TE measures the prior's noise, not the method)."""
    text = f"{m[key]:.3f}"
    if prior is not None and m is not prior and m["TE_median"] > 0.9 * prior["TE_median"]:
        text += " (= prior)"
    return text


def format_deepi2p_table(results: Dict[str, Dict[str, Dict[str, float]]], ep2t_frozen_from_lcd: bool = False) -> str:
    """``ep2t_frozen_from_lcd``: the EP2T row's tensoriser was trained with LCD and kept fixed
    (not trained jointly with DeepI2P, as in the paper); its label says so."""
    labels = dict(LABELS, ep2t=LABELS["ep2t"] + ", frozen from LCD") if ep2t_frozen_from_lcd else LABELS
    cols = ["RE mean", "RE med", "TE mean", "TE med", "succ %", "frustum acc %", "frustum AUC", "label w", "cell scale px", "ms/query"]
    lines = []
    for split, per_rep in results.items():
        lines.append(f"\n{split} split (DeepI2P: per-point frustum/cell classification + inverse camera projection; all queries;"
                     " frustum AUC: 0.5 = no better than chance at ranking points inside;"
                     " pose = orientation search at the position prior, then robust LM in rotation and translation;"
                     " label w, cell scale = the pose stage's calibration for that labeller, measured on validation windows"
                     " (training windows not trained on when there is no validation split);"
                     " GT frustum labels = the ceiling of this pose stage;"
                     " TE (= prior): median TE not 10 % below the position prior's, so the position is not solved and TE is the prior's noise)")
        lines.append("| representation | " + " | ".join(cols) + " |")
        lines.append("|" + "---|" * (len(cols) + 1))
        prior = per_rep.get("prior")
        for rep, m in per_rep.items():
            row = [f"{m['RE_mean']:.2f}", f"{m['RE_median']:.2f}", _te_cell(m, "TE_mean", prior), _te_cell(m, "TE_median", prior),
                   f"{100 * m['success']:.1f}",
                   f"{100 * m['frustum_acc']:.1f}" if "frustum_acc" in m else "-",
                   f"{m['frustum_auc']:.3f}" if "frustum_auc" in m else "-",
                   f"{m['label_weight']:g}" if "label_weight" in m else "-",
                   " / ".join(f"{x:.0f}" for x in m["cell_scale_px"]) if "cell_scale_px" in m else "-", f"{m['ms_per_query']:.1f}"]
            lines.append(f"| {labels[rep]} | " + " | ".join(row) + " |")
    return "\n".join(lines)


