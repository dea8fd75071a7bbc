"""Every example script runs (they are what users copy) and EP2T.save/load round-trips."""
from __future__ import annotations

import runpy
from pathlib import Path

import pytest
import torch

import ep2t

EXAMPLES = sorted((Path(__file__).parents[2] / "examples").glob("*.py"))
QUICK = [p for p in EXAMPLES if p.name != "run_on_real_data.py"]


@pytest.mark.parametrize("path", QUICK, ids=lambda p: p.name)
def test_example_runs(path, capsys):
    runpy.run_path(str(path), run_name="__main__")
    assert capsys.readouterr().out.strip()


def test_real_data_example(capsys, work):
    """The real-data example on tiny files in the real layouts (it generates them itself)."""
    mod = runpy.run_path(str(Path(__file__).parents[2] / "examples" / "run_on_real_data.py"))
    mod["main"](["--work", str(work)])
    out = capsys.readouterr().out
    assert "every experiment ran on files in the real dataset layouts" in out
    with pytest.raises(SystemExit, match="lacks"):
        mod["main"](["flow", "--data", "/nonexistent"])


def test_examples_exist():
    assert len(EXAMPLES) >= 3


def test_save_load_round_trip(tmp_path):
    m = ep2t.EP2T(ep2t.EP2TConfig(centres=(3, 3, 2), k=4, la_channels=(4, 8), fp_channels=(8,), head_hidden=8, feature_dim=8))
    m.save(tmp_path / "m.pt")
    m2 = ep2t.EP2T.load(tmp_path / "m.pt")
    assert m2.config == m.config
    for (n, a), (_, b) in zip(m.state_dict().items(), m2.state_dict().items()):
        assert torch.equal(a, b), n
    (tmp_path / "cut.pt").write_bytes((tmp_path / "m.pt").read_bytes()[:100])
    with pytest.raises(ValueError, match="not a readable EP2T file"):
        ep2t.EP2T.load(tmp_path / "cut.pt")
    with pytest.raises(FileNotFoundError):
        ep2t.EP2T.load(tmp_path / "none.pt")
