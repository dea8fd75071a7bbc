"""The calibrated paired interval, Holm's adjustment, the power figures and the verdicts of
tasks.eval.stats."""
from __future__ import annotations

import math

import numpy as np
import pytest

from tasks.eval.stats import (VERDICTS, adjust, block_length, compare, design, detectable_effect, holm, long_run_variance, mean_sd,
                         paired_interval, student_t_cdf, student_t_ppf, verdict)


def test_mean_sd_over_seeds():
    x = np.array([[1.0, 3.0], [3.0, 5.0], [5.0, 7.0]])  # seed means 2, 4, 6
    assert mean_sd(x) == {"mean": 4.0, "sd": 2.0, "seeds": 3}
    assert np.isnan(mean_sd([1.0, 2.0])["sd"])


def test_student_t_matches_scipy():
    st = pytest.importorskip("scipy.stats")
    for df in (0.8, 1, 2, 2.7, 4, 9.5, 30, 250, 1e4):
        for t in (-40, -3, -1, 0, 0.4, 2.1, 7):
            assert student_t_cdf(t, df) == pytest.approx(st.t.cdf(t, df), abs=1e-7)
        for q in (0.001, 0.2, 0.5, 0.8, 0.975, 0.999):
            assert student_t_ppf(q, df) == pytest.approx(st.t.ppf(q, df), rel=1e-7, abs=1e-9)


def _ar1(rng, shape, phi):
    """AR(1) noise of unit variance along the last axis."""
    e = rng.normal(size=shape)
    if phi == 0:
        return e
    x = np.empty(shape)
    x[..., 0] = e[..., 0]
    for j in range(1, shape[-1]):
        x[..., j] = phi * x[..., j - 1] + math.sqrt(1 - phi ** 2) * e[..., j]
    return x


def _experiments(rng, sims, seeds, n, seed_ratio, phi, effect):
    """``sims`` paired experiments ``a, b [sims, seeds, n]``: a seed effect whose sd is
    ``seed_ratio`` times the sampling sd of one seed's mean, per-sample noise half shared by
    every seed (the one test set) and half seed-specific, AR(1) with ``phi`` along the samples,
    and a true mean difference ``effect`` that varies from sample to sample."""
    noise = math.sqrt(0.5) * _ar1(rng, (sims, 1, n), phi) + math.sqrt(0.5) * _ar1(rng, (sims, seeds, n), phi)
    sd_mean = math.sqrt((1 + phi) / (1 - phi) / n)
    a = rng.normal(0, 1, (sims, seeds, n))
    gain = effect * (1 + 0.5 * rng.normal(size=(sims, 1, n)))
    return a, a + gain + rng.normal(0, seed_ratio * sd_mean, (sims, seeds, 1)) + noise


REGIMES = {"seed sd >> sample sd": (5.0, 0.0), "equal": (1.0, 0.0), "sample sd >> seed sd": (0.2, 0.0), "AR(1) 0.8": (0.2, 0.8)}


@pytest.mark.parametrize("seeds", [3, 5])
@pytest.mark.parametrize("regime", list(REGIMES))
def test_the_interval_is_calibrated_at_few_seeds(regime, seeds):
    """2000 simulated experiments without an effect: the nominal 95 % interval excludes zero at
    most 6.5 % of the time; with a known effect (that varies over samples) it covers it at least
    93 % of the time. A percentile bootstrap over three seeds excludes zero in about a quarter
    of the seed-dominated experiments."""
    ratio, phi = REGIMES[regime]
    rng = np.random.default_rng(1000 * seeds + list(REGIMES).index(regime))
    sims, n = 2000, 120
    for effect in (0.0, 0.3):
        a, b = _experiments(rng, sims, seeds, n, ratio, phi, effect)
        miss = 0
        for i in range(sims):
            r = paired_interval(a[i], b[i], p_value=False)
            miss += not r["lo"] <= effect <= r["hi"]
        if effect == 0:
            assert miss / sims <= 0.065, f"false-positive rate {miss / sims:.3f}"
        else:
            assert 1 - miss / sims >= 0.93, f"coverage {1 - miss / sims:.3f}"


def test_pure_seed_effect_gives_the_t_interval_of_the_seed_means():
    """Differences that are constant within a seed: the interval is the classical t-interval of
    the three seed means (2 degrees of freedom), by hand."""
    d = np.array([1.0, 2.0, 4.0])[:, None] * np.ones((3, 50))
    r = paired_interval(np.zeros_like(d), d)
    half = 4.302653 * 1.527525 / math.sqrt(3)  # t(0.975, 2) * sd / sqrt(S)
    assert r["diff"] == pytest.approx(7 / 3)
    assert (r["lo"], r["hi"]) == pytest.approx((7 / 3 - half, 7 / 3 + half), rel=1e-5)
    assert r["p"] == pytest.approx(2 * (1 - student_t_cdf((7 / 3) / (1.527525 / math.sqrt(3)), 2)), rel=2e-3)


def test_power_figure_and_p_by_hand():
    """One seed of independent samples (block 1): the classical one-sample t-interval; the
    detectable effect at 80 % power is (t(0.975, 5) + t(0.8, 5)) * s / sqrt(n)."""
    x = np.arange(1.0, 7.0)  # mean 3.5, sample variance 3.5
    r = paired_interval(np.zeros(6), x, block=1)
    se = math.sqrt(3.5 / 6)
    assert r["se"] == pytest.approx(se)
    assert (r["lo"], r["hi"]) == pytest.approx((3.5 - 2.570582 * se, 3.5 + 2.570582 * se), rel=1e-6)
    assert detectable_effect(r) == pytest.approx((2.570582 + 0.919544) * se, rel=1e-6)
    assert r["p"] == pytest.approx(0.005934, rel=2e-3)  # two-sided, t = 4.583 on 5 df
    c = compare(np.zeros(6), x, block=1)
    assert c.note.startswith("one training seed")


def test_holm_by_hand():
    # sorted 0.005, 0.01, 0.03, 0.04 -> x4, x3, x2, x1 = 0.02, 0.03, 0.06, 0.04 -> running max
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])
    assert holm([]) == []


def test_adjust_holms_the_primary_family_only():
    rng = np.random.default_rng(0)
    a = rng.normal(0, 1, (3, 100))
    cs = [compare(a, a + 0.2 + rng.normal(0, 1, a.shape), primary=True) for _ in range(3)]
    extra = compare(a, a + 0.2 + rng.normal(0, 1, a.shape))
    adjust(cs + [extra])
    assert [c.p_adjusted for c in cs] == pytest.approx(holm([c.p for c in cs]))
    assert extra.p_adjusted is None and extra.role() == "exploratory (unadjusted)"


def test_verdicts():
    assert verdict(0.1, 0.2) == "better" and verdict(-0.2, -0.1) == "worse" and verdict(-0.1, 0.1) == "no detectable difference"
    assert verdict(0.1, 0.2, higher_is_better=False) == "worse"
    assert verdict(0.01, 0.2, p=0.2) == "no detectable difference"  # the adjusted p decides
    assert verdict(-0.05, 0.05, p=0.9, paper=0.1, detectable=0.2) == "equivalent within the paper's effect"
    assert verdict(-0.3, 0.3, p=0.9, paper=0.1, detectable=0.4) == "inconclusive: could not detect the paper's effect"
    assert verdict(-0.02, 0.15, p=0.2, paper=0.1, detectable=0.09) == "inconclusive: the paper's effect is not ruled out"
    assert verdict(-0.3, 0.3, p=0.9, paper=0.0, detectable=0.4) == "no detectable difference"  # an effect of zero: none
    assert set(VERDICTS) >= {verdict(0.1, 0.2), verdict(-0.05, 0.05, p=0.9, paper=0.1)}


def test_comparison_row_names_power_paper_block_and_role():
    rng = np.random.default_rng(1)
    a = rng.normal(10, 1, (3, 80))
    c = compare(a, a - 0.1 + rng.normal(0, 0.3, a.shape), higher_is_better=False, paper=-0.2, primary=True)
    row = c.row()
    assert row["paper"] == "-20.0 %" and c.paper_absolute == pytest.approx(0.2 * c.a["mean"])
    assert row["role"] == "primary (Holm)" and row["block"] == str(c.block)
    assert row["detectable (80 %)"].endswith("%)") and c.detectable > 0
    assert c.verdict == "better"  # a consistent 1 % drop of an error


def test_block_length_follows_the_autocorrelation():
    rng = np.random.default_rng(2)
    assert block_length(rng.normal(size=3000)) == 1
    assert 36 <= block_length(_ar1(rng, (4000,), 0.8)) <= 52  # 4 x the first lag below 0.1 (0.8 ** k < 0.1 from k = 11)
    assert block_length(np.cumsum(rng.normal(size=40))) == 10  # a drift: capped at samples / 4
    assert block_length(np.ones(20)) == 1


def test_long_run_variance_of_ar1():
    """AR(1) with unit variance and phi 0.8: n var(mean) -> (1 + phi) / (1 - phi) = 9 (batch
    means of 44 samples come within about 10 % of it); block 1 is the sample variance."""
    rng = np.random.default_rng(3)
    x = _ar1(rng, (40, 2000), 0.8)
    est = np.mean([long_run_variance(row, block_length(row)) for row in x])
    assert est == pytest.approx(9.0, rel=0.15)
    x = rng.normal(size=50)
    assert long_run_variance(x, 1) == pytest.approx(x.var(ddof=1))


def test_design_carries_the_parts_to_more_seeds_and_samples():
    rng = np.random.default_rng(4)
    a = rng.normal(0, 1, (3, 100))
    b = a + rng.normal(0, 0.5, (3, 1)) + rng.normal(0, 1, a.shape)
    r = paired_interval(a, b)
    more = design(r, 12, 400)
    assert detectable_effect(more) < detectable_effect(design(r, 12, 100)) < detectable_effect(r)
    with pytest.raises(ValueError, match="two training seeds"):
        design(paired_interval(a[:1], b[:1]), 5, 100)


def test_errors():
    with pytest.raises(ValueError, match="equal shapes"):
        paired_interval(np.zeros((2, 5)), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="non-finite"):
        paired_interval([0.0, np.nan], [0.0, 1.0])
    with pytest.raises(ValueError, match="block"):
        paired_interval(np.zeros(5), np.zeros(5), block=6)
    with pytest.raises(ValueError, match="level"):
        paired_interval(np.zeros(5), np.ones(5), level=1.5)
    row = compare(np.ones((2, 3)), np.ones((2, 3)) * 2).row()
    assert row["verdict"] == "better" and row["B - A"] == "1.000"


def test_seed_rows_give_spread_paired_interval_and_verdict():
    """The ``--seeds`` table of a generalisation experiment, from per-seed runs: mean +- sd of
    each variant, the paired difference, its interval, the paper's effect, the Holm-adjusted
    p-value of the primary metric and the verdict, per row."""
    from tasks.experiments.generalisation.seeds import seed_rows, table

    rng = np.random.default_rng(0)
    frames = rng.gamma(2.0, 1.0, 200)  # per-frame difficulty, shared by both variants
    per_seed = {}
    for s in range(3):
        base = frames + rng.normal(0, 0.05, 200) + 0.1 * s
        better = base - 0.3 + rng.normal(0, 0.1, 200)  # + EP2T lowers the AEE by 0.3 on average
        same = base + rng.normal(0, 0.05, 200)  # no effect on the second metric
        res = {v: {"per_sample": {"dt1/AEE": list(a), "dt1/outlier_pct": list(b)}} for v, a, b in
               (("baseline", base, base), ("ep2t", better, same))}
        res["baseline"]["per_sample"]["dt1/AEE"][5] = float("nan")  # a frame without a value is dropped, not fatal
        rows = [{"experiment": "flow dt=1", "dataset": "synthetic", "model": "cgan", "metric": name, "reference": 1.0,
                 "baseline": float(np.nanmean(res["baseline"]["per_sample"][k])), "ep2t": float(np.mean(res["ep2t"]["per_sample"][k])),
                 "key": k, "higher": False} for name, k in (("AEE", "dt1/AEE"), ("outliers", "dt1/outlier_pct"))]
        rows.append({"experiment": "flow dt=1", "dataset": "synthetic", "model": "cgan", "metric": "LPIPS", "reference": "unavailable",
                     "baseline": "unavailable", "ep2t": "unavailable"})  # a row without per-sample values
        per_seed[s] = {"rows": rows, "results": res}
    aee, other, lpips = seed_rows(per_seed)
    assert aee["verdict"] == "better" and float(aee["difference"]) == pytest.approx(-0.3, abs=0.01) and aee["_samples"] == 199
    lo, hi = (float(x) for x in aee["95 % CI"].strip("[]").split(","))
    assert lo < -0.28 and hi > -0.32 and hi < 0
    assert " +- " in aee["baseline"] and aee["seeds"] == 3
    assert aee["role"] == "primary (Holm)" and aee["paper"] == "-11.8 %"  # cGAN flow, Table 3: 0.34 -> 0.30
    assert other["role"] == "exploratory (unadjusted)" and other["paper"] == "-91.7 %"
    assert other["verdict"] in ("equivalent within the paper's effect", "inconclusive: could not detect the paper's effect",
                                "inconclusive: the paper's effect is not ruled out")
    assert lpips["verdict"] == "-" and lpips["baseline"] == "unavailable"
    assert "paper's effect" in table([aee, other, lpips])
