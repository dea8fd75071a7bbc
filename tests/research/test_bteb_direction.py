"""bteb-direction: the contrast loss's best constant flow, and the command on a tiny BTEB run."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tasks.__main__ import main as tasks_main


def _moving_dots(vx: float, vy: float, size: int = 32, dots: int = 40, steps: int = 12, seed: int = 0) -> np.ndarray:
    """Events of random dots that move by ``(vx, vy)`` px over the window: x, y, t (0..1 s), p."""
    rng = np.random.default_rng(seed)
    p0 = rng.uniform(6, size - 6, (dots, 2))
    ev = []
    for k, t in enumerate(np.linspace(0, 1, steps)):
        xy = np.round(p0 + t * np.array([vx, vy]))
        ev.append(np.column_stack([xy, np.full(dots, t), np.where(np.arange(dots) % 2, 1.0, -1.0)]))
    ev = np.concatenate(ev).astype(np.float32)
    return ev[np.argsort(ev[:, 2], kind="stable")]


@pytest.mark.parametrize("v", [(4.0, 0.0), (-4.0, 2.0), (0.0, -6.0)])
def test_best_constant_flow_is_the_motion(v):
    """Dots that move by v over the window: the grid flow with the lowest contrast loss is v, and it
    beats zero flow; the global RNG is untouched."""
    from ep2t import EventBatch
    from tasks.experiments.generalisation.bteb_direction import best_constant_flow

    batch = EventBatch.from_samples([_moving_dots(*v)], 32, 32)
    state = torch.random.get_rng_state()
    best, l_best, l_zero = best_constant_flow(batch, 32, 32)
    assert best == v and l_best < l_zero
    assert torch.equal(torch.random.get_rng_state(), state)


def test_bteb_direction_command(work, tmp_path):
    tasks_main(["reconstruction", "train", "--model", "bteb", "--no-ep2t", "--preset", "tiny", "--work", str(work), "--out", str(tmp_path / "r")])
    run = tmp_path / "r"  # the seed folder: config.json and the shared flow.ckpt
    tasks_main(["bteb-direction", str(run), "--split", "val", "--windows", "3"])
    res = json.loads((run / "bteb_direction_val.json").read_text())
    assert res["split"] == "val" and res["windows"] == len(res["per_window"]) <= 3
    assert all(-1 <= r["cosine"] <= 1 and r["loss_best"] <= r["loss_zero"] for r in res["per_window"])
    moved = [r["cosine"] for r in res["per_window"] if any(r["best_constant_flow"])]
    assert res["windows_that_moved"] == len(moved) and res["data_fingerprint"]
    if moved:
        assert res["agreeing_share"] == pytest.approx(np.mean(np.array(moved) > 0.5))
        assert res["mean_cosine"] == pytest.approx(np.mean(moved))
    with pytest.raises(SystemExit):  # the test splits are not a choice
        tasks_main(["bteb-direction", str(run), "--split", "test"])
    with pytest.raises(SystemExit, match="--windows 0"):
        tasks_main(["bteb-direction", str(run), "--windows", "0"])


def test_flow_smooth_weight_reaches_the_contrast_loss(monkeypatch, flow_step_ctx):
    """ReconConfig.flow_smooth_weight is the weight stage 1 trains with; a negative one is refused."""
    from tasks.experiments.generalisation.reconstruction import ReconConfig, bteb_flow_step

    with pytest.raises(SystemExit, match="flow_smooth_weight=-1"):
        ReconConfig(flow_smooth_weight=-1)
    seen = []
    import adapters.bteb

    monkeypatch.setattr(adapters.bteb, "contrast_loss", lambda flow, ev, smooth_weight, **kw: seen.append(smooth_weight) or flow.sum())

    bteb_flow_step(flow_step_ctx, {"events": [None]}, smooth_weight=2.5)
    assert seen == [2.5]
