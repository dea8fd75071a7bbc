"""The lean training backward: LA's MLP + max (ep2t.lean_mlp) and attention (_LeanAttention)
against plain autograd through the same layers and against finite differences."""
from __future__ import annotations

import pytest
import torch

from ep2t import lean_mlp
from ep2t.attention import _attend_dense
from ep2t.attention_fast import attend_lean as _attend_lean
from ep2t.lean_mlp import _pack_bits, _unpack_bits, mlp_max
from ep2t.model import SharedMLP, _gather_points


def _mlp(widths, seed=0):
    torch.manual_seed(seed)
    mlp = SharedMLP(7, widths).double().train()
    with torch.no_grad():  # negative gammas too: the max of the output is then the min of z
        for bn in mlp.norms:
            bn.weight.uniform_(-1.5, 1.5)
            bn.bias.uniform_(-0.5, 0.5)
    return mlp


def _plain(mlp, feats, centres, idx):
    """The reference: gather, concatenate, the module's own forward, max over K."""
    b, m, k = idx.shape
    nb = _gather_points(feats, idx)
    x = torch.cat([nb[..., :3] - centres[None, :, None, :], nb], -1)
    return mlp(x.reshape(-1, 7), None, pool=k).reshape(b, m, -1)


def _lean(mlp, feats, centres, idx):
    out, stats = mlp_max(feats, centres, idx, [lin.weight for lin in mlp.linears], [bn.weight for bn in mlp.norms],
                         [bn.bias for bn in mlp.norms], mlp.norms[0].eps)
    return out, stats


def _inputs(b=2, n=15, m=5, k=4, seed=0, duplicates=False):
    g = torch.Generator().manual_seed(seed)
    feats = torch.rand(b, n, 4, generator=g, dtype=torch.float64)
    centres = torch.rand(m, 3, generator=g, dtype=torch.float64)
    if duplicates:  # replaced neighbours repeat the nearest event; two events coincide
        idx = torch.randint(0, n, (b, m, k), generator=g)
        idx[:, :, 2:] = idx[:, :, :1]
        feats[:, 1] = feats[:, 0]
    else:
        idx = torch.stack([torch.stack([torch.randperm(n, generator=g)[:k] for _ in range(m)]) for _ in range(b)])
    return feats.requires_grad_(True), centres.requires_grad_(True), idx


@pytest.mark.parametrize("widths", [(5,), (4, 6), (4, 6, 5)])
@pytest.mark.parametrize("duplicates", [False, True])
def test_mlp_max_equals_plain_autograd(widths, duplicates, monkeypatch):
    """Values, the inputs' and every parameter's gradient and the batch statistics equal
    autograd through SharedMLP, over several chunks (3 pairs per chunk), with ties."""
    monkeypatch.setattr(lean_mlp, "ROWS_PER_CHUNK", 12)
    mlp = _mlp(widths)
    feats, centres, idx = _inputs(duplicates=duplicates)
    w = torch.randn(2, 5, widths[-1], dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    grads = []
    for fn in (_plain, lambda *a: _lean(*a)[0]):
        for t in (feats, centres, *mlp.parameters()):
            t.grad = None
        out = fn(mlp, feats, centres, idx)
        (out * w).sum().backward()
        grads.append([out.detach(), feats.grad.clone(), centres.grad.clone(), *(p.grad.clone() for p in mlp.parameters())])
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-10)
    # the batch statistics it returns are those BatchNorm computes (biased variance)
    _, stats = _lean(mlp, feats, centres, idx)
    nb = _gather_points(feats, idx)
    x = torch.cat([nb[..., :3] - centres[None, :, None, :], nb], -1).reshape(-1, 7).detach()
    for lin, bn, (mean, var) in zip(mlp.linears, mlp.norms, stats):
        z = x @ lin.weight.detach().t()
        torch.testing.assert_close(mean, z.mean(0), atol=1e-12, rtol=1e-10)
        torch.testing.assert_close(var, z.var(0, unbiased=False), atol=1e-12, rtol=1e-10)
        x = torch.relu(bn.weight.detach() * (z - mean) / torch.sqrt(var + bn.eps) + bn.bias.detach())


def test_mlp_max_gradcheck(monkeypatch):
    """Finite differences (no ties, so the max is differentiable)."""
    monkeypatch.setattr(lean_mlp, "ROWS_PER_CHUNK", 8)
    mlp = _mlp((3, 4))
    feats, centres, idx = _inputs(b=1, n=9, m=3, k=4, seed=1)
    params = [lin.weight for lin in mlp.linears] + [bn.weight for bn in mlp.norms] + [bn.bias for bn in mlp.norms]

    def f(feats, centres, *p):
        return mlp_max(feats, centres, idx, p[:2], p[2:4], p[4:], 1e-5)[0]

    assert torch.autograd.gradcheck(f, (feats, centres, *params), atol=1e-6, rtol=1e-5)


def test_tie_bits_round_trip():
    g = torch.Generator().manual_seed(0)
    for k in (1, 7, 8, 13, 64):
        b = torch.rand(3, k, 5, generator=g) < 0.3
        packed = _pack_bits(b)
        assert packed.dtype == torch.uint8 and packed.shape == (3, (k + 7) // 8, 5)
        assert torch.equal(_unpack_bits(packed, k, torch.float32).bool(), b)


@pytest.mark.parametrize("masked", [False, True])
def test_lean_attention_equals_dense(masked):
    """Values and q/k/v gradients of the lean attention against the dense reference, with a
    chunk that does not divide M; masked: a sample with masked positions and an all-masked one."""
    g = torch.Generator().manual_seed(0)
    b, d, c, m = 3, 4, 6, 13
    q, k, v = (torch.randn(b, ch, m, generator=g, dtype=torch.float64, requires_grad=True) for ch in (d, d, c))
    mask = None
    if masked:
        mask = torch.rand(b, m, generator=g) > 0.3
        mask[2] = False
    w = torch.randn(b, c, m, generator=g, dtype=torch.float64)
    res = []
    for fn in (lambda: _attend_dense(q, k, v, mask), lambda: _attend_lean(q, k, v, mask, 5)):
        for t in (q, k, v):
            t.grad = None
        out = fn()
        (out * w).sum().backward()
        res.append([out.detach(), q.grad.clone(), k.grad.clone(), v.grad.clone()])
    for a, r in zip(*res):
        torch.testing.assert_close(a, r, atol=1e-12, rtol=1e-10)


def test_lean_attention_gradcheck():
    g = torch.Generator().manual_seed(1)
    q, k, v = (torch.randn(1, ch, 7, generator=g, dtype=torch.float64, requires_grad=True) for ch in (3, 3, 4))
    assert torch.autograd.gradcheck(lambda q, k, v: _attend_lean(q, k, v, None, 3), (q, k, v), atol=1e-6, rtol=1e-5)
