"""Offset attention (PCT-style) and the Spatio-temporal Separated Attention block (STA).

Offset attention over ``M`` positions with features ``x`` ``[B, C, M]`` and an optional
query source ``q_src`` (cross-attention; default ``x``)::

    q = W_qk q_src,  k = W_qk x,  v = W_v x          (q and k share one projection)
    E[i, j] = q_i . k_j
    S = softmax_j(E)                                   (over keys)
    A[i, j] = S[i, j] / sum_i' S[i', j]                (L1 over queries)
    r_j = sum_i v_i A[i, j]
    out = x + ReLU(W_t (x - r))

Memory-efficient forms (:mod:`ep2t.attention_fast`): ``A[i, j] = S[i, j] / c_j`` with
``c_j = sum_i S[i, j]``, so one chunked pass over query rows (each chunk's row softmax, then
``[v; 1] S``) gives ``r`` without keeping an ``M x M`` matrix alive for more than one chunk;
keys whose column sum underflows are recomputed in log space (``A[i, j] =
softmax_i(E[i, j] - lse_i)``, ``lse_i = logsumexp_j E[i, j]``). PCT adds 1e-9 to the column
sum; neither implementation needs that guard, so neither uses it. PCT's BatchNorm after
``W_t`` is left out, as it is unused in the published EP2T code (only modules that are used
exist).

Positions can be masked (``mask`` ``[B, M]``): masked positions are neither keys nor
queries, and their outputs are zero.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .attention_fast import attend_fast, attend_lean, attend_log_space, neg_big
from .traceable import tracing


__all__ = ["offset_attention_weights", "OffsetAttention", "STA", "ATTENTION_IMPLS"]

ATTENTION_IMPLS = ("fast", "dense")


def _attend_dense(q: Tensor, k: Tensor, v: Tensor, mask: Optional[Tensor]) -> Tensor:
    """Reference: the full ``[B, M, M]`` matrix, as written in the module docstring, with the
    L1 normalisation over queries taken in log space (``softmax_i log S[i, j]``), which is
    the same quantity and stays exact for a key whose every ``S[i, j]`` underflows."""
    neg = neg_big(q.dtype)
    e = torch.bmm(q.transpose(1, 2), k)  # [B, M_i, M_j]
    if mask is not None:
        e = e.masked_fill(~mask[:, None, :], neg)  # masked keys
    log_s = torch.log_softmax(e, dim=-1)
    if mask is not None:
        log_s = log_s.masked_fill(~mask[:, :, None], neg)  # masked queries
    a = torch.softmax(log_s, dim=1)
    out = torch.bmm(v, a)  # [B, C, M_j]
    return out if mask is None else out * mask[:, None, :].to(out.dtype)


def offset_attention_weights(q: Tensor, k: Tensor, mask: Optional[Tensor] = None) -> Tensor:
    """``A`` ``[B, M, M]`` of the module docstring (for inspection and tests)."""
    eye = torch.eye(q.shape[2], dtype=q.dtype, device=q.device).expand(q.shape[0], -1, -1)
    return _attend_dense(q, k, eye, mask)


class OffsetAttention(nn.Module):
    """Offset attention block; ``forward(x [B, C, M], q_src=None, mask=None) -> [B, C, M]``.

    Args:
        channels: ``C``; qk_ratio: ``C / d`` of the shared query/key projection (PCT: 4).
        impl: ``"fast"`` (chunked, :mod:`ep2t.attention_fast`) or ``"dense"`` (reference); can be overridden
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
        elif tracing():  # no data-dependent step for the compiler
            r = attend_log_space(q, k, v, mask, self.chunk)
        elif self.lean and torch.is_grad_enabled():
            r = attend_lean(q, k, v, mask, self.chunk).to(v.dtype)
        else:
            r = attend_fast(q, k, v, mask, self.chunk)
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
