"""The accuracy ceiling of the synthetic N-Caltech101-like set: a template-matching oracle.

The set's classes are analytic shapes (``tasks.synthetic.recognition.SHAPES``) placed at a
random position, rotation (any) and scale (0.25-0.4 of the short side of a frame whose size
is itself drawn, 0.6-1 of the nominal sensor, and not stored in the files) and seen through
three small saccades. The oracle knows the shapes and those ranges (no learning, no training
data): for a sample it compares the event image (events per pixel, both polarities,
square-rooted against hot pixels) with the edge map ``|grad inside(shape)|`` of every class at
every rotation (15 deg steps), every scale the ranges allow (a geometric grid, about 12 %
apart) and every position, by normalised cross-correlation (both blurred by the saccade's
extent), and answers the class of the best match. Its accuracy
is a ceiling *estimate* (a strong classifier that a learned model is not expected to beat on
these samples); if it is near 100 % the classes are distinguishable under the augmentations.

Cost: a few seconds per sample (half resolution, 240x180 sensor); computed once per data folder
and cached in ``<data>/ceiling_<split>.json``.
"""
from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from tasks.synthetic.recognition import SHAPES, shape_sdf

ANGLES = np.deg2rad(np.arange(0, 360, 15))
SCALE = (0.25, 0.4)  # the shape's scale, of the frame's short side (the generator's range)
FRAME = 0.6  # the smallest frame, of the nominal sensor size
DOWN = 2  # work at half resolution
BLUR = 1.5  # px (at half resolution): about the saccade amplitude (3 px full resolution)


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur, zero outside the image."""
    # imported here: the command line loads this module for its options, and the
    # registration job's install (.[registration]) has no scipy
    from scipy.ndimage import gaussian_filter

    return gaussian_filter(img, sigma, mode="constant")


@functools.lru_cache(maxsize=4096)  # every sample of a split uses the same templates (one frame size)
def edge_template(name: str, scale_px: float, angle: float) -> np.ndarray:
    """``|grad inside|`` of shape ``name`` at ``scale_px`` and ``angle``, centred in a square
    canvas (blurred like the event image); ``[S, S]`` float64, read-only (cached)."""
    half = int(np.ceil(1.2 * scale_px + 3 * BLUR)) + 1
    ys, xs = np.mgrid[-half : half + 1, -half : half + 1].astype(np.float64)
    u, v = xs / scale_px, ys / scale_px
    ca, sa = np.cos(angle), np.sin(angle)
    u, v = ca * u + sa * v, -sa * u + ca * v
    # the generator's soft edge is 0.8 full-resolution pixels wide: 0.4 at half resolution
    inside = 1 / (1 + np.exp(np.clip(shape_sdf(name, u, v) * scale_px / (0.8 / DOWN), -50, 50)))
    gy, gx = np.gradient(inside)
    t = _blur(np.hypot(gx, gy), BLUR)
    t.flags.writeable = False
    return t


def event_image(x: np.ndarray, y: np.ndarray, width: int, height: int) -> np.ndarray:
    """Events per pixel at half resolution, square-rooted, blurred: ``[H / 2, W / 2]``."""
    h, w = (height + DOWN - 1) // DOWN, (width + DOWN - 1) // DOWN
    img = np.zeros((h, w))
    np.add.at(img, (np.asarray(y, int) // DOWN, np.asarray(x, int) // DOWN), 1.0)
    return _blur(np.sqrt(img), BLUR)


class Matcher:
    """Normalised cross-correlation of one event image with square templates of one size ``S``
    (zero padding, no wrap-around), read at the admissible template centres only."""

    def __init__(self, img: np.ndarray, size: int, lo: np.ndarray, hi: np.ndarray) -> None:
        h, w = img.shape
        self.shape, self.size = (h + size, w + size), size
        c = size // 2  # template centre (cy, cx) <-> shift (cy - c, cx - c), modulo the padded shape
        self.rows = (np.arange(lo[0], hi[0] + 1) - c) % self.shape[0]
        self.cols = (np.arange(lo[1], hi[1] + 1) - c) % self.shape[1]
        self.F = np.fft.rfft2(img, self.shape)
        box = np.fft.rfft2(np.ones((size, size)), self.shape)
        s1 = self._corr(self.F, box)  # sum of the image under the window
        s2 = self._corr(np.fft.rfft2(img * img, self.shape), box)
        self.spread = np.sqrt(np.maximum(s2 - s1 * s1 / size ** 2, 1e-12))  # |window - its mean|

    def _corr(self, A: np.ndarray, B: np.ndarray) -> np.ndarray:
        """``out[dy, dx] = sum_yx a[y + dy, x + dx] b[y, x]`` at the admissible shifts."""
        return np.fft.irfft2(A * np.conj(B), self.shape)[np.ix_(self.rows, self.cols)]

    def ncc(self, tmpl: np.ndarray) -> np.ndarray:
        """NCC of ``tmpl`` at every admissible centre."""
        t0 = tmpl - tmpl.mean()  # zero mean: the window's mean drops out of the numerator
        num = self._corr(self.F, np.fft.rfft2(t0, self.shape))
        return num / (self.spread * max(np.linalg.norm(t0), 1e-12))

    def best(self, tmpl: np.ndarray) -> float:
        """Max NCC of ``tmpl`` over the admissible centres."""
        return float(self.ncc(tmpl).max())


def scales_px(sensor: Tuple[int, int]) -> np.ndarray:
    """Shape scales (half-resolution pixels) the generator can draw on a ``(W, H)`` sensor: a
    geometric grid about 12 % apart from the smallest frame's smallest to the largest's largest."""
    lo, hi = SCALE[0] * FRAME * min(sensor) / DOWN, SCALE[1] * min(sensor) / DOWN
    return np.geomspace(lo, hi, int(np.ceil(np.log(hi / lo) / np.log(1.12))) + 1)


def classify(x: np.ndarray, y: np.ndarray, sensor: Tuple[int, int], classes: List[str]) -> int:
    """The oracle's class index (into ``classes``: names from ``SHAPES``) for one sample's
    events on a ``(W, H)`` sensor (the largest frame)."""
    img = event_image(x, y, *sensor)
    lo, hi = np.zeros(2, int), np.array(img.shape) - 1  # any centre inside the frame
    scores = np.full(len(classes), -np.inf)
    for s in scales_px(sensor):
        m = None
        for ci, name in enumerate(classes):
            for a in ANGLES:
                t = edge_template(name, s, a)
                m = m or Matcher(img, t.shape[0], lo, hi)  # every template of this scale has the same size
                scores[ci] = max(scores[ci], m.best(t))
    return int(np.argmax(scores))


def oracle_accuracy(dataset, frame: Tuple[int, int], cache: Optional[Path] = None) -> Dict:
    """Accuracy of the oracle on an ``EventClassification`` split of the synthetic set
    (class folder names must be :data:`SHAPES` names); ``frame``: the generator's largest
    frame ``(W, H)``. ``cache``: a JSON file read if it exists (same samples, same frame) and
    written otherwise. Returns ``{"accuracy", "samples", "correct", ...}``."""
    files = [str(Path(f).name) + f"/{label}" for f, label in dataset.items]
    if cache is not None and Path(cache).exists():
        stored = json.loads(Path(cache).read_text())
        if stored.get("files") == files and stored.get("frame") == list(frame):
            return stored
    unknown = sorted(set(dataset.classes) - set(SHAPES))
    if unknown:
        raise ValueError(f"the oracle knows the synthetic shapes {SHAPES}, not the classes {unknown} (real data has no ceiling oracle)")
    correct = []
    for i in range(len(dataset)):
        ev, label = dataset[i]
        correct.append(bool(len(ev)) and classify(ev["x"], ev["y"], frame, dataset.classes) == label)
    out = {"accuracy": float(np.mean(correct)), "samples": len(correct), "correct": correct, "files": files, "frame": list(frame),
           "method": "template-matching oracle (knows the shapes and augmentation ranges)"}
    if cache is not None:
        Path(cache).write_text(json.dumps(out))
    return out
