"""``python -m tasks.benchmark tensorize``: ep2t's count image and voxel grid against tonic's."""
from __future__ import annotations

import argparse
from typing import Dict, List

import numpy as np
import torch

from tasks.benchmarks.timing import format_table, median_time


def _random_events(n: int, size: int, seed: int) -> np.ndarray:
    """Uniformly random events as a tonic structured array, time-sorted, t in us."""
    rng = np.random.default_rng(seed)
    ev = np.zeros(n, dtype=[("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", np.int8)])
    ev["x"] = rng.integers(0, size, n)
    ev["y"] = rng.integers(0, size, n)
    ev["t"] = np.sort(rng.integers(0, 50_000, n))
    ev["p"] = rng.integers(0, 2, n)
    return ev


def bench_tensorize(args: argparse.Namespace) -> List[Dict[str, object]]:
    import tonic.transforms as tt

    from ep2t import EventBatch, count_image, voxel_grid

    size = args.size
    sensor = (size, size, 2)
    rows: List[Dict[str, object]] = []
    for n in args.events:
        ev = _random_events(n, size, seed=n)
        batch = EventBatch.from_tonic(ev, sensor)
        cases = {
            "count image": (
                lambda: tt.ToFrame(sensor_size=sensor, event_count=n)(ev.copy()),
                lambda: count_image(batch),
                lambda: count_image(EventBatch.from_tonic(ev, sensor)),
            ),
            "voxel grid (3 bins)": (
                lambda: tt.ToVoxelGrid(sensor_size=sensor, n_time_bins=3)(ev.copy()),
                lambda: voxel_grid(batch, 3),
                lambda: voxel_grid(EventBatch.from_tonic(ev, sensor), 3),
            ),
        }
        copy_time = median_time(lambda: ev.copy(), args.repeats)
        for name, (ref, cand, cand_e2e) in cases.items():
            t_ref = max(median_time(ref, args.repeats) - copy_time, 1e-9)
            t_c = median_time(cand, args.repeats)
            t_e2e = median_time(cand_e2e, args.repeats)
            rows.append(
                {
                    "representation": name,
                    "events": f"{n:,}",
                    "tonic Mev/s": f"{n / t_ref / 1e6:.1f}",
                    "ep2t Mev/s": f"{n / t_c / 1e6:.1f}",
                    "ratio": f"{t_ref / t_c:.1f}x",
                    "ep2t+from_tonic Mev/s": f"{n / t_e2e / 1e6:.1f}",
                    "ratio (e2e)": f"{t_ref / t_e2e:.1f}x",
                }
            )
    print(f"tensorize benchmark: {size}x{size}, uniform random events, {torch.get_num_threads()} torch threads, "
          f"median of {args.repeats}; tonic time excludes the input copy it needs (it edits p in place)")
    print(format_table(rows, list(rows[0].keys())))
    return rows


def add_parser(sub) -> None:
    p = sub.add_parser("tensorize", help="ep2t tensorisers vs tonic")
    p.add_argument("--events", type=int, nargs="+", default=[20_000, 1_000_000])
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--repeats", type=int, default=7)
    p.set_defaults(fn=bench_tensorize)
