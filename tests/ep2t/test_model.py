"""EP2T: shapes, fast == dense (values and gradients), invariances, ablations, errors."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from ep2t import EP2T, EP2TConfig, EStatistic, EventBatch
from tests.conftest import random_sample

TINY = dict(centres=(4, 4, 2), k=8, la_channels=(4, 8, 8), fp_channels=(8, 8),
            head_hidden=16, feature_dim=8, attention_chunk=7, knn_chunk=5)


def tiny(**kw) -> EP2T:
    torch.manual_seed(0)
    return EP2T(EP2TConfig(**{**TINY, **kw}))


def make_batch(kind: str, seed: int = 0) -> EventBatch:
    rng = np.random.default_rng(seed)
    h = w = 16
    if kind == "empty":
        return EventBatch.from_samples([np.zeros((0, 4)), random_sample(rng, 30, h, w)], h, w)
    if kind == "single":
        return EventBatch.from_samples([random_sample(rng, 1, h, w), random_sample(rng, 40, h, w)], h, w)
    if kind == "sparse":
        return EventBatch.from_samples([random_sample(rng, 5, h, w), random_sample(rng, 3, h, w)], h, w)
    a, b = random_sample(rng, 120, h, w), random_sample(rng, 70, h, w)
    if kind == "clustered":
        for s in (a, b):
            s[:, 0] = np.clip(rng.normal(4, 1, len(s)).round(), 0, w - 1)
            s[:, 1] = np.clip(rng.normal(10, 1, len(s)).round(), 0, h - 1)
    elif kind == "tied":
        for s in (a, b):
            s[:, 0] = s[:, 0] // 4 * 4
            s[:, 1] = s[:, 1] // 4 * 4
            s[:, 2] = np.round(s[:, 2], 2)
    elif kind == "constant_time":
        a[:, 2] = 1.0
        b[:, 2] = 2.0
    return EventBatch.from_samples([a, b], h, w)


KINDS = ["random", "clustered", "tied", "sparse", "single", "empty", "constant_time"]


def test_paper_defaults():
    cfg = EP2TConfig()
    assert cfg.centres == (30, 30, 5) and cfg.num_centres == 4500 and cfg.k == 64
    assert cfg.branch_weights == ((0.8, 0.1), (0.1, 0.8), (0.5, 0.5)) and cfg.fp_k == 4
    model = EP2T()
    assert model.out_channels == 77 and len(model.channel_names) == 77
    assert sum(isinstance(m, torch.nn.Module) and type(m).__name__ == "OffsetAttention" for m in model.modules()) == 5


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("train", [False, True])
def test_fast_equals_dense(kind, train):
    """Values and parameter gradients; in train mode in float64, where the lean backward and
    the dense reference must agree to rounding (in float32, a sample of one event makes the
    BatchNorm variance tiny and either path's rounding alone reaches 1e-5; see
    test_lean_backward_float32_within_rounding)."""
    batch = make_batch(kind)
    model = tiny()
    if train:
        model = model.double()
    model.train(train)
    outs, grads = {}, {}
    wgt = torch.randn(batch.batch_size, model.out_channels, 16, 16, generator=torch.Generator().manual_seed(1))
    for impl in ("fast", "dense"):
        model.zero_grad()
        out = model(batch, impl=impl)
        (out * wgt).mean().backward()  # mean keeps gradients O(1), so atol is meaningful
        outs[impl] = out.detach()
        grads[impl] = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    torch.testing.assert_close(outs["fast"], outs["dense"], atol=1e-5, rtol=1e-5)
    assert grads["fast"].keys() == grads["dense"].keys() and len(grads["fast"]) > 10
    for n in grads["fast"]:
        torch.testing.assert_close(grads["fast"][n], grads["dense"][n], atol=1e-5, rtol=1e-4, msg=n)
    assert torch.isfinite(outs["fast"]).all()


@pytest.mark.parametrize("kind", ["random", "empty", "sparse"])
def test_inference_in_centre_chunks_equals_one_pass(kind, monkeypatch):
    """Without autograd, LA runs its centres in chunks of ``INFERENCE_ROWS`` rows (3 centres
    here, so 32 centres take 11 chunks, the last one short); the grid equals the single pass
    taken under autograd, bit for bit up to matmul rounding."""
    import ep2t.model as model_module

    batch = make_batch(kind)
    model = tiny().eval()
    one_pass = model(batch).detach()  # grad enabled: one pass over all centres
    monkeypatch.setattr(model_module, "INFERENCE_ROWS", 3 * TINY["k"])
    with torch.no_grad():
        chunked = model(batch)
    torch.testing.assert_close(chunked, one_pass, atol=1e-6, rtol=1e-6)


def test_batch_equals_each_sample_alone_and_padding_invariance():
    batch = make_batch("random", seed=3)
    model = tiny().eval()
    with torch.no_grad():
        full = model(batch)
        for i, s in enumerate(batch.unbind()):
            alone = model(EventBatch.from_tensors([s], 16, 16))
            torch.testing.assert_close(alone[0], full[i], atol=1e-5, rtol=1e-5)
        padded = EventBatch.from_tensors(batch.unbind(), 16, 16, max_events=batch.max_events + 13)
        torch.testing.assert_close(model(padded), full, atol=1e-6, rtol=1e-6)
        pf = model.point_features(padded)
        assert pf.shape == (2, batch.max_events + 13, 8)
        assert (pf[~padded.mask] == 0).all()
        torch.testing.assert_close(pf[padded.mask].norm(dim=-1), torch.ones(int(padded.mask.sum())))


def test_empty_sample_gives_zero_grid():
    batch = make_batch("empty")
    out = tiny().eval()(batch)
    assert out[0].abs().sum() == 0 and out[1].abs().sum() > 0


def test_deterministic():
    batch = make_batch("tied")
    model = tiny().eval()
    with torch.no_grad():
        assert torch.equal(model(batch), model(batch))


def test_gradcheck_tiny():
    cfg = dict(TINY, centres=(2, 2, 2), k=4, la_channels=(3, 4), fp_channels=(4,), head_hidden=5, feature_dim=4)
    torch.manual_seed(0)
    model = EP2T(EP2TConfig(**cfg)).double().eval()
    rng = np.random.default_rng(0)
    batch = EventBatch.from_samples([random_sample(rng, 12, 16, 16), random_sample(rng, 7, 16, 16)], 16, 16)
    names = ["la.0.mlp.linears.0.weight", "sta.att_st.qk.weight", "sta.cross_t.v.weight", "fp.mlp.linears.0.weight", "head.linears.1.weight", "weight_head.weight"]
    params = dict(model.named_parameters())
    base = {n: p.detach() for n, p in params.items()}

    def f(*ps):
        return torch.func.functional_call(model, {**base, **dict(zip(names, ps))}, (batch,))

    inputs = tuple(base[n].clone().requires_grad_(True) for n in names)
    assert torch.autograd.gradcheck(f, inputs, atol=1e-5, rtol=1e-3, fast_mode=True)


def test_ablation_switches():
    full = tiny()
    assert full.out_channels == 8 + 13
    no_sep = tiny(sta_separation=False)
    assert sum(type(m).__name__ == "OffsetAttention" for m in no_sep.modules()) == 1
    no_sta = tiny(use_sta=False)
    assert not hasattr(no_sta, "sta")
    no_lafp = tiny(use_la_fp=False)
    assert not hasattr(no_lafp, "la") and hasattr(no_lafp, "sta")
    batch = make_batch("random")
    for m in (no_sep, no_sta, no_lafp):
        m.eval()
        torch.testing.assert_close(m(batch, impl="fast"), m(batch, impl="dense"), atol=1e-5, rtol=1e-5)
    # with everything off EP2T is E-Statistic: 13 channels, no parameters
    plain = tiny(use_sta=False, use_la_fp=False)
    assert plain.out_channels == 13 and sum(p.numel() for p in plain.parameters()) == 0
    torch.testing.assert_close(plain(batch), EStatistic()(batch))
    with pytest.raises(ValueError, match="no point features"):
        plain.point_features(batch)


def test_configurable_tensorizers_and_fp_all_centres():
    m = tiny(tensorizers=("feature", "voxel"), bins=5)
    assert m.out_channels == 8 + 10
    batch = make_batch("random")
    assert m.eval()(batch).shape == (2, 18, 16, 16)
    allc = tiny(fp_k=None).eval()  # the paper's formula: every centre contributes
    torch.testing.assert_close(allc(batch, impl="fast"), allc(batch, impl="dense"), atol=1e-5, rtol=1e-5)


def test_config_errors():
    with pytest.raises(ValueError, match="tensorizers"):
        EP2TConfig(tensorizers=("feature", "histogram"))
    with pytest.raises(ValueError, match="branch_weights"):
        EP2TConfig(branch_weights=((0.8, 0.1),))
    with pytest.raises(ValueError, match="impl"):
        EP2TConfig(impl="sparse")
    with pytest.raises(ValueError, match="fp_k"):
        EP2TConfig(fp_k=10_000)
    with pytest.raises(ValueError, match="unknown"):
        EP2TConfig.from_dict({"kk": 3})
    assert EP2TConfig.from_dict(EP2TConfig().to_dict()) == EP2TConfig()
    with pytest.raises(TypeError, match="EventBatch"):
        tiny()(torch.zeros(1, 5, 4))


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    batch = make_batch("random")
    model = tiny().eval()
    ref = model(batch)
    out = model.cuda()(batch.to("cuda")).cpu()
    torch.testing.assert_close(out, ref, atol=1e-4, rtol=1e-4)


def _train_step(model: EP2T, batch: EventBatch, impl=None):
    """Output, event gradient, parameter gradients and buffers of one weighted-sum step."""
    pts = batch.events.clone().requires_grad_(True)
    out = model(EventBatch.unchecked(pts, batch.mask, batch.height, batch.width), impl=impl)
    (out * torch.linspace(0, 1, out.numel(), dtype=out.dtype).reshape(out.shape)).sum().backward()
    return (out.detach(), pts.grad.clone(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None},
            {n: v.clone() for n, v in model.named_buffers()})


def _grouped_event_grad(grad: torch.Tensor, batch: EventBatch) -> torch.Tensor:
    """Event gradients ``[B, N, 4]`` summed over groups of identical events of a sample.

    Among exact duplicates a max has tied winners, and any split of the gradient between them
    is a valid subgradient; which split a path takes depends on whether its float arithmetic
    (BLAS kernels differ by machine) sees the duplicates' activations as bitwise equal. Moving
    all copies together keeps them tied, so the group's sum is unique: compare that."""
    out = torch.zeros_like(grad)
    for b in range(grad.shape[0]):
        _, group = torch.unique(batch.events[b], dim=0, return_inverse=True)  # [N] group of each event
        out[b].index_add_(0, group, grad[b])
    return out


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("separated", [True, False])
def test_lean_backward_gives_the_dense_step(kind, separated):
    """recompute=True (LA through ep2t.lean_mlp, attention through _LeanAttention) against the
    plain fast path and the dense reference in train mode, in float64 so that the comparison
    sees the arithmetic, not float32 rounding: outputs, event and parameter gradients, and the
    BatchNorm running statistics (updated once per step)."""
    batch = make_batch(kind)
    lean = _train_step(tiny(recompute=True, sta_separation=separated).double().train(), batch)
    for ref_impl, rec in (("fast", False), ("dense", True)):
        o0, g0, p0, b0 = _train_step(tiny(recompute=rec, sta_separation=separated).double().train(), batch, impl=ref_impl)
        o1, g1, p1, b1 = lean
        torch.testing.assert_close(o1, o0, atol=1e-10, rtol=1e-9)
        # event gradients come back in the events' float32, each rounded to ~6e-8 of its size:
        # compare the group sums to that precision of the largest gradient
        torch.testing.assert_close(_grouped_event_grad(g1.double(), batch), _grouped_event_grad(g0.double(), batch),
                                   atol=5e-7 * float(g0.abs().max()), rtol=1e-6)
        assert p0.keys() == p1.keys() and p0
        for n in p0:
            torch.testing.assert_close(p1[n], p0[n], atol=1e-10, rtol=1e-9, msg=n)
        for n in b0:
            torch.testing.assert_close(b1[n], b0[n], atol=1e-12, rtol=1e-12, msg=n)


@pytest.mark.parametrize("kind", ["random", "empty", "tied"])
def test_lean_backward_float32_within_rounding(kind):
    """In float32 the lean and the plain step differ only by rounding: relative to each
    gradient's size, the lean step is about as far from the float64 step as the plain one
    (within 3x: either path's summation order may land a few ulps further on some machine)."""
    batch = make_batch(kind)
    ref = _train_step(tiny(recompute=False).double().train(), batch)

    def errors(rec):
        o, g, p, _ = _train_step(tiny(recompute=rec).train(), batch)
        rel = lambda a, b: float((a.double() - b).abs().max()) / (float(b.abs().max()) + 1e-12)  # noqa: E731
        return [rel(o, ref[0]), rel(g, ref[1])] + [rel(p[n], ref[2][n]) for n in sorted(p)]

    plain, lean = errors(False), errors(True)
    for e_plain, e_lean in zip(plain, lean):
        assert e_lean <= max(3 * e_plain, 2e-5), (plain, lean)
