"""``collate_fn`` for DataLoaders whose samples are ``(events, target)`` pairs.

``torch.utils.data.default_collate`` cannot batch variable-length event streams; tonic's
``PadTensors`` pads without a mask. :class:`EventCollate` pads into an
:class:`~ep2t.EventBatch` (with its mask) and collates the targets as ``default_collate``
would::

    loader = DataLoader(dataset, batch_size=8, num_workers=2, pin_memory=True,
                        collate_fn=ep2t.EventCollate(height=260, width=346))
    for batch, labels in loader:          # EventBatch [8, N, 4] + mask, tensor [8]
        grid = ep2t.EStatistic()(batch.to(device))
"""
from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence

import numpy as np
from torch import Tensor
from torch.utils.data import default_collate

from .events import EventBatch, _fields, _is_structured, _prepare_sample, _split_columns

__all__ = ["EventCollate"]


class EventCollate:
    """Turn a list of samples into ``(EventBatch, targets)``.

    A sample is ``(events, target)`` (a tuple or list of two) or ``events`` alone (then the
    call returns the ``EventBatch`` alone). ``events`` is a tonic structured array or a dict
    with fields ``x, y, t, p``, or an ``[N, 4]`` array / tensor whose columns are in
    ``columns`` order.

    Args:
        height, width: sensor size in pixels (every sample must fit it).
        columns: column order of ``[N, 4]`` arrays, a permutation of ``"xytp"``.
        time_unit: unit of the raw stamps (``"us"``: tonic's convention; ``"s"``, ``"ms"``,
            ``"ns"``). Each sample's stamps are made relative to its first event in 64-bit.
        max_events: pad every sample to this length (a longer sample is an error: subsample it
            in the dataset's transform, e.g. ``ep2t.transforms.SampleEvents``).
        polarity: ``"auto"``, ``"01"``, ``"pm1"`` or ``"bool"`` (see ``EventBatch.from_samples``).
        sort: sort unsorted samples by time instead of raising.

    The instance is a plain picklable object, so it works with ``num_workers > 0``.
    """

    def __init__(self, height: int, width: int, columns: str = "xytp", time_unit: str = "us",
                 max_events: Optional[int] = None, polarity: str = "auto", sort: bool = False) -> None:
        for name, v in (("height", height), ("width", width)):
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"EventCollate: {name} must be a positive int, got {v!r}")
        if sorted(columns.lower()) != sorted("xytp"):
            raise ValueError(f"EventCollate: columns={columns!r} must be a permutation of 'xytp'")
        self.height, self.width = int(height), int(width)
        self.columns, self.time_unit, self.max_events = columns, time_unit, max_events
        self.polarity, self.sort = polarity, sort

    def _events(self, ev: Any, i: int) -> Tensor:
        where = f"EventCollate sample {i}"
        structured = _is_structured(ev)
        cols = _fields(ev, where) if structured or isinstance(ev, Mapping) else _split_columns(ev, self.columns, where)
        return _prepare_sample(*cols, self.height, self.width, self.time_unit, None, self.polarity, self.sort, where,
                               structured=structured)

    def __call__(self, samples: Sequence[Any]):
        if len(samples) == 0:
            raise ValueError("EventCollate: an empty list of samples")
        paired = [isinstance(s, (tuple, list)) and len(s) == 2 for s in samples]
        if any(paired) and not all(paired):
            raise ValueError("EventCollate: mix of (events, target) pairs and bare event arrays in one batch")
        events = [s[0] for s in samples] if paired[0] else list(samples)
        batch = EventBatch.from_tensors([self._events(e, i) for i, e in enumerate(events)],
                                        self.height, self.width, self.max_events, trusted=True)
        if not paired[0]:
            return batch
        return batch, default_collate([s[1] for s in samples])

    def __repr__(self) -> str:
        return (f"EventCollate(height={self.height}, width={self.width}, columns={self.columns!r}, "
                f"time_unit={self.time_unit!r}, max_events={self.max_events})")
