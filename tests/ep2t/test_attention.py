"""Offset attention: the chunked two-pass path equals the dense reference."""
from __future__ import annotations

import pytest
import torch

from ep2t.attention import STA, OffsetAttention, _attend_dense, _attend_fast, offset_attention_weights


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
