"""BTEB ("Back to Event Basics", Paredes-Valles & de Croon, CVPR 2021): self-supervised
optical flow and event-to-image reconstruction; our own code following the paper's losses.

* Flow: an EV-FlowNet-style network (:class:`adapters.evflownet.EVFlowNet`) on 5-bin voxel
  grids, trained by contrast maximisation (:func:`contrast_loss`: events are warped to the
  window start and to its end by the per-pixel flow; the per-polarity images of average
  normalised timestamps should be small, i.e. sharp, normalised by the active pixels) plus
  Charbonnier smoothness.
* Reconstruction: :class:`RecurrentReconstruction`, a FireNet-style light recurrent network
  (head conv, ConvGRU, residual block, ConvGRU, residual block, 1x1 prediction of log
  intensity), trained with the flow network frozen by :func:`reconstruction_loss`:
  event-based photometric constancy (the linearised event generation model:
  ``C * E(x) ~ -grad L(x) . u(x)``, an L1 residual in the paper, or its square), total
  variation (weight 0.1 in the paper) and temporal consistency (``L_k(x) ~ L_{k-1}(x -
  u_k(x))``, weight 0.05), unrolled over consecutive windows.

The reconstruction is known up to an offset and a positive scale (a self-supervised method sees
only brightness *changes*; their polarity fixes the sign). ``tasks.experiments.generalisation.reconstruction``
therefore evaluates it after a per-frame least-squares affine fit to the frame with its scale held
``>= 0``, applied to its mean-image reference too;
:func:`normalise_image` (1st/99th percentiles to [0, 1]) is the GT-free alternative for display.
"""
from __future__ import annotations

from typing import List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ep2t import EventBatch
from ep2t.tensorize import count_image, normalized_time

from adapters.evflownet import charbonnier, smoothness_loss, warp

__all__ = ["ConvGRU", "RecurrentReconstruction", "contrast_loss", "reconstruction_loss", "normalise_image", "flow_at_events"]


class ConvGRU(nn.Module):
    def __init__(self, cin: int, hidden: int, kernel: int = 3) -> None:
        super().__init__()
        self.gates = nn.Conv2d(cin + hidden, 2 * hidden, kernel, padding=kernel // 2)
        self.cand = nn.Conv2d(cin + hidden, hidden, kernel, padding=kernel // 2)
        self.hidden = hidden

    def forward(self, x: Tensor, h: Optional[Tensor]) -> Tensor:
        if h is None:
            h = x.new_zeros(x.shape[0], self.hidden, *x.shape[-2:])
        z, r = torch.sigmoid(self.gates(torch.cat([x, h], 1))).chunk(2, 1)
        c = torch.tanh(self.cand(torch.cat([x, r * h], 1)))
        return (1 - z) * h + z * c


class _Res(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.a, self.b = nn.Conv2d(c, c, 3, padding=1), nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(x + self.b(F.relu(self.a(x))))


class RecurrentReconstruction(nn.Module):
    """``forward(x [B, C_in, H, W], state) -> (log intensity [B, 1, H, W], new state)``; ``state=None`` starts a sequence."""

    input_conv = "head"

    def __init__(self, in_channels: int = 5, base: int = 16) -> None:
        super().__init__()
        self.head = nn.Conv2d(in_channels, base, 3, padding=1)
        self.g1, self.r1 = ConvGRU(base, base), _Res(base)
        self.g2, self.r2 = ConvGRU(base, base), _Res(base)
        self.pred = nn.Conv2d(base, 1, 1)

    def forward(self, x: Tensor, state: Optional[Tuple[Tensor, Tensor]] = None) -> Tuple[Tensor, Tuple[Tensor, Tensor]]:
        h1, h2 = state if state is not None else (None, None)
        x = F.relu(self.head(x))
        h1 = self.g1(x, h1)
        x = self.r1(h1)
        h2 = self.g2(x, h2)
        x = self.r2(h2)
        return self.pred(x), (h1, h2)


def flow_at_events(flow: Tensor, batch: EventBatch) -> Tensor:
    """Per-event flow ``[B, N, 2]`` read at each event's pixel from ``flow [B, 2, H, W]``."""
    b, _, h, w = flow.shape
    idx = (batch.y.long().clamp(0, h - 1) * w + batch.x.long().clamp(0, w - 1))  # [B, N]
    f = flow.flatten(2).gather(2, idx[:, None].expand(b, 2, -1))  # [B, 2, N]
    return f.transpose(1, 2)


def _splat(x: Tensor, y: Tensor, weight: Tensor, plane: Tensor, h: int, w: int, planes: int) -> Tensor:
    """Bilinear splat of ``weight`` at float positions into ``[B, planes, H, W]`` (out-of-image shares dropped)."""
    b, n = x.shape
    x0, y0 = x.floor(), y.floor()
    out = x.new_zeros(b * planes * h * w)
    base = (torch.arange(b, device=x.device)[:, None] * planes + plane) * (h * w)
    for dx in (0, 1):
        for dy in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            k = (1 - (x - xi).abs()) * (1 - (y - yi).abs()) * weight
            ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
            idx = base + (yi.clamp(0, h - 1) * w + xi.clamp(0, w - 1)).long()
            out = out.index_add(0, idx.flatten(), (k * ok).flatten())
    return out.view(b, planes, h, w)


CONTRAST_NORMS = ("active", "unwarped")  # contrast_loss's ``normalise``


def contrast_loss(flow: Tensor, batch: EventBatch, smooth_weight: float = 0.1, dequantise: bool = True,
                  normalise: str = "active") -> Tensor:
    """Average-timestamp contrast-maximisation loss for ``flow [B, 2, H, W]`` (pixels over the window).

    For reference times 0 and 1 (window start / end) events move by ``(t_ref - tn) * u``;
    per polarity, the image of average weights ``sum(k * w) / sum(k)`` (``w`` = tn toward
    the end, 1 - tn toward the start) is squared and summed, divided per sample by
    (``normalise``) ``"active"``: the number of pixels the *warped* events reach (as in
    Hagenaars et al. 2021), or ``"unwarped"``: the number of pixels the events occupy before
    warping, a constant of the window. With ``"active"`` a flow that spreads the events over
    more pixels enlarges the divisor, so it can pay even across the motion; with
    ``"unwarped"`` only the sum itself (Zhu et al. 2019's loss) depends on the flow, and the
    divisor keeps windows of different event counts on one scale.

    ``dequantise``: each event is placed uniformly at random inside its pixel (torch's
    global RNG) before warping. Event coordinates are integers, so with bilinear voting zero
    flow stacks every event exactly on a pixel centre and beats any sub-pixel flow: the loss
    then has a spurious minimum at zero with walls at +-0.5 px, and training drifts to the
    reversed flow (measured on the synthetic flow data). Jitter removes that lattice bias.
    """
    if normalise not in CONTRAST_NORMS:
        raise ValueError(f"normalise={normalise!r}: one of {', '.join(CONTRAST_NORMS)}")
    h, w = flow.shape[-2:]
    tn = normalized_time(batch)
    m = batch.mask.to(flow.dtype)
    u = flow_at_events(flow, batch)
    plane = (batch.p > 0).long()
    x, y = batch.x, batch.y
    fixed = None
    if normalise == "unwarped":  # pixels (per polarity plane) holding an event, at the events' own coordinates
        fixed = (_splat(x.round(), y.round(), m, plane, h, w, 2) > 1e-3).to(flow.dtype).sum((1, 2, 3)).clamp_min(1)
    if dequantise:
        x = x + torch.rand_like(x) - 0.5
        y = y + torch.rand_like(y) - 0.5
    total = flow.new_zeros(())
    for t_ref, wt in ((1.0, tn), (0.0, 1 - tn)):
        xs = x + (t_ref - tn) * u[..., 0]
        ys = y + (t_ref - tn) * u[..., 1]
        k = _splat(xs, ys, m, plane, h, w, 2)
        kt = _splat(xs, ys, m * wt, plane, h, w, 2)
        avg = kt / (k + 1e-9)
        active = (k > 1e-3).to(flow.dtype).sum((1, 2, 3)).clamp_min(1) if fixed is None else fixed
        total = total + ((avg ** 2).sum((1, 2, 3)) / active).mean()
    return total + smooth_weight * smoothness_loss(flow)


def _grad(img: Tensor) -> Tuple[Tensor, Tensor]:
    gx = F.pad(img[..., :, 2:] - img[..., :, :-2], (1, 1, 0, 0)) / 2
    gy = F.pad(img[..., 2:, :] - img[..., :-2, :], (0, 0, 1, 1)) / 2
    return gx, gy


PHOTOMETRIC_NORMS = ("l1", "l2")


def reconstruction_loss(recs: List[Tensor], flows: List[Tensor], events: List[EventBatch], contrast: float = 0.2,
                        tv_weight: float = 0.1, tc_weight: float = 0.05, photometric: str = "l1") -> Tensor:
    """BTEB's loss over an unrolled sequence: ``recs[k]`` ``[B, 1, H, W]`` log intensity at the end
    of window ``k``, ``flows[k]`` its flow (pixels over the window), ``events[k]`` its events.

    ``photometric``: the norm of the photometric-constancy residual, ``"l1"`` (the paper's) or
    ``"l2"`` (its mean square). Where a window holds well under one event per pixel, the
    per-pixel change ``C E`` is zero at most pixels, and an L1 residual is smallest for an image
    without gradients (its minimiser is the median, zero); the squared residual's is a scaled
    regression of ``C E`` on ``-grad L . u``, which a textured image lowers."""
    if photometric not in PHOTOMETRIC_NORMS:
        raise ValueError(f"photometric={photometric!r}: one of {', '.join(PHOTOMETRIC_NORMS)}")
    total = recs[0].new_zeros(())
    for k, (rec, flow, ev) in enumerate(zip(recs, flows, events)):
        c = count_image(ev)
        e = (c[:, 1:2] - c[:, 0:1]) * contrast  # signed log-brightness change per pixel
        gx, gy = _grad(rec)
        r = e + gx * flow[:, :1] + gy * flow[:, 1:]
        total = total + (r.abs().mean() if photometric == "l1" else r.square().mean())
        total = total + tv_weight * (gx.abs().mean() + gy.abs().mean())
        if k > 0:
            total = total + tc_weight * charbonnier(rec - warp(recs[k - 1], -flow)).mean()
    return total / len(recs)


def normalise_image(x: Tensor, lo: float = 0.01, hi: float = 0.99) -> Tensor:
    """Per image ``[B, 1, H, W]``: map the ``lo``/``hi`` quantiles to 0/1 and clamp."""
    flat = x.flatten(1)
    q = torch.quantile(flat.float(), torch.tensor([lo, hi], device=x.device), dim=1)  # [2, B]
    a, b = q[0][:, None, None, None], q[1][:, None, None, None]
    return ((x - a) / (b - a).clamp_min(1e-6)).clamp(0, 1)
