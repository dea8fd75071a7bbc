"""BTEB's collapse probe and the reconstruction preset's BTEB loss settings, and ``tune --base``."""
from __future__ import annotations

import json

import pytest
import torch

from tasks.__main__ import main as tasks_main


def test_bteb_probe_scores_a_flat_image_by_the_events_alone():
    """A constant image has no gradient: its single-window loss is the mean |C (ON - OFF)| per pixel."""
    from ep2t import EventBatch
    from tasks.experiments.generalisation.bteb_probe import single_window_loss

    ev = torch.tensor([[1, 1, 0.1, 1], [1, 1, 0.2, 1], [2, 3, 0.3, -1], [0, 0, 0.4, 1]], dtype=torch.float32)
    batch = EventBatch.from_samples([ev.numpy()], 4, 4)
    flow = torch.randn(1, 2, 4, 4)
    # pixel (1, 1): +2 ON, pixel (2, 3): 1 OFF, pixel (0, 0): 1 ON, over 16 pixels
    assert single_window_loss(torch.zeros(1, 1, 4, 4), flow, batch, 0.2) == pytest.approx(0.2 * (2 + 1 + 1) / 16)


def test_recon_config_refuses_an_unknown_photometric_norm_and_a_negative_tv_weight():
    from tasks.experiments.generalisation.reconstruction import ReconConfig

    with pytest.raises(SystemExit, match="photometric='huber': one of l1, l2"):
        ReconConfig(photometric="huber")
    with pytest.raises(SystemExit, match="tv_weight=-0.1: must be >= 0"):
        ReconConfig(tv_weight=-0.1)


def test_tune_base_settings_reach_every_run(tmp_path, monkeypatch):
    """``--base FILE``: its settings are in every compared run's override, beside the tuned key."""
    from tasks.experiments.generalisation import tune

    seen = []
    monkeypatch.setattr(tune, "_train_pair", lambda args, mod, cls, out, override, seed, variant: (
        seen.append(json.loads(override.read_text())) or {variant: {"metric": "AEE", "value": float(seed), "epoch": 0, "split": "val"}}, None))
    base = tmp_path / "base.json"
    base.write_text(json.dumps({"schedule": "cosine"}))
    tasks_main(["tune", "flow", "--set", "lr=0.001,0.0002", "--base", str(base), "--seeds", "0,1", "--preset", "tiny", "--out", str(tmp_path / "t")])
    assert seen == [{"schedule": "cosine", "lr": v} for v in (0.001, 0.001, 0.0002, 0.0002)]
    res = json.loads((tmp_path / "t" / "tune.json").read_text())
    assert res["base"] == {"schedule": "cosine"} and 'with schedule="cosine"' in (tmp_path / "t" / "tune.md").read_text()
