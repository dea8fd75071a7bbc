"""Add EP2T's grid to an existing network as extra input channels (paper Sec. 4.3).

:func:`inject` widens the network's input convolution by ``ep2t.out_channels`` input
channels whose weights are zero, and returns a module whose ``forward(native, events)`` is
``backbone(cat(native, ep2t(events)))``. At initialisation it computes exactly what the
backbone computes on ``native`` alone, so an A/B comparison starts from the same function.

**Why EP2T's gradients are zero on the first step.** The new input weights ``W_e`` start at
zero, and EP2T's output ``E`` reaches the loss only through ``W_e * E``: the gradient with
respect to EP2T's parameters is proportional to ``W_e``, hence exactly zero on step 1. The
gradient with respect to ``W_e`` itself is proportional to ``E``, which is not zero, so the
first optimiser step makes ``W_e`` non-zero and EP2T receives gradients from step 2 on. This
is the price of an identical start; it is expected, not a bug.

Example (a torchvision ResNet whose native input is a 2-channel count image)::

    net = torchvision.models.resnet18(num_classes=10)
    net.conv1 = nn.Conv2d(2, 64, 7, 2, 3, bias=False)        # the native input: 2 channels
    model = ep2t.inject(net, ep2t.EP2T(ep2t.EP2TConfig(centres=(8, 8, 2), k=16)))
    logits = model(ep2t.count_image(batch), batch)            # [B, 10]
"""
from __future__ import annotations

import copy
from typing import Any, Optional

import torch
from torch import Tensor, nn

from .events import EventBatch

__all__ = ["inject", "InjectedNetwork", "widen_input_conv", "find_input_conv"]


def widen_input_conv(conv: nn.Conv2d, extra: int) -> nn.Conv2d:
    """A copy of ``conv`` with ``extra`` more input channels appended; their weights are zero.

    ``conv``: an ``nn.Conv2d(C_in -> C_out)`` or a subclass (its class, attributes and own
    ``forward`` are kept: the module is copied and only its weight widened); returns the same
    kind of module with ``C_in + extra`` inputs, on the same device and dtype, whose output on
    ``cat(x, anything)`` equals ``conv(x)``. A subclass whose output the zero channels change
    (weight standardisation over the input channels, say) is refused with its name: checked on
    a probe input from a private generator, so no global random number is drawn.
    """
    if not isinstance(conv, nn.Conv2d):
        raise TypeError(f"input_conv must name an nn.Conv2d, got {type(conv).__name__}")
    if getattr(conv, "ep2t_extra_channels", 0):
        raise ValueError(f"this {type(conv).__name__} was already widened for EP2T ({conv.ep2t_extra_channels} channels): "
                         "inject EP2T into a fresh backbone, or replace the EP2T of the InjectedNetwork")
    if conv.groups != 1:
        raise ValueError("widening a grouped input convolution is not supported; name an ungrouped conv as input_conv")
    if getattr(conv, "parametrizations", None) is not None or not isinstance(conv._parameters.get("weight"), nn.Parameter):
        raise TypeError(f"{type(conv).__name__}: its weight is parametrised (weight or spectral norm): inject cannot widen "
                        "it; remove the parametrisation first or name another input_conv")
    if extra < 0:
        raise ValueError(f"extra must be >= 0, got {extra}")
    # copied, not rebuilt: a subclass keeps its forward and attributes, and no random number is
    # drawn, so whatever is built after the injection is the same with and without EP2T
    weight = conv.weight
    conv.weight = None  # the copy takes every attribute but the weight, which is replaced below
    try:
        new = copy.deepcopy(conv)
    finally:
        conv.weight = weight
    wide = torch.zeros(weight.shape[0], weight.shape[1] + extra, *weight.shape[2:], device=weight.device, dtype=weight.dtype)
    with torch.no_grad():
        wide[:, : conv.in_channels].copy_(weight)
    new.weight = nn.Parameter(wide, requires_grad=weight.requires_grad)
    new.in_channels = conv.in_channels + extra
    new.ep2t_extra_channels = extra
    if type(conv) is not nn.Conv2d:
        _check_widened(conv, new, extra)
    return new


def _check_widened(conv: nn.Conv2d, new: nn.Conv2d, extra: int) -> None:
    """Refuse a widened subclass whose output on ``cat(x, e)`` is not ``conv(x)``."""
    g = torch.Generator(device=conv.weight.device).manual_seed(0)
    size = [max(8, 2 * int(k) * int(d)) for k, d in zip(conv.kernel_size, conv.dilation)]
    x = torch.randn(2, conv.in_channels, *size, generator=g, device=conv.weight.device, dtype=conv.weight.dtype)
    e = torch.randn(2, extra, *size, generator=g, device=conv.weight.device, dtype=conv.weight.dtype)
    was = conv.training, new.training
    conv.eval(), new.eval()
    try:
        with torch.no_grad():
            same = torch.allclose(new(torch.cat([x, e], 1)), conv(x), rtol=1e-4, atol=1e-5)
    finally:
        conv.train(was[0]), new.train(was[1])
    if not same:
        raise TypeError(f"{type(conv).__module__}.{type(conv).__name__} changes its output when zero input channels are added "
                        "(its forward transforms the weight, e.g. weight standardisation): inject cannot keep the backbone's "
                        "function; name a plain nn.Conv2d as input_conv or replace this one before injecting")


def find_input_conv(backbone: nn.Module, input_conv: Optional[str] = None) -> str:
    """The dotted path of the convolution that sees the network's input.

    In order: the ``input_conv`` argument; the backbone's own ``input_conv`` attribute (a
    string, as the project's baselines declare it); the first ``nn.Conv2d`` in
    ``backbone.named_modules()`` order (``conv1`` for torchvision's ResNets).
    """
    path = input_conv if input_conv is not None else getattr(backbone, "input_conv", None)
    if path is None:
        path = next((name for name, m in backbone.named_modules() if isinstance(m, nn.Conv2d)), None)
        if path is None:
            raise ValueError(f"{type(backbone).__name__} has no nn.Conv2d; pass input_conv='dotted.path' of its input convolution")
    if not isinstance(path, str):
        raise TypeError(f"input_conv must be a dotted attribute path (str), got {type(path).__name__}")
    try:
        backbone.get_submodule(path)
    except AttributeError as err:
        raise ValueError(f"input_conv={path!r}: {type(backbone).__name__} has no such submodule ({err})") from None
    return path


def _set_submodule(root: nn.Module, path: str, new: nn.Module) -> None:
    parent_path, _, name = path.rpartition(".")
    parent = root.get_submodule(parent_path) if parent_path else root
    setattr(parent, name, new)


class InjectedNetwork(nn.Module):
    """``backbone(cat(native, ep2t(events)), *args, **kwargs)``.

    Args:
        backbone: the network; its input convolution (see :func:`find_input_conv`) takes the
            ``Cn`` native channels and is widened in place to ``Cn + ep2t.out_channels``.
        ep2t: an :class:`ep2t.EP2T` (or any module ``EventBatch -> [B, Ce, H, W]`` with an
            ``out_channels`` attribute). ``None`` keeps the backbone as it is and ignores
            ``events``: the baseline of an A/B pair, with the same parameter names.
        input_conv: dotted path of the input convolution (default: see above).

    Attributes ``backbone``, ``ep2t`` and ``input_conv`` (the resolved path) are public.
    """

    def __init__(self, backbone: nn.Module, ep2t: Optional[nn.Module], input_conv: Optional[str] = None) -> None:
        super().__init__()
        if isinstance(backbone, InjectedNetwork):
            raise ValueError("backbone is already an InjectedNetwork: inject EP2T once (its ep2t attribute can be replaced)")
        self.backbone, self.ep2t = backbone, ep2t
        self.input_conv = find_input_conv(backbone, input_conv)
        if ep2t is not None:
            extra = getattr(ep2t, "out_channels", None)
            if not isinstance(extra, int):
                raise TypeError(f"ep2t must expose an int out_channels, got {type(ep2t).__name__}")
            _set_submodule(backbone, self.input_conv, widen_input_conv(backbone.get_submodule(self.input_conv), extra))

    def shared_parameters(self):
        """``(name, tensor)`` of the backbone's parameters as the plain backbone has them: the
        widened input convolution contributes its native input channels only. Equal for an
        A/B pair that starts identical (the baseline is ``ep2t=None``)."""
        conv = self.backbone.get_submodule(self.input_conv)
        native = conv.in_channels - (self.ep2t.out_channels if self.ep2t is not None else 0)
        out = []
        for name, p in self.backbone.named_parameters():
            if name == f"{self.input_conv}.weight":
                p = p[:, :native]
            out.append((name, p))
        return out

    def grid(self, native: Tensor, events: Optional[EventBatch]) -> Tensor:
        """The backbone's input ``[B, Cn + Ce, H, W]`` (``[B, Cn, H, W]`` without EP2T)."""
        if self.ep2t is None:
            return native
        if not isinstance(events, EventBatch):
            raise TypeError(f"events must be an ep2t.EventBatch, got {type(events).__name__}")
        e = self.ep2t(events)
        if e.shape[0] != native.shape[0] or e.shape[-2:] != native.shape[-2:]:
            raise ValueError(f"EP2T grid {tuple(e.shape)} does not match the native input {tuple(native.shape)} in "
                             "batch size or H x W; build the EventBatch with the native grid's height and width")
        return torch.cat([native, e.to(native.dtype)], 1)

    def forward(self, native: Tensor, events: Optional[EventBatch] = None, *args: Any, **kwargs: Any):
        """``native``: ``[B, Cn, H, W]``; ``events``: the batch EP2T sees (same ``H, W``)."""
        return self.backbone(self.grid(native, events), *args, **kwargs)


def inject(backbone: nn.Module, ep2t: Optional[nn.Module], input_conv: Optional[str] = None) -> InjectedNetwork:
    """Widen ``backbone``'s input convolution for EP2T's channels (zero weights) and wrap it.

    Returns an :class:`InjectedNetwork` whose ``forward(native, events)`` computes
    ``backbone(cat(native, ep2t(events)))``; identical to ``backbone(native)`` at
    initialisation. The backbone is modified in place (its input conv is replaced).
    EP2T's parameters get exactly zero gradient on the first step (see the module docstring).
    """
    return InjectedNetwork(backbone, ep2t, input_conv)
