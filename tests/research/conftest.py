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


@pytest.fixture
def flow_step_ctx():
    """A step context for BTEB stage 1's step alone: a flow "network" giving zero flow, no
    autocast, no optimiser step (for tests of what the step hands the loss)."""
    import torch

    class Ctx:
        models = {"flow": lambda ev: [torch.zeros(1, 2, 4, 4, requires_grad=True)]}

        @staticmethod
        def autocast():
            return torch.autocast("cpu", enabled=False)

        @staticmethod
        def backward_step(loss, name):
            pass

    return Ctx
