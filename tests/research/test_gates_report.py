"""The kept baseline gates (results/gates) and docs/gates.md, generated from them."""
from __future__ import annotations

import json

import pytest

from tasks.reports import evidence, gates


def _gate(passed: bool, aee: float):
    return {"rule": "val AEE <= 0.6 x zero flow's at dt1", "values": {"dt1 AEE": aee, "dt1 zero-flow AEE": 1.2}, "passed": passed}


def _flow_run(d, passes):
    """A generalisation ``--seeds`` run's metrics.json with the baseline's gate per seed."""
    per_seed = {str(s): {"rows": [], "results": {"baseline": {"gate": _gate(ok, 0.5 if ok else 1.0)}}} for s, ok in enumerate(passes)}
    d.mkdir(parents=True)
    (d / "metrics.json").write_text(json.dumps({"seeds": list(range(len(passes))), "world_seed": 12, "per_seed": per_seed,
                                                "label": "CPU preset", "data_fingerprint": "fff000111222"}))


def test_gates_are_kept_per_seed_and_the_document_counts_the_failures(tmp_path, monkeypatch):
    monkeypatch.setattr(gates, "RESULTS", tmp_path / "gates")
    monkeypatch.setattr(evidence, "RESULTS", tmp_path / "evidence")  # no kept evidence run
    _flow_run(tmp_path / "run", [True, False, True])
    path = gates.keep(tmp_path / "run", "flow-evflownet-w12", "python -m tasks flow train --no-ep2t --seeds 0,1,2")
    rec = json.loads(path.read_text())
    assert [g["seed"] for g in rec["gates"]] == [0, 1, 2] and [g["passed"] for g in rec["gates"]] == [True, False, True]
    assert rec["world_seed"] == 12 and rec["data_fingerprint"] == "fff000111222"
    doc = gates.document(tmp_path / "gates")
    # the summary line, then one row per seed
    assert "3 gates kept, 1 failed." in doc and "| flow-evflownet-w12 | 12 | baseline | 2/3 (**fails**) |" in doc
    assert doc.count("| flow-evflownet-w12 | 12 | baseline |") == 1 + 3
    assert "| **no** | dt1 AEE 1, dt1 zero-flow AEE 1.2 |" in doc


def test_registration_rows_each_keep_their_gate():
    per_seed = {"1": {"gates": {"lcd:estat": {"rule": "r", "values": {"success": 0.5}, "passed": True}, "lcd:gray": None}},
                "0": {"gates": {"lcd:estat": {"rule": "r", "values": {"success": 0.1}, "passed": False}}}}
    got = gates.seed_gates({"per_seed": per_seed})
    assert [(g["row"], g["seed"], g["passed"]) for g in got] == [("lcd:estat", 0, False), ("lcd:estat", 1, True)]


def test_a_one_seed_registration_run_keeps_its_rows_gates_under_its_training_seed():
    m = {"gates": {"lcd:gray": {"rule": "r", "values": {"success": 0.5}, "passed": True},
                   "lcd:gray@val_challenging": {"rule": "c", "values": {"success": 0.0}, "passed": False}},
         "config": {"train_seed": 3, "seed": 0}}
    assert [(g["row"], g["seed"], g["passed"]) for g in gates.seed_gates(m)] == [("lcd:gray", 3, True), ("lcd:gray@val_challenging", 3, False)]


def test_a_run_without_gates_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(gates, "RESULTS", tmp_path / "gates")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "metrics.json").write_text(json.dumps({"seeds": [0, 1], "per_seed": {"0": {"results": {}}}}))
    with pytest.raises(SystemExit, match="no seed recorded a gate"):
        gates.keep(tmp_path / "run", "x", "cmd")
    with pytest.raises(SystemExit, match="no metrics.json"):
        gates.keep(tmp_path / "nowhere", "x", "cmd")


def test_a_superseded_run_leaves_the_current_table_and_its_count(tmp_path, monkeypatch):
    monkeypatch.setattr(gates, "RESULTS", tmp_path / "gates")
    monkeypatch.setattr(evidence, "RESULTS", tmp_path / "evidence")
    _flow_run(tmp_path / "old", [False, False, False])
    _flow_run(tmp_path / "new", [True, True, False])
    gates.keep(tmp_path / "old", "recon-bteb-w12", "cmd old")
    gates.keep(tmp_path / "new", "recon-bteb-l2-w12", "cmd new")
    with pytest.raises(SystemExit, match="no such kept gate run"):
        gates.supersede("recon-bteb-w12", "nope", "the loss", tmp_path / "gates")
    with pytest.raises(SystemExit, match="say what changed"):
        gates.supersede("recon-bteb-w12", "recon-bteb-l2-w12", " ", tmp_path / "gates")
    gates.supersede("recon-bteb-w12", "recon-bteb-l2-w12", "the preset's loss changed", tmp_path / "gates")
    doc = gates.document(tmp_path / "gates")
    current, old = doc.split("## Superseded runs")
    assert "3 gates kept, 1 failed (and 3 of superseded runs, listed last)." in current
    assert "| recon-bteb-l2-w12 | 12 | baseline | 2/3 (**fails**) |" in current and "recon-bteb-w12 |" not in current
    assert old.count("| recon-bteb-w12 | 12 | baseline |") == 3 and "superseded by recon-bteb-l2-w12: the preset's loss changed" in old
