"""``collate_fn`` for DataLoaders of event samples: ``(events, target, ...)`` tuples, dicts or bare events.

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

from .convert import fields, is_structured, prepare_sample, split_columns
from .events import EventBatch

__all__ = ["EventCollate"]


class EventCollate:
    """Turn a list of samples into an :class:`~ep2t.EventBatch` and collated targets.

    A sample is one of (every sample of a batch the same kind):

    - ``events`` alone: the call returns the ``EventBatch``;
    - a tuple or list ``(events, target, ...)`` of any length: returns ``(EventBatch, targets, ...)``,
      each further position collated as ``default_collate`` would;
    - a dict with the events under ``events_key``: returns a dict, ``events_key`` holding the
      ``EventBatch`` and every other key collated by ``default_collate``.

    ``events`` is a tonic structured array or a dict with fields ``x, y, t, p``, an ``[N, 4]``
    array / tensor whose columns are in ``columns`` order, or a one-sample ``EventBatch`` (what
    ``ep2t.transforms.ToEventBatch`` returns; its sensor size must match).

    Args:
        height, width: sensor size in pixels (every sample must fit it); or
        sensor_size: tonic's ``(W, H, P)`` instead of ``height, width``.
        columns: column order of ``[N, 4]`` arrays, a permutation of ``"xytp"``.
        time_unit: unit of the raw stamps (``"us"``: tonic's convention; ``"s"``, ``"ms"``,
            ``"ns"``). Each sample's stamps are made relative to its first event in 64-bit.
            Float stamps spanning under one unit with ``"us"``/``"ns"`` (or under 1e-3 with
            ``"ms"``) warn, as ``EventBatch.from_tonic`` does: they are likely seconds.
        max_events: pad every sample to this length (a longer sample is an error: subsample it
            in the dataset's transform, e.g. ``ep2t.transforms.SampleEvents``).
        polarity: ``"auto"``, ``"01"``, ``"pm1"`` or ``"bool"`` (see ``EventBatch.from_samples``).
        sort: sort unsorted samples by time instead of raising.
        events_key: the key of the events in dict samples.

    The instance is a plain picklable object, so it works with ``num_workers > 0``.
    """

    def __init__(self, height: Optional[int] = None, width: Optional[int] = None, columns: str = "xytp", time_unit: str = "us",
                 max_events: Optional[int] = None, polarity: str = "auto", sort: bool = False,
                 sensor_size: Optional[Sequence[int]] = None, events_key: str = "events") -> None:
        if sensor_size is not None:
            if height is not None or width is not None:
                raise ValueError("EventCollate: give either height and width or sensor_size=(W, H, P), not both")
            if not isinstance(sensor_size, (tuple, list)) or len(sensor_size) < 2:
                raise ValueError(f"EventCollate: sensor_size must be tonic's (W, H, P), got {sensor_size!r}")
            width, height = sensor_size[0], sensor_size[1]
        for name, v in (("height", height), ("width", width)):
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"EventCollate: {name} must be a positive int (or pass sensor_size=(W, H, P)), got {v!r}")
        if sorted(columns.lower()) != sorted("xytp"):
            raise ValueError(f"EventCollate: columns={columns!r} must be a permutation of 'xytp'")
        self.height, self.width = int(height), int(width)
        self.columns, self.time_unit, self.max_events = columns, time_unit, max_events
        self.polarity, self.sort, self.events_key = polarity, sort, events_key

    def _events(self, ev: Any, i: int) -> Tensor:
        where = f"EventCollate sample {i}"
        if isinstance(ev, EventBatch):
            if ev.batch_size != 1 or (ev.height, ev.width) != (self.height, self.width):
                raise ValueError(f"{where}: an EventBatch of {ev.batch_size} sample(s) at {ev.height}x{ev.width}; expected one "
                                 f"sample at {self.height}x{self.width} (height x width)")
            return ev.unbind()[0]
        structured = is_structured(ev)
        cols = fields(ev, where) if structured or isinstance(ev, Mapping) else split_columns(ev, self.columns, where)
        # the unit check of from_tonic for every layout: float stamps in "us" that span under 1 are seconds
        return prepare_sample(*cols, self.height, self.width, self.time_unit, None, self.polarity, self.sort, where,
                               structured=True)

    def _kind(self, sample: Any) -> str:
        if isinstance(sample, (tuple, list)):
            return "tuple"
        if isinstance(sample, Mapping) and self.events_key in sample:
            return "dict"
        return "events"

    def __call__(self, samples: Sequence[Any]):
        if len(samples) == 0:
            raise ValueError("EventCollate: an empty list of samples")
        kinds = {self._kind(s) for s in samples}
        if len(kinds) != 1:
            raise ValueError(f"EventCollate: a mix of sample layouts in one batch ({sorted(kinds)}): use one layout")
        kind = kinds.pop()
        if kind == "tuple":
            lengths = {len(s) for s in samples}
            if len(lengths) != 1 or 0 in lengths:
                raise ValueError(f"EventCollate: tuple samples of lengths {sorted(lengths)}; every sample needs the events "
                                 "first and the same number of targets")
            events = [s[0] for s in samples]
        elif kind == "dict":
            events = [s[self.events_key] for s in samples]
        else:
            events = list(samples)
        batch = EventBatch.from_tensors([self._events(e, i) for i, e in enumerate(events)],
                                        self.height, self.width, self.max_events, trusted=True)
        if kind == "events":
            return batch
        if kind == "dict":
            rest = default_collate([{k: v for k, v in s.items() if k != self.events_key} for s in samples])
            return {self.events_key: batch, **rest}
        return (batch, *(default_collate([s[j] for s in samples]) for j in range(1, len(samples[0]))))

    def __repr__(self) -> str:
        return (f"EventCollate(height={self.height}, width={self.width}, columns={self.columns!r}, "
                f"time_unit={self.time_unit!r}, max_events={self.max_events})")
