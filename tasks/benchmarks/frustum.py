"""``python -m tasks.benchmark frustum``: frustum selection of map points.

Half-space frustum test (four side planes through the crop corners + near/far, one
matmul) against projecting every point (vectorised) and against the per-point loop.
"""
from __future__ import annotations

import argparse
from typing import Dict, List

import numpy as np

from tasks.benchmarks.timing import format_table, median_time


def bench_frustum(args: argparse.Namespace) -> List[Dict[str, object]]:
    from tasks.data.e2p import frustum_mask, frustum_mask_naive, frustum_mask_projection

    rng = np.random.default_rng(0)
    K = np.array([[226.4, 0, 128.0], [0, 226.4, 128.0], [0, 0, 1]])
    rows = []
    for n in args.points:
        pts = rng.uniform([-8, -6, -3], [8, 6, 12], size=(n, 3))
        t_half = median_time(lambda: frustum_mask(pts, K, 256, 256), args.repeats)
        t_proj = median_time(lambda: frustum_mask_projection(pts, K, 256, 256), args.repeats)
        sub = pts[: min(n, 20000)]
        t_loop = median_time(lambda: frustum_mask_naive(sub, K, 256, 256), 1) * n / len(sub)
        same = np.array_equal(frustum_mask(pts, K, 256, 256), frustum_mask_projection(pts, K, 256, 256))
        rows.append({"map points": f"{n:,}", "half-space ms": f"{t_half * 1e3:.2f}", "projection ms": f"{t_proj * 1e3:.2f}",
                     "speed-up vs projection": f"{t_proj / t_half:.2f}x", "per-point loop ms (extrapolated)": f"{t_loop * 1e3:.0f}",
                     "speed-up vs loop": f"{t_loop / t_half:.0f}x", "same points": str(same)})
    print("frustum selection, 256x256 crop, uniform random map points, median of", args.repeats)
    print(format_table(rows, list(rows[0].keys())))
    return rows


def add_parser(sub) -> None:
    p = sub.add_parser("frustum", help="E2P frustum selection vs naive projection")
    p.add_argument("--points", type=int, nargs="+", default=[100_000, 1_000_000])
    p.add_argument("--repeats", type=int, default=7)
    p.set_defaults(fn=bench_frustum)
