"""Shared helpers and hypothesis settings for the test suite."""
from __future__ import annotations

# ``tasks`` first: it pins numpy's and torch's kernels to one instruction set before they load
# (tasks.isa), so the tests generate the same synthetic data as ``python -m tasks`` does
import tasks  # noqa: F401

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, settings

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


@pytest.fixture(scope="session")
def work(tmp_path_factory):
    """Tiny synthetic data of the flow, recon and recognition presets (real file layouts), generated once."""
    from tasks.generalisation.common import synthetic_root

    w = tmp_path_factory.mktemp("gen_data")
    for preset in ("flow", "recon", "recognition"):
        synthetic_root(preset, w, 0, tiny=True)
    return w
