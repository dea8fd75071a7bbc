"""The baselines' native representation in front of ``ep2t.inject`` (paper Sec. 4.3).

A baseline is split into its *native representation* (a module ``EventBatch -> [B, Cn, H, W]``:
count/timestamp images, SBT stacks, voxel grids, EST's learned quantisation) and its
*backbone* (a module taking that grid, plus any extra arguments such as a recurrent state).
:class:`Injected` computes the native grid and hands it, with the events, to the library's
:func:`ep2t.inject` wrapper, the one mechanism that adds EP2T's channels: the backbone's
input convolution (named by its ``input_conv`` attribute) is widened with zero weights, so at
initialisation the injected model computes exactly what the baseline computes; EP2T then
trains jointly with the baseline (the published code trained them apart).

Both variants of an A/B pair hold the backbone at the same parameter names
(``net.backbone.*``), so their shared parameters can be compared one to one.
"""
from __future__ import annotations

from typing import Any, Optional

from torch import Tensor, nn

from ep2t import inject

__all__ = ["Injected"]


class Injected(nn.Module):
    """``backbone(cat(native(events), ep2t(events)), *args)``; ``ep2t=None`` is the plain baseline.

    Args:
        native: ``EventBatch -> [B, Cn, H, W]`` (may have parameters, e.g. EST's kernel MLP).
        backbone: a module whose ``input_conv`` attribute names the conv that takes ``Cn`` channels.
        ep2t: an ``ep2t.EP2T`` (or any ``EventBatch -> [B, Ce, H, W]`` module with ``out_channels``).
        ep2t_events: optional function ``EventBatch -> EventBatch`` choosing the events EP2T
            sees (e.g. a random subset; EP2T's cost grows with the event count).
    """

    def __init__(self, native: nn.Module, backbone: nn.Module, ep2t: Optional[nn.Module] = None, ep2t_events=None) -> None:
        super().__init__()
        if ep2t is not None and not isinstance(getattr(backbone, "input_conv", None), str):
            raise AttributeError(f"{type(backbone).__name__} has no 'input_conv' attribute naming its input convolution")
        self.native = native
        self.net = inject(backbone, ep2t)
        self.ep2t_events = ep2t_events

    def shared_parameters(self):
        """``(name, tensor)`` that the baseline and the + EP2T variant share: the native
        representation's parameters and the backbone's (see ``InjectedNetwork.shared_parameters``)."""
        return [(f"native.{n}", p) for n, p in self.native.named_parameters()] + \
            [(f"backbone.{n}", p) for n, p in self.net.shared_parameters()]

    @property
    def backbone(self) -> nn.Module:
        return self.net.backbone

    @property
    def ep2t(self) -> Optional[nn.Module]:
        return self.net.ep2t

    def _ep2t_batch(self, events, ep2t_events):
        if self.ep2t is None:
            return None
        if ep2t_events is not None:
            return ep2t_events
        return self.ep2t_events(events) if self.ep2t_events is not None else events

    def representation(self, events, ep2t_events=None) -> Tensor:
        """The backbone input ``[B, Cn (+ Ce), H, W]``; ``ep2t_events`` (optional) is the batch
        EP2T sees instead of ``events`` (e.g. a random subset, chosen by the data pipeline)."""
        return self.net.grid(self.native(events), self._ep2t_batch(events, ep2t_events))

    def forward(self, events, *args: Any, ep2t_events=None, **kwargs: Any):
        return self.net(self.native(events), self._ep2t_batch(events, ep2t_events), *args, **kwargs)
