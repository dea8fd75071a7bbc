"""EP2T's building blocks: BatchNorm over valid rows only, and the shared MLP of Local
Aggregation, Feature Propagation and the head."""
from __future__ import annotations

from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .traceable import tracing

__all__ = ["MaskedBatchNorm", "SharedMLP"]


class MaskedBatchNorm(nn.BatchNorm1d):
    """BatchNorm over rows ``[R, C]`` whose statistics use only rows where ``mask``.

    In training mode with fewer than two valid rows the running statistics are used
    (a batch statistic of one value is undefined). Masked rows come out as zero.
    """

    def forward(self, x: Tensor, mask: Optional[Tensor] = None) -> Tensor:  # type: ignore[override]
        if mask is not None and tracing():
            return self._forward_static(x, mask)
        if mask is None or bool(mask.all()):
            if self.training and x.shape[0] < 2:
                return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
            return super().forward(x)
        out = torch.zeros_like(x)
        xv = x[mask]
        train = self.training and xv.shape[0] >= 2
        out[mask] = F.batch_norm(xv, self.running_mean, self.running_var, self.weight, self.bias, train, self.momentum, self.eps)
        return out

    def _forward_static(self, x: Tensor, mask: Tensor) -> Tensor:
        """:meth:`forward` without host syncs or data-dependent shapes (for compilers):
        statistics as mask-weighted sums, the "fewer than two rows" rule as a ``where``."""
        w = mask.to(x.dtype).unsqueeze(1)  # [R, 1]
        if self.training and self.track_running_stats and self.momentum is None:
            raise ValueError("MaskedBatchNorm: momentum=None (a cumulative average) cannot be compiled; set a momentum")
        if not self.training:
            y = F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
            return y * w
        rows = w.sum()
        mean = (x * w).sum(0) / rows.clamp_min(1)
        var = ((x - mean) ** 2 * w).sum(0) / rows.clamp_min(1)
        enough = rows >= 2
        use_mean = torch.where(enough, mean, self.running_mean.to(x.dtype))
        use_var = torch.where(enough, var, self.running_var.to(x.dtype))
        y = (x - use_mean) * torch.rsqrt(use_var + self.eps)
        if self.affine:
            y = y * self.weight + self.bias
        if self.track_running_stats:
            with torch.no_grad():
                f = self.momentum
                unbiased = var * rows / (rows - 1).clamp_min(1)
                new_mean = self.running_mean * (1 - f) + mean.detach().to(self.running_mean.dtype) * f
                new_var = self.running_var * (1 - f) + unbiased.detach().to(self.running_var.dtype) * f
                self.running_mean.copy_(torch.where(enough, new_mean, self.running_mean))
                self.running_var.copy_(torch.where(enough, new_var, self.running_var))
                # eager counts a batch only when every row is valid (nn.BatchNorm1d's own path)
                self.num_batches_tracked.add_((mask.all() & enough).to(self.num_batches_tracked.dtype))
        return y * w

    @torch.no_grad()
    def update_running(self, mean: Tensor, var: Tensor, rows: int, count_batch: bool) -> None:
        """Running statistics from a batch's ``mean`` and biased ``var`` over ``rows`` rows, as
        ``forward`` updates them in training (unbiased variance; ``count_batch``: the batch
        counter moves too, as it does when every row is valid)."""
        if count_batch:
            self.num_batches_tracked += 1
        f = self.momentum
        self.running_mean.mul_(1 - f).add_(mean.to(self.running_mean.dtype), alpha=f)
        self.running_var.mul_(1 - f).add_((var * (rows / (rows - 1))).to(self.running_var.dtype), alpha=f)


class SharedMLP(nn.Module):
    """Linear + MaskedBatchNorm + ReLU per layer on rows ``[R, C_in] -> [R, C_out]``
    (a 1x1 convolution over points, written as a matmul). ``last_norm=False``: the last
    layer is a plain biased Linear, without BatchNorm."""

    def __init__(self, c_in: int, widths: Sequence[int], last_act: bool = True, last_norm: bool = True) -> None:
        super().__init__()
        self.linears = nn.ModuleList()
        self.norms = nn.ModuleList()
        c = c_in
        for i, w in enumerate(widths):
            plain = i == len(widths) - 1 and not last_norm
            self.linears.append(nn.Linear(c, w, bias=plain))
            if not plain:
                self.norms.append(MaskedBatchNorm(w))
            c = w
        self.last_act, self.last_norm = last_act, last_norm

    def _affine(self, i: int, x: Tensor, mask: Optional[Tensor], bias: bool = True) -> Tensor:
        lin = self.linears[i]
        if i == len(self.linears) - 1 and not self.last_norm:
            return lin(x) if bias else x @ lin.weight.t()
        bn = self.norms[i]
        if self.training:
            return bn(lin(x), mask)
        # inference: BatchNorm is an affine map; fold it into the matmul (a separate BN
        # pass over [rows, C] costs as much as the matmul itself)
        scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
        w = lin.weight * scale[:, None]
        if not bias:
            return x @ w.t()
        return F.linear(x, w, bn.bias - bn.running_mean * scale)

    def _bias(self, i: int) -> Tensor:
        if i == len(self.linears) - 1 and not self.last_norm:
            return self.linears[i].bias
        bn = self.norms[i]
        return bn.bias - bn.running_mean * bn.weight * torch.rsqrt(bn.running_var + bn.eps)

    def _act(self, x: Tensor) -> Tensor:
        return F.relu_(x) if not x.requires_grad else F.relu(x)

    def forward(self, x: Tensor, mask: Optional[Tensor] = None, pool: Optional[int] = None) -> Tensor:
        """``[R, C_in] -> [R, C_out]``; with ``pool=K`` rows come in groups of ``K`` and the
        output is their max, ``[R / K, C_out]`` (in inference the last layer's bias and
        ReLU, both monotone, are applied after the max, on K times fewer rows)."""
        n = len(self.linears)
        for i in range(n - 1):
            x = self._act(self._affine(i, x, mask))
        act = self.last_act
        if pool is None:
            x = self._affine(n - 1, x, mask)
            return self._act(x) if act else x
        if self.training or not act:
            x = self._affine(n - 1, x, mask)
            x = self._act(x) if act else x
            return x.reshape(-1, pool, x.shape[-1]).amax(1)
        x = self._affine(n - 1, x, mask, bias=False)
        x = x.reshape(-1, pool, x.shape[-1]).amax(1) + self._bias(n - 1)
        return self._act(x)
