"""The paired bootstrap and the verdict of tasks.stats."""
from __future__ import annotations

import numpy as np
import pytest

from tasks.stats import compare, mean_sd, paired_bootstrap, verdict


def test_mean_sd_over_seeds():
    x = np.array([[1.0, 3.0], [3.0, 5.0], [5.0, 7.0]])  # seed means 2, 4, 6
    assert mean_sd(x) == {"mean": 4.0, "sd": 2.0, "seeds": 3}
    assert np.isnan(mean_sd([1.0, 2.0])["sd"])


def test_a_clear_gain_is_better_and_its_interval_holds_it():
    rng = np.random.default_rng(0)
    a = rng.normal(0.5, 0.1, (3, 80))
    b = a + 0.05 + rng.normal(0, 0.02, a.shape)
    c = compare(a, b, draws=3000)
    assert c.verdict == "better" and c.lo < 0.05 < c.hi and c.lo > 0
    assert compare(a, b, higher_is_better=False, draws=1000).verdict == "worse"  # e.g. an error metric
    assert compare(b, a, draws=1000).verdict == "worse"


def test_pairing_sees_a_small_consistent_gain_under_large_sample_spread():
    """Per-sample difficulty varies a lot and is shared by both variants: paired differences
    remove it, so a small consistent gain is detected."""
    rng = np.random.default_rng(1)
    difficulty = rng.normal(0, 1.0, 60)
    a = difficulty + rng.normal(0, 0.01, (2, 60))
    b = difficulty + 0.02 + rng.normal(0, 0.01, (2, 60))
    assert compare(a, b, draws=3000).verdict == "better"
    # unpaired, the same gain is invisible: shuffling b's samples breaks the pairing
    assert compare(a, b[:, rng.permutation(60)], draws=3000).verdict == "no detectable difference"


@pytest.mark.parametrize("seeds", [1, 3])
def test_no_difference_covers_zero_at_least_level_of_the_time(seeds):
    """Under no difference the 95 % interval holds 0 in about 95 % of repeated experiments
    with one seed; with several seeds that do not differ, resampling seeds too makes it
    conservative (never anti-conservative). 200 experiments: a loose band."""
    rng = np.random.default_rng(2)
    hits = 0
    for _ in range(200):
        a = rng.normal(0, 1, (seeds, 40))
        b = a + rng.normal(0, 0.5, a.shape)
        r = paired_bootstrap(a, b, draws=600, seed=int(rng.integers(1 << 30)))
        hits += r["lo"] <= 0 <= r["hi"]
    assert 0.88 <= hits / 200 <= (0.99 if seeds == 1 else 1.0)


def test_seed_spread_widens_the_interval():
    """A gain that flips sign between training seeds is not called better, however many
    test samples there are."""
    rng = np.random.default_rng(3)
    a = rng.normal(0, 0.1, (4, 500))
    b = a + np.array([0.3, -0.25, 0.28, -0.3])[:, None]
    assert compare(a, b, draws=3000).verdict == "no detectable difference"


def test_blocks_for_correlated_samples():
    """Strongly autocorrelated differences: resampling blocks gives a wider interval."""
    rng = np.random.default_rng(4)
    walk = np.cumsum(rng.normal(0, 0.2, 200))
    a, b = np.zeros((1, 200)), (walk - walk.mean() + 0.05)[None]
    iid, blk = paired_bootstrap(a, b, draws=2000), paired_bootstrap(a, b, draws=2000, block=20)
    assert (blk["hi"] - blk["lo"]) > 2 * (iid["hi"] - iid["lo"])


def test_verdict_and_errors():
    assert verdict(0.1, 0.2) == "better" and verdict(-0.2, -0.1) == "worse" and verdict(-0.1, 0.1) == "no detectable difference"
    assert compare([1.0, 2.0, 3.0], [1.5, 2.5, 3.5], draws=200).note.startswith("one training seed")
    with pytest.raises(ValueError, match="equal shapes"):
        paired_bootstrap(np.zeros((2, 5)), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="non-finite"):
        paired_bootstrap([0.0, np.nan], [0.0, 1.0])
    with pytest.raises(ValueError, match="block"):
        paired_bootstrap(np.zeros(5), np.zeros(5), block=6)
    row = compare(np.ones((2, 3)), np.ones((2, 3)) * 2, draws=100).row()
    assert row["verdict"] == "better" and row["B - A"] == "1.000"


def test_seed_rows_give_spread_paired_interval_and_verdict():
    """The ``--seeds`` table of a generalisation experiment, from per-seed runs: mean +- sd of
    each variant, the paired difference, its interval and the verdict, per row."""
    from tasks.generalisation.seeds import seed_rows, table

    rng = np.random.default_rng(0)
    frames = rng.gamma(2.0, 1.0, 200)  # per-frame difficulty, shared by both variants
    per_seed = {}
    for s in range(3):
        base = frames + rng.normal(0, 0.05, 200) + 0.1 * s
        better = base - 0.3 + rng.normal(0, 0.1, 200)  # + EP2T lowers the AEE by 0.3 on average
        same = base + rng.normal(0, 0.05, 200)  # no effect on the second metric
        res = {v: {"per_sample": {"dt1/AEE": list(a), "dt1/other": list(b)}} for v, a, b in
               (("baseline", base, base), ("ep2t", better, same))}
        res["baseline"]["per_sample"]["dt1/AEE"][5] = float("nan")  # a frame without a value is dropped, not fatal
        rows = [{"experiment": "flow dt=1", "dataset": "synthetic", "model": "m", "metric": name, "reference": 1.0,
                 "baseline": float(np.nanmean(res["baseline"]["per_sample"][k])), "ep2t": float(np.mean(res["ep2t"]["per_sample"][k])),
                 "key": k, "higher": False, "block": 8} for name, k in (("AEE", "dt1/AEE"), ("other", "dt1/other"))]
        rows.append({"experiment": "flow dt=1", "dataset": "synthetic", "model": "m", "metric": "LPIPS", "reference": "unavailable",
                     "baseline": "unavailable", "ep2t": "unavailable"})  # a row without per-sample values
        per_seed[s] = {"rows": rows, "results": res}
    aee, other, lpips = seed_rows(per_seed, draws=2000)
    assert aee["verdict"] == "better" and float(aee["difference"]) == pytest.approx(-0.3, abs=0.01) and aee["_samples"] == 199
    lo, hi = (float(x) for x in aee["95 % CI"].strip("[]").split(","))
    assert lo < -0.28 and hi > -0.32 and hi < 0
    assert " +- " in aee["baseline"] and aee["seeds"] == 3
    assert other["verdict"] == "no detectable difference"
    assert lpips["verdict"] == "-" and lpips["baseline"] == "unavailable"
    assert "no detectable difference" in table([aee, other, lpips])
