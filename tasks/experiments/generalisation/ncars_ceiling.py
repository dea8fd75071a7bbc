"""The accuracy ceiling of the synthetic N-Cars-like set: a motion-compensating car oracle.

The oracle knows the generator (:func:`tasks.synthetic.recognition.write_ncars_like`): the
whole scene translates at one velocity over the 100 ms window, and a ``cars`` sample holds one
side-view car (:func:`~tasks.synthetic.recognition.car_sdf`) among clutter that includes car
parts. It uses no learning beyond one number. For a sample:

1. **Velocity** by contrast maximisation: over the generator's velocity ranges, the ``(vx,
   vy)`` whose motion-compensated event image (every event moved back to the window start,
   ``x - vx t``) has the largest variance; a 5 px/s grid, then a 1 px/s one around its best.
2. **Car score**: the signed compensated image (square roots of ON minus OFF events per pixel,
   blurred) against signed edge templates of the car, ``grad inside(car) . v / |v|`` (an edge
   makes events in proportion to its motion across it, of one polarity where the car is
   brighter than what it moves over and the other where darker), over the generator's lengths,
   heights and both facings, at every admissible centre, by normalised cross-correlation
   (:class:`recognition_ceiling.Matcher`); the score is the largest ``|NCC|`` (a dark or a
   bright car).
3. **Decision**: ``cars`` when the score reaches a threshold, the one that classifies the
   *training* split best (the only fitted number; validation and test are only scored).

Its accuracy is a ceiling *estimate*: a classifier that knows what a car looks like and how
the scene moved. Occluded or mostly cut-off cars bring it below 1; so does slow motion (a few
pixels over the window), which leaves the velocity, and the edges, poorly defined.

Cost: about half a second per sample; computed once per data folder and cached in
``<data>/ceiling_ncars_<split>_split<seed>.json``.
"""
from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from tasks.experiments.generalisation.recognition_ceiling import Matcher, _blur
from tasks.synthetic.recognition import CAR_CENTRE, CAR_HEIGHT, CAR_LENGTH, EGO_SPEED, EGO_VERTICAL, NCARS_SIZE, car_sdf, soft_mask

MARGIN = 24  # px on each side of the compensated image: events moved back by up to 200 px/s x 0.1 s
BLUR = 1.0  # px: the compensated edges are sharp to about a pixel
LENGTHS = np.geomspace(CAR_LENGTH[0] * NCARS_SIZE[0], CAR_LENGTH[1] * NCARS_SIZE[0], 9)  # about 10 % apart
HEIGHTS = np.linspace(*CAR_HEIGHT, 4)
FACES = (-1.0, 1.0)


def _warped_counts(x: np.ndarray, y: np.ndarray, t: np.ndarray, v: Tuple[float, float]) -> np.ndarray:
    """Events per pixel after moving each back to the window start: ``[H + 2M, W + 2M]``."""
    w, h = NCARS_SIZE
    xs = np.rint(x - v[0] * t).astype(np.int64) + MARGIN
    ys = np.rint(y - v[1] * t).astype(np.int64) + MARGIN
    W, H = w + 2 * MARGIN, h + 2 * MARGIN
    keep = (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
    return np.bincount(ys[keep] * W + xs[keep], minlength=W * H).reshape(H, W).astype(np.float64)


def estimate_velocity(x: np.ndarray, y: np.ndarray, t: np.ndarray) -> Tuple[float, float]:
    """The velocity (px/s) in the generator's ranges that sharpens the events most (the
    variance of :func:`_warped_counts`); ``t`` in seconds from the window start."""
    def best(vxs: Sequence[float], vys: Sequence[float]) -> Tuple[float, float]:
        scores = [(_warped_counts(x, y, t, (vx, vy)).var(), vx, vy) for vx in vxs for vy in vys]
        _, vx, vy = max(scores)
        return float(vx), float(vy)

    lo, hi = EGO_SPEED
    coarse = np.arange(lo, hi + 1e-9, 5.0)
    vx, vy = best(np.concatenate([-coarse[::-1], coarse]), np.arange(-EGO_VERTICAL, EGO_VERTICAL + 1e-9, 5.0))
    return best(np.arange(vx - 4, vx + 4.5, 1.0), np.clip(np.arange(vy - 4, vy + 4.5, 1.0), -EGO_VERTICAL, EGO_VERTICAL))


@functools.lru_cache(maxsize=2048)
def car_template(length: float, height_ratio: float, face: float, direction: Tuple[float, float]) -> np.ndarray:
    """Signed edge template ``[S, S]`` of the car centred in a square canvas: ``grad inside . d``
    for the unit motion direction ``d`` (rounded by the caller, so templates are shared), blurred."""
    height = length * height_ratio * 0.5
    half = int(np.ceil(length / 2 + 3 * BLUR)) + 2
    ys, xs = np.mgrid[-half : half + 1, -half : half + 1].astype(np.float64)
    inside = soft_mask(car_sdf(xs, ys, 0.0, 0.0, length, height, face))  # the generator's own soft edge
    gy, gx = np.gradient(inside)
    t = _blur(gx * direction[0] + gy * direction[1], BLUR)
    t.flags.writeable = False
    return t


def car_score(x: np.ndarray, y: np.ndarray, t_us: np.ndarray, p: np.ndarray) -> float:
    """The largest ``|NCC|`` of a sample's compensated signed events with any car template at
    any admissible centre (``t_us``: microseconds; ``p``: polarity, ON > 0)."""
    if len(x) < 2:
        return 0.0
    t = (np.asarray(t_us, np.float64) - float(np.min(t_us))) * 1e-6
    x, y, on = np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(p) > 0
    v = estimate_velocity(x, y, t)
    img = _blur(np.sqrt(_warped_counts(x[on], y[on], t[on], v)) - np.sqrt(_warped_counts(x[~on], y[~on], t[~on], v)), BLUR)
    n = np.hypot(*v)
    d = (round(v[0] / n, 2), round(v[1] / n, 2))
    w, h = NCARS_SIZE
    lo = np.array([CAR_CENTRE[1][0] * h, CAR_CENTRE[0][0] * w]).astype(int) + MARGIN  # (row, col) of the car's centre
    hi = np.array([CAR_CENTRE[1][1] * h, CAR_CENTRE[0][1] * w]).astype(int) + MARGIN
    score = 0.0
    for length in LENGTHS:
        m = None
        for r in HEIGHTS:
            for face in FACES:
                tmpl = car_template(float(length), float(r), face, d)
                m = m or Matcher(img, tmpl.shape[0], lo, hi)  # one template size per length
                score = max(score, float(np.abs(m.ncc(tmpl)).max()))
    return score


def split_scores(dataset, cache: Optional[Path] = None) -> Dict:
    """``{"scores", "labels", "files"}`` of an N-Cars ``EventClassification`` split (class 1 =
    ``cars``), read from ``cache`` when it holds the same files, else computed and written."""
    files = [f"{Path(f).parent.name}/{Path(f).name}" for f, _ in dataset.items]
    if cache is not None and Path(cache).exists():
        stored = json.loads(Path(cache).read_text())
        if stored.get("files") == files:
            return stored
    if list(dataset.classes) != ["background", "cars"]:
        raise ValueError(f"the N-Cars oracle knows the classes ['background', 'cars'], not {dataset.classes}")
    scores, labels = [], []
    for i in range(len(dataset)):
        ev, label = dataset[i]
        scores.append(car_score(ev["x"], ev["y"], ev["t"], ev["p"]))
        labels.append(int(label))
    out = {"scores": scores, "labels": labels, "files": files}
    if cache is not None:
        Path(cache).write_text(json.dumps(out))
    return out


def fit_threshold(scores: Sequence[float], labels: Sequence[int]) -> float:
    """The score threshold (``cars`` when ``score >= threshold``) with the highest accuracy on
    these samples: candidates halfway between consecutive distinct scores (and beyond both
    ends); of equally good ones, the middle one."""
    s, y = np.asarray(scores, np.float64), np.asarray(labels)
    u = np.unique(s)
    cands = np.concatenate([[u[0] - 1.0], (u[:-1] + u[1:]) / 2, [u[-1] + 1.0]])
    acc = np.array([((s >= c) == (y == 1)).mean() for c in cands])
    best = np.flatnonzero(acc == acc.max())
    return float(cands[best[len(best) // 2]])


def oracle_accuracy(train, splits: Dict[str, object], data: Path, seed: int) -> Dict[str, Dict]:
    """The oracle's threshold fitted on ``train`` and its accuracy on each of ``splits``
    (``{name: EventClassification}``): ``{name: {"accuracy", "samples", "threshold", "method"}}``;
    the per-split scores are cached under ``data``."""
    tr = split_scores(train, Path(data) / f"ceiling_ncars_train_split{seed}.json")
    thr = fit_threshold(tr["scores"], tr["labels"])

    def correct(sc: Dict) -> np.ndarray:
        return (np.asarray(sc["scores"]) >= thr) == (np.asarray(sc["labels"]) == 1)

    train_accuracy = float(correct(tr).mean())
    out = {}
    for name, ds in splits.items():
        ok = correct(split_scores(ds, Path(data) / f"ceiling_ncars_{name}_split{seed}.json"))
        out[name] = {"accuracy": float(ok.mean()) if len(ok) else float("nan"), "samples": int(len(ok)),
                     "threshold": thr, "train_accuracy": train_accuracy,
                     "method": "motion-compensating car-template oracle (knows the car, the ego-motion ranges; one threshold fitted on train)"}
    return out
