"""DeepI2P's scene radius, chosen on the validation flight from the data alone.

DeepI2P classifies map points around a position prior as in or out of the camera's view
(``tasks.data.e2p.build_samples``: ``scene_points`` points drawn within ``scene_radius`` m of
the prior). The radius is a property of the cache, not of training: too small, and the wall
the camera faces lies outside the ball, so a window has no scene point in view and nothing to
register with; larger than needed, and the points in view become a smaller share of the
sample (the classifier's rare class gets rarer). So, per candidate radius, on the validation
windows (the same windows, crops and position priors the cache holds for that split):

* ``empty``: windows with fewer than ``min_inside`` scene points in view (GT pose);
* ``inside_share``: the mean share of a window's scene points in view;
* ``inside_p10``: the 10th percentile of the in-view count.

:func:`choose_radius` takes the radius with no empty window and the largest mean in-view
share (the smallest such radius on a tie). ``python -m tasks tune scene-radius --set
scene_radius=4,5,6,8`` prints the table; no network is trained and no test split is read.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Sequence

import numpy as np

from tasks.experiments.worlds import SPLITS, build_kwargs, prepare_world
from tasks.experiments.registration.deepi2p import scene_labels_of
from tasks.experiments.registration.profile import Profile


def scene_coverage(seq, world_map: np.ndarray, radii: Sequence[float], fen: int, seed: int, crop: int = 256,
                   scene_points: int = 1024, min_inside: int = 10) -> Dict[float, Dict[str, float]]:
    """Per radius in ``radii``: ``{"windows", "empty", "inside_share", "inside_p10"}`` of the
    windows of ``seq`` (see the module docstring). ``seed``, ``fen``, ``crop``,
    ``scene_points``: the split's build settings, so the windows, priors and scene points are
    those its cache holds (at the cache's radius)."""
    from tasks.data.e2p import build_samples

    out = {}
    for r in radii:
        samples = build_samples(seq, world_map, fen=fen, crop=crop, n_points=1, mode="eval", seed=seed, scene_points=scene_points,
                                scene_radius=float(r))
        inside = np.array([int(scene_labels_of(s)[0].sum()) for s in samples])
        if len(inside) == 0:
            raise ValueError(f"{seq.name}: no window to measure the scene radius on")
        out[float(r)] = {"windows": int(len(inside)), "empty": int((inside < min_inside).sum()),
                         "inside_share": float((inside / scene_points).mean()), "inside_p10": float(np.percentile(inside, 10))}
    return out


def choose_radius(cov: Dict[float, Dict[str, float]]) -> float:
    """The radius without an empty window and with the largest mean in-view share (ties: the
    smallest radius); without any radius free of empty windows, the one with the fewest."""
    ok = [r for r, c in cov.items() if c["empty"] == 0]
    if not ok:
        return min(cov, key=lambda r: (cov[r]["empty"], r))
    best = max(cov[r]["inside_share"] for r in ok)
    return min(r for r in ok if cov[r]["inside_share"] >= best - 1e-12)


def tune_scene_radius(radii: List[float], world_seed: int, work: Path, out: Path, profile: str = "quick") -> Dict:
    """The table of :func:`scene_coverage` on world ``world_seed``'s validation flight; writes
    ``tune.md`` and ``tune.json`` under ``out``."""
    import json

    from tasks.data.e2p import map_from_scans
    from tasks.data.filters import RefractoryFiltered
    from tasks.data.mvsec import MVSECSequence

    prof = Profile.get(profile)
    kw = build_kwargs(prof)
    world = prepare_world(prof.world_name, world_seed, Path(work), prof.seconds, kw, prof.world_bounds)
    (name,) = SPLITS["val"]
    seq = MVSECSequence(world.raw / f"{name}_data.hdf5")
    if prof.refractory > 0:
        seq = RefractoryFiltered(seq, prof.refractory)
    # the cache's build seed of the validation split (its first sequence): world seed * 1000
    cov = scene_coverage(seq, map_from_scans(seq, 0.05), radii, kw["fen"], seed=world_seed * 1000, crop=kw.get("crop", 256),
                         scene_points=kw.get("scene_points", 1024))
    pick = choose_radius(cov)
    lines = [f"tune scene-radius (DeepI2P scene points, world seed {world_seed}, validation flight {name}; data only: no training, "
             "no test split read): the radius without a window with < 10 scene points in view and with the largest in-view share",
             "", "| scene_radius (m) | windows | windows with < 10 points in view | mean in-view share % | 10th pct in-view points |",
             "|---|---|---|---|---|"]
    for r, c in cov.items():
        lines.append(f"| {r:g}{' (best)' if r == pick else ''} | {c['windows']} | {c['empty']} | {100 * c['inside_share']:.1f} | {c['inside_p10']:.0f} |")
    text = "\n".join(lines)
    print(text)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "tune.md").write_text(text + "\n")
    (out / "tune.json").write_text(json.dumps({"experiment": "scene-radius", "key": "scene_radius", "split": "val", "world_seed": world_seed,
                                               "coverage": {str(r): c for r, c in cov.items()}, "best": pick}, indent=2))
    print(f"written: {out}/tune.md, tune.json")
    return {"best": pick, "coverage": cov}


__all__ = ["scene_coverage", "choose_radius", "tune_scene_radius"]
