"""``python -m tasks.benchmark synth``: event-simulator throughput at 346x260.

Reports simulated seconds per wall second and events per wall second for the 'normal'
and 'challenging' conditions of the E2P preset, and the renderer's cost per sample.
"""
from __future__ import annotations

import argparse
import time
from typing import Dict, List

import numpy as np

from .timing import format_table, median_time


def bench_synth(args: argparse.Namespace) -> List[Dict[str, object]]:
    from .synthetic.geometry import Pinhole
    from .synthetic.render import Renderer
    from .synthetic.scene import Scene
    from .synthetic.world import Conditions, record_sequence

    cam = Pinhole()
    rows = []
    for name in ("normal", "challenging"):
        cond = Conditions.preset(name, args.seconds)
        scene = Scene.room(0, hdr=cond.hdr)
        t0 = time.perf_counter()
        rec = record_sequence(scene, cam, cond, seed=1, lidar=False)
        wall_total = time.perf_counter() - t0
        st = rec["stats"]
        n = len(rec["events"])
        rows.append({"conditions": name, "simulated s": f"{args.seconds:.1f}", "events": f"{n:,}",
                     "events/sim s": f"{n / args.seconds:,.0f}", "render samples": st["accepted"] + st["rejected"],
                     "sim wall s": f"{st['sim_wall_s']:.1f}",
                     "sim s / wall s": f"{args.seconds / st['sim_wall_s']:.3f}",
                     "events / wall s": f"{n / st['sim_wall_s']:,.0f}",
                     "with frames+depth+flow wall s": f"{wall_total:.1f}"})
    r = Renderer(Scene.room(0), cam)
    from .synthetic.geometry import look_at

    T = look_at(np.array([0.0, 0.0, 1.8]), np.array([3.0, 1.0, 1.0]))
    t_render = median_time(lambda: r.render(T), 5)
    print(f"synthetic world benchmark, {cam.width}x{cam.height}, render {t_render * 1e3:.1f} ms per sample (CPU)")
    print(format_table(rows, list(rows[0].keys())))
    return rows


def add_parser(sub) -> None:
    p = sub.add_parser("synth", help="event simulator throughput at 346x260")
    p.add_argument("--seconds", type=float, default=1.0)
    p.set_defaults(fn=bench_synth)
