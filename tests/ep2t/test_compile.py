"""EP2T under torch.compile(fullgraph=True) and torch.export: the static-shape paths equal the
eager ones, EventBatch is a pytree, and compiled or exported models compute what eager does."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

import ep2t
import ep2t.attention
import ep2t.blocks
import ep2t.model
import ep2t.tensorize
from ep2t import EP2T, EP2TConfig, EventBatch
from ep2t.neighbors import CentreGrid, centre_knn, event_centre_knn
from ep2t.traceable import centre_knn_static, event_centre_knn_static, tracing
from tests.conftest import random_sample

H, W = 24, 32


def _batch(seed: int, sizes=(180, 131)) -> EventBatch:
    rng = np.random.default_rng(seed)
    return EventBatch.from_tensors([torch.from_numpy(random_sample(rng, n, H, W)).float() for n in sizes], H, W)


def _config(**kw) -> EP2TConfig:
    return EP2TConfig.fast(centres=(4, 4, 2), k=8, **kw)


def test_tracing_is_false_in_eager_code():
    assert tracing() is False


def test_the_knn_operators_equal_the_eager_searches():
    import ep2t.traceable as tr

    if not tr.OPS:
        pytest.skip("this torch has no torch.library.custom_op")
    g = torch.Generator().manual_seed(3)
    pts = torch.randint(0, 6, (2, 50, 3), generator=g).float() / 5
    mask = torch.ones(2, 50, dtype=torch.bool)
    mask[1, 31:] = False
    grid = CentreGrid((3, 3, 2))
    ref = centre_knn(pts, mask, grid.coords(), 6, 1.0, 0.5, impl="dense")
    for a, b in zip(ref, tr.traced_centre_knn(pts, mask, grid.coords(), 6, 1.0, 0.5)):
        assert torch.equal(a, b)
    ref = event_centre_knn(pts, grid, 4, impl="dense")
    got = tr.traced_event_centre_knn(pts, grid, 4)
    assert torch.equal(ref[0], got[0]) and torch.equal(ref[1], got[1])


# --------------------------------------------------------------------------------------
# static-shape k-nearest neighbours: bit for bit the dense references
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("k", [1, 5, 40])  # 40: more neighbours than the shorter sample's events
def test_static_centre_knn_equals_the_dense_reference(k):
    g = torch.Generator().manual_seed(k)
    # coordinates on a coarse lattice: many exactly tied distances
    pts = torch.randint(0, 6, (3, 37, 3), generator=g).float() / 5
    mask = torch.ones(3, 37, dtype=torch.bool)
    mask[1, 20:] = False
    mask[2] = False  # an empty sample
    centres = CentreGrid((3, 2, 2)).coords()
    ref = centre_knn(pts, mask, centres, k, 1.0, 0.5, impl="dense")
    got = centre_knn_static(pts, mask, centres, k, 1.0, 0.5, chunk=5)
    for a, b in zip(ref, got):
        assert torch.equal(a, b)


@pytest.mark.parametrize("k", [1, 4, 12])
def test_static_event_centre_knn_equals_the_dense_reference(k):
    g = torch.Generator().manual_seed(k)
    pts = torch.randint(0, 5, (2, 29, 3), generator=g).float() / 4
    grid = CentreGrid((3, 2, 2))
    ref = event_centre_knn(pts, grid, k, impl="dense")
    got = event_centre_knn_static(pts, grid.coords(), k, chunk=5)
    assert torch.equal(ref[0], got[0]) and torch.equal(ref[1], got[1])


# --------------------------------------------------------------------------------------
# every static path, run eagerly, against the eager fast path
# --------------------------------------------------------------------------------------
def test_static_tensorisers_equal_the_eager_ones(monkeypatch):
    b = _batch(0)
    w = torch.rand(b.mask.shape) * b.mask
    feats = torch.randn(*b.mask.shape, 5) * b.mask.unsqueeze(-1)
    fns = [lambda: ep2t.count_image(b), lambda: ep2t.count_image(b, w), lambda: ep2t.timestamp_image(b),
           lambda: ep2t.timestamp_image(b, w), lambda: ep2t.voxel_grid(b, 3, w), lambda: ep2t.stack_by_time(b, 3, w),
           lambda: ep2t.feature_image(b, feats), lambda: ep2t.normalized_time(b)]
    eager = [f() for f in fns]
    monkeypatch.setattr(ep2t.tensorize, "tracing", lambda: True)
    for i, (f, ref) in enumerate(zip(fns, eager)):
        torch.testing.assert_close(f(), ref, rtol=1e-6, atol=1e-6, msg=f"tensoriser {i}")


def test_static_masked_batch_norm_equals_the_eager_one(monkeypatch):
    x = torch.randn(40, 6)
    mask = torch.rand(40) > 0.3
    for rows in (mask, torch.ones(40, dtype=torch.bool), torch.zeros(40, dtype=torch.bool), mask & (torch.arange(40) == 3)):
        a, b = ep2t.blocks.MaskedBatchNorm(6), ep2t.blocks.MaskedBatchNorm(6)
        ya = a(x, rows)
        monkeypatch.setattr(ep2t.blocks, "tracing", lambda: True)
        yb = b(x, rows)
        monkeypatch.setattr(ep2t.blocks, "tracing", lambda: False)
        torch.testing.assert_close(yb, ya, rtol=1e-5, atol=1e-5)
        for name, buf in a.named_buffers():
            torch.testing.assert_close(dict(b.named_buffers())[name], buf, rtol=1e-6, atol=1e-7, msg=name)


@pytest.mark.parametrize("ops", [True, False], ids=["knn-operators", "static-knn"])
def test_static_ep2t_equals_eager_in_values_gradients_and_running_statistics(monkeypatch, ops):
    """Every traced path run eagerly; ``static-knn``: the searches a torch without
    ``torch.library.custom_op`` traces."""
    import ep2t.traceable

    monkeypatch.setattr(ep2t.traceable, "OPS", ops and ep2t.traceable.OPS)
    b = _batch(1)
    eager = EP2T(_config()).train()
    static = copy.deepcopy(eager)
    out = eager(b)
    out.square().mean().backward()
    for mod in (ep2t.model, ep2t.blocks, ep2t.tensorize, ep2t.attention):  # the static paths, run eagerly
        monkeypatch.setattr(mod, "tracing", lambda: True)
    out2 = static(b)
    out2.square().mean().backward()
    torch.testing.assert_close(out2, out, rtol=1e-5, atol=1e-5)
    for (name, p), q in zip(eager.named_parameters(), static.parameters()):
        torch.testing.assert_close(q.grad, p.grad, rtol=1e-4, atol=1e-6, msg=name)
    for (name, buf), other in zip(eager.named_buffers(), static.buffers()):
        torch.testing.assert_close(other.to(buf.dtype), buf, rtol=1e-5, atol=1e-6, msg=name)


# --------------------------------------------------------------------------------------
# pytree, export, compile
# --------------------------------------------------------------------------------------
def test_event_batch_is_a_pytree():
    from torch.utils import _pytree as pytree

    b = _batch(2)
    leaves, spec = pytree.tree_flatten(b)
    assert len(leaves) == 2 and leaves[0] is b.events and leaves[1] is b.mask
    back = pytree.tree_unflatten(leaves, spec)
    assert isinstance(back, EventBatch) and (back.height, back.width) == (H, W) and torch.equal(back.events, b.events)


def _dynamic_events():
    n = torch.export.Dim("events", min=2, max=1 << 20)
    return [{1: n}, {1: n}]


def test_export_ep2t_with_a_dynamic_event_count_equals_eager():
    model = EP2T(_config()).eval()
    prog = torch.export.export(model, (_batch(3),), dynamic_shapes=(_dynamic_events(),))
    other = _batch(4, sizes=(301, 250))  # another event count than the traced one
    with torch.no_grad():
        torch.testing.assert_close(prog.module()(other), model(other), rtol=1e-5, atol=1e-5)


def test_export_ep2t_injected_into_resnet18_equals_eager():
    torchvision = pytest.importorskip("torchvision")
    net = ep2t.inject(torchvision.models.resnet18(num_classes=4), EP2T(_config())).eval()
    native = torch.randn(2, 3, H, W)
    prog = torch.export.export(net, (native, _batch(5)), dynamic_shapes=(None, _dynamic_events()))
    other = _batch(6, sizes=(90, 222))
    with torch.no_grad():
        torch.testing.assert_close(prog.module()(native, other), net(native, other), rtol=1e-5, atol=1e-5)


def test_compile_fullgraph_inference_equals_eager():
    model = EP2T(_config()).eval()
    b = _batch(7)
    compiled = torch.compile(model, fullgraph=True)  # a graph break would raise
    with torch.no_grad():
        torch.testing.assert_close(compiled(b), model(b), rtol=1e-5, atol=1e-5)


def test_compile_fullgraph_training_equals_eager():
    eager = EP2T(_config()).train()
    compiled_model = copy.deepcopy(eager)
    compiled = torch.compile(compiled_model, fullgraph=True)
    b = _batch(8)
    out = eager(b)
    out.square().mean().backward()
    out2 = compiled(b)
    out2.square().mean().backward()
    torch.testing.assert_close(out2, out, rtol=1e-4, atol=1e-5)
    for (name, p), q in zip(eager.named_parameters(), compiled_model.parameters()):
        torch.testing.assert_close(q.grad, p.grad, rtol=1e-4, atol=1e-6, msg=name)
