"""tonic structured arrays -> ep2t transform -> DataLoader with an EventBatch collate."""
import numpy as np
import torch
from tonic.transforms import Compose, Downsample

import ep2t
from ep2t.transforms import SampleEvents, ToEStatistic

sensor = (64, 48, 2)  # tonic's (W, H, P)
rng = np.random.default_rng(0)


def make_sample(n: int) -> np.ndarray:
    ev = np.zeros(n, dtype=[("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", np.int8)])
    ev["x"], ev["y"] = rng.integers(0, 64, n), rng.integers(0, 48, n)
    ev["t"], ev["p"] = np.sort(rng.integers(0, 50_000, n)), rng.integers(0, 2, n)
    return ev


samples = [make_sample(int(rng.integers(500, 2000))) for _ in range(6)]
# 1. hand-crafted grids inside a tonic pipeline
to_grid = Compose([Downsample(time_factor=1.0), ToEStatistic(sensor_size=sensor)])
print("E-Statistic per sample:", tuple(to_grid(samples[0].copy()).shape))
# 2. raw events batched for a learned representation: a collate building one EventBatch
loader = torch.utils.data.DataLoader(samples, batch_size=3, collate_fn=lambda xs: ep2t.EventBatch.from_tonic(
    [SampleEvents(1024, seed=0)(x) for x in xs], sensor_size=sensor, max_events=1024))
for batch in loader:
    print(batch)
