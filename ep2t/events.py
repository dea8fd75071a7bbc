"""The one event container of the library, :class:`EventBatch`: a padded float32 tensor
``events [B, N, 4]`` with columns ``(x, y, t, p)``, a bool ``mask [B, N]`` saying which rows
are real events, and the sensor ``height`` / ``width``; and its constructors.

Conventions (those of tonic, EST and E2VID where they agree):

* ``x``, ``y`` are pixel coordinates, ``0 <= x < width``, ``0 <= y < height``.
* ``t`` is in **seconds relative to the window start**. Absolute stamps (MVSEC float64
  seconds near 1.5e9, VECtor / tonic int64 microseconds) are made relative in 64-bit
  arithmetic *before* the float32 cast: float32 at 1.5e9 s resolves only ~128 s.
* ``p`` is ``-1.0`` or ``+1.0``. Inputs may use ``{0, 1}``, ``{-1, +1}`` or ``bool``.
* Padded rows are all-zero and ``mask`` is ``False`` there. A sample with no events is
  legal (its mask row is all ``False``) and yields zero grids in every tensoriser.

Constructors validate input (:mod:`ep2t.convert`): a :class:`ValueError` names problem and fix.
"""
from __future__ import annotations

import dataclasses
from typing import Any, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from .convert import ArrayLike, check_size, fields, is_structured, prepare_sample, split_columns, to_tensor
from .traceable import tracing
from .windows import Windows, fen_windows, fit_windows, sample_events, select_windows  # re-exported: their old home

__all__ = ["EventBatch", "Windows", "fen_windows", "fit_windows", "select_windows", "sample_events"]


def require_batch(obj: Any, where: str) -> "EventBatch":
    """``obj`` if it is an :class:`EventBatch`, else a ``TypeError`` that says how to build one."""
    if isinstance(obj, EventBatch):
        return obj
    if is_structured(obj):
        hint = "ep2t.EventBatch.from_tonic(events, sensor_size=(W, H, 2))"
    elif isinstance(obj, (np.ndarray, Tensor)):
        hint = "ep2t.EventBatch.from_array(events, height=H, width=W, columns='xytp', time_unit='s')"
    else:
        hint = "ep2t.EventBatch.from_samples / from_array / from_tonic"
    raise TypeError(f"{where} expects an ep2t.EventBatch, got {type(obj).__module__}.{type(obj).__name__}; build one with {hint}")


@dataclasses.dataclass(frozen=True)
class EventBatch:
    """A batch of event windows, padded to a common length.

    Attributes:
        events: float32 ``[B, N, 4]``, columns ``(x, y, t, p)``: pixels, seconds relative
            to the window start, polarity in ``{-1, +1}``. Padded rows are zero.
        mask: bool ``[B, N]``, ``True`` for real events.
        height: sensor height ``H`` in pixels.
        width: sensor width ``W`` in pixels.

    The direct constructor validates shapes, dtypes and the values of masked-in rows;
    use the ``from_*`` class methods to build a batch from raw data.
    """

    events: Tensor
    mask: Tensor
    height: int
    width: int

    def __post_init__(self) -> None:
        ev, m = self.events, self.mask
        if not isinstance(ev, Tensor) or not isinstance(m, Tensor):
            raise ValueError("EventBatch: events and mask must be torch tensors; use EventBatch.from_* for arrays")
        if ev.ndim != 3 or ev.shape[-1] != 4:
            raise ValueError(f"EventBatch: events must be [B, N, 4] (x, y, t, p), got {tuple(ev.shape)}")
        if ev.dtype != torch.float32:
            raise ValueError(f"EventBatch: events must be float32, got {ev.dtype}; use EventBatch.from_* to convert")
        if m.dtype != torch.bool:
            raise ValueError(f"EventBatch: mask must be bool, got {m.dtype}")
        if tuple(m.shape) != tuple(ev.shape[:2]):
            raise ValueError(
                f"EventBatch: mask shape {tuple(m.shape)} does not match events {tuple(ev.shape[:2])}; "
                "the mask must be [B, N] with one entry per event row"
            )
        if m.device != ev.device:
            raise ValueError(f"EventBatch: mask on {m.device} but events on {ev.device}; move both together")
        for name in ("height", "width"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"EventBatch: {name} must be a positive int, got {v!r}")
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "width", int(self.width))
        if ev.numel() and not tracing():
            self._check_values()

    def _check_values(self) -> None:
        ev, m = self.events, self.mask
        if bool(m.all()):
            valid = ev.reshape(-1, 4)  # no padding: check in place, no masked copy
        else:
            valid = ev[m]
        if valid.numel() == 0:
            return
        if not bool(torch.isfinite(valid).all()):
            raise ValueError("EventBatch: events contain NaN or inf; drop those events first")
        lo = valid.amin(dim=0).tolist()
        hi = valid.amax(dim=0).tolist()
        if lo[0] < 0 or hi[0] >= self.width or lo[1] < 0 or hi[1] >= self.height:
            raise ValueError(
                f"EventBatch: coordinates outside the {self.width}x{self.height} sensor "
                f"(x {lo[0]:g}..{hi[0]:g}, y {lo[1]:g}..{hi[1]:g}); "
                "pass the right height/width or crop the events"
            )
        if lo[2] < 0:
            raise ValueError("EventBatch: negative times; t must be seconds relative to the window start")
        p = valid[:, 3]
        if not bool((p.abs() == 1).all()):
            raise ValueError("EventBatch: polarity must be -1 or +1 in events[..., 3]; use from_* to convert {0,1}")

    @classmethod
    def unchecked(cls, events: Tensor, mask: Tensor, height: int, width: int) -> "EventBatch":
        """Wrap tensors taken from a validated batch (a device move, pytree unflattening) without
        the value checks; anything else should use a ``from_*`` constructor."""
        obj = object.__new__(cls)
        for k, v in (("events", events), ("mask", mask), ("height", int(height)), ("width", int(width))):
            object.__setattr__(obj, k, v)
        return obj

    @property
    def batch_size(self) -> int:
        """``B``."""
        return self.events.shape[0]

    @property
    def max_events(self) -> int:
        """``N``, the padded length."""
        return self.events.shape[1]

    @property
    def lengths(self) -> Tensor:
        """int64 ``[B]``: number of valid events per sample."""
        return self.mask.sum(dim=1)

    @property
    def device(self) -> torch.device:
        return self.events.device

    @property
    def x(self) -> Tensor:
        """float32 ``[B, N]`` pixel column."""
        return self.events[..., 0]

    @property
    def y(self) -> Tensor:
        """float32 ``[B, N]`` pixel row."""
        return self.events[..., 1]

    @property
    def t(self) -> Tensor:
        """float32 ``[B, N]`` seconds since the window start."""
        return self.events[..., 2]

    @property
    def p(self) -> Tensor:
        """float32 ``[B, N]`` polarity in {-1, +1} (0 on padding)."""
        return self.events[..., 3]

    def to(self, device: Union[str, torch.device], non_blocking: bool = False) -> "EventBatch":
        """The same batch on ``device``."""
        return EventBatch(
            self.events.to(device, non_blocking=non_blocking),
            self.mask.to(device, non_blocking=non_blocking),
            self.height,
            self.width,
        )

    def pin_memory(self) -> "EventBatch":
        """The same batch in page-locked host memory (``DataLoader(pin_memory=True)`` calls this)."""
        return EventBatch.unchecked(self.events.pin_memory(), self.mask.pin_memory(), self.height, self.width)

    def downsample(self, factor: int) -> "EventBatch":
        """The same events on a sensor ``factor`` times coarser (as tonic's ``Downsample``).

        Pixel ``(x, y)`` becomes ``(x // factor, y // factor)`` on a
        ``ceil(H / factor) x ceil(W / factor)`` sensor; times and polarities are kept.
        A count image of the result is the count image of ``self`` sum-pooled over
        ``factor x factor`` blocks. Used where a network reads a small grid anyway: the
        tensorisers then never build the full-resolution one. ``factor=1`` returns ``self``.
        """
        if not isinstance(factor, (int, np.integer)) or isinstance(factor, bool) or factor < 1:
            raise ValueError(f"downsample: factor must be a positive int, got {factor!r}")
        if factor == 1:
            return self
        xy = torch.div(self.events[..., :2], factor, rounding_mode="floor") * self.mask.unsqueeze(-1)
        ev = torch.cat([xy, self.events[..., 2:]], -1)
        return EventBatch.unchecked(ev, self.mask, -(-self.height // factor), -(-self.width // factor))

    def __len__(self) -> int:
        return self.batch_size

    def __repr__(self) -> str:
        return (
            f"EventBatch(B={self.batch_size}, N={self.max_events}, events={self.lengths.tolist()}, "
            f"height={self.height}, width={self.width}, device={self.device})"
        )

    # ------------------------------------------------------------------ conversions
    def to_packed(self) -> Tuple[Tensor, Tensor]:
        """Packed form: float32 ``[M, 4]`` events and int64 ``[M]`` batch index.

        ``M = lengths.sum()``; events keep their order, samples are concatenated in order.
        """
        b = torch.arange(self.batch_size, device=self.device).unsqueeze(1).expand_as(self.mask)
        return self.events[self.mask], b[self.mask]

    def unbind(self) -> List[Tensor]:
        """List of float32 ``[n_i, 4]`` tensors, one per sample (views where possible)."""
        return [self.events[i][self.mask[i]] for i in range(self.batch_size)]

    @classmethod
    def from_packed(
        cls,
        events: ArrayLike,
        batch_index: ArrayLike,
        batch_size: int,
        height: int,
        width: int,
        max_events: Optional[int] = None,
    ) -> "EventBatch":
        """Build from packed float32 ``[M, 4]`` (x, y, t, p) events and int ``[M]`` batch index.

        Events already follow the library conventions (relative seconds, p in {-1,+1}).
        The batch index need not be sorted; within a sample the order of rows is kept.
        ``batch_size`` is explicit because trailing samples may be empty.
        """
        ev = to_tensor(events, "events").to(torch.float32)
        bi = to_tensor(batch_index, "batch_index")
        if ev.ndim != 2 or ev.shape[1] != 4:
            raise ValueError(f"from_packed: events must be [M, 4], got {tuple(ev.shape)}")
        if bi.ndim != 1 or bi.numel() != ev.shape[0]:
            raise ValueError(f"from_packed: batch_index must be [{ev.shape[0]}], got {tuple(bi.shape)}")
        if bi.is_floating_point() or bi.dtype == torch.bool:
            raise ValueError(f"from_packed: batch_index must be an integer tensor, got {bi.dtype}")
        bi = bi.to(torch.int64).to(ev.device)
        if bi.numel() and (int(bi.min()) < 0 or int(bi.max()) >= batch_size):
            raise ValueError(
                f"from_packed: batch_index values {int(bi.min())}..{int(bi.max())} outside [0, {batch_size}); "
                "pass the right batch_size"
            )
        counts = torch.bincount(bi, minlength=batch_size)
        n = int(counts.max()) if batch_size and bi.numel() else 0
        if max_events is not None:
            if n > max_events:
                raise ValueError(f"from_packed: a sample has {n} events > max_events={max_events}; sample fewer")
            n = max_events
        order = torch.sort(bi, stable=True).indices
        sorted_b = bi[order]
        starts = torch.cumsum(counts, 0) - counts
        pos = torch.arange(bi.numel(), device=ev.device) - starts[sorted_b]
        out = ev.new_zeros(batch_size, n, 4)
        mask = torch.zeros(batch_size, n, dtype=torch.bool, device=ev.device)
        out[sorted_b, pos] = ev[order]
        mask[sorted_b, pos] = True
        return cls(out, mask, height, width)

    @classmethod
    def from_tensors(
        cls, samples: Sequence[Tensor], height: int, width: int, max_events: Optional[int] = None, trusted: bool = False
    ) -> "EventBatch":
        """Stack already-converted float32 ``[n_i, 4]`` samples (library conventions) into a batch.

        ``trusted=True`` skips the value checks (for samples produced by this module).
        """
        lens = [int(s.shape[0]) for s in samples]
        n = max(lens, default=0)
        if max_events is not None:
            if n > max_events:
                raise ValueError(
                    f"a sample has {n} events > max_events={max_events}; use ep2t.events.sample_events to subsample"
                )
            n = max_events
        check_size(height, width)
        dev = samples[0].device if len(samples) else torch.device("cpu")
        if len(samples) == 1 and lens[0] == n:  # nothing to pad: no copy
            out = samples[0].to(torch.float32).unsqueeze(0)
            mask = torch.ones(1, n, dtype=torch.bool, device=dev)
        else:
            out = torch.zeros(len(samples), n, 4, dtype=torch.float32, device=dev)
            mask = torch.zeros(len(samples), n, dtype=torch.bool, device=dev)
            for i, s in enumerate(samples):
                out[i, : lens[i]] = s
                mask[i, : lens[i]] = True
        if trusted:
            return cls.unchecked(out, mask, height, width)
        return cls(out, mask, height, width)

    @classmethod
    def from_samples(
        cls,
        samples: Sequence[ArrayLike],
        height: int,
        width: int,
        columns: str = "xytp",
        time_unit: str = "s",
        t0: Optional[Sequence[Optional[float]]] = None,
        polarity: str = "auto",
        sort: bool = False,
        max_events: Optional[int] = None,
    ) -> "EventBatch":
        """A list of variable-length ``[n_i, 4]`` arrays/tensors -> padded batch.

        Args:
            samples: numpy arrays or tensors of shape ``[n_i, 4]``; ``n_i = 0`` is legal.
            columns: the column order of the arrays, a permutation of ``"xytp"``.
            time_unit: unit of the raw stamps: ``"s"``, ``"ms"``, ``"us"`` or ``"ns"``.
            t0: per-sample window start in the raw unit (default: each sample's first stamp).
                Stamps are made relative to it in 64-bit before the float32 cast.
            polarity: ``"auto"``, ``"01"``, ``"pm1"`` or ``"bool"``.
            sort: sort unsorted samples by time (stable) instead of raising.
            max_events: pad every sample to this length (error if one is longer).
        """
        if isinstance(samples, (np.ndarray, Tensor)) and samples.ndim == 2:
            raise ValueError("from_samples takes a list of [n_i, 4] arrays; use from_array for one sample")
        if t0 is not None and len(t0) != len(samples):
            raise ValueError(f"t0 has {len(t0)} entries for {len(samples)} samples")
        prepared = []
        for i, s in enumerate(samples):
            where = f"sample {i}"
            cols = split_columns(s, columns, where)
            prepared.append(
                prepare_sample(*cols, height, width, time_unit, None if t0 is None else t0[i], polarity, sort, where)
            )
        return cls.from_tensors(prepared, height, width, max_events, trusted=True)

    @classmethod
    def from_array(
        cls,
        array: ArrayLike,
        height: int,
        width: int,
        columns: str = "xytp",
        time_unit: str = "s",
        t0: Optional[float] = None,
        polarity: str = "auto",
        sort: bool = False,
        max_events: Optional[int] = None,
    ) -> "EventBatch":
        """One ``[N, 4]`` array or tensor (column order ``columns``) -> a batch of one.

        See :meth:`from_samples` for the arguments.
        """
        return cls.from_samples(
            [array], height, width, columns, time_unit, None if t0 is None else [t0], polarity, sort, max_events
        )

    @classmethod
    def from_tonic(
        cls,
        samples: Union[np.ndarray, Mapping, Sequence[Union[np.ndarray, Mapping]]],
        sensor_size: Tuple[int, int, int],
        t0: Optional[Sequence[Optional[float]]] = None,
        time_unit: str = "us",
        polarity: str = "auto",
        sort: bool = False,
        max_events: Optional[int] = None,
    ) -> "EventBatch":
        """tonic structured arrays (fields x, y, t, p; t in microseconds) -> batch.

        Args:
            samples: one structured array / dict of columns, or a list of them.
            sensor_size: tonic's ``(W, H, P)``.
            t0: optional per-sample window start in microseconds.
        """
        if sensor_size is None:
            raise ValueError("from_tonic: sensor_size is None (tonic datasets whose sample sizes vary, such as "
                             "NCALTECH101, have no fixed sensor_size); pass (W, H, 2) yourself, e.g. the largest "
                             "frame of the dataset, or (int(ev['x'].max()) + 1, int(ev['y'].max()) + 1, 2) per sample")
        if not isinstance(sensor_size, (tuple, list)) or len(sensor_size) < 2:
            raise ValueError(f"sensor_size must be tonic's (W, H, P), got {sensor_size!r}")
        width, height = int(sensor_size[0]), int(sensor_size[1])
        if isinstance(samples, Mapping) or is_structured(samples):
            samples = [samples]
        if t0 is not None and len(t0) != len(samples):
            raise ValueError(f"t0 has {len(t0)} entries for {len(samples)} samples")
        prepared = []
        for i, s in enumerate(samples):
            where = f"sample {i}"
            cols = fields(s, where)
            prepared.append(
                prepare_sample(*cols, height, width, time_unit, None if t0 is None else t0[i], polarity, sort, where,
                                structured=True)
            )
        return cls.from_tensors(prepared, height, width, max_events, trusted=True)

    @staticmethod
    def collate(batches: Sequence["EventBatch"]) -> "EventBatch":
        """Concatenate batches of the same sensor size along the batch axis."""
        if not batches:
            raise ValueError("collate: no batches given")
        h, w = batches[0].height, batches[0].width
        if any((b.height, b.width) != (h, w) for b in batches):
            raise ValueError("collate: batches have different sensor sizes; crop or resize first")
        samples = [s for b in batches for s in b.unbind()]
        return EventBatch.from_tensors(samples, h, w)
