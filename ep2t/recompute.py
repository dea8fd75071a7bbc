"""Recompute-in-backward for EP2T's training step (``EP2TConfig(recompute=True)``).

Autograd normally keeps every intermediate of LA's per-neighbourhood MLP (M centres x K
neighbours rows per branch) and of each attention block's chunks until the backward pass:
most of the train step's memory. :func:`recompute` runs a function under
``torch.utils.checkpoint`` (non-reentrant): only its inputs are kept, and its forward is run
again, one block at a time, when the backward pass needs it. The gradients are those of the
plain path (the recomputation is the same arithmetic on the same inputs).

BatchNorm in training mode is the one subtlety: running again, it would update its running
statistics a second time. Inside the recomputation :func:`statistics_frozen` is true and
:class:`ep2t.model.MaskedBatchNorm` normalises with the batch statistics (which are what
training mode uses anyway) without touching its running buffers.
"""
from __future__ import annotations

import contextlib
import threading
from typing import Any, Callable

import torch
from torch.utils.checkpoint import checkpoint

__all__ = ["recompute", "statistics_frozen"]

_state = threading.local()


def statistics_frozen() -> bool:
    """True while a :func:`recompute` block runs for the second time (during backward)."""
    return getattr(_state, "frozen", 0) > 0


@contextlib.contextmanager
def _frozen():
    _state.frozen = getattr(_state, "frozen", 0) + 1
    try:
        yield
    finally:
        _state.frozen -= 1


def recompute(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)``, keeping only ``args`` for the backward pass (see the module docstring).

    Outside autograd (``no_grad``, inference) it is a plain call.
    """
    if not torch.is_grad_enabled():
        return fn(*args)
    calls = [0]

    def run(*a):
        calls[0] += 1
        if calls[0] == 1:
            return fn(*a)
        with _frozen():
            return fn(*a)

    return checkpoint(run, *args, use_reentrant=False)
