"""E-cGAN (Wang et al., CVPR 2019): a pix2pix conditional GAN on event stacks; our own code
following pix2pix's design.

* :class:`UNetGenerator`: ``depth`` x (Conv 4x4 stride 2, BN, LeakyReLU 0.2) with widths
  64-128-256-512-512-... (``base`` scales them), then ``depth`` x (ConvTranspose 4x4 stride 2,
  BN, ReLU) with U-Net skips and dropout 0.5 on the three innermost decoder stages. The paper
  size is ``depth=8`` on 256x256; a 2^depth input size is required (``depth`` adapts crops).
  The output is ``tanh`` mapped to [0, 1] for images, linear for flow. ``norm="instance"``
  is pix2pix at batch size 1 (its default), where batch and instance normalisation coincide
  and test-time statistics are those of the test image, as pix2pix evaluates.
* :class:`PatchDiscriminator`: PatchGAN 64-128-256-512 (70x70 receptive field) on
  ``cat(output, condition)``: a 30x30 logit map on 256x256 inputs (pix2pix's layout; the
  notes' "31x31" counts one more padded row).
* :func:`generator_loss` / :func:`discriminator_loss`: adversarial (BCE with logits) + L1.
"""
from __future__ import annotations

from typing import List

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["UNetGenerator", "PatchDiscriminator", "generator_loss", "discriminator_loss"]


class UNetGenerator(nn.Module):
    """``forward(x [B, C_in, H, W]) -> [B, C_out, H, W]`` with ``H, W`` divisible by ``2**depth``."""

    input_conv = "down.0.0"

    def __init__(self, in_channels: int, out_channels: int, base: int = 64, depth: int = 8, output: str = "image",
                 norm: str = "batch") -> None:
        super().__init__()
        if norm not in ("batch", "instance"):
            raise ValueError("norm must be 'batch' or 'instance' (pix2pix at batch size 1, where the two coincide)")
        Norm = nn.BatchNorm2d if norm == "batch" else (lambda c: nn.InstanceNorm2d(c, affine=True))
        if depth < 4:
            raise ValueError("depth must be >= 4")
        if output not in ("image", "linear"):
            raise ValueError("output must be 'image' ([0, 1]) or 'linear' (flow)")
        widths = [base * min(2 ** i, 8) for i in range(depth)]
        self.down = nn.ModuleList()
        c = in_channels
        for i, w in enumerate(widths):
            layers: List[nn.Module] = [nn.Conv2d(c, w, 4, 2, 1, bias=i == 0 or i == depth - 1)]
            if 0 < i < depth - 1:  # pix2pix: no norm on the outermost and the innermost (1x1) layer
                layers.append(Norm(w))
            layers.append(nn.LeakyReLU(0.2, inplace=False))
            self.down.append(nn.Sequential(*layers))
            c = w
        self.up = nn.ModuleList()
        for i in reversed(range(1, depth)):
            cin = widths[i] if i == depth - 1 else 2 * widths[i]
            layers = [nn.ConvTranspose2d(cin, widths[i - 1], 4, 2, 1, bias=False), Norm(widths[i - 1]), nn.ReLU(inplace=False)]
            if i >= depth - 3:
                layers.append(nn.Dropout(0.5))
            self.up.append(nn.Sequential(*layers))
        self.last = nn.ConvTranspose2d(2 * widths[0], out_channels, 4, 2, 1)
        self.depth, self.output = depth, output

    def forward(self, x: Tensor) -> Tensor:
        m = 2 ** self.depth
        if x.shape[-1] % m or x.shape[-2] % m:
            raise ValueError(f"UNetGenerator(depth={self.depth}) needs H, W divisible by {m}, got {tuple(x.shape[-2:])}")
        skips = []
        for d in self.down:
            x = d(x)
            skips.append(x)
        for i, u in enumerate(self.up):
            x = u(x if i == 0 else torch.cat([x, skips[-1 - i]], 1))
        x = self.last(torch.cat([x, skips[0]], 1))
        return (torch.tanh(x) + 1) / 2 if self.output == "image" else x


class PatchDiscriminator(nn.Module):
    """``forward(output, condition) -> logits [B, 1, h, w]`` (one per overlapping patch)."""

    def __init__(self, in_channels: int, base: int = 64) -> None:
        super().__init__()
        w = [base, 2 * base, 4 * base, 8 * base]
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, w[0], 4, 2, 1), nn.LeakyReLU(0.2),
            nn.Conv2d(w[0], w[1], 4, 2, 1, bias=False), nn.BatchNorm2d(w[1]), nn.LeakyReLU(0.2),
            nn.Conv2d(w[1], w[2], 4, 2, 1, bias=False), nn.BatchNorm2d(w[2]), nn.LeakyReLU(0.2),
            nn.Conv2d(w[2], w[3], 4, 1, 1, bias=False), nn.BatchNorm2d(w[3]), nn.LeakyReLU(0.2),
            nn.Conv2d(w[3], 1, 4, 1, 1))

    def forward(self, output: Tensor, condition: Tensor) -> Tensor:
        return self.net(torch.cat([output, condition], 1))


def generator_loss(d_fake: Tensor, fake: Tensor, target: Tensor, l1_weight: float = 100.0, valid=None) -> Tensor:
    adv = F.binary_cross_entropy_with_logits(d_fake, torch.ones_like(d_fake))
    diff = (fake - target).abs()
    l1 = (diff * valid).sum() / (valid.sum() * diff.shape[1]).clamp_min(1) if valid is not None else diff.mean()
    return adv + l1_weight * l1


def discriminator_loss(d_real: Tensor, d_fake: Tensor) -> Tensor:
    return 0.5 * (F.binary_cross_entropy_with_logits(d_real, torch.ones_like(d_real))
                  + F.binary_cross_entropy_with_logits(d_fake, torch.zeros_like(d_fake)))
