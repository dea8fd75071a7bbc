"""Initialisation that depends only on a seed and a part's name, never on what else was built.

An A/B pair (a baseline and the same baseline + EP2T, or two input representations) must
start from bit-identical shared parameters. With one global random stream that fails as soon
as one variant builds something more (EP2T) or something of another shape (an input
convolution with more channels) before the shared layers: every later draw moves.

* :func:`seeded` builds one part (backbone, EP2T, discriminator, ...) from its own stream,
  derived from ``(seed, part)``, and leaves the global stream as it found it.
* :func:`independent` builds a shape-dependent layer (an input or output convolution whose
  channel count depends on the representation) without consuming the enclosing stream, so
  the layers built after it are the same in every variant.
* :func:`init_digest` is the SHA-256 of named tensors' values, in a fixed order: the record
  that lets anyone check a pair (``backbone_init_sha256`` in the experiments' metrics).
"""
from __future__ import annotations

import contextlib
import hashlib
from typing import Iterable, Iterator, Tuple

import torch
from torch import Tensor

__all__ = ["seeded", "independent", "init_digest", "part_seed"]


def part_seed(seed: int, part: str) -> int:
    """A 63-bit seed from ``(seed, part)`` (stable across runs and machines)."""
    h = hashlib.sha256(f"{int(seed)}/{part}".encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


@contextlib.contextmanager
def _reseeded(seed_of) -> Iterator[None]:
    """The CPU and (initialised) CUDA generators seeded with ``seed_of()`` inside the block and
    restored to their state before it afterwards."""
    devices = list(range(torch.cuda.device_count())) if torch.cuda.is_initialized() else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed_of())
        yield


def seeded(seed: int, part: str):
    """Inside: the generators are seeded from ``(seed, part)``; outside, they are restored."""
    return _reseeded(lambda: part_seed(seed, part))


def independent():
    """Inside: a stream drawn from the current one (deterministic, uncorrelated with what the
    enclosing code draws next); outside, the enclosing stream continues as if nothing ran."""
    return _reseeded(lambda: int(torch.randint(0, 2**62, (1,))) ^ 0x5DEECE66D)


def init_digest(named: Iterable[Tuple[str, Tensor]]) -> str:
    """SHA-256 (hex) of the names, shapes, dtypes and values of ``named`` in the given order."""
    h = hashlib.sha256()
    for name, t in named:
        t = t.detach().to("cpu").contiguous()
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype};".encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()
