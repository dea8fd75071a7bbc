"""What EP2T computes, checked against answers written out or computed by brute force in numpy.

The fast-vs-dense tests elsewhere prove that two implementations agree; these prove that
the semantics both share are the documented ones (each test kills one plausible mistake:
swapped replacement radii, no replacement, the wrong query source in STA's
cross-attention, inverse distance instead of inverse squared distance in FP, a wrong metric).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from ep2t import EP2T, EP2TConfig, EventBatch
from ep2t.attention import STA, OffsetAttention
from ep2t.model import FeaturePropagation, LocalAggregation
from ep2t.neighbors import CentreGrid, centre_knn


# --------------------------------------------------------------------------------------
# Local Aggregation: the metric and the neighbour replacement
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("impl", ["fast", "dense"])
def test_la_neighbour_replacement_hand_made(impl):
    """One centre at (0.5, 0.5, 0.5), weights (0.8, 0.1), radii: space 0.01, time 0.04.

    event  offset          d_space  d_time  metric 0.8 ds + 0.1 dt  replaced?
    e0     0               0        0       0                      no (the nearest)
    e1     dx = 0.05       0.00125  0       0.001                  no
    e2     dt = 0.15       0        0.0225  0.00225                no  (0.0225 < 0.04)
    e3     dx = 0.15       0.01125  0       0.009                  yes (0.01125 >= 0.01)
    e4     dt = 0.25       0        0.0625  0.00625                yes (0.0625 >= 0.04)
    e5     far corner      -        -       large                  not among the 5
    K = 5 by the metric: e0, e1, e2, e4, e3 -> after replacement by e0: 0, 1, 2, 0, 0.
    (Swapped radii would give 0, 1, 0, 0, 3; no replacement 0, 1, 2, 4, 3.)
    """
    c = torch.tensor([[0.5, 0.5, 0.5]])
    pts = torch.tensor([[0.5, 0.5, 0.5], [0.55, 0.5, 0.5], [0.5, 0.5, 0.65], [0.65, 0.5, 0.5], [0.5, 0.5, 0.75],
                        [0.95, 0.95, 0.05]])[None]
    mask = torch.ones(1, 6, dtype=torch.bool)
    la = LocalAggregation(0.8, 0.1, radius_space=0.01, radius_time=0.04, k=5, channels=(4,))
    assert la.neighbours(pts, mask, c, impl).tolist() == [[[0, 1, 2, 0, 0]]]


@pytest.mark.parametrize("weights", [(0.8, 0.1), (0.1, 0.8), (0.5, 0.5), (2.0, 0.3)])
@pytest.mark.parametrize("impl", ["fast", "dense"])
def test_metric_against_brute_force(weights, impl):
    ws, wt = weights
    g = torch.Generator().manual_seed(3)
    pts = torch.rand(2, 300, 3, generator=g)
    mask = torch.ones(2, 300, dtype=torch.bool)
    mask[1, 250:] = False
    cen = torch.rand(40, 3, generator=g)
    idx, dist, _ = centre_knn(pts, mask, cen, 7, ws, wt, impl=impl)
    p, c = pts.double().numpy(), cen.double().numpy()
    for b in range(2):
        valid = np.flatnonzero(mask[b].numpy())
        d = p[b][valid][None] - c[:, None]                                  # [M, n, 3]
        brute = ws * (d[..., 0] ** 2 + d[..., 1] ** 2) / 2 + wt * d[..., 2] ** 2
        want = valid[np.argsort(brute, axis=1, kind="stable")[:, :7]]
        got = idx[b].numpy()
        # the same neighbours (ties at float32 resolution aside, there are none here)
        assert (np.sort(got, 1) == np.sort(want, 1)).all()
        np.testing.assert_allclose(dist[b].numpy(), np.take_along_axis(brute, np.argsort(brute, 1)[:, :7], 1), rtol=1e-5, atol=1e-7)


# --------------------------------------------------------------------------------------
# STA: offset attention and the composition of its five blocks
# --------------------------------------------------------------------------------------
def _offset_attention_numpy(att: OffsetAttention, x: np.ndarray, q_src: np.ndarray) -> np.ndarray:
    """The module docstring's formula for one sample ``x, q_src [C, M]``, in float64 numpy."""
    wqk = att.qk.weight.detach().double().numpy()[:, :, 0]
    wv, bv = att.v.weight.detach().double().numpy()[:, :, 0], att.v.bias.detach().double().numpy()
    wt, bt = att.trans.weight.detach().double().numpy()[:, :, 0], att.trans.bias.detach().double().numpy()
    q, k, v = wqk @ q_src, wqk @ x, wv @ x + bv[:, None]
    e = q.T @ k                                                   # E[i, j] = q_i . k_j
    s = np.exp(e - e.max(1, keepdims=True))
    s /= s.sum(1, keepdims=True)                                  # softmax over keys j
    a = s / s.sum(0, keepdims=True)                               # L1 over queries i
    r = v @ a                                                     # r_j = sum_i v_i A[i, j]
    return x + np.maximum(wt @ (x - r) + bt[:, None], 0)


@pytest.mark.parametrize("qk_ratio", [4, 1])
def test_offset_attention_against_numpy(qk_ratio):
    torch.manual_seed(1)
    att = OffsetAttention(8, qk_ratio=qk_ratio, chunk=5).double()
    x, q = torch.randn(1, 8, 13, dtype=torch.float64), torch.randn(1, 8, 13, dtype=torch.float64)
    want = _offset_attention_numpy(att, x[0].numpy(), q[0].numpy())
    for impl in ("fast", "dense"):
        np.testing.assert_allclose(att(x, q_src=q, impl=impl)[0].detach().numpy(), want, rtol=1e-9, atol=1e-9)
    assert att.qk.out_channels == 8 // qk_ratio


def test_sta_is_its_documented_composition():
    """G = A_st(f_st), T = A_t(f_t), S = A_s(f_s), Tc = A_ct(f_t, q=f_s), Sc = A_cs(f_s, q=f_t),
    R = sigmoid(tanh(T sigmoid(Tc)) sigmoid(G) + tanh(S sigmoid(Sc)) sigmoid(G)),
    out = f_st + R tanh(G); each block checked against the numpy formula."""
    torch.manual_seed(2)
    sta = STA(6, separated=True, chunk=4).double()
    f_s, f_t, f_st = (torch.randn(1, 6, 11, dtype=torch.float64) for _ in range(3))
    s_, t_, st_ = (f[0].numpy() for f in (f_s, f_t, f_st))
    g = _offset_attention_numpy(sta.att_st, st_, st_)
    t = _offset_attention_numpy(sta.att_t, t_, t_)
    s = _offset_attention_numpy(sta.att_s, s_, s_)
    tc = _offset_attention_numpy(sta.cross_t, t_, s_)      # temporal keys/values, spatial queries
    sc = _offset_attention_numpy(sta.cross_s, s_, t_)      # spatial keys/values, temporal queries
    sig = lambda z: 1 / (1 + np.exp(-z))  # noqa: E731
    r = sig(np.tanh(t * sig(tc)) * sig(g) + np.tanh(s * sig(sc)) * sig(g))
    want = st_ + r * np.tanh(g)
    for impl in ("fast", "dense"):
        np.testing.assert_allclose(sta(f_s, f_t, f_st, impl=impl)[0].detach().numpy(), want, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------------------
# Feature Propagation: inverse squared distance interpolation
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("fp_k", [4, None])
@pytest.mark.parametrize("impl", ["fast", "dense"])
def test_fp_interpolation_against_numpy(fp_k, impl):
    grid = CentreGrid((3, 4, 2))
    fp = FeaturePropagation(grid, 5, (5,), k=fp_k).double()
    g = torch.Generator().manual_seed(4)
    pts = torch.rand(2, 30, 3, generator=g, dtype=torch.float64)
    pts[0, 0] = grid.coords(dtype=torch.float64)[7]              # an event on a centre: the 1e-5 floor
    f = torch.randn(2, 5, grid.num_centres, generator=g, dtype=torch.float64)
    got = fp.interpolate(pts, f, impl=impl).numpy()
    c = grid.coords(dtype=torch.float64).numpy()
    for b in range(2):
        d2 = ((pts[b].numpy()[:, None] - c[None]) ** 2).sum(-1)                 # [N, M]
        near = np.argsort(d2, 1, kind="stable")[:, : (fp_k or grid.num_centres)]
        w = 1.0 / np.maximum(np.take_along_axis(d2, near, 1), 1e-5)            # 1 / d^2
        w /= w.sum(1, keepdims=True)
        want = np.einsum("nk,nkc->nc", w, f[b].numpy().T[near])
        np.testing.assert_allclose(got[b], want, rtol=1e-6, atol=1e-9)


# --------------------------------------------------------------------------------------
# the published code's choices as switches
# --------------------------------------------------------------------------------------
def test_published_code_switches():
    tiny = dict(centres=(3, 3, 2), k=4, la_channels=(4, 8), fp_channels=(8,), head_hidden=8, feature_dim=8)
    ours = EP2T(EP2TConfig(**tiny))
    pub = EP2T(EP2TConfig(**tiny, qk_ratio=1, shared_la_mlp=True, head_last_bn=False))
    assert ours.sta.att_t.qk.out_channels == 2 and pub.sta.att_t.qk.out_channels == 8
    assert len({id(la.mlp) for la in ours.la}) == 3 and len({id(la.mlp) for la in pub.la}) == 1
    assert len(ours.head.norms) == 2 and len(pub.head.norms) == 1 and pub.head.linears[-1].bias is not None
    n_ours = sum(p.numel() for p in ours.parameters())
    n_pub = sum(p.numel() for p in pub.parameters())
    assert n_pub != n_ours
    b = EventBatch.from_samples([np.stack([np.arange(20) % 8, np.arange(20) % 6, np.linspace(0, 0.01, 20),
                                           np.where(np.arange(20) % 2, 1, -1)], 1)], 6, 8)
    for m in (ours, pub):
        out = m.train()(b)
        out.pow(2).mean().backward()
        assert torch.isfinite(out).all()
        m.eval()
        torch.testing.assert_close(m(b, impl="fast"), m(b, impl="dense"), atol=1e-5, rtol=1e-5)
