"""ReconConfig.schedule: the cGAN's learning-rate schedule over its epochs."""
from __future__ import annotations

import pytest

from tasks.__main__ import build_parser


def _exp(work, tmp_path, model, fields):
    from tasks.experiments.generalisation.reconstruction import ReconstructionExperiment

    cfg = tmp_path / f"{model}.json"
    cfg.write_text(fields)
    return ReconstructionExperiment(build_parser().parse_args(["reconstruction", "train", "--model", model, "--preset", "tiny",
                                                                "--work", str(work), "--config", str(cfg), "--out", str(tmp_path / model)]))


def test_cosine_decays_the_cgan_rate_to_zero_over_its_epochs(work, tmp_path):
    exp = _exp(work, tmp_path, "cgan", '{"schedule": "cosine", "epochs": 4}')
    opts, scheds = exp.optimisers(exp.build("baseline"))
    assert set(scheds) == {"net", "disc"}
    rates = []
    for _ in range(4):
        rates.append(opts["net"].param_groups[0]["lr"])
        opts["net"].step(), scheds["net"].step()
    assert rates[0] == pytest.approx(exp.cfg.lr) and all(a > b for a, b in zip(rates, rates[1:]))
    assert opts["net"].param_groups[0]["lr"] == pytest.approx(0.0, abs=1e-12)


def test_step_is_the_default_and_bteb_refuses_cosine(work, tmp_path):
    from tasks.experiments.generalisation.reconstruction import ReconConfig

    assert ReconConfig().schedule == "step" and ReconConfig.preset("paper").schedule == "step"
    with pytest.raises(SystemExit, match="schedule='linear'"):
        ReconConfig(schedule="linear")
    with pytest.raises(SystemExit, match="BTEB's two stages keep the step schedule"):
        _exp(work, tmp_path, "bteb", '{"schedule": "cosine"}')
