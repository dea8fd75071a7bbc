"""The fast paths of offset attention (see :mod:`ep2t.attention` for the quantity).

With the row softmax ``S = softmax_j(E)`` and the column sums ``c_j = sum_i S[i, j]``, the
offset weights are ``A[i, j] = S[i, j] / c_j``, so ``r_j = (sum_i v_i S[i, j]) / c_j``.
A chunk of query rows holds whole rows of ``E``: one pass over query chunks computes ``S``
chunk by chunk (``torch.softmax``, one fused kernel per row) and one matmul of ``[v; 1]``
with it accumulates the numerators and ``c`` together. Each score is exponentiated once and
no ``M x M`` matrix lives beyond one chunk (:func:`attend_fast`).

Underflow: a key that every query ignores (``E[i, j]`` far below each row's maximum) can
have every ``S[i, j]`` below the smallest normal float, so ``c_j`` is zero or has lost
digits while ``A[:, j] = softmax_i(E[i, j] - lse_i)`` is well defined. Columns with
``c_j < sqrt(tiny)`` are therefore recomputed in log space (one more pass over the query
chunks for ``lse``, then an ``[M, J]`` block for the ``J`` such columns); above that bound
the float entries lost below the normal range change ``c_j`` by less than ``M sqrt(tiny)``
relatively. :func:`attend_log_space` is the earlier two-pass form with no data-dependent
step, which :class:`~ep2t.attention.OffsetAttention` uses while a compiler traces.

:class:`LeanAttention` gives :func:`attend_fast` (no mask) a backward that keeps only
``q``, ``k``, ``v``, the output and per-key normalisers, rebuilding one chunk of ``S`` at a
time. With ``G[i, j] = v_i . dr_j`` and ``D_j = dr_j . r_j``: ``dv_i = sum_j A[i, j] dr_j``,
``dF = A (G - D_j)`` (the column softmax), ``dE = dF - S sum_j dF[i, j]`` (the row softmax),
``dq_i = sum_j dE[i, j] k_j`` and ``dk_j = sum_i dE[i, j] q_i``; every sum over ``j`` stays
inside a chunk of query rows.

``chunk`` counts query rows per step for one sample; a batch of ``B`` takes ``chunk // B``
rows per step, so a step's ``[B, rows, M]`` blocks keep one size (and stay in cache)
whatever the batch.
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

__all__ = ["neg_big", "attend_fast", "attend_log_space", "LeanAttention", "attend_lean"]


def neg_big(dtype: torch.dtype) -> float:
    """A finite "minus infinity": ``exp`` of it is exactly 0, and fully masked rows stay
    finite (uniform) instead of NaN, so gradients never meet NaN."""
    return torch.finfo(dtype).min / 2


def _low_bound(dtype: torch.dtype) -> float:
    """Column sums below this are recomputed in log space (see the module docstring)."""
    return torch.finfo(dtype).tiny ** 0.5


def _key_bias(mask: Optional[Tensor], like: Tensor) -> Optional[Tensor]:
    """``[B, 1, M]``: 0 at valid keys, :func:`neg_big` at masked ones (``None`` without a mask)."""
    if mask is None:
        return None
    b, m = mask.shape
    return torch.zeros(b, 1, m, dtype=like.dtype, device=like.device).masked_fill(~mask[:, None, :], neg_big(like.dtype))


def _rows(chunk: int, q: Tensor) -> int:
    """Query rows per step for the batch of ``q`` ``[B, d, M]`` (module docstring)."""
    return max(1, chunk // max(1, q.shape[0]))


def _row_lse(q: Tensor, k: Tensor, key_bias: Optional[Tensor], chunk: int) -> Tensor:
    """``lse_i = logsumexp_j E[i, j]`` over valid keys, ``[B, M_i]``, chunk by chunk."""
    qt = q.transpose(1, 2)
    chunk = _rows(chunk, q)
    out = []
    for s in range(0, q.shape[2], chunk):
        e = torch.bmm(qt[:, s : s + chunk], k)
        out.append(torch.logsumexp(e if key_bias is None else e + key_bias, dim=-1))
    return torch.cat(out, 1)


def _log_space_columns(q: Tensor, k: Tensor, lse: Tensor, mask: Optional[Tensor], b: int, j: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """Sample ``b``'s exact weights ``A[:, j]`` ``[M_i, J]`` at key columns ``j``, with
    ``F = E - lse_i`` ``[M_i, J]`` and ``col_j = logsumexp_i F[i, j]`` ``[J]``."""
    f = q[b].t() @ k[b][:, j] - lse[b][:, None]
    if mask is not None:
        f = f.masked_fill(~mask[b][:, None], neg_big(f.dtype))  # masked queries take no part
    col = torch.logsumexp(f, 0)
    return (f - col).exp(), f, col


def attend_fast(q: Tensor, k: Tensor, v: Tensor, mask: Optional[Tensor], chunk: int, normalisers: bool = False):
    """``r`` ``[B, C, M]`` from ``q``, ``k`` ``[B, d, M]`` and ``v`` ``[B, C, M]``; memory
    ``O(B M chunk)``. Masked positions are neither keys nor queries; their outputs are zero.

    ``normalisers=True`` (no mask; :class:`LeanAttention`) also returns ``inv_c`` ``[B, M]``
    (``1 / c_j``, 0 at the log-space columns) and ``fix``: ``None``, or ``(low, lse, col)``
    with ``low`` bool ``[B, M]`` the log-space columns, ``lse`` ``[B, M]`` and ``col``
    ``[B, M]`` (``logsumexp_i F[i, j]``, meaningful where ``low``).
    """
    b, cv, m = v.shape
    qt = q.transpose(1, 2)  # [B, M_i, d]
    key_bias = _key_bias(mask, q)
    v_aug = torch.cat([v, torch.ones_like(v[:, :1])], 1)  # [B, C + 1, M_i]: numerators and c_j
    if mask is not None:
        v_aug = v_aug * mask[:, None, :].to(v.dtype)  # masked queries add nothing
    in_place = not (torch.is_grad_enabled() and any(t.requires_grad for t in (q, k, v)))
    acc, rows = None, _rows(chunk, q)
    for s in range(0, m, rows):
        e = torch.bmm(qt[:, s : s + rows], k)  # [B, c, M_j]
        if key_bias is not None:
            e = e.add_(key_bias) if in_place else e + key_bias
        p = torch.softmax(e, dim=-1)  # S, one chunk of query rows
        if acc is None:
            acc = torch.bmm(v_aug[:, :, s : s + rows], p)
        elif in_place:
            acc.baddbmm_(v_aug[:, :, s : s + rows], p)
        else:
            acc = torch.baddbmm(acc, v_aug[:, :, s : s + rows], p)
    col_sum = acc[:, cv]  # c_j: [B, M_j]
    small = col_sum < _low_bound(col_sum.dtype)
    inv_c = torch.where(small, torch.zeros_like(col_sum), 1.0 / torch.where(small, torch.ones_like(col_sum), col_sum))
    low = small if mask is None else small & mask  # masked keys (c_j = 0) stay zero
    out = acc[:, :cv] * inv_c[:, None, :]
    fix = None
    if bool(low.any()):
        lse = _row_lse(q, k, key_bias, chunk)
        col = torch.zeros_like(lse)
        for bi in range(b):
            j = low[bi].nonzero().squeeze(1)
            if j.numel():
                a, _, col_j = _log_space_columns(q, k, lse, mask, bi, j)
                out[bi, :, j] = v[bi] @ a
                col[bi, j] = col_j
        fix = (low, lse, col)
    if normalisers:
        return out, inv_c, fix
    return out if mask is None else out * mask[:, None, :].to(out.dtype)


def attend_log_space(q: Tensor, k: Tensor, v: Tensor, mask: Optional[Tensor], chunk: int) -> Tensor:
    """The same ``r`` in two chunked log-space passes (``lse`` over keys, then the column
    softmax of ``E - lse_i``), with no data-dependent step: the form traced by compilers."""
    b, _, m = q.shape
    neg = neg_big(q.dtype)
    key_bias = _key_bias(mask, q)
    bias = -_row_lse(q, k, key_bias, chunk)  # [B, M_i]
    if mask is not None:
        bias = bias.masked_fill(~mask, neg)
    # the bias rides in the matmul as an extra coordinate (k_j, 1) . (q_i, -lse_i); the layout
    # [j, i] runs the softmax over queries along contiguous memory
    q_aug = torch.cat([q, bias.unsqueeze(1)], 1)  # [B, d + 1, M_i]
    kt = torch.cat([k, torch.ones_like(k[:, :1])], 1).transpose(1, 2)  # [B, M_j, d + 1]
    vt = v.transpose(1, 2)  # [B, M_i, C]
    out, chunk = [], _rows(chunk, q)
    for s in range(0, m, chunk):
        w = torch.softmax(torch.bmm(kt[:, s : s + chunk], q_aug), dim=-1)  # [B, c, M_i]
        out.append(torch.bmm(w, vt))
    out = torch.cat(out, 1).transpose(1, 2)  # [B, C, M_j]
    return out if mask is None else out * mask[:, None, :].to(out.dtype)


class LeanAttention(torch.autograd.Function):
    """:func:`attend_fast` (no mask) whose backward keeps ``O(B M (d + C))`` (module docstring)."""

    @staticmethod
    def forward(ctx, q: Tensor, k: Tensor, v: Tensor, chunk: int) -> Tensor:
        r, inv_c, fix = attend_fast(q, k, v, None, chunk, normalisers=True)
        ctx.save_for_backward(q, k, v, r, inv_c)
        ctx.chunk, ctx.fix = chunk, fix
        return r

    @staticmethod
    def backward(ctx, dr: Tensor):
        q, k, v, r, inv_c = ctx.saved_tensors
        dr = dr.contiguous()
        d_out = (dr * r).sum(1, keepdim=True)  # D_j: [B, 1, M_j]
        dr_aug = torch.cat([dr, d_out], 1)  # [B, C + 1, M_j]
        v_neg = torch.cat([v, -torch.ones_like(v[:, :1])], 1)  # (v_i, -1) . (dr_j, D_j) = G - D_j
        inv_c = inv_c.unsqueeze(1)  # [B, 1, M_j]
        fix = ctx.fix
        lows = None if fix is None else [fix[0][bi].nonzero().squeeze(1) for bi in range(q.shape[0])]
        dq, dk, dv = torch.empty_like(q), torch.zeros_like(k), torch.empty_like(v)
        chunk = _rows(ctx.chunk, q)
        for s in range(0, q.shape[2], chunk):
            sl = slice(s, s + chunk)
            qc = q[:, :, sl]  # [B, d, c]
            e = torch.bmm(qc.transpose(1, 2), k)  # E: [B, c, M_j]
            p = torch.softmax(e, dim=-1)  # S
            a = p * inv_c  # A, but 0 at the log-space columns ...
            if lows is not None:  # ... which take exp(E - lse_i - col_j)
                _, lse, col = fix
                for bi, j in enumerate(lows):
                    if j.numel():
                        a[bi][:, j] = (e[bi][:, j] - lse[bi, sl, None] - col[bi, j]).exp()
            del e
            g = torch.bmm(v_neg[:, :, sl].transpose(1, 2), dr_aug)  # G - D_j
            dv[:, :, sl] = torch.bmm(dr, a.transpose(1, 2))
            d_f = a.mul_(g)  # dF (in place of A)
            d_e = d_f.addcmul_(p, d_f.sum(-1, keepdim=True), value=-1)  # dF - S sum_j dF
            dq[:, :, sl] = torch.bmm(k, d_e.transpose(1, 2))
            dk.baddbmm_(qc, d_e)
        return dq, dk, dv, None


def attend_lean(q: Tensor, k: Tensor, v: Tensor, mask: Optional[Tensor], chunk: int) -> Tensor:
    """:func:`attend_fast`'s values with :class:`LeanAttention`'s backward. A masked batch is
    attended sample by sample over its valid positions (masked positions are neither keys
    nor queries, so dropping them is the same attention) and scattered back as zeros."""
    with torch.autocast(q.device.type, enabled=False):  # exact arithmetic in one float dtype
        dtype = torch.promote_types(q.dtype, torch.float32)
        q, k, v = q.to(dtype), k.to(dtype), v.to(dtype)
        if mask is None:
            return LeanAttention.apply(q, k, v, chunk)
        rows = []
        for b in range(q.shape[0]):
            keep = mask[b].nonzero().squeeze(1)
            r = v.new_zeros(v.shape[1:])
            if keep.numel():
                rb = LeanAttention.apply(q[b : b + 1, :, keep], k[b : b + 1, :, keep], v[b : b + 1, :, keep], chunk)[0]
                r = r.index_copy(1, keep, rb)
            rows.append(r)
        return torch.stack(rows)
