"""Baseline gates: the rules, and a comparison on a baseline that failed its gate gets no verdict."""
from __future__ import annotations

import numpy as np

from tasks.eval import gates
from tasks.experiments.generalisation.seeds import seed_rows


def test_the_gate_rules():
    assert gates.flow_gate({"dt1": {"AEE": 0.5, "zero_flow_AEE": 1.0}, "dt4": {"AEE": 2.0, "zero_flow_AEE": 4.0}})["passed"]
    failed = gates.flow_gate({"dt1": {"AEE": 0.5, "zero_flow_AEE": 1.0}, "dt4": {"AEE": 2.5, "zero_flow_AEE": 4.0}})
    assert not failed["passed"] and failed["values"]["dt4 AEE"] == 2.5 and "dt1, dt4" in failed["rule"]
    assert gates.reconstruction_gate(0.006, 0.5, 0.01, 0.35)["passed"]
    assert not gates.reconstruction_gate(0.0075, 0.5, 0.01, 0.35)["passed"]  # MSE above 0.7 x the mean frame's
    assert not gates.reconstruction_gate(0.006, 0.4, 0.01, 0.35)["passed"]  # SSIM not 0.1 above it
    g = gates.recognition_gate(0.8, 0.5, None)  # no ceiling measured: 1.0, so 0.875 is needed
    assert not g["passed"] and g["values"]["needed"] == 0.875 and "not measured" in g["rule"]
    assert gates.recognition_gate(0.8, 0.1, 0.9)["passed"]  # 0.1 + 0.75 * 0.8 = 0.7
    assert gates.retrieval_gate(0.16, 0.05)["passed"] and not gates.retrieval_gate(0.14, 0.05)["passed"]
    assert gates.pose_gate(0.69, 1.0)["passed"] and not gates.pose_gate(0.71, 1.0)["passed"]


def _per_seed(gate_passed):
    rng = np.random.default_rng(0)
    out = {}
    for s, ok in enumerate(gate_passed):
        res = {}
        for v in ("baseline", "ep2t"):
            vals = list(1.0 + 0.1 * rng.standard_normal(40))
            res[v] = {"per_sample": {"dt1/AEE": vals}}
        if ok is not None:
            res["baseline"]["gate"] = gates.flow_gate({"dt1": {"AEE": 0.5 if ok else 0.9, "zero_flow_AEE": 1.0}})
        row = {"experiment": "flow dt=1", "dataset": "synthetic", "model": "evflownet", "metric": "AEE (px)", "reference": 1.2,
               "baseline": float(np.mean(res["baseline"]["per_sample"]["dt1/AEE"])),
               "ep2t": float(np.mean(res["ep2t"]["per_sample"]["dt1/AEE"])), "key": "dt1/AEE", "higher": False}
        out[s] = {"rows": [row], "results": res}
    return out


def test_a_baseline_that_failed_its_gate_in_one_seed_gets_no_verdict():
    row = seed_rows(_per_seed([True, False, True]))[0]
    assert row["verdict"].startswith("baseline has not learned the task (gate: val AEE <= 0.6 x zero flow's")
    assert "failed in seed 1" in row["verdict"] and row["gate"] == "failed (seed 1)"
    assert row["difference"] != "-"  # the interval is still shown


def test_a_baseline_that_passed_keeps_its_verdict_and_an_unmeasured_gate_says_so():
    passed = seed_rows(_per_seed([True, True, True]))[0]
    assert passed["gate"] == "passed" and not passed["verdict"].startswith("baseline has not learned")
    old = seed_rows(_per_seed([None, None, None]))[0]  # runs from before the gate
    assert old["gate"] == "not measured" and not old["verdict"].startswith("baseline has not learned")


def test_registration_pairs_read_the_baseline_row_s_gate():
    from tasks.experiments.registration.seeds import summary_rows

    rng = np.random.default_rng(1)

    def rows():
        return {rep: {"per_sample": {"RE": list(5 + rng.standard_normal(30)), "TE": list(0.2 + 0.01 * rng.standard_normal(30)),
                                     "success": list((rng.random(30) < 0.4).astype(float))}} for rep in ("estat", "ep2t")}

    per_seed = {}
    for s in range(3):
        per_seed[s] = {"results": {"test": rows()}, "results_deepi2p": {},
                       "gates": {"lcd:estat": gates.retrieval_gate(0.1 if s == 2 else 0.4, 0.05), "lcd:ep2t": gates.retrieval_gate(0.4, 0.05)}}
    pairs = summary_rows(per_seed)["pairs"]
    mine = [p for p in pairs if p["A"] == "E-Statistic"]
    assert mine and all(p["verdict"].startswith("baseline has not learned the task") for p in mine)
    assert all(p["A gate (val)"] == "failed (seed 2)" for p in mine)


def test_a_challenging_test_comparison_reads_the_challenging_validation_gate():
    """test_challenging is gated on the challenging validation flight where the run measured
    it; the normal test split keeps the normal one. Runs without it (worlds before v9) read the
    normal gate for both."""
    from tasks.experiments.registration.metrics import CHALLENGING_GATE
    from tasks.experiments.registration.seeds import summary_rows

    rng = np.random.default_rng(2)

    def rows():
        return {rep: {"per_sample": {"RE": list(5 + rng.standard_normal(30)), "TE": list(0.2 + 0.01 * rng.standard_normal(30)),
                                     "success": list((rng.random(30) < 0.4).astype(float))}} for rep in ("estat", "ep2t")}

    def run(challenging: bool):
        per_seed = {}
        for s in range(3):
            g = {"lcd:estat": gates.retrieval_gate(0.4, 0.05), "lcd:ep2t": gates.retrieval_gate(0.4, 0.05)}
            if challenging:  # E-Statistic at random retrieval's level on the challenging validation flight
                g["lcd:estat" + CHALLENGING_GATE] = gates.retrieval_gate(0.05, 0.05, "val_challenging")
            per_seed[s] = {"results": {"test": rows(), "test_challenging": rows()}, "results_deepi2p": {}, "gates": g}
        return {p["split"]: p for p in summary_rows(per_seed)["pairs"] if p["A"] == "E-Statistic" and p["metric"].startswith("RE")}

    pairs = run(True)
    assert pairs["test_challenging"]["verdict"].startswith("baseline has not learned the task (gate: val_challenging success")
    assert pairs["test_challenging"]["A gate (val)"] == "failed (seed 0, 1, 2)"
    assert pairs["test"]["A gate (val)"] == "passed" and not pairs["test"]["verdict"].startswith("baseline has not learned")
    old = run(False)
    assert old["test_challenging"]["A gate (val)"] == "passed"
