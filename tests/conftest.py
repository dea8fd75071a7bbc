"""Helpers shared by the library's tests (tests/ep2t: torch, numpy and pytest only) and the
research code's (tests/research, which add their own conftest)."""
from __future__ import annotations

# the research code first, where it is present: ``tasks`` pins numpy's and torch's kernels to one
# instruction set before they load (tasks.runtime.isa), so the tests generate the same synthetic data as
# ``python -m tasks`` does; the library's tests need none of it
try:
    import tasks  # noqa: F401
except ImportError:
    pass

import numpy as np
import pytest
import torch

try:  # hypothesis is in the test extra; the library's own tests skip their property tests without it
    from hypothesis import HealthCheck, settings
except ImportError:
    pass
else:
    settings.register_profile("ci", max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    settings.load_profile("ci")


def random_sample(rng: np.random.Generator, n: int, height: int, width: int, t_span: float = 0.05) -> np.ndarray:
    """float64 [n, 4] (x, y, t seconds sorted, p in {-1,+1}) integer-pixel events."""
    out = np.zeros((n, 4))
    out[:, 0] = rng.integers(0, width, n)
    out[:, 1] = rng.integers(0, height, n)
    out[:, 2] = np.sort(rng.uniform(0, t_span, n))
    out[:, 3] = rng.choice([-1.0, 1.0], n)
    return out


def tonic_sample(rng: np.random.Generator, n: int, height: int, width: int, t_us: int = 50_000) -> np.ndarray:
    """tonic structured array (x, y, t us int64 sorted, p int8 {0,1})."""
    ev = np.zeros(n, dtype=[("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", np.int8)])
    ev["x"] = rng.integers(0, width, n)
    ev["y"] = rng.integers(0, height, n)
    ev["t"] = np.sort(rng.integers(0, t_us, n))
    ev["p"] = rng.integers(0, 2, n)
    return ev


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(autouse=True)
def _seed_torch():
    torch.manual_seed(0)


def flip_a_weight_byte(path) -> None:
    """Flip one byte inside the largest stored tensor of a torch.save zip, leaving the archive whole."""
    import zipfile
    from pathlib import Path

    with zipfile.ZipFile(path) as z:
        info = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
        offset = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    raw = bytearray(Path(path).read_bytes())
    raw[offset + info.file_size // 2] ^= 0xFF
    Path(path).write_bytes(bytes(raw))
