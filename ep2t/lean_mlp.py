"""LA's shared MLP and max over K with a memory-lean backward (``EP2TConfig(recompute=True)``).

One LA branch maps every (centre, neighbour) row, ``R = B M K`` rows of 7 features, through
``L`` layers of Linear (no bias) + BatchNorm (batch statistics) + ReLU, and takes the max over
the ``K`` rows of each centre. Plain autograd keeps every layer's ``[R, C]`` activations for the
backward pass (about 1 GB at the paper's sizes). :func:`mlp_max` keeps only

* the neighbour indices (rows are gathered again from the ``[B, N, 4]`` event features),
* the pre-normalisation output ``z`` of the second-to-last layer (``[R, C_{L-1}]``),
* per layer the batch mean and inverse standard deviation, and per (centre, channel) the
  value that won the max,

and rebuilds everything else chunk by chunk.

Forward: BatchNorm needs each layer's statistics over all rows before the next layer can be
evaluated, so layer ``l``'s statistics take one pass over the rows (layers before it rebuilt
from the gathered inputs). In training BatchNorm is a per-channel affine map
``y = s (z - mu) + beta`` with ``s = gamma / sigma``, so ``max_k ReLU(y_k) = ReLU(y(z*))`` where
``z*`` is the max of ``z`` over ``k`` when ``gamma >= 0`` and the min otherwise (``sigma > 0``):
the last pass keeps it, and which rows reach it, while it gathers the last layer's statistics.

Backward: with ``xhat = (z - mu) / sigma`` over the ``n`` rows,
``dz = s (dy - mean(dy) - xhat mean(dy xhat))``, ``dgamma = sum(dy xhat)``, ``dbeta = sum(dy)``.
The means run over every row, so each layer takes one pass: the last layer's ``dy`` is the
max's gradient at the winning rows (its sums come straight from the winning values), and its pass
gives ``dW_L`` and ``dy_{L-1}`` (stored, with its sums); each earlier pass turns ``dy_l`` into
``dW_l`` and ``dy_{l-1}``; the first also gives the inputs' gradient, scattered back to the
events and the centres. Ties in the max (a replaced neighbour repeats its row) send the
whole gradient to one row where autograd splits it; the rows are identical, so every
parameter and input gradient is the same sum.
"""
from __future__ import annotations

from typing import List, Sequence, Tuple

import torch
from torch import Tensor

__all__ = ["mlp_max", "ROWS_PER_CHUNK"]

ROWS_PER_CHUNK = 8192  # rows per pass step: [rows, 64] float32 temporaries of 2 MB, which stay in cache


class _Moments:
    """Per-channel mean and variance of rows seen chunk by chunk: sums of ``z - shift`` and
    of its square, accumulated in float64, with ``shift`` the first chunk's mean (so the
    variance does not lose digits to a large mean)."""

    def __init__(self) -> None:
        self.n = 0
        self.shift = self.s1 = self.s2 = None

    def add(self, z: Tensor) -> None:
        if self.shift is None:
            self.shift = z[:1024].mean(0)
            self.s1 = torch.zeros(z.shape[1], dtype=torch.float64, device=z.device)
            self.s2 = torch.zeros_like(self.s1)
        d = z - self.shift
        self.s1 += d.sum(0).double()
        self.s2 += d.pow_(2).sum(0).double()
        self.n += z.shape[0]

    def mean_var(self) -> Tuple[Tensor, Tensor]:
        """Mean and biased variance (what BatchNorm normalises with), float64."""
        m1 = self.s1 / self.n
        return self.shift.double() + m1, (self.s2 / self.n - m1 * m1).clamp_min(0)


class _Layers:
    """The MLP's parameters and statistics, and the chunked row operations of both passes."""

    def __init__(self, feats: Tensor, centres: Tensor, idx: Tensor, weights: Sequence[Tensor], eps: float) -> None:
        b, n, _ = feats.shape
        _, m, k = idx.shape
        self.m, self.k = m, k
        self.flat_feats = feats.reshape(b * n, feats.shape[-1])
        # global row indices into flat_feats, one row of K per (sample, centre) pair
        self.idx = (idx + (torch.arange(b, device=idx.device) * n).view(b, 1, 1)).reshape(b * m, k)
        self.centres = centres
        self.weights = list(weights)
        self.eps = eps
        self.pairs = b * m
        self.step = max(1, ROWS_PER_CHUNK // k)  # pairs per chunk
        self.mu: List[Tensor] = []
        self.inv: List[Tensor] = []  # inverse standard deviations
        self.scale: List[Tensor] = []  # gamma * inv
        self.beta: List[Tensor] = []

    def chunks(self):
        for s in range(0, self.pairs, self.step):
            yield s, min(s + self.step, self.pairs)

    def inputs(self, s: int, e: int) -> Tensor:
        """``[(e - s) K, 7]`` rows: dx, dy, dt (from the centre), x, y, t, p."""
        nb = self.flat_feats[self.idx[s:e]]  # [c, K, 4]
        c = self.centres[torch.arange(s, e, device=nb.device) % self.m]  # [c, 3]
        return torch.cat([nb[..., :3] - c[:, None, :], nb], -1).reshape(-1, 7)

    def set_stats(self, mom: _Moments, gamma: Tensor, beta: Tensor) -> None:
        mean, var = mom.mean_var()
        dtype = gamma.dtype
        inv = torch.rsqrt(var + self.eps)
        self.set_constants(mean.to(dtype), inv.to(dtype), (gamma.double() * inv).to(dtype), beta)

    def set_constants(self, mu: Tensor, inv: Tensor, scale: Tensor, beta: Tensor) -> None:
        self.mu.append(mu)
        self.inv.append(inv)
        self.scale.append(scale)
        self.beta.append(beta)

    def act(self, l: int, z: Tensor) -> Tensor:
        """ReLU(BatchNorm_l(z)) as ``(z - mu) scale + beta`` (a new tensor; ``z`` is kept).
        Centring first keeps float32 digits when the variance is tiny (a folded
        ``z scale + shift`` would cancel two large terms)."""
        return torch.addcmul(self.beta[l], z - self.mu[l], self.scale[l]).relu_()

    def chain(self, x: Tensor, layers: int) -> Tensor:
        """The activation of layer ``layers - 1`` from inputs ``x``."""
        a = x
        for l in range(layers):
            a = self.act(l, a @ self.weights[l].t())
        return a

    def bn_grad(self, l: int, dy: Tensor, z: Tensor, s_dy: Tensor, s_dyx: Tensor, n: int) -> Tensor:
        """BatchNorm's input gradient ``scale (dy - mean(dy) - xhat mean(dy xhat))`` from the
        full sums over ``n`` rows, as ``scale dy + (z - mu) b + c`` with per-channel b, c."""
        sc, inv = self.scale[l], self.inv[l]
        return torch.addcmul(-sc * s_dy / n, z - self.mu[l], -sc * inv * s_dyx / n).addcmul_(dy, sc)

    def sums(self, l: int, dy: Tensor, z: Tensor) -> Tuple[Tensor, Tensor]:
        """``(sum dy, sum dy xhat_l)`` over the rows of a chunk."""
        return dy.sum(0), ((z - self.mu[l]) * dy).sum(0) * self.inv[l]


class _MLPMax(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feats, centres, idx, eps, n_layers, *params):
        weights, gammas, betas = params[:n_layers], params[n_layers : 2 * n_layers], params[2 * n_layers :]
        net = _Layers(feats, centres, idx, weights, eps)
        L, k = n_layers, net.k
        rows = net.pairs * k
        stats = []
        z_store = None
        # passes 1 .. L-1: the statistics of layers 1 .. L-1; the last of them keeps z_{L-1}
        for l in range(L - 1):
            mom = _Moments()
            if l == L - 2:
                z_store = feats.new_empty(rows, weights[l].shape[0])
            for s, e in net.chunks():
                z = net.chain(net.inputs(s, e), l) @ weights[l].t()
                mom.add(z)
                if z_store is not None:
                    z_store[s * k : e * k] = z
            net.set_stats(mom, gammas[l], betas[l])
            stats.append(mom.mean_var())
        # last pass: the last layer's statistics, and its max and min over K
        c_out = weights[-1].shape[0]
        mom = _Moments()
        # the sign of BatchNorm's scale gamma / sigma is the sign of gamma, known already:
        # per channel the winner is the max of z (gamma >= 0) or its min
        up = gammas[-1] >= 0
        z_win = feats.new_empty(net.pairs, c_out)
        # which rows reach the winning value, one bit per row: the backward splits the
        # gradient between exactly these rows, whatever rounding a recomputation meets
        winners = torch.empty(net.pairs, (k + 7) // 8, c_out, dtype=torch.uint8, device=feats.device)
        for s, e in net.chunks():
            a = net.act(L - 2, z_store[s * k : e * k]) if L > 1 else net.inputs(s, e)
            z = a @ weights[-1].t()
            mom.add(z)
            zr = z.view(e - s, k, c_out)
            z_win[s:e] = torch.where(up, zr.amax(1), zr.amin(1))
            winners[s:e] = _pack_bits(zr == z_win[s:e].unsqueeze(1))
        net.set_stats(mom, gammas[-1], betas[-1])
        stats.append(mom.mean_var())
        out = net.act(L - 1, z_win)
        ctx.save_for_backward(feats, centres, idx, z_store if z_store is not None else feats.new_empty(0), z_win, winners, out, *params,
                              *net.mu, *net.inv, *net.scale)
        ctx.eps, ctx.n_layers = eps, n_layers
        packed = torch.cat([torch.cat([m, v]) for m, v in stats])
        ctx.mark_non_differentiable(packed)
        return out, packed

    @staticmethod
    def backward(ctx, g_out, _g_stats):
        L = ctx.n_layers
        saved = ctx.saved_tensors
        feats, centres, idx, z_store, z_win, winners, out = saved[:7]
        weights = saved[7 : 7 + L]
        net = _Layers(feats, centres, idx, weights, ctx.eps)
        # the forward's own normalisation constants, so that rebuilt activations are bitwise its
        betas, per_layer = saved[7 + 2 * L : 7 + 3 * L], saved[7 + 3 * L :]
        for l in range(L):
            net.set_constants(*(per_layer[i * L + l] for i in range(3)), betas[l])
        k, n = net.k, net.pairs * net.k
        d_w = [torch.zeros_like(w) for w in weights]
        d_gamma, d_beta = [None] * L, [None] * L
        want_x = ctx.needs_input_grad[0] or ctx.needs_input_grad[1]
        d_feats = torch.zeros_like(net.flat_feats) if want_x else None
        d_centres = torch.zeros_like(centres) if want_x else None

        # the last layer: dy is the max's gradient at the winning rows
        g = g_out * (out > 0)
        s_dy, s_dyx = net.sums(L - 1, g, z_win)
        d_gamma[-1], d_beta[-1] = s_dyx, s_dy
        dy_next = z_store.new_empty(n, weights[-2].shape[0]) if L > 1 else None
        sums_next = None
        for s, e in net.chunks():
            if L > 1:
                z_prev = z_store[s * k : e * k]
                a_prev = net.act(L - 2, z_prev)
            else:
                a_prev = net.inputs(s, e)
            z = a_prev @ weights[-1].t()
            # the max's gradient, split evenly between tied rows as autograd's amax does
            tied = _unpack_bits(winners[s:e], k, g.dtype)
            dy = tied.mul_((g[s:e] / tied.sum(1)).unsqueeze(1)).view_as(z)
            dz = net.bn_grad(L - 1, dy, z, s_dy, s_dyx, n)
            d_w[-1].addmm_(dz.t(), a_prev)
            if L > 1:
                dy_prev = torch.ops.aten.threshold_backward(dz @ weights[-1], a_prev, 0)  # ReLU's gradient
                dy_next[s * k : e * k] = dy_prev
                part = net.sums(L - 2, dy_prev, z_prev)
                sums_next = part if sums_next is None else (sums_next[0] + part[0], sums_next[1] + part[1])
            elif want_x:
                _scatter_inputs(net, s, e, dz @ weights[0], d_feats, d_centres)

        # earlier layers, last to first: dy_l (stored) -> dW_l and dy_{l-1}
        for l in range(L - 2, -1, -1):
            dy_l, (s_dy, s_dyx) = dy_next, sums_next
            d_gamma[l], d_beta[l] = s_dyx, s_dy
            dy_next = z_store.new_empty(n, weights[l - 1].shape[0]) if l else None
            sums_next = None
            for s, e in net.chunks():
                x = net.inputs(s, e)
                if l:
                    a_pp = net.chain(x, l - 1)  # the input of layer l - 1
                    z_prev = a_pp @ weights[l - 1].t()
                    a_prev = net.act(l - 1, z_prev)
                else:
                    a_prev = x
                z = z_store[s * k : e * k] if l == L - 2 else a_prev @ weights[l].t()
                dz = net.bn_grad(l, dy_l[s * k : e * k], z, s_dy, s_dyx, n)
                d_w[l].addmm_(dz.t(), a_prev)
                if l:
                    dy_prev = torch.ops.aten.threshold_backward(dz @ weights[l], a_prev, 0)
                    dy_next[s * k : e * k] = dy_prev
                    part = net.sums(l - 1, dy_prev, z_prev)
                    sums_next = part if sums_next is None else (sums_next[0] + part[0], sums_next[1] + part[1])
                elif want_x:
                    _scatter_inputs(net, s, e, dz @ weights[0], d_feats, d_centres)
            del dy_l
        d_feats = d_feats.view_as(feats) if want_x else None
        return (d_feats, d_centres, None, None, None, *d_w, *d_gamma, *d_beta)


def _pack_bits(b: Tensor) -> Tensor:
    """bool ``[P, K, C]`` -> uint8 ``[P, ceil(K / 8), C]`` (row ``8 i + j`` is bit ``j`` of byte ``i``)."""
    p, k, c = b.shape
    pad = (-k) % 8
    if pad:
        b = torch.cat([b, b.new_zeros(p, pad, c)], 1)
    w = (2 ** torch.arange(8, device=b.device, dtype=torch.uint8)).view(1, 1, 8, 1)
    return (b.view(p, -1, 8, c).to(torch.uint8) * w).sum(2, dtype=torch.uint8)


def _unpack_bits(x: Tensor, k: int, dtype: torch.dtype) -> Tensor:
    """Inverse of :func:`_pack_bits`: a 0/1 mask ``[P, k, C]`` in ``dtype``."""
    p, kb, c = x.shape
    shifts = torch.arange(8, device=x.device, dtype=torch.uint8).view(1, 1, 8, 1)
    return ((x.unsqueeze(2) >> shifts) & 1).view(p, kb * 8, c)[:, :k].to(dtype)


def _scatter_inputs(net: _Layers, s: int, e: int, dx: Tensor, d_feats: Tensor, d_centres: Tensor) -> None:
    """Gradient of the 7 input features of pairs ``s..e`` back to events and centres."""
    k = net.k
    dx = dx.view(e - s, k, 7)
    d_nb = dx[..., 3:].clone()
    d_nb[..., :3] += dx[..., :3]
    d_feats.index_add_(0, net.idx[s:e].reshape(-1), d_nb.reshape(-1, 4))
    d_centres.index_add_(0, torch.arange(s, e, device=dx.device) % net.m, -dx[..., :3].sum(1))


def mlp_max(feats: Tensor, centres: Tensor, idx: Tensor, weights: Sequence[Tensor], gammas: Sequence[Tensor],
            betas: Sequence[Tensor], eps: float) -> Tuple[Tensor, List[Tuple[Tensor, Tensor]]]:
    """Max over K of ``ReLU(BN(Linear(...)))`` on the gathered rows, with a lean backward.

    Args:
        feats: ``[B, N, 4]`` event features (x, y, t, p) of samples with events.
        centres: ``[M, 3]``; idx: int64 ``[B, M, K]`` neighbour indices into ``N``.
        weights: per layer ``[C_l, C_{l-1}]`` (``C_0 = 7``); gammas, betas: ``[C_l]``.
        eps: BatchNorm's epsilon.

    Returns:
        ``[B, M, C_L]`` and, per layer, the batch mean and biased variance (float64 ``[C_l]``)
        for the caller's running statistics. Gradients reach ``feats``, ``centres`` and every
        parameter; they equal plain autograd's through the same layers.
    """
    n_layers = len(weights)
    b, m, _ = idx.shape
    with torch.autocast(feats.device.type, enabled=False):  # exact arithmetic in the parameters' dtype
        out, packed = _MLPMax.apply(feats, centres, idx, eps, n_layers, *weights, *gammas, *betas)
    stats, o = [], 0
    for w in weights:
        c = w.shape[0]
        stats.append((packed[o : o + c], packed[o + c : o + 2 * c]))
        o += 2 * c
    return out.view(b, m, -1), stats
