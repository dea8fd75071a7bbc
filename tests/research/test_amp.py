"""Mixed precision: EP2T and the experiments under torch.autocast.

Stated tolerance: under bf16 autocast EP2T's grid stays within 2 % (relative L2) and 0.05
(max abs; the grid is in [-1, 1]) of float32. bf16 keeps 8 mantissa bits, so the MLP
outputs carry ~0.4 % error; the neighbour search itself runs on float32 coordinates.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ep2t import EP2T, EP2TConfig, EventBatch
from tests.conftest import random_sample


def _grid_error(device: str, dtype) -> tuple:
    rng = np.random.default_rng(0)
    b = EventBatch.from_samples([random_sample(rng, 2000, 64, 64) for _ in range(2)], 64, 64).to(device)
    torch.manual_seed(0)
    m = EP2T(EP2TConfig(centres=(8, 8, 2), k=16)).to(device).eval()
    with torch.no_grad():
        ref = m(b)
        with torch.autocast(device, dtype=dtype):
            out = m(b)
    err = (out.float() - ref)
    return float(err.norm() / ref.norm()), float(err.abs().max())


def test_ep2t_bf16_autocast_cpu():
    rel, mx = _grid_error("cpu", torch.bfloat16)
    assert rel < 0.02 and mx < 0.05, (rel, mx)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_ep2t_autocast_cuda(dtype):
    rel, mx = _grid_error("cuda", dtype)
    assert rel < 0.02 and mx < 0.05, (rel, mx)


def test_ep2t_trains_under_bf16():
    rng = np.random.default_rng(1)
    b = EventBatch.from_samples([random_sample(rng, 500, 32, 32) for _ in range(2)], 32, 32)
    m = EP2T(EP2TConfig(centres=(3, 3, 2), k=4))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = m(b).float().square().mean()
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)


def test_experiment_under_bf16(tmp_path, work):
    from tasks.__main__ import main as tasks_main

    tasks_main(["flow", "train", "--model", "evflownet", "--preset", "tiny", "--amp", "bf16", "--work", str(work), "--out", str(tmp_path / "o")])
    rows = json.loads((tmp_path / "o" / "metrics.json").read_text())["rows"]
    assert all(np.isfinite(r["ep2t"]) and np.isfinite(r["baseline"]) for r in rows)
    with pytest.raises(ValueError, match="fp16 needs CUDA"):
        tasks_main(["flow", "train", "--model", "evflownet", "--no-ep2t", "--preset", "tiny", "--amp", "fp16", "--device", "cpu",
                    "--work", str(work), "--out", str(tmp_path / "o2")])
