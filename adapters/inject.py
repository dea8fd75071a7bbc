"""One mechanism to add EP2T to an existing event network (paper Sec. 4.3).

A baseline is split into its *native representation* (a module ``EventBatch -> [B, Cn, H, W]``:
count/timestamp images, SBT stacks, voxel grids, EST's learned quantisation) and its
*backbone* (a module taking that grid, plus any extra arguments such as a recurrent state).
:class:`Injected` feeds ``cat(native(events), ep2t(events))`` to the backbone after widening
the backbone's input convolution by ``ep2t.out_channels``. The new input weights are zero,
so at initialisation the injected model computes exactly what the baseline computes (a
test checks this); from the first step on the new weights and EP2T's own parameters get
gradients and train jointly with the baseline (the published code trained them apart).

Each backbone names its input convolution in ``input_conv`` (a dotted attribute path), so
there is no guessing which convolution sees the input.
"""
from __future__ import annotations

from typing import Any, Optional

import torch
from torch import Tensor, nn

__all__ = ["widen_input_conv", "Injected", "set_submodule"]


def set_submodule(root: nn.Module, path: str, new: nn.Module) -> None:
    parent_path, _, name = path.rpartition(".")
    parent = root.get_submodule(parent_path) if parent_path else root
    setattr(parent, name, new)


def widen_input_conv(conv: nn.Conv2d, extra: int) -> nn.Conv2d:
    """A copy of ``conv`` with ``extra`` more input channels appended; their weights are zero.

    ``conv``: ``nn.Conv2d(C_in -> C_out)``; returns ``nn.Conv2d(C_in + extra -> C_out)`` on the
    same device/dtype whose output on ``cat(x, anything)`` equals ``conv(x)``.
    """
    if not isinstance(conv, nn.Conv2d):
        raise TypeError(f"input_conv must be an nn.Conv2d, got {type(conv).__name__}")
    if conv.groups != 1:
        raise ValueError("widening a grouped input convolution is not supported")
    new = nn.Conv2d(conv.in_channels + extra, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                    conv.dilation, 1, conv.bias is not None, conv.padding_mode,
                    device=conv.weight.device, dtype=conv.weight.dtype)
    with torch.no_grad():
        new.weight.zero_()
        new.weight[:, : conv.in_channels].copy_(conv.weight)
        if conv.bias is not None:
            new.bias.copy_(conv.bias)
    return new


class Injected(nn.Module):
    """``backbone(cat(native(events), ep2t(events)), *args)``; ``ep2t=None`` is the plain baseline.

    Args:
        native: ``EventBatch -> [B, Cn, H, W]`` (may have parameters, e.g. EST's kernel MLP).
        backbone: a module with an ``input_conv`` attribute path whose conv takes ``Cn`` channels.
        ep2t: an ``ep2t.EP2T`` (or any ``EventBatch -> [B, Ce, H, W]`` module with ``out_channels``).
        ep2t_events: optional function ``EventBatch -> EventBatch`` choosing the events EP2T
            sees (e.g. a random subset; EP2T's cost grows with the event count).
    """

    def __init__(self, native: nn.Module, backbone: nn.Module, ep2t: Optional[nn.Module] = None, ep2t_events=None) -> None:
        super().__init__()
        self.native, self.backbone, self.ep2t = native, backbone, ep2t
        self.ep2t_events = ep2t_events
        if ep2t is not None:
            path = getattr(backbone, "input_conv", None)
            if not isinstance(path, str):
                raise AttributeError(f"{type(backbone).__name__} has no 'input_conv' attribute naming its input convolution")
            set_submodule(backbone, path, widen_input_conv(backbone.get_submodule(path), int(ep2t.out_channels)))

    def representation(self, events, ep2t_events=None) -> Tensor:
        """The backbone input ``[B, Cn (+ Ce), H, W]``; ``ep2t_events`` (optional) is the batch
        EP2T sees instead of ``events`` (e.g. a random subset, chosen by the data pipeline)."""
        x = self.native(events)
        if self.ep2t is None:
            return x
        ev = ep2t_events if ep2t_events is not None else (self.ep2t_events(events) if self.ep2t_events is not None else events)
        e = self.ep2t(ev)
        if e.shape[-2:] != x.shape[-2:]:
            raise ValueError(f"EP2T grid {tuple(e.shape[-2:])} and native grid {tuple(x.shape[-2:])} differ; give both the same sensor size")
        return torch.cat([x, e.to(x.dtype)], 1)

    def forward(self, events, *args: Any, ep2t_events=None, **kwargs: Any):
        return self.backbone(self.representation(events, ep2t_events), *args, **kwargs)
