"""Evidence for "does B differ from A?": spread over training seeds and a paired bootstrap.

A comparison of two variants (a baseline and + EP2T, or two representations) is measured
per training seed and per test sample: arrays ``a, b`` of shape ``[seeds, samples]``, the
same test samples in the same order for both (the pairing). The metric of a run is the mean
over its samples.

:func:`paired_bootstrap` resamples both sources of variation: seeds with replacement (a
new training run would draw another seed) and, independently, test samples with
replacement (another test set from the same distribution), the same resampled samples for
both variants. The statistic is ``mean(b) - mean(a)`` over the resampled seeds and samples;
the percentile interval of its bootstrap distribution is the confidence interval. When the
seeds do not in fact differ, resampling them as well widens the interval (conservative:
it may miss a small effect, it does not invent one).
:func:`verdict` reads the interval: ``better`` / ``worse`` when it excludes zero on one
side (with ``higher_is_better`` saying which side is good), otherwise ``no detectable
difference``: a result, not a failure.

With one seed the interval reflects test-sample variation only (:func:`compare` says so).
Consecutive test windows are correlated; ``block`` resamples runs of ``block`` consecutive
samples together (a moving-block bootstrap), so a correlated test set is not taken for a
larger independent one.
"""
from __future__ import annotations

import dataclasses
from typing import Dict, List, Optional

import numpy as np

__all__ = ["mean_sd", "paired_bootstrap", "verdict", "Comparison", "compare", "parse_seeds"]


def _as_runs(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 1:
        raise ValueError(f"{name}: expected per-seed, per-sample values [seeds, samples], got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name}: {int((~np.isfinite(x)).sum())} non-finite values; drop or fix those samples first")
    return x


def mean_sd(x) -> Dict[str, float]:
    """Per-seed means of ``x [seeds, samples]``: their mean and sample standard deviation
    (``sd`` is NaN for one seed) and the number of seeds."""
    runs = _as_runs(x, "x").mean(1)
    return {"mean": float(runs.mean()), "sd": float(runs.std(ddof=1)) if len(runs) > 1 else float("nan"), "seeds": int(len(runs))}


def _sample_indices(rng: np.random.Generator, n: int, block: int, draws: int) -> np.ndarray:
    """``[draws, n]`` resampled sample indices, in blocks of ``block`` consecutive samples."""
    if block <= 1:
        return rng.integers(0, n, (draws, n))
    starts = rng.integers(0, n - block + 1, (draws, -(-n // block)))
    idx = (starts[:, :, None] + np.arange(block)).reshape(draws, -1)
    return idx[:, :n]


def paired_bootstrap(a, b, draws: int = 10000, seed: int = 0, block: int = 1, level: float = 0.95) -> Dict[str, float]:
    """``mean(b) - mean(a)`` with a ``level`` percentile interval (see the module docstring).

    Args:
        a, b: ``[seeds, samples]`` (or ``[samples]`` for one seed); the same shape, paired by
            index: seed ``i`` of ``a`` and ``b`` share the data order, sample ``j`` is one
            test sample.
        draws: bootstrap replicates; seed: of the resampling; block: consecutive samples
            resampled together (1: independent samples).

    Returns:
        ``{"diff", "lo", "hi", "level", "seeds", "samples"}``.
    """
    a, b = _as_runs(a, "a"), _as_runs(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"paired values need equal shapes [seeds, samples]; got a {a.shape}, b {b.shape}")
    if not 0 < level < 1:
        raise ValueError(f"level={level} must be in (0, 1)")
    s, n = a.shape
    if not 1 <= block <= n:
        raise ValueError(f"block={block} must be in [1, samples={n}]")
    d = b - a  # the pairing: differences per seed and sample
    rng = np.random.default_rng(seed)
    reps = np.empty(draws)
    chunk = max(1, 2_000_000 // max(s * n, 1))  # bound memory: [chunk, seeds, samples] at a time
    for lo in range(0, draws, chunk):
        m = min(chunk, draws - lo)
        seeds = rng.integers(0, s, (m, s))
        samples = _sample_indices(rng, n, block, m)
        reps[lo : lo + m] = d[seeds[:, :, None], samples[:, None, :]].mean((1, 2))
    q = (1 - level) / 2
    return {"diff": float(d.mean()), "lo": float(np.quantile(reps, q)), "hi": float(np.quantile(reps, 1 - q)),
            "level": level, "seeds": s, "samples": n}


def verdict(lo: float, hi: float, higher_is_better: bool = True) -> str:
    """``better``, ``worse`` (for B against A) or ``no detectable difference``."""
    if lo > 0:
        return "better" if higher_is_better else "worse"
    if hi < 0:
        return "worse" if higher_is_better else "better"
    return "no detectable difference"


@dataclasses.dataclass
class Comparison:
    """B against A on one metric: per-variant mean +- sd over seeds, the paired difference,
    its interval and the verdict."""

    a: Dict[str, float]
    b: Dict[str, float]
    diff: float
    lo: float
    hi: float
    level: float
    verdict: str
    note: str = ""

    def row(self, digits: int = 3) -> Dict[str, str]:
        f = f"{{:.{digits}f}}"

        def ms(x):
            return f.format(x["mean"]) + ("" if np.isnan(x["sd"]) else " +- " + f.format(x["sd"]))

        return {"A": ms(self.a), "B": ms(self.b), "B - A": f.format(self.diff),
                f"{100 * self.level:.0f} % CI": f"[{f.format(self.lo)}, {f.format(self.hi)}]", "verdict": self.verdict}


def compare(a, b, higher_is_better: bool = True, draws: int = 10000, seed: int = 0, block: int = 1,
            level: float = 0.95, note: Optional[str] = None) -> Comparison:
    """:func:`mean_sd` of both, :func:`paired_bootstrap` of ``b - a`` and its :func:`verdict`."""
    bs = paired_bootstrap(a, b, draws, seed, block, level)
    n_seeds = bs["seeds"]
    auto = "one training seed: the interval covers test-sample variation only" if n_seeds == 1 else ""
    return Comparison(mean_sd(a), mean_sd(b), bs["diff"], bs["lo"], bs["hi"], level, verdict(bs["lo"], bs["hi"], higher_is_better),
                      note if note is not None else auto)


def parse_seeds(text: str) -> List[int]:
    """``"0-9"``, ``"0,3,5"`` or ``"0-2,7"`` -> sorted unique seeds."""
    out = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if b < a:
                    raise ValueError
                out.update(range(a, b + 1))
            else:
                out.add(int(part))
        except ValueError:
            raise SystemExit(f"--seeds {text!r}: expected seeds like 0-9, 0,3,5 or 0-2,7 (non-negative, ranges ascending)") from None
    if not out or min(out) < 0:
        raise SystemExit(f"--seeds {text!r}: expected at least one non-negative seed")
    return sorted(out)
