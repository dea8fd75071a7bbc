"""Random symmetries of a square crop (the dihedral group of the square), applied alike to its
events and its frames: a training augmentation for flow learned without labels.

A network trained by contrast maximisation on sequences whose camera mostly moves one way can
learn that direction as a prior rather than reading it from the events (on one synthetic world
BTEB's flow network predicted about the same leftward flow for windows that moved right, and
its reconstructions came out inverted). Flips reverse a motion's components and a transpose
swaps them, so over the eight symmetries every direction is equally likely.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np

__all__ = ["AUGMENTS", "Symmetry", "draw_symmetry", "apply_to_events", "apply_to_frames", "apply_to_flow"]

AUGMENTS = ("none", "dihedral")

Symmetry = Tuple[bool, bool, bool]  # (transpose, flip x, flip y), applied in that order


def draw_symmetry(rng: np.random.Generator) -> Symmetry:
    """One of the eight symmetries, uniformly."""
    t, fx, fy = (bool(b) for b in rng.integers(0, 2, size=3))
    return t, fx, fy


def apply_to_events(ev: np.ndarray, size: int, sym: Symmetry) -> np.ndarray:
    """Events float32 ``[n, 4]`` (x, y, t, p) in a ``size`` x ``size`` crop's pixels, moved by ``sym``
    (a copy; t and p unchanged). Integer pixels stay integer pixels of the same crop."""
    t, fx, fy = sym
    out = ev.copy()
    if t:
        out[:, [0, 1]] = ev[:, [1, 0]]
    if fx:
        out[:, 0] = size - 1 - out[:, 0]
    if fy:
        out[:, 1] = size - 1 - out[:, 1]
    return out


def apply_to_frames(frames: np.ndarray, sym: Symmetry) -> np.ndarray:
    """Frames ``[..., size, size]`` (rows = y, columns = x) moved by ``sym``, as the events are."""
    t, fx, fy = sym
    out = np.swapaxes(frames, -1, -2) if t else frames
    if fx:
        out = out[..., ::-1]
    if fy:
        out = out[..., ::-1, :]
    return np.ascontiguousarray(out)


def apply_to_flow(flow: np.ndarray, sym: Symmetry) -> np.ndarray:
    """A flow field ``[2, size, size]`` (x then y component, pixels) moved by ``sym``: its pixels
    move as the frames do, and its vectors turn with them (a transpose swaps the components, a
    flip negates its own)."""
    t, fx, fy = sym
    out = apply_to_frames(flow, sym)
    if t:
        out = out[::-1]
    sign = np.array([-1.0 if fx else 1.0, -1.0 if fy else 1.0], dtype=flow.dtype)[:, None, None]
    return np.ascontiguousarray(out * sign)
