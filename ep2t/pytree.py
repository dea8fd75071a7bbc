"""``EventBatch`` as a registered pytree, so that ``torch.export`` and ``torch.compile`` take
it as a model input: the two tensors (``events``, ``mask``) are the leaves, the sensor size
``(height, width)`` is the static context. Imported by ``ep2t``'s ``__init__``.

Unflattening skips the value checks of ``EventBatch.__init__``: the tensors are the ones a
validated batch was flattened into, or a tracer's stand-ins for them.
"""
from __future__ import annotations

from typing import Any, List, Tuple

from .events import EventBatch

__all__ = ["register_event_batch"]


def _flatten(batch: EventBatch) -> Tuple[List[Any], Tuple[int, int]]:
    return [batch.events, batch.mask], (batch.height, batch.width)


def _flatten_with_keys(batch: EventBatch):
    from torch.utils._pytree import GetAttrKey

    return [(GetAttrKey("events"), batch.events), (GetAttrKey("mask"), batch.mask)], (batch.height, batch.width)


def _unflatten(leaves, context: Tuple[int, int]) -> EventBatch:
    events, mask = leaves
    return EventBatch.unchecked(events, mask, *context)


def _to_dumpable(context: Tuple[int, int]) -> List[int]:
    return list(context)


def _from_dumpable(dumped) -> Tuple[int, int]:
    return int(dumped[0]), int(dumped[1])


def register_event_batch() -> bool:
    """Register :class:`EventBatch` with torch's pytree utilities (idempotent). Returns
    False on a torch without them (then compile and export cannot take an EventBatch)."""
    try:
        from torch.utils import _pytree as pytree
    except ImportError:  # pragma: no cover - very old torch
        return False
    if EventBatch in getattr(pytree, "SUPPORTED_NODES", {}):
        return True
    kwargs = dict(serialized_type_name="ep2t.EventBatch", to_dumpable_context=_to_dumpable,
                  from_dumpable_context=_from_dumpable, flatten_with_keys_fn=_flatten_with_keys)
    try:
        pytree.register_pytree_node(EventBatch, _flatten, _unflatten, **kwargs)
    except TypeError:  # an older signature without some keywords
        pytree.register_pytree_node(EventBatch, _flatten, _unflatten)
    return True


register_event_batch()
