"""BTEB stage 1's contrast loss divided by the warped events' pixels or by the unwarped ones'."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from ep2t import EventBatch


def _dots(vx: float, vy: float, size: int = 32, dots: int = 40, steps: int = 12, seed: int = 0) -> np.ndarray:
    """Random dots moving by ``(vx, vy)`` px over a 1 s window: x, y, t, p (alternating polarity)."""
    rng = np.random.default_rng(seed)
    p0 = rng.uniform(6, size - 6, (dots, 2))
    ev = [np.column_stack([np.round(p0 + t * np.array([vx, vy])), np.full(dots, t), np.where(np.arange(dots) % 2, 1.0, -1.0)])
          for t in np.linspace(0, 1, steps)]
    ev = np.concatenate(ev).astype(np.float32)
    return ev[np.argsort(ev[:, 2], kind="stable")]


def _const(ux: float, uy: float, size: int = 32, batch: int = 1) -> torch.Tensor:
    f = torch.zeros(batch, 2, size, size)
    f[:, 0], f[:, 1] = ux, uy
    return f


def test_unwarped_divides_by_a_constant_of_the_window():
    """At zero flow (no jitter) both divisors are the pixels the events hold, so the losses are
    equal; under "unwarped" the divisor stays that count whatever the flow, so the loss is the
    warped sum over it, while under "active" it follows the warped image's pixels."""
    from adapters.bteb import _splat, contrast_loss, normalized_time

    batch = EventBatch.from_samples([_dots(5.0, 0.0), _dots(-3.0, 2.0, seed=1)], 32, 32)
    zero = _const(0, 0, batch=2)
    a = contrast_loss(zero, batch, smooth_weight=0, dequantise=False, normalise="active")
    u = contrast_loss(zero, batch, smooth_weight=0, dequantise=False, normalise="unwarped")
    assert float(a) == pytest.approx(float(u), rel=1e-6)

    flow = _const(2.5, -1.0, batch=2)
    plane, m, tn = (batch.p > 0).long(), batch.mask.float(), normalized_time(batch)
    held = (_splat(batch.x, batch.y, m, plane, 32, 32, 2) > 1e-3).float().sum((1, 2, 3))
    sums, reached = 0.0, []
    for t_ref, wt in ((1.0, tn), (0.0, 1 - tn)):
        xs, ys = batch.x + (t_ref - tn) * 2.5, batch.y + (t_ref - tn) * -1.0
        k, kt = _splat(xs, ys, m, plane, 32, 32, 2), _splat(xs, ys, m * wt, plane, 32, 32, 2)
        s = ((kt / (k + 1e-9)) ** 2).sum((1, 2, 3))
        sums = sums + s / held
        reached.append(s / (k > 1e-3).float().sum((1, 2, 3)))
    got = contrast_loss(flow, batch, smooth_weight=0, dequantise=False, normalise="unwarped")
    assert float(got) == pytest.approx(float(sums.mean()), rel=1e-5)
    got = contrast_loss(flow, batch, smooth_weight=0, dequantise=False, normalise="active")
    assert float(got) == pytest.approx(float((reached[0] + reached[1]).mean()), rel=1e-5)
    with pytest.raises(ValueError, match="normalise='pixels'"):
        contrast_loss(flow, batch, normalise="pixels")


@pytest.mark.parametrize("v", [(4.0, 0.0), (-4.0, 2.0), (0.0, -6.0)])
def test_unwarped_loss_is_lowest_at_the_motion(v):
    from tasks.experiments.generalisation.bteb_direction import best_constant_flow

    batch = EventBatch.from_samples([_dots(*v)], 32, 32)
    best, l_best, l_zero = best_constant_flow(batch, 32, 32, normalise="unwarped")
    assert best == v and l_best < l_zero


def test_flow_loss_norm_reaches_stage_one(monkeypatch, flow_step_ctx):
    """ReconConfig.flow_loss_norm is what stage 1 trains with; unknown values are refused."""
    import adapters.bteb
    from tasks.experiments.generalisation.recon_steps import bteb_flow_step
    from tasks.experiments.generalisation.reconstruction import ReconConfig

    with pytest.raises(SystemExit, match="flow_loss_norm='pixels'"):
        ReconConfig(flow_loss_norm="pixels")
    assert ReconConfig().flow_loss_norm == "active" and ReconConfig.preset("paper").flow_loss_norm == "active"
    seen = []
    monkeypatch.setattr(adapters.bteb, "contrast_loss", lambda flow, ev, smooth_weight, normalise: seen.append(normalise) or flow.sum())

    bteb_flow_step(flow_step_ctx, {"events": [None]}, smooth_weight=0.1, normalise="unwarped")
    assert seen == ["unwarped"]
