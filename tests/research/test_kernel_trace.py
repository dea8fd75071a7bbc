"""The per-operation trace of one registration training step (``tasks.repro.kernel_trace``): it is
deterministic in one process, allocations are not hashed, and the comparison names the first
operation, parameter or code-path difference."""
import copy

import pytest

from tasks.repro import kernel_trace as kt


@pytest.fixture(scope="module")
def tiny_trace():
    # the EP2T row exercises LA's memory-lean MLP, whose buffers start uninitialised
    return kt.trace_step("ep2t", batch=2, events=96)


def test_trace_is_deterministic_and_skips_allocations(tiny_trace):
    again = kt.trace_step("ep2t", batch=2, events=96)
    assert kt.compare(tiny_trace, again)["kind"] == "same"
    ops = [r["op"].split(".")[0] for r in tiny_trace["records"]]
    assert "new_empty" in ops and "convolution" in ops and "addmm" in ops
    # the backward pass is traced too: Adam's update and autograd's gradient kernels
    assert any(o.endswith("_backward") for o in ops)
    for r in tiny_trace["records"]:
        if r["op"].split(".")[0] in kt._ALLOCATIONS:
            assert set(r["digests"]) == {"uninitialised"}
    sites = {r["site"].split(":")[0] for r in tiny_trace["records"]}
    assert "ep2t/lean_mlp.py" in sites and "adapters/lcd.py" in sites


def test_compare_names_the_first_difference(tiny_trace):
    recs = tiny_trace["records"]
    i = next(j for j, r in enumerate(recs) if r["op"].startswith("addmm") and j > 10)
    other = copy.deepcopy(tiny_trace)
    other["records"][i]["digests"][0] = "0" * 16
    other["records"][i + 1]["digests"] = ["1" * 16] * len(other["records"][i + 1]["digests"])
    c = kt.compare(tiny_trace, other)
    assert (c["kind"], c["index"], c["differing"]) == ("values", i, 2)

    other = copy.deepcopy(tiny_trace)
    other["records"][5]["op"] = "mm.default"
    c = kt.compare(tiny_trace, other)
    assert (c["kind"], c["index"]) == ("sequence", 5)

    other = copy.deepcopy(tiny_trace)
    other["records"] = other["records"][:-1]
    assert kt.compare(tiny_trace, other) == {"kind": "sequence", "index": len(recs) - 1, "a": recs[-1], "b": None,
                                              "differing": 0}

    other = copy.deepcopy(tiny_trace)
    name = sorted(other["params"])[3]
    other["params"][name] = "f" * 16
    c = kt.compare(tiny_trace, other)
    assert (c["kind"], c["index"]) == ("params", name)


def test_cli_writes_reads_and_refuses_another_step(tmp_path, capsys):
    import argparse

    path = str(tmp_path / "t.json.gz")
    args = argparse.Namespace(rep="estat", batch=2, events=64, seed=0, threads=1, out=path, compare=None)
    kt.run(args)
    assert kt.load(path)["meta"]["rep"] == "estat"
    args.out, args.compare = None, path
    out = kt.run(args)
    assert out["comparison"]["kind"] == "same"
    assert "same bits as" in capsys.readouterr().out
    args.batch = 3
    with pytest.raises(SystemExit, match="traced another step"):
        kt.run(args)
    (tmp_path / "bad.json").write_text("{\"x\": 1}")
    args.batch, args.compare = 2, str(tmp_path / "bad.json")
    with pytest.raises(SystemExit, match="not a kernel trace"):
        kt.run(args)
    args.compare = str(tmp_path / "missing.json.gz")
    with pytest.raises(SystemExit, match="cannot read the trace"):
        kt.run(args)
