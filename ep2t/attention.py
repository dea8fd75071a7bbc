"""Offset attention (PCT-style) and the Spatio-temporal Separated Attention block (STA).

Offset attention over ``M`` positions with features ``x`` ``[B, C, M]`` and an optional
query source ``q_src`` (cross-attention; default ``x``)::

    q = W_qk q_src,  k = W_qk x,  v = W_v x          (q and k share one projection)
    E[i, j] = q_i . k_j
    S = softmax_j(E)                                   (over keys)
    A[i, j] = S[i, j] / sum_i' S[i', j]                (L1 over queries)
    r_j = sum_i v_i A[i, j]
    out = x + ReLU(W_t (x - r))

Exact memory-efficient form (the fast path): with ``lse_i = logsumexp_j E[i, j]``,
``A[i, j] = softmax_i(E[i, j] - lse_i)``, so two chunked passes (one for ``lse``, one for
the column softmax) give the same result without keeping an ``M x M`` matrix alive for
more than one chunk. PCT adds 1e-9 to the column sum; the log-space form needs no guard,
so neither implementation uses it. PCT's BatchNorm after ``W_t`` is left out, as it is
unused in the published EP2T code (only modules that are used exist).

Positions can be masked (``mask`` ``[B, M]``): masked positions are neither keys nor
queries, and their outputs are zero.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .traceable import tracing


__all__ = ["offset_attention_weights", "OffsetAttention", "STA", "ATTENTION_IMPLS"]

ATTENTION_IMPLS = ("fast", "dense")


def _neg(dtype: torch.dtype) -> float:
    # a finite "minus infinity": exp() of it is exactly 0, and fully masked rows stay
    # finite (uniform) instead of NaN, so gradients never meet NaN
    return torch.finfo(dtype).min / 2


def _attend_dense(q: Tensor, k: Tensor, v: Tensor, mask: Optional[Tensor]) -> Tensor:
    """Reference: the full ``[B, M, M]`` matrix, exactly as written in the module docstring."""
    e = torch.bmm(q.transpose(1, 2), k)  # [B, M_i, M_j]
    if mask is not None:
        e = e.masked_fill(~mask[:, None, :], _neg(e.dtype))  # masked keys
    s = torch.softmax(e, dim=-1)
    if mask is not None:
        s = s * mask[:, :, None].to(s.dtype)  # masked queries
    a = s / s.sum(dim=1, keepdim=True).clamp_min(torch.finfo(s.dtype).tiny)
    out = torch.bmm(v, a)  # [B, C, M_j]
    return out if mask is None else out * mask[:, None, :].to(out.dtype)


def _attend_fast(q: Tensor, k: Tensor, v: Tensor, mask: Optional[Tensor], chunk: int, normalisers: bool = False):
    """Two-pass chunked evaluation of the same quantity; memory O(B * M * chunk).

    ``normalisers=True`` (no mask) also returns ``lse`` ``[B, M_i]`` (over keys) and ``col``
    ``[B, M_j]``, ``col_j = logsumexp_i (E[i, j] - lse_i)``: then ``A = exp(E - lse_i - col_j)``,
    which is what :class:`_LeanAttention`'s backward rebuilds."""
    b, _, m = q.shape
    qt = q.transpose(1, 2)  # [B, M_i, d]
    neg = _neg(q.dtype)
    key_bias = None if mask is None else torch.zeros(b, 1, m, dtype=q.dtype, device=q.device).masked_fill(~mask[:, None, :], neg)
    # pass 1: lse_i over keys j
    lse = []
    for s in range(0, m, chunk):
        e = torch.bmm(qt[:, s : s + chunk], k)  # [B, c, M_j]
        if key_bias is not None:
            e = e + key_bias
        if e.requires_grad:
            lse.append(torch.logsumexp(e, dim=-1))
        else:  # the same, in place: max + log(sum(exp(e - max)))
            mx = e.amax(dim=-1, keepdim=True)
            lse.append((mx + e.sub_(mx).exp_().sum(dim=-1, keepdim=True).log_()).squeeze(-1))
    bias = -torch.cat(lse, 1)
    # pass 2: for each chunk of positions j, softmax over queries i of E[i, j] - lse_i,
    # laid out [j, i] so the reductions run along contiguous memory. The bias rides in
    # the matmul as an extra coordinate (k_j, 1) . (q_i, -lse_i), and the softmax's
    # division is applied to the small [c, C] output instead of the [c, M] weights.
    if mask is not None:
        bias = bias.masked_fill(~mask, neg)
    q_aug = torch.cat([q, bias.unsqueeze(1)], 1)  # [B, d + 1, M_i]
    kt = torch.cat([k, torch.ones_like(k[:, :1])], 1).transpose(1, 2)  # [B, M_j, d + 1]
    vt = v.transpose(1, 2)  # [B, M_i, C]
    out, col = [], []
    for s in range(0, m, chunk):
        e = torch.bmm(kt[:, s : s + chunk], q_aug)  # [B, c, M_i]
        mx = e.amax(dim=-1, keepdim=True)
        if e.requires_grad:
            w = (e - mx).exp()
        else:
            w = e.sub_(mx).exp_()
        total = w.sum(dim=-1, keepdim=True)
        out.append(torch.bmm(w, vt) / total)
        if normalisers:
            col.append((mx + total.log()).squeeze(-1))
    out = torch.cat(out, 1).transpose(1, 2)  # [B, C, M_j]
    if normalisers:
        return out, -bias, torch.cat(col, 1)
    return out if mask is None else out * mask[:, None, :].to(out.dtype)


class _LeanAttention(torch.autograd.Function):
    """``_attend_fast`` (no mask) whose backward keeps only q, k, v, the output and the two
    normalisers (``O(B M (d + C))``), never an ``M x M`` block beyond one chunk of queries.

    With ``S = softmax_j(E)``, ``A = exp(E - lse_i - col_j)``, ``G[i, j] = v_i . dr_j`` and
    ``D_j = dr_j . r_j``: ``dv_i = sum_j A[i, j] dr_j``, ``dF = A (G - D_j)`` (the column
    softmax), ``dE = dF - S sum_j dF[i, j]`` (the row log-sum-exp), ``dq_i = sum_j dE k_j``,
    ``dk_j = sum_i dE q_i``. Every sum over ``j`` stays inside a block of query rows, so one
    pass over query chunks gives all gradients.
    """

    @staticmethod
    def forward(ctx, q: Tensor, k: Tensor, v: Tensor, chunk: int) -> Tensor:
        r, lse, col = _attend_fast(q, k, v, None, chunk, normalisers=True)
        ctx.save_for_backward(q, k, v, r, lse, col)
        ctx.chunk = chunk
        return r

    @staticmethod
    def backward(ctx, dr: Tensor):
        q, k, v, r, lse, col = ctx.saved_tensors
        dr = dr.contiguous()
        d_out = (dr * r).sum(1).unsqueeze(1)  # D_j: [B, 1, M_j]
        dq, dk, dv = torch.empty_like(q), torch.zeros_like(k), torch.empty_like(v)
        col = col.unsqueeze(1)
        m = q.shape[2]
        for s in range(0, m, ctx.chunk):
            sl = slice(s, s + ctx.chunk)
            qc = q[:, :, sl]  # [B, d, c]
            f = torch.bmm(qc.transpose(1, 2), k).sub_(lse[:, sl, None])  # E - lse_i: [B, c, M_j]
            a = (f - col).exp_()
            p = f.exp_()  # S (in place of f)
            g = torch.bmm(v[:, :, sl].transpose(1, 2), dr).sub_(d_out)  # G - D_j
            dv[:, :, sl] = torch.bmm(dr, a.transpose(1, 2))
            d_f = a.mul_(g)  # dF (in place of A)
            d_e = d_f.sub_(p.mul_(d_f.sum(-1, keepdim=True)))  # dF - S sum_j dF
            dq[:, :, sl] = torch.bmm(k, d_e.transpose(1, 2))
            dk.baddbmm_(qc, d_e)
        return dq, dk, dv, None


def _attend_lean(q: Tensor, k: Tensor, v: Tensor, mask: Optional[Tensor], chunk: int) -> Tensor:
    """``_attend_fast``'s values with :class:`_LeanAttention`'s backward. A masked batch is
    attended sample by sample over its valid positions (masked positions are neither keys
    nor queries, so dropping them is the same attention) and scattered back as zeros."""
    with torch.autocast(q.device.type, enabled=False):  # exact arithmetic in one float dtype
        dtype = torch.promote_types(q.dtype, torch.float32)
        q, k, v = q.to(dtype), k.to(dtype), v.to(dtype)
        if mask is None:
            return _LeanAttention.apply(q, k, v, chunk)
        rows = []
        for b in range(q.shape[0]):
            keep = mask[b].nonzero().squeeze(1)
            r = v.new_zeros(v.shape[1:])
            if keep.numel():
                rb = _LeanAttention.apply(q[b : b + 1, :, keep], k[b : b + 1, :, keep], v[b : b + 1, :, keep], chunk)[0]
                r = r.index_copy(1, keep, rb)
            rows.append(r)
        return torch.stack(rows)


def offset_attention_weights(q: Tensor, k: Tensor, mask: Optional[Tensor] = None) -> Tensor:
    """``A`` ``[B, M, M]`` of the module docstring (for inspection and tests)."""
    eye = torch.eye(q.shape[2], dtype=q.dtype, device=q.device).expand(q.shape[0], -1, -1)
    return _attend_dense(q, k, eye, mask)


class OffsetAttention(nn.Module):
    """Offset attention block; ``forward(x [B, C, M], q_src=None, mask=None) -> [B, C, M]``.

    Args:
        channels: ``C``; qk_ratio: ``C / d`` of the shared query/key projection (PCT: 4).
        impl: ``"fast"`` (chunked two-pass) or ``"dense"`` (reference); can be overridden
            per call. chunk: positions per chunk of the fast path.
    """

    def __init__(self, channels: int = 64, qk_ratio: int = 4, chunk: int = 1024) -> None:
        super().__init__()
        self.qk = nn.Conv1d(channels, max(1, channels // qk_ratio), 1, bias=False)
        self.v = nn.Conv1d(channels, channels, 1)
        self.trans = nn.Conv1d(channels, channels, 1)
        self.chunk = chunk
        # fast path with autograd: the lean backward of _LeanAttention (set by EP2T's config)
        self.lean = False

    def forward(self, x: Tensor, q_src: Optional[Tensor] = None, mask: Optional[Tensor] = None, impl: str = "fast") -> Tensor:
        if impl not in ATTENTION_IMPLS:
            raise ValueError(f"impl={impl!r} must be one of {ATTENTION_IMPLS}")
        q = self.qk(x if q_src is None else q_src)
        k = self.qk(x)
        v = self.v(x)
        if impl == "dense":
            r = _attend_dense(q, k, v, mask)
        elif self.lean and torch.is_grad_enabled() and not tracing():
            r = _attend_lean(q, k, v, mask, self.chunk).to(v.dtype)
        else:
            r = _attend_fast(q, k, v, mask, self.chunk)
        out = x + F.relu(self.trans(x - r))
        return out if mask is None else out * mask[:, None, :].to(out.dtype)


class STA(nn.Module):
    """Spatio-temporal Separated Attention (paper Sec. 3.1.2).

    ``forward(f_s, f_t, f_st, mask=None) -> [B, C, M]`` with each input ``[B, C, M]``
    (spatial, temporal, spatio-temporal LA features). With ``separated=True``::

        G = A(f_st), T = A(f_t), S = A(f_s), Tc = A(f_t, q=f_s), Sc = A(f_s, q=f_t)
        R = sigmoid(tanh(T * sigmoid(Tc)) * sigmoid(G) + tanh(S * sigmoid(Sc)) * sigmoid(G))
        out = f_st + R * tanh(G)

    (self-attention per domain, cross-attention between domains, retention gates, merge
    into the spatio-temporal domain; five attention blocks, each with its own weights).
    ``separated=False`` is the ablation "w/o S-T separation in STA": the three feature
    sets are summed and pass one offset attention block.
    """

    def __init__(self, channels: int = 64, separated: bool = True, chunk: int = 1024, qk_ratio: int = 4) -> None:
        super().__init__()
        self.separated = separated
        if separated:
            self.att_st = OffsetAttention(channels, qk_ratio, chunk)
            self.att_t = OffsetAttention(channels, qk_ratio, chunk)
            self.att_s = OffsetAttention(channels, qk_ratio, chunk)
            self.cross_t = OffsetAttention(channels, qk_ratio, chunk)
            self.cross_s = OffsetAttention(channels, qk_ratio, chunk)
        else:
            self.att = OffsetAttention(channels, qk_ratio, chunk)

    @property
    def lean(self) -> bool:
        """Every block's fast path uses the lean attention backward (:class:`_LeanAttention`)."""
        return all(m.lean for m in self.modules() if isinstance(m, OffsetAttention))

    @lean.setter
    def lean(self, on: bool) -> None:
        for m in self.modules():
            if isinstance(m, OffsetAttention):
                m.lean = bool(on)


    def forward(self, f_s: Tensor, f_t: Tensor, f_st: Tensor, mask: Optional[Tensor] = None, impl: str = "fast") -> Tensor:
        if not self.separated:
            return self.att(f_s + f_t + f_st, mask=mask, impl=impl)
        g = self.att_st(f_st, mask=mask, impl=impl)
        t = self.att_t(f_t, mask=mask, impl=impl)
        s = self.att_s(f_s, mask=mask, impl=impl)
        tc = self.cross_t(f_t, q_src=f_s, mask=mask, impl=impl)
        sc = self.cross_s(f_s, q_src=f_t, mask=mask, impl=impl)
        sg = torch.sigmoid(g)
        r = torch.sigmoid(torch.tanh(t * torch.sigmoid(tc)) * sg + torch.tanh(s * torch.sigmoid(sc)) * sg)
        return f_st + r * torch.tanh(g)
