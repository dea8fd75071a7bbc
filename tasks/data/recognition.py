"""N-Caltech101 (``.bin``) and N-Cars (``.dat``) readers and datasets with fixed splits.

Splits are deterministic and documented:

* N-Caltech101: per class, files sorted by name and permuted with ``seed`` (default 0);
  val and test get floor(15%) each (at least one test and, with three or more files, one
  val sample per class), train the rest. There is no official split.
* N-Cars: the official ``n-cars_train`` / ``n-cars_test`` folders; val is 10% of
  ``n-cars_train`` per class (sorted, permuted with ``seed``), train the rest.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Dict, List, Tuple

import numpy as np
import torch

from tasks.core.engine import derive_seed
from tasks.data.windows import subsample

EVENT_DTYPE = np.dtype([("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", np.int8)])


def read_ncaltech_bin(path) -> np.ndarray:
    """Structured events (x, y, t us, p 0/1) of an ATIS ``.bin`` (5 bytes per event).

    Records with y == 240 are timestamp-overflow markers: each adds 2**13 us to the
    stamps after it (the convention of the published reader), and is dropped.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"N-Caltech101 file not found: {p}")
    raw = np.fromfile(p, dtype=np.uint8)
    if raw.size % 5:
        raise ValueError(f"{p}: truncated, {raw.size} bytes is not a whole number of 5-byte events "
                         f"(last {raw.size % 5} bytes dangling); re-copy the file")
    r = raw.reshape(-1, 5).astype(np.int64)
    x, y = r[:, 0], r[:, 1]
    ts = ((r[:, 2] & 0x7F) << 16) | (r[:, 3] << 8) | r[:, 4]
    over = y == 240
    ts = ts + np.cumsum(over) * (2**13)
    keep = ~over
    _check_atis(p, x[keep], y[keep], ts[keep])
    out = np.empty(int(keep.sum()), EVENT_DTYPE)
    out["x"], out["y"], out["t"], out["p"] = x[keep], y[keep], ts[keep], (r[keep, 2] >> 7)
    return out


# N-Caltech101's recordings fit 240 x 180 pixels; its stamps rise (overflow markers included)
_NCALTECH_SIZE = (240, 180)
_MAX_BACKWARD = 0.01  # share of stamps that may step back before a file is not a recording


def _check_atis(p: Path, x: np.ndarray, y: np.ndarray, t: np.ndarray) -> None:
    """Refuse bytes that parse as events but are no N-Caltech101 recording (random data, text):
    coordinates outside its sensor, or stamps that do not rise."""
    if not len(x):
        return
    w, h = _NCALTECH_SIZE
    if int(x.max()) >= w or int(y.max()) >= h:
        raise ValueError(f"{p}: events at x up to {int(x.max())}, y up to {int(y.max())} lie outside N-Caltech101's "
                         f"{w}x{h} pixels; not an N-Caltech101 .bin recording (re-copy it)")
    back = float(np.mean(np.diff(t) < 0)) if len(t) > 1 else 0.0
    if back > _MAX_BACKWARD:
        raise ValueError(f"{p}: {100 * back:.0f} % of the timestamps step back; not an N-Caltech101 .bin recording "
                         "(re-copy it)")


def read_ncars_dat(path) -> np.ndarray:
    """Structured events (x, y, t us, p 0/1) of a Prophesee ``.dat`` file."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"N-Cars file not found: {p}")
    raw = p.read_bytes()
    pos = 0
    while raw[pos : pos + 1] == b"%":
        nl = raw.find(b"\n", pos)
        if nl < 0:
            raise ValueError(f"{p}: header line never ends; not a .dat file")
        pos = nl + 1
    if len(raw) < pos + 2:
        raise ValueError(f"{p}: truncated before the event type/size bytes")
    ev_size = raw[pos + 1]  # raw[pos] is the event type (0: CD events)
    if ev_size != 8:
        raise ValueError(f"{p}: event size {ev_size}, expected 8 (t uint32, addr uint32)")
    body = raw[pos + 2 :]
    if len(body) % 8:
        raise ValueError(f"{p}: truncated, {len(body)} record bytes is not a multiple of 8; re-copy the file")
    rec = np.frombuffer(body, dtype=[("t", "<u4"), ("a", "<u4")])
    out = np.empty(len(rec), EVENT_DTYPE)
    a = rec["a"]
    out["x"], out["y"] = a & 0x3FFF, (a & 0x0FFFC000) >> 14
    out["t"], out["p"] = rec["t"], (a & 0x10000000) >> 28
    return out


def _split(files: List[Path], fractions: Tuple[float, float], seed: int) -> Tuple[List[Path], List[Path], List[Path]]:
    files = sorted(files)
    perm = np.random.default_rng(seed).permutation(len(files))
    files = [files[i] for i in perm]
    n = len(files)
    # floors for val and test (at least one each when there are enough files); train gets the rest
    n_test = max(1, int(np.floor(n * (1 - fractions[0] - fractions[1]) + 1e-9))) if n >= 2 else 0
    n_val = max(1, int(np.floor(n * fractions[1] + 1e-9))) if n >= 3 else 0
    n_train = n - n_val - n_test
    return files[:n_train], files[n_train : n_train + n_val], files[n_train + n_val :]


class EventClassification:
    """A list of (file, label) with a reader; ``__getitem__`` -> (structured events, label).

    ``transform`` (e.g. ``ep2t.transforms.ToEventBatch``) is applied to the events.
    """

    def __init__(self, items: List[Tuple[Path, int]], classes: List[str], reader: Callable, sensor_size, transform=None) -> None:
        self.items, self.classes, self.reader, self.sensor_size, self.transform = items, classes, reader, sensor_size, transform

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int):
        path, label = self.items[i]
        ev = self.reader(path)
        return (self.transform(ev) if self.transform else ev), label


def ncaltech101(root, split: str = "train", seed: int = 0, transform=None,
                fractions: Tuple[float, float] = (0.7, 0.15)) -> EventClassification:
    """N-Caltech101 from ``root`` (the folder holding one sub-folder per class, or its parent
    ``Caltech101/``); works offline, no archive check. sensor_size = (240, 180, 2).

    N-Caltech101 has no official split: each class's files are shuffled by ``seed`` and split
    into ``fractions`` = (train, val) shares, the rest test (70 / 15 / 15 by default)."""
    if len(fractions) != 2 or not all(0 < f < 1 for f in fractions) or sum(fractions) >= 1:
        raise ValueError(f"fractions={tuple(fractions)}: give (train, val) shares in (0, 1) that leave a test share")
    root = Path(root)
    if (root / "Caltech101").is_dir():
        root = root / "Caltech101"
    if not root.is_dir():
        raise FileNotFoundError(f"N-Caltech101 folder not found: {root} (expected one sub-folder per class of .bin files)")
    classes = sorted(d.name for d in root.iterdir() if d.is_dir() and not d.name.startswith("."))
    if not classes:
        raise FileNotFoundError(f"{root}: no class folders of .bin files")
    empty = [c for c in classes if not any((root / c).glob("*.bin"))]
    if empty:
        raise ValueError(f"{root}: class folders without .bin files: {empty[:5]}; an empty class would count as one with "
                         "no samples: remove the folders or restore their files")
    which = {"train": 0, "val": 1, "test": 2}
    if split not in which:
        raise ValueError(f"split={split!r} must be train, val or test")
    items = []
    for c, name in enumerate(classes):
        parts = _split(list((root / name).glob("*.bin")), tuple(fractions), seed)
        items += [(f, c) for f in parts[which[split]]]
    return EventClassification(items, classes, read_ncaltech_bin, (240, 180, 2), transform)


def ncars(root, split: str = "train", seed: int = 0, transform=None, val_share: float = 0.1) -> EventClassification:
    """N-Cars from ``root`` holding ``n-cars_train`` and ``n-cars_test``; sensor (120, 100, 2).
    N-Cars has no validation split: ``val_share`` of each class's training files (shuffled by
    ``seed``) is it, the rest train; ``test`` is ``n-cars_test``."""
    if split not in ("train", "val", "test"):
        raise ValueError(f"split={split!r} must be train, val or test")
    if not 0 < val_share < 1:
        raise ValueError(f"val_share={val_share!r}: give the validation share of the training files, in (0, 1)")
    root = Path(root)
    folder = root / ("n-cars_test" if split == "test" else "n-cars_train")
    if not folder.is_dir():
        raise FileNotFoundError(f"N-Cars folder not found: {folder} (expected n-cars_train/ and n-cars_test/ with cars/ and background/)")
    classes = ["background", "cars"]
    items = []
    for c, name in enumerate(classes):
        files = list((folder / name).glob("*.dat"))
        if split == "test":
            items += [(f, c) for f in sorted(files)]
        else:
            tr, va, te = _split(files, (1 - val_share, val_share), seed)
            items += [(f, c) for f in ((tr + te) if split == "train" else va)]
    return EventClassification(items, classes, read_ncars_dat, (120, 100, 2), transform)


class Recognition(torch.utils.data.Dataset):
    """Wraps an ``EventClassification`` split: item = (events float32 ``[n, 4]`` (x, y, t s, p),
    EP2T subset, label); training adds a random horizontal flip. ``cfg``: the experiment's
    config (``max_events``, ``ep2t_points``)."""

    def __init__(self, base, cfg, train: bool, seed: int) -> None:
        self.base, self.cfg, self.train, self.seed, self.epoch = base, cfg, train, seed, 0
        self.width, self.height = base.sensor_size[0], base.sensor_size[1]
        if len(base) == 0:
            raise ValueError("empty split: check the dataset folder")

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int) -> Dict:
        ev, label = self.base[i]
        arr = np.zeros((len(ev), 4), np.float32)
        if len(ev):
            t = ev["t"].astype(np.int64)
            arr[:, 0], arr[:, 1] = ev["x"], ev["y"]
            arr[:, 2] = (t - t.min()) * 1e-6
            arr[:, 3] = np.where(ev["p"] > 0, 1.0, -1.0)
            arr = arr[np.argsort(arr[:, 2], kind="stable")]
            inside = (arr[:, 0] < self.width) & (arr[:, 1] < self.height)
            arr = arr[inside]  # a few real recordings have stray pixels outside the nominal sensor
        seed = derive_seed(self.seed, self.epoch if self.train else -1, i, "recog")
        arr = subsample(arr, self.cfg.max_events, seed)
        if self.train and np.random.default_rng(seed).random() < 0.5:
            arr[:, 0] = self.width - 1 - arr[:, 0]
        return {"events": arr, "ep2t_events": subsample(arr, self.cfg.ep2t_points, seed + 1), "label": int(label),
                "size": (self.height, self.width)}


def collate_recognition(items: List[Dict]) -> Dict:
    from ep2t import EventBatch

    h, w = items[0]["size"]
    return {"events": EventBatch.from_samples([it["events"] for it in items], h, w),
            "ep2t_events": EventBatch.from_samples([it["ep2t_events"] for it in items], h, w),
            "label": torch.tensor([it["label"] for it in items])}
