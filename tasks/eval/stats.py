"""Evidence for "does B differ from A?": a paired interval calibrated at few training seeds,
verdicts against the paper's effect, Holm's adjustment and the power of a run.

A comparison of two variants (a baseline and + EP2T, or two representations) is measured
per training seed and per test sample: arrays ``a, b`` of shape ``[seeds, samples]``, the
same test samples in the same order for both (the pairing). The metric of a run is the mean
over its samples; the estimate is ``D = mean(b - a)`` over seeds and samples.

**The interval.** The differences ``d[s, j] = b - a`` are modelled as
``mu + u_s + c_j + e_sj``: a seed effect ``u`` (another initialisation learns another
model), a test-sample effect ``c`` shared by every seed (the test set is one draw from its
distribution) and the seed-by-sample rest ``e``; ``c`` and ``e`` may be correlated between
consecutive samples (neighbouring windows or frames). The variance of ``D`` is
``var(u) / S + (lambda_c + lambda_e / S) / n``, with ``lambda`` a long-run variance (the
variance of a mean of ``n`` correlated samples times ``n``). It is estimated from three
views of the table:

- the per-sample means over seeds ``d[:, j].mean()`` give ``lambda_c + lambda_e / S``
  (:func:`long_run_variance`);
- the residuals ``d - row means - column means + D`` give ``lambda_e``;
- the spread of the per-seed means gives ``var(u) + lambda_e / n``; the seed part is what is
  left after ``lambda_e / n`` is taken away (never below zero).

The interval is Banerjee's: ``D +- sqrt(t_seed^2 * seed part + t_sample^2 * sample part)``,
each part of the variance scaled by its own Student t quantile (``S - 1`` degrees of freedom for
the seed part, the batch means' for the sample part). It is conservative whatever the ratio of
the two parts, where one t quantile at Welch-Satterthwaite degrees of freedom undercovers when
the seed part's estimate happens to be small (the estimated degrees of freedom then grow
just when the seed spread was underestimated). Why not a percentile
bootstrap over seeds: with three seeds, resampling them puts the lower bound at the worst
seed's mean (all three draws equal that seed with probability 1/27 > 2.5 %), so the interval
excludes zero whenever three seeds share a sign: 25 % of the time under no effect when the
seed spread dominates. The t quantile at ``S - 1`` degrees of freedom is what keeps the
coverage at 2-10 seeds; with one seed the interval covers test-sample variation only, and
:func:`compare` says so.

**Correlated samples.** The long-run variance is estimated by overlapping batch means: the
means of every run of ``block`` consecutive samples, their spread scaled to ``n * var(mean)``,
on ``n / block - 1`` degrees of freedom. It is the closed form of a moving-block
bootstrap with blocks of ``block``, so the interval is deterministic and cheap. ``block`` is by
default read from the data (:func:`block_length`): four times the first lag whose
autocorrelation falls below 0.1 (batches not much longer than that underestimate the variance),
at most a quarter of the test set; 1 for independent samples. A block at that cap means the
test samples' correlation outlasts a quarter of the test set (a drift along one sequence):
the interval then rests on about four independent stretches, and the table's block column
shows it.

**Verdicts.** :func:`verdict` reads the (Holm-adjusted, for primary metrics) p-value and, where
the paper reports the effect of the same comparison, compares the interval and the minimum
detectable effect (:func:`detectable_effect`, 80 % power at the two-sided 5 % level) with it:
``better`` / ``worse``; ``equivalent within the paper's effect`` (the interval lies inside
+- the paper's effect); ``inconclusive: could not detect the paper's effect`` (the detectable
effect is larger than the paper's); ``inconclusive: the paper's effect is not ruled out``;
``no detectable difference`` only where the paper gives no effect size. :func:`holm` adjusts
an experiment's primary comparisons together (:func:`adjust`).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Dict, List, Optional, Sequence

import numpy as np

from tasks.eval.studentt import student_t_cdf, student_t_ppf, t_quantile as _t_quantile

__all__ = ["mean_sd", "block_length", "long_run_variance", "paired_interval", "student_t_cdf", "student_t_ppf", "holm",
           "detectable_effect", "design", "verdict", "Comparison", "compare", "adjust", "parse_seeds", "ALPHA", "POWER", "VERDICTS"]

ALPHA = 0.05  # two-sided level of every interval and test
VERDICTS = ("better", "worse", "equivalent within the paper's effect", "inconclusive: could not detect the paper's effect",
            "inconclusive: the paper's effect is not ruled out", "no detectable difference")
POWER = 0.8  # the power of the minimum detectable effect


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


# --- correlated samples ------------------------------------------------------------------------

def _autocovariance(x: np.ndarray, max_lag: int) -> np.ndarray:
    """``[max_lag + 1]`` autocovariances of the rows of ``x [rows, n]`` about each row's mean,
    divisor ``n``, averaged over the rows."""
    xc = x - x.mean(1, keepdims=True)
    n = x.shape[1]
    lags = min(max_lag, n - 1)
    full = sum(np.correlate(row, row, "full")[n - 1 : n + lags] for row in xc)
    return np.concatenate([full / (n * len(xc)), np.zeros(max_lag - lags)])


def block_length(x, threshold: float = 0.1) -> int:
    """The batch length for correlated consecutive samples ``x [samples]`` (or ``[seeds,
    samples]``: the per-sample means over seeds): four times the first lag whose sample
    autocorrelation falls below ``threshold``, at most a quarter of the samples; 1 for
    independent samples (the first lag already below it)."""
    x = np.asarray(x, np.float64)
    if x.ndim == 2:
        x = x.mean(0)
    n = x.size
    cap = max(1, n // 4)
    gam = _autocovariance(x[None], cap)
    if gam[0] == 0:
        return 1
    below = np.flatnonzero(gam[1:] / gam[0] < threshold)
    lag = int(below[0]) + 1 if below.size else cap
    return 1 if lag == 1 else min(4 * lag, cap)


def long_run_variance(x, block: int) -> float:
    """``n * var(mean(x))`` for ``x [samples]`` (or ``[rows, samples]``, averaged over the rows)
    by overlapping batch means of ``block`` consecutive samples (with the finite-sample
    normalisation ``n * block / ((n - block) * (n - block + 1))``); ``block`` 1 is the sample
    variance."""
    x = np.atleast_2d(np.asarray(x, np.float64))
    n = x.shape[1]
    if block <= 1 or n < 2:
        return float(np.mean(x.var(1, ddof=1))) if n > 1 else 0.0
    csum = np.concatenate([np.zeros((x.shape[0], 1)), np.cumsum(x, 1)], 1)
    means = (csum[:, block:] - csum[:, :-block]) / block  # every window of `block` consecutive samples
    dev = means - x.mean(1, keepdims=True)
    return float(np.mean((dev ** 2).sum(1))) * n * block / ((n - block) * (n - block + 1))


def _window_df(n: int, block: int) -> float:
    """The degrees of freedom of the overlapping-batch-means variance from ``n`` samples: the
    number of non-overlapping batches less one (overlapping batches hold somewhat more; the
    lower count keeps the interval's coverage where the batch mean underestimates)."""
    if block <= 1:
        return max(1.0, n - 1.0)
    return max(1.0, n / block - 1.0)


def _half_width(var_seed_part: float, var_sample_part: float, df_seed: float, df_sample: float, q: float) -> float:
    """Banerjee's half-width: each variance part scaled by the square of its own t quantile."""
    t_seed = _t_quantile(q, df_seed) if var_seed_part > 0 else 0.0
    return math.sqrt(t_seed ** 2 * var_seed_part + _t_quantile(q, df_sample) ** 2 * var_sample_part)


def _p_value(diff: float, parts: tuple) -> float:
    """The two-sided level at which the interval's edge reaches zero (bisection on the level's
    logarithm; the half-width falls as the level's tail grows)."""
    if parts[0] + parts[1] <= 0:
        return 1.0 if diff == 0 else 0.0
    lo, hi = 1e-12, 1.0  # p lies in (lo, hi]
    if abs(diff) >= _half_width(*parts, 1 - lo / 2):
        return lo
    while hi / lo > 1.001:
        mid = math.sqrt(lo * hi)
        if abs(diff) >= _half_width(*parts, 1 - mid / 2):
            hi = mid
        else:
            lo = mid
    return hi


def paired_interval(a, b, block: Optional[int] = None, level: float = 1 - ALPHA, p_value: bool = True) -> Dict[str, float]:
    """``mean(b) - mean(a)`` with its calibrated interval (see the module docstring).

    Args:
        a, b: ``[seeds, samples]`` (or ``[samples]`` for one seed), paired by index: seed ``i``
            of ``a`` and ``b`` share the data order, sample ``j`` is one test sample.
        block: the correlation length of consecutive samples; ``None`` reads it from the
            differences (:func:`block_length`).
        level: the interval's coverage.
        p_value: compute ``p`` (a search over levels; ``False`` leaves it NaN, for simulations).

    Returns:
        ``{"diff", "lo", "hi", "se", "p", "level", "block", "seeds", "samples", "var_seed",
        "lambda_c", "lambda_e", "df_sample"}``: ``p`` is the two-sided p-value of no difference
        (the level at which the interval touches zero); ``var_seed`` the seed variance,
        ``lambda_c`` / ``lambda_e`` the long-run variances of the shared and the seed-by-sample
        parts, ``df_sample`` the sample part's degrees of freedom (what :func:`design` and
        ``python -m tasks power`` plan with).
    """
    a, b = _as_runs(a, "a"), _as_runs(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"paired values need equal shapes [seeds, samples]; got a {a.shape}, b {b.shape}")
    if not 0 < level < 1:
        raise ValueError(f"level={level} must be in (0, 1)")
    s, n = a.shape
    d = b - a
    per_sample = d.mean(0)
    if block is None:
        block = block_length(per_sample)
    if not 1 <= block <= n:
        raise ValueError(f"block={block} must be in [1, samples={n}]")
    lam_shared = long_run_variance(per_sample, block)  # lambda_c + lambda_e / S
    if s > 1:
        resid = d - d.mean(1, keepdims=True) - per_sample[None] + d.mean()
        lam_e = long_run_variance(resid, block) * s / (s - 1)
        var_seed = max(float(d.mean(1).var(ddof=1)) - lam_e / n, 0.0)
        lam_c = max(lam_shared - lam_e / s, 0.0)
    else:
        lam_e, var_seed, lam_c = float("nan"), float("nan"), lam_shared
    iv = {"block": int(block), "seeds": s, "samples": n, "var_seed": var_seed, "lambda_c": lam_c, "lambda_e": lam_e,
          "df_sample": _window_df(n, block)}
    return {"diff": float(d.mean()), "level": level, **iv, **_interval_parts(float(d.mean()), iv, level, p_value)}


def _variance_parts(iv: Dict[str, float]) -> tuple:
    """``(seed part, sample part, seed df, sample df)`` of the variance of the mean difference."""
    s, n = iv["seeds"], iv["samples"]
    seed_part = iv["var_seed"] / s if s > 1 else 0.0
    sample_part = (iv["lambda_c"] + (iv["lambda_e"] / s if s > 1 else 0.0)) / n
    return seed_part, sample_part, max(s - 1, 1), iv["df_sample"]


def _interval_parts(diff: float, iv: Dict[str, float], level: float, p_value: bool = False) -> Dict[str, float]:
    """``lo``, ``hi``, ``se`` and ``p`` of ``diff`` from the variance parts in ``iv``."""
    parts = _variance_parts(iv)
    half = _half_width(*parts, 0.5 + level / 2)
    return {"lo": diff - half, "hi": diff + half, "se": math.sqrt(parts[0] + parts[1]),
            "p": _p_value(diff, parts) if p_value else float("nan")}


def design(iv: Dict[str, float], seeds: int, samples: int) -> Dict[str, float]:
    """The variance parts of :func:`paired_interval`'s result ``iv`` (from two or more seeds)
    carried to another design: ``seeds`` training seeds and ``samples`` test samples of the same
    distribution and correlation."""
    if iv["seeds"] < 2:
        raise ValueError("planning needs the seed variance: a run with at least two training seeds")
    return {**iv, "seeds": int(seeds), "samples": int(samples), "df_sample": max(1.0, (iv["df_sample"] + 1) * samples / iv["samples"] - 1)}


# --- multiplicity, power and verdicts ----------------------------------------------------------

def holm(pvalues: Sequence[float]) -> List[float]:
    """Holm's step-down adjusted p-values, in the input order: the k-th smallest of ``m`` is
    multiplied by ``m - k + 1``, made non-decreasing and capped at 1."""
    p = np.asarray(pvalues, np.float64)
    m = len(p)
    out = np.empty(m)
    running = 0.0
    for rank, i in enumerate(np.argsort(p, kind="stable")):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out.tolist()


def detectable_effect(iv: Dict[str, float], alpha: float = ALPHA, power: float = POWER) -> float:
    """The smallest true difference that the interval of :func:`paired_interval`'s result ``iv``
    (at level ``1 - alpha``) excludes zero for with probability ``power``: its half-width plus
    the same combination of the variance parts at the ``power`` quantile."""
    parts = _variance_parts(iv)
    return _half_width(*parts, 1 - alpha / 2) + _half_width(*parts, power)


def verdict(lo: float, hi: float, higher_is_better: bool = True, p: Optional[float] = None, paper: Optional[float] = None,
            detectable: Optional[float] = None, alpha: float = ALPHA) -> str:
    """The verdict for B against A.

    Args:
        lo, hi: the interval of ``B - A``; p: its (adjusted) p-value, if any (else the interval
            decides); paper: the paper's effect for this comparison as an absolute size on the
            same scale (``None`` or 0: the paper gives none); detectable: the run's minimum
            detectable effect.
    """
    significant = (p < alpha) if p is not None else (lo > 0 or hi < 0)
    if significant:
        up = (lo + hi) / 2 > 0
        return "better" if up == higher_is_better else "worse"
    if not paper:
        return "no detectable difference"
    paper = abs(paper)
    if -paper < lo and hi < paper:
        return "equivalent within the paper's effect"
    if detectable is not None and detectable > paper:
        return "inconclusive: could not detect the paper's effect"
    return "inconclusive: the paper's effect is not ruled out"


@dataclasses.dataclass
class Comparison:
    """B against A on one metric: per-variant mean +- sd over seeds, the paired difference, its
    interval, p-value (Holm-adjusted once :func:`adjust` ran on a primary family), the minimum
    detectable effect, the paper's effect and the verdict."""

    a: Dict[str, float]
    b: Dict[str, float]
    diff: float
    lo: float
    hi: float
    level: float
    verdict: str
    note: str = ""
    se: float = float("nan")
    p: float = float("nan")
    p_adjusted: Optional[float] = None
    block: int = 1
    detectable: float = float("nan")
    paper_relative: Optional[float] = None
    primary: bool = False
    higher_is_better: bool = True

    @property
    def paper_absolute(self) -> Optional[float]:
        """The paper's effect on this run's scale: relative effect times A's mean."""
        if not self.paper_relative:
            return None
        return abs(self.paper_relative * self.a["mean"])

    def decide(self) -> None:
        """Set :attr:`verdict` from the p-value (adjusted where there is one) and the paper's effect."""
        p = self.p_adjusted if self.p_adjusted is not None else self.p
        self.verdict = verdict(self.lo, self.hi, self.higher_is_better, p, self.paper_absolute, self.detectable)

    def role(self) -> str:
        return "primary (Holm)" if self.primary else "exploratory (unadjusted)"

    def paper_text(self) -> str:
        return "-" if not self.paper_relative else f"{100 * self.paper_relative:+.1f} %"

    def detectable_text(self) -> str:
        a = abs(self.a["mean"])
        return f"{self.detectable:.3g}" + (f" ({100 * self.detectable / a:.1f} %)" if a > 0 else "")

    def row(self, digits: int = 3) -> Dict[str, str]:
        f = f"{{:.{digits}f}}"

        def ms(x):
            return f.format(x["mean"]) + ("" if np.isnan(x["sd"]) else " +- " + f.format(x["sd"]))

        p = self.p_adjusted if self.p_adjusted is not None else self.p
        return {"A": ms(self.a), "B": ms(self.b), "B - A": f.format(self.diff),
                f"{100 * self.level:.0f} % CI": f"[{f.format(self.lo)}, {f.format(self.hi)}]", "p": f"{p:.3g}",
                "detectable (80 %)": self.detectable_text(), "paper": self.paper_text(), "block": str(self.block),
                "role": self.role(), "verdict": self.verdict}


def compare(a, b, higher_is_better: bool = True, block: Optional[int] = None, level: float = 1 - ALPHA,
            paper: Optional[float] = None, primary: bool = False, note: Optional[str] = None) -> Comparison:
    """:func:`mean_sd` of both, :func:`paired_interval` of ``b - a``, its detectable effect and
    its :func:`verdict` (unadjusted: call :func:`adjust` on an experiment's comparisons).

    Args:
        paper: the paper's effect for this comparison relative to A (``-0.27``: B 27 % below A);
            ``None`` where the paper has none. primary: one of the experiment's primary metrics.
    """
    iv = paired_interval(a, b, block, level)
    auto = "one training seed: the interval covers test-sample variation only" if iv["seeds"] == 1 else ""
    c = Comparison(mean_sd(a), mean_sd(b), iv["diff"], iv["lo"], iv["hi"], level, "", note if note is not None else auto,
                   se=iv["se"], p=iv["p"], block=iv["block"], detectable=detectable_effect(iv, 1 - level),
                   paper_relative=paper, primary=primary, higher_is_better=higher_is_better)
    c.decide()
    return c


def adjust(comparisons: Sequence[Comparison]) -> None:
    """Holm-adjust the primary comparisons of one experiment together and re-decide their verdicts;
    exploratory ones keep their unadjusted p-values."""
    primary = [c for c in comparisons if c.primary]
    for c, q in zip(primary, holm([c.p for c in primary])):
        c.p_adjusted = q
        c.decide()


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
