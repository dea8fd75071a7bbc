"""The kept evidence runs (results/evidence) and docs/results.md, generated from them."""
from __future__ import annotations

import json

import numpy as np
import pytest

from tasks.reports import evidence


def _registration_run(d, seeds=2, queries=40):
    rng = np.random.default_rng(0)
    per_seed = {}
    for s in range(seeds):
        res = {}
        for rep in ("gray", "estat", "ep2t"):
            re = rng.gamma(2.0, 2.0, queries)
            res[rep] = {"per_sample": {"RE": re.tolist(), "TE": (0.1 * re).tolist(), "success": (re < 4).astype(float).tolist()},
                        "TE_median": float(np.median(0.1 * re)), "RE_mean": float(re.mean()), "ms_per_query": 3.0}
        per_seed[str(s)] = {"results": {"test": res}, "results_deepi2p": {}}
    d.mkdir(parents=True, exist_ok=True)
    (d / "metrics.json").write_text(json.dumps({"seeds": list(range(seeds)), "world_seed": 5, "wall_s": 100.0,
                                                "config": {"data_fingerprint": "abc123def456"},
                                                "cpu": {"torch_cpu_capability": "AVX2", "pinned": True}, "per_seed": per_seed}))


def test_a_kept_run_recomputes_its_table(tmp_path, monkeypatch):
    from tasks.experiments.registration.seeds import table_from_metrics

    monkeypatch.setattr(evidence, "RESULTS", tmp_path / "results")
    _registration_run(tmp_path / "run")
    path = evidence.keep(tmp_path / "run", "registration-w5", "python -m tasks registration --world-seed 5 --seeds 0,1")
    again = evidence.keep(tmp_path / "run", "registration-w5", "python -m tasks registration --world-seed 5 --seeds 0,1")
    assert path.read_bytes() == again.read_bytes()  # the same bytes for the same content
    rec = evidence.load(path)
    assert rec["data_fingerprint"] == "abc123def456" and rec["kernels"] == "CPU kernels AVX2 (pinned)" and rec["world_seed"] == 5
    assert "RE_mean" not in rec["per_seed"]["0"]["results"]["test"]["ep2t"]  # only what the table reads is kept
    rows = list(evidence.comparisons(rec))
    assert {r["comparison"] for r in rows} == {"registration, LCD, test: EP2T (E2PNet) vs E-Statistic",
                                              "registration, LCD, test: EP2T (E2PNet) vs Grayscale image"}
    # the kept values give the run's own table
    table = table_from_metrics(tmp_path / "run" / "metrics.json")
    for r in rows:
        assert r["difference [95 % CI]"].split(" ", 1)[1] in table
    doc = evidence.document([path])
    assert "## registration-w5" in doc and "abc123def456" in doc and "primary (Holm)" in doc
    assert rec["wall_s"] == 100.0 and "notes" not in rec
    # a run made in parts: its wall time and how it was made, as given
    parts = evidence.load(evidence.keep(tmp_path / "run", "registration-w6", "cmd", wall_s=250.0, notes="seeds in two processes"))
    assert parts["wall_s"] == 250.0 and parts["notes"] == "seeds in two processes"


def test_a_rerun_on_the_same_world_supersedes_the_kept_run(tmp_path, monkeypatch):
    """The old run is kept under another name, marked superseded: not current, its figures kept."""
    monkeypatch.setattr(evidence, "RESULTS", tmp_path / "results")
    _registration_run(tmp_path / "run")
    evidence.keep(tmp_path / "run", "registration-w5", "old command")
    old = evidence.supersede("registration-w5", "registration-w5", "registration-w5-v1", "new data")
    new = evidence.keep(tmp_path / "run", "registration-w5", "new command")
    recs = [evidence.load(p) for p in (old, new)]
    assert evidence.statuses(recs) == {"registration-w5-v1": "superseded", "registration-w5": "current"}
    assert recs[0]["superseded_by"] == "registration-w5 (new data)" and recs[0]["per_seed"] == recs[1]["per_seed"]
    assert "superseded by registration-w5 (new data)" in evidence.document([old, new])
    with pytest.raises(SystemExit, match="already kept"):
        evidence.supersede("registration-w5", "x", "registration-w5-v1", "")
    with pytest.raises(SystemExit, match="no kept run"):
        evidence.supersede("nothing", "x", "y", "")


def test_keep_refuses_one_seed_and_odd_names(tmp_path, monkeypatch):
    monkeypatch.setattr(evidence, "RESULTS", tmp_path / "results")
    _registration_run(tmp_path / "one", seeds=1)
    with pytest.raises(SystemExit, match="two or more seeds"):
        evidence.keep(tmp_path / "one", "x", "cmd")
    _registration_run(tmp_path / "two")
    with pytest.raises(SystemExit, match="letters, digits"):
        evidence.keep(tmp_path / "two", "../escape", "cmd")


def test_the_committed_documents_are_what_report_generates():
    """docs/results.md, docs/benchmarks.md, docs/wall-times.md and the README's results are what
    ``python -m tasks report`` writes from results/."""
    from tasks.reports import report

    for path, text in report.documents().items():
        assert path.read_text() == text, f"{path} is not current: run python -m tasks report"
    assert "| registration-lcd-w12 |" in evidence.glance()


def test_a_run_on_an_older_world_is_superseded():
    recs = [{"name": "registration-lcd-w11", "world_seed": 11}, {"name": "registration-lcd-w13", "world_seed": 13},
            {"name": "flow-cgan-w11", "world_seed": 11}]
    assert evidence.statuses(recs) == {"registration-lcd-w11": "superseded", "registration-lcd-w13": "current",
                                       "flow-cgan-w11": "current"}


def test_a_benchmark_measured_on_other_library_code_is_stale(tmp_path):
    import json

    from tasks.benchmarks.results import ep2t_digest
    from tasks.reports import report

    row = {"preset": "fast", "seconds": "0.1"}
    (tmp_path / "a.json").write_text(json.dumps({"command": "c", "commit": "x", "ep2t_digest": ep2t_digest(), "rows": [row]}))
    (tmp_path / "b.json").write_text(json.dumps({"command": "c", "commit": "y", "ep2t_digest": "000000000000", "rows": [row]}))
    doc = report.benchmarks_document(tmp_path)
    assert "## a (current)" in doc and "## b (stale: ep2t/ changed since)" in doc and "| fast | 0.1 |" in doc


def test_the_library_digest_ignores_docs_but_not_code(tmp_path):
    from tasks.benchmarks.results import ep2t_digest

    def tree(name, src):
        (tmp_path / name / "ep2t").mkdir(parents=True)
        (tmp_path / name / "ep2t" / "m.py").write_text(src)
        return ep2t_digest(tmp_path / name)

    base = tree("a", '"""Doc."""\n\ndef f(x):\n    """Doc."""\n    return x + 1  # why\n')
    assert tree("b", '"""Other doc."""\n\ndef f(x):\n    return x + 1\n') == base
    assert tree("c", '"""Doc."""\n\ndef f(x):\n    return x + 2\n') != base
