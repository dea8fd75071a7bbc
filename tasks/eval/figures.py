"""The experiments' figures (flow colour coding beside GT, reconstructions beside frames,
confusion matrices) and the two steps every figure of the project shares: :func:`pyplot`
(matplotlib on its file backend, imported only when a figure is drawn: the library itself
never needs it) and :func:`save` (layout, write, close)."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import numpy as np


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path: Path, dpi: int = 80, tight: bool = True) -> None:
    """Lay out, write ``path`` and close ``fig`` (an open figure holds its memory until closed)."""
    if tight:
        fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)


def flow_to_rgb(flow: np.ndarray, max_mag: Optional[float] = None) -> np.ndarray:
    """Middlebury-style colour coding: hue = direction, saturation = magnitude; ``[2, h, w] -> [h, w, 3]``."""
    import matplotlib.colors as mc  # matplotlib: only for figures

    f = np.nan_to_num(flow)
    mag = np.linalg.norm(f, axis=0)
    m = max_mag or max(float(np.percentile(mag, 99)), 1e-6)
    hsv = np.stack([(np.arctan2(f[1], f[0]) / (2 * np.pi)) % 1.0, np.clip(mag / m, 0, 1), np.ones_like(mag)], -1)
    return mc.hsv_to_rgb(hsv)


def flow_figure(path: Path, examples, title: str) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(len(examples), 3, figsize=(7.5, 2.6 * len(examples)), squeeze=False)
    for r, (it, pred) in enumerate(examples):
        c = it["crop"]
        img = np.zeros((c, c))
        e = it["events"]
        np.add.at(img, (e[:, 1].astype(int), e[:, 0].astype(int)), e[:, 3])
        m = max(float(np.percentile(np.linalg.norm(np.nan_to_num(it["flow"]), axis=0), 99)), 1e-6)
        ax[r, 0].imshow(img, cmap="bwr", vmin=-2, vmax=2)
        ax[r, 0].set_title(f"events (dt={it['dt']})", fontsize=8)
        ax[r, 1].imshow(flow_to_rgb(it["flow"], m))
        ax[r, 1].set_title("GT flow", fontsize=8)
        ax[r, 2].imshow(flow_to_rgb(pred, m))
        ax[r, 2].set_title("predicted flow (same colour scale)", fontsize=8)
        for a in ax[r]:
            a.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    # the colour wheel legend
    yy, xx = np.mgrid[-1:1:64j, -1:1:64j]
    wheel = flow_to_rgb(np.stack([xx, yy]), 1.0)
    wheel[np.hypot(xx, yy) > 1] = 1
    inset = fig.add_axes([0.01, 0.01, 0.08, 0.08])
    inset.imshow(wheel)
    inset.axis("off")
    save(fig, path, dpi=80, tight=False)  # laid out above, before the inset


def recon_figure(path: Path, examples, title: str) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(len(examples), 3, figsize=(7.5, 2.6 * len(examples)), squeeze=False)
    for r, (ev, pred, target) in enumerate(examples):
        img = np.zeros_like(target)
        np.add.at(img, (ev[:, 1].astype(int), ev[:, 0].astype(int)), ev[:, 3])
        for a, im, t, kw in ((ax[r, 0], img, "events", {"cmap": "bwr", "vmin": -2, "vmax": 2}),
                             (ax[r, 1], pred, "reconstruction", {"cmap": "gray", "vmin": 0, "vmax": 1}),
                             (ax[r, 2], target, "frame", {"cmap": "gray", "vmin": 0, "vmax": 1})):
            a.imshow(im, **kw)
            a.set_title(t, fontsize=8)
            a.axis("off")
    fig.suptitle(title, fontsize=9)
    save(fig, path, dpi=80)


def confusion_figure(path: Path, cm: np.ndarray, classes: List[str], title: str) -> None:
    plt = pyplot()
    n = len(classes)
    fig, ax = plt.subplots(figsize=(1.0 + 0.45 * n, 0.8 + 0.45 * n))
    ax.imshow(cm, cmap="Blues")
    for i in range(n):
        for j in range(n):
            ax.text(j, i, int(cm[i, j]), ha="center", va="center", fontsize=7, color="black" if cm[i, j] < cm.max() / 2 else "white")
    ax.set_xticks(range(n), classes, rotation=90, fontsize=7)
    ax.set_yticks(range(n), classes, fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title, fontsize=8)
    save(fig, path, dpi=90)
