"""Offset attention: the chunked two-pass path equals the dense reference."""
from __future__ import annotations

import pytest
import torch

from ep2t.attention import STA, OffsetAttention, _attend_dense, offset_attention_weights
from ep2t.attention_fast import attend_fast as _attend_fast
from ep2t.attention_fast import attend_lean


@pytest.mark.parametrize("m, chunk", [(37, 8), (64, 64), (50, 128)])
@pytest.mark.parametrize("masked", [False, True])
def test_fast_equals_dense(m, chunk, masked):
    g = torch.Generator().manual_seed(m)
    q = torch.randn(2, 4, m, generator=g, dtype=torch.float64, requires_grad=True)
    k = torch.randn(2, 4, m, generator=g, dtype=torch.float64, requires_grad=True)
    v = torch.randn(2, 6, m, generator=g, dtype=torch.float64, requires_grad=True)
    mask = None
    if masked:
        mask = torch.ones(2, m, dtype=torch.bool)
        mask[0, m // 2 :] = False
        mask[1, :3] = False
    a = _attend_fast(q, k, v, mask, chunk)
    b = _attend_dense(q, k, v, mask)
    torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
    w = torch.randn_like(a)
    ga = torch.autograd.grad((a * w).sum(), (q, k, v))
    gb = torch.autograd.grad((b * w).sum(), (q, k, v))
    for x, y in zip(ga, gb):
        torch.testing.assert_close(x, y, atol=1e-10, rtol=1e-10)
    if masked:
        assert (a[0, :, m // 2 :] == 0).all()


def test_weights_normalise_over_queries():
    q, k = torch.randn(1, 4, 20), torch.randn(1, 4, 20)
    a = offset_attention_weights(q, k)
    torch.testing.assert_close(a.sum(1), torch.ones(1, 20))  # L1 over queries i


def test_offset_attention_and_sta_impls_agree():
    torch.manual_seed(0)
    x = [torch.randn(2, 8, 30) for _ in range(3)]
    att = OffsetAttention(8, chunk=7)
    torch.testing.assert_close(att(x[0], impl="fast"), att(x[0], impl="dense"), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(att(x[0], q_src=x[1], impl="fast"), att(x[0], q_src=x[1], impl="dense"), atol=1e-5, rtol=1e-5)
    for sep in (True, False):
        sta = STA(8, separated=sep, chunk=7)
        torch.testing.assert_close(sta(*x, impl="fast"), sta(*x, impl="dense"), atol=1e-5, rtol=1e-5)
        assert sum(1 for m in sta.modules() if isinstance(m, OffsetAttention)) == (5 if sep else 1)
    with pytest.raises(ValueError, match="impl"):
        att(x[0], impl="flash")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("masked", [False, True])
def test_keys_every_query_ignores_are_recomputed_in_log_space(dtype, masked):
    """Keys 0 and 3 score far below every row's maximum (by 60 q_0 in float32, 1000 q_0 in
    float64): every S[i, j] of theirs lies below sqrt(tiny) (or underflows to 0), but
    A[:, j] = softmax_i(E[i, j] - lse_i) is well defined. The fast path (values and
    gradients) and the lean backward agree with the dense reference evaluated in float64 on
    the same inputs, as closely as the dense reference itself does in the tested dtype
    plus the rounding of scores of that size (an ulp of 4e-6 at 60 in float32)."""
    g = torch.Generator().manual_seed(3)
    m = 11
    q = torch.randn(2, 3, m, generator=g, dtype=torch.float64)
    k = torch.randn(2, 3, m, generator=g, dtype=torch.float64)
    q[:, 0] = q[:, 0].abs() + 1
    scale = 60.0 if dtype == torch.float32 else 1000.0
    k[:, 0, [0, 3]] = -scale
    v = torch.randn(2, 4, m, generator=g, dtype=torch.float64)
    w = torch.randn(2, 4, m, generator=g, dtype=torch.float64)
    mask = None
    if masked:
        mask = torch.ones(2, m, dtype=torch.bool)
        mask[1, -3:] = False
    with torch.no_grad():
        assert _attend_fast(q.to(dtype), k.to(dtype), v.to(dtype), None, 4, normalisers=True)[2] is not None

    def run(fn, dt):
        x = [t.to(dt).requires_grad_() for t in (q, k, v)]
        out = fn(*x, mask, 4) if fn is not _attend_dense else fn(*x, mask)
        grads = torch.autograd.grad((out * w.to(dt)).sum(), x)
        return [t.double() for t in (out, *grads)]

    exact = run(_attend_dense, torch.float64)
    assert exact[0][:, :, [0, 3]].abs().amax() > 0.1  # a real output, not the underflowed zero
    floor = [(a - e).abs().amax().item() for a, e in zip(run(_attend_dense, dtype), exact)]
    for fn in (_attend_fast, attend_lean):
        for a, e, f in zip(run(fn, dtype), exact, floor):
            assert (a - e).abs().amax().item() <= 4 * f + 16 * scale * torch.finfo(dtype).eps * e.abs().amax().item()
        with torch.no_grad():
            out = fn(q.to(dtype), k.to(dtype), v.to(dtype), mask, 4).double()
        assert (out - exact[0]).abs().amax().item() <= 4 * floor[0] + 16 * scale * torch.finfo(dtype).eps
