"""``python -m tasks power DIR``: the seeds and test samples a comparison needs for the paper's effect."""
from __future__ import annotations

import json

import numpy as np
import pytest

from tasks.eval.stats import design, detectable_effect, paired_interval


def _registration_run(tmp_path, seeds=3, queries=60, seed_sd=0.3):
    """A ``registration --seeds`` metrics.json: LCD on one test split, three representations."""
    rng = np.random.default_rng(0)
    difficulty = rng.gamma(2.0, 2.0, queries)
    per_seed = {}
    for s in range(seeds):
        res = {}
        for rep, shift in (("gray", 1.0), ("estat", 0.0), ("ep2t", -0.5)):
            re = difficulty + shift + rng.normal(0, seed_sd) + rng.normal(0, 1.0, queries)
            te = 0.1 * re + rng.normal(0, 0.05, queries)
            res[rep] = {"per_sample": {"RE": re.tolist(), "TE": te.tolist(), "success": (re < 4).astype(float).tolist()},
                        "TE_median": float(np.median(te))}
        per_seed[str(s)] = {"results": {"test": res}, "results_deepi2p": {}}
    (tmp_path / "metrics.json").write_text(json.dumps({"seeds": list(range(seeds)), "world_seed": 0, "wall_s": 600.0 * seeds,
                                                      "per_seed": per_seed}))
    return per_seed


def test_power_table_plans_seeds_and_samples_for_the_papers_effect(tmp_path, capsys):
    from tasks.__main__ import main
    from tasks.reports.power import plan

    per_seed = _registration_run(tmp_path)
    assert main(["power", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "600 s per training seed" in out
    line = next(x for x in out.splitlines() if x.startswith("| LCD test: EP2T (E2PNet) vs E-Statistic, RE"))
    assert "3 x 60" in line and "-27.4 %" in line  # Table 1, LCD: 4.968 -> 3.606
    assert "success" not in out  # exploratory metrics are not planned for
    a = np.stack([per_seed[str(s)]["results"]["test"]["estat"]["per_sample"]["RE"] for s in range(3)])
    b = np.stack([per_seed[str(s)]["results"]["test"]["ep2t"]["per_sample"]["RE"] for s in range(3)])
    target = 0.274 * a.mean()
    p = plan(a, b, target)
    iv = paired_interval(a, b, p_value=False)
    # the planned design is the smallest that reaches the target
    if p["need_seeds"] is not None and p["need_seeds"] > 2:
        assert detectable_effect(design(iv, p["need_seeds"], 60)) <= target < detectable_effect(design(iv, p["need_seeds"] - 1, 60))
    if p["need_samples"] is not None and p["need_samples"] > 2:
        assert detectable_effect(design(iv, 3, p["need_samples"])) <= target < detectable_effect(design(iv, 3, p["need_samples"] - 1))
    assert f"| {p['need_seeds']} |" in line or "not reachable" in line


def test_seed_variance_that_dominates_is_not_reachable_with_more_samples(tmp_path):
    from tasks.reports.power import plan

    rng = np.random.default_rng(1)
    a = rng.normal(5, 1, (3, 80))
    b = a + rng.normal(0, 2.0, (3, 1)) + rng.normal(0, 0.1, a.shape)  # seeds differ by far more than the samples
    p = plan(a, b, 0.5)
    assert p["seed_share"] > 0.9 and p["need_samples"] is None and p["need_seeds"] is not None and p["need_seeds"] > 3


def test_power_refuses_a_one_seed_run_and_a_missing_folder(tmp_path):
    from tasks.__main__ import main

    _registration_run(tmp_path, seeds=1)
    with pytest.raises(SystemExit, match="at least two"):
        main(["power", str(tmp_path)])
    with pytest.raises(SystemExit, match="no metrics.json"):
        main(["power", str(tmp_path / "missing")])
