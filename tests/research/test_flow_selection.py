"""BTEB stage 1 choosing its epoch on validation (ReconConfig.flow_selection = "val")."""
from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from tasks.__main__ import build_parser
from tasks.__main__ import main as tasks_main


def _args(work, out, cfg_file, action="train"):
    return ["reconstruction", action, "--model", "bteb", "--no-ep2t", "--preset", "tiny", "--work", str(work),
            "--config", str(cfg_file), "--out", str(out)]


def test_stage_one_keeps_its_best_validation_epoch(work, tmp_path):
    """Two stage-1 epochs scored on the validation windows: the kept epoch is the lower score's
    (the earlier on a tie), its weights score exactly that value again, ``eval`` loads them, the
    result names the choice, and a stale choice from an earlier run in the folder is forgotten."""
    from tasks.core.checkpoint import load_weights
    from tasks.core.experiment import _load_stage
    from tasks.experiments.generalisation.reconstruction import ReconstructionExperiment, flow_validation_loss

    cfg = tmp_path / "sel.json"
    cfg.write_text('{"flow_selection": "val", "flow_epochs": 2}')
    out = tmp_path / "r"
    out.mkdir()
    # a stale choice that would win any comparison: a fresh stage 1 must not keep it
    (out / "flow.best.json").write_text(json.dumps({"metric": "loss_cm", "value": -1.0, "epoch": 7, "split": "val"}))
    torch.save({"flow": {}}, out / "flow.best.pt")
    tasks_main(_args(work, out, cfg))

    best = json.loads((out / "flow.best.json").read_text())
    rows = [json.loads(line) for line in (out / "flow.log.jsonl").read_text().splitlines()]
    scores = [r["val_flow_loss_cm"] for r in rows if "val_flow_loss_cm" in r]
    assert len(scores) == 2 and best["split"] == "val" and best["metric"] == "loss_cm"
    assert best["value"] == min(scores) and best["epoch"] == scores.index(min(scores))
    assert json.loads((out / "baseline" / "metrics.json").read_text())["selected_flow"] == best

    exp = ReconstructionExperiment(build_parser().parse_args(_args(work, out, cfg, "eval")))
    models = exp.build("baseline")
    for st in exp.stages("baseline", models):
        _load_stage(st)
        if st.after is not None:
            st.after()
    kept = load_weights(out / "flow.best.pt")["flow"]
    assert all(torch.equal(t, kept[k]) for k, t in models["flow"].state_dict().items())
    from tasks.experiments.generalisation.bteb_probe import load_flow_network  # the diagnostics read the same epoch

    probed = load_flow_network(out, "test")[3]["flow"].state_dict()
    assert all(torch.equal(t, kept[k]) for k, t in probed.items())
    models["flow"].eval()
    assert flow_validation_loss(models["flow"], exp.flow_val_ds, exp.cfg, torch.device("cpu")) == pytest.approx(best["value"], rel=1e-6)


def test_last_epoch_is_the_default_and_unknown_values_are_refused(work, tmp_path):
    from tasks.experiments.generalisation.reconstruction import ReconConfig, ReconstructionExperiment

    with pytest.raises(SystemExit, match="flow_selection='best'"):
        ReconConfig(flow_selection="best")
    cfg = tmp_path / "none.json"
    cfg.write_text("{}")
    exp = ReconstructionExperiment(build_parser().parse_args(_args(work, tmp_path / "r", cfg)))
    assert exp.cfg.flow_selection == "last" and exp.flow_val_ds is None
    flow_stage = exp.training(exp.build("baseline"))[0]
    assert flow_stage.shared and flow_stage.validate is None


def test_flow_validation_loss_is_fixed_and_leaves_the_rng(work, tmp_path):
    """The same weights score the same on every call (one dequantisation draw), the global RNG
    is untouched, and with one batch the score is stage 1's loss on it under that draw."""
    from adapters.bteb import contrast_loss
    from tasks.data.recon_windows import collate
    from tasks.experiments.generalisation.recon_steps import FLOW_VAL_SEED
    from tasks.experiments.generalisation.reconstruction import ReconstructionExperiment, flow_validation_loss

    cfg = tmp_path / "sel.json"
    cfg.write_text('{"flow_selection": "val"}')
    exp = ReconstructionExperiment(build_parser().parse_args(_args(work, tmp_path / "r", cfg)))
    flow = exp.build("baseline")["flow"].eval()
    ds, dev = exp.flow_val_ds, torch.device("cpu")
    assert len(ds) > 0
    state = torch.random.get_rng_state()
    a = flow_validation_loss(flow, ds, exp.cfg, dev)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert flow_validation_loss(flow, ds, exp.cfg, dev) == a
    one = dataclasses.replace(exp.cfg, batch=len(ds))  # every window in one batch: one loss call on the same draw
    torch.manual_seed(FLOW_VAL_SEED)
    ev = collate([ds[i] for i in range(len(ds))])["events"][0]
    with torch.no_grad():
        ref = float(contrast_loss(flow(ev)[-1].float(), ev, smooth_weight=exp.cfg.flow_smooth_weight))
    assert flow_validation_loss(flow, ds, one, dev) == pytest.approx(ref, rel=1e-6)
