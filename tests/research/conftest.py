"""Fixtures of the research code's tests (adapters/, tasks/)."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def work(tmp_path_factory):
    """Tiny synthetic data of the flow, recon and recognition presets (real file layouts), generated once."""
    from tasks.experiments.generalisation.common import synthetic_root

    w = tmp_path_factory.mktemp("gen_data")
    for preset in ("flow", "recon", "recognition"):
        synthetic_root(preset, w, 0, tiny=True)
    return w
