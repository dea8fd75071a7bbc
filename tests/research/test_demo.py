"""The README's main job (the end-to-end demo) runs and writes what it promises."""
from __future__ import annotations

import h5py

from tasks.experiments.demo import run_demo


def test_demo_end_to_end(tmp_path, capsys):
    run_demo(tmp_path, seconds=0.6, seed=0)
    out = capsys.readouterr().out
    assert "EP2T (fast path, CPU)" in out and "(4, 77, 256, 256)" in out or "77, 256, 256)" in out
    assert (tmp_path / "demo_grids.png").stat().st_size > 10_000
    with h5py.File(tmp_path / "demo_flying_data.hdf5") as f:
        assert f["davis/left/events"].shape[0] >= 20_000
