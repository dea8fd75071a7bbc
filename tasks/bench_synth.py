"""``python -m tasks.benchmark synth``: renderer and event-simulator throughput at 346x260.

First the renderer, reference against candidate in this process: the plain render (every
ray against every box) and the culled one (each box against its projected rectangle's
rays), interleaved over the poses of world 0's flights; it prints ms per pose, the ratio
and whether every output is bit-identical. Then simulated seconds per wall second and events per wall
second for the 'normal' and 'challenging' conditions of the E2P preset.

``--sequences S``: instead, world 0's whole E2P preset (six flights of ``S`` simulated
seconds, the pilot, files and figures) written one sequence at a time in this process (the
reference) and two at a time in worker processes (the default on 2 cores,
:func:`tasks.synthetic.cli.run_sequences`), in ``--rounds`` interleaved rounds; it prints the
wall times, their ratio and whether every flight's events have the same SHA-1.
"""
from __future__ import annotations

import argparse
import hashlib
import time
from typing import Dict, List

import numpy as np

from .timing import format_table, median_time


def bench_synth(args: argparse.Namespace) -> List[Dict[str, object]]:
    if args.sequences:
        return sequences_ab(args.sequences, args.rounds)
    from .synthetic.geometry import Pinhole
    from .synthetic.render import Renderer
    from .synthetic.scene import Scene
    from .synthetic.world import Conditions, record_sequence

    cam = Pinhole()
    render_ab(cam, args.poses)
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


def render_ab(cam, n_poses: int, rounds: int = 2) -> List[Dict[str, object]]:
    """Plain against culled render: ms per pose (median of three passes over ``n_poses`` poses
    per flight of world 0, both conditions; ``rounds`` rounds of plain then culled, so a
    slow spell of the machine falls on both), the speed-up, and whether every output is
    bit-identical to the plain render's."""
    from .synthetic.cli import preset_scene, sequence_plan
    from .synthetic.render import Renderer
    from .synthetic.world import Conditions, flight_trajectory

    views = []
    for name, cond_name, path_seed in sequence_plan("e2p", 0):
        cond = Conditions.preset(cond_name, 3.0)
        scene = preset_scene("e2p", 0, hdr=cond.hdr)
        traj = flight_trajectory(scene, cond, path_seed, base_seed=7)
        views += [(scene, traj.pose(float(t))) for t in np.linspace(0, cond.duration, n_poses)]
    scenes = {id(sc): sc for sc, _ in views}

    def timed(cull: bool):
        renderers = {k: Renderer(sc, cam, cull=cull) for k, sc in scenes.items()}
        # timed passes keep no output (held outputs change what the heap does); an untimed
        # pass then digests every output for the bit comparison
        sec = median_time(lambda: [renderers[id(sc)].render(T) for sc, T in views], 3)
        digests = [hashlib.sha1(b"".join(v.tobytes() for v in renderers[id(sc)].render(T).values())).hexdigest() for sc, T in views]
        return sec / len(views), digests

    rows = []
    for r in range(rounds):
        (plain, ref), (culled, digests) = timed(False), timed(True)
        rows.append({"round": r + 1, "plain (reference) ms / pose": f"{plain * 1e3:.2f}", "culled ms / pose": f"{culled * 1e3:.2f}",
                     "plain / culled": f"{plain / culled:.2f}", "bit-identical": "yes" if digests == ref else "NO"})
    print(f"render A/B: {len(views)} poses of world 0's six flights, {cam.width}x{cam.height}, CPU")
    print(format_table(rows, list(rows[0].keys())))
    return rows


def sequences_ab(seconds: float, rounds: int = 1, workers: int = 2) -> List[Dict[str, object]]:
    """World 0's E2P preset written with one sequence at a time (in process) against
    ``workers`` at a time, ``rounds`` rounds of (one, then ``workers``) into a temporary folder:
    wall seconds each, the ratio, and whether the six flights' event SHA-1s are equal."""
    import tempfile
    from pathlib import Path

    from .synthetic.cli import run_preset

    rows = []
    with tempfile.TemporaryDirectory(prefix="ep2t-bench-sequences-") as tmp:
        for r in range(rounds):
            wall, sha = {}, {}
            for w in (1, workers):
                t0 = time.perf_counter()
                info = run_preset("e2p", Path(tmp) / f"r{r}w{w}", seed=0, duration=seconds, workers=w)
                wall[w] = time.perf_counter() - t0
                sha[w] = {n: q["events_sha1"] for n, q in info["sequences"].items()}
            rows.append({"round": r + 1, "one at a time (reference) s": f"{wall[1]:.1f}", f"{workers} at a time s": f"{wall[workers]:.1f}",
                         "ratio": f"{wall[1] / wall[workers]:.2f}", "same events (SHA-1)": "yes" if sha[1] == sha[workers] else "NO"})
    print(f"E2P preset A/B: world 0, six flights of {seconds:g} s, one sequence at a time against {workers}, CPU")
    print(format_table(rows, list(rows[0].keys())))
    return rows


def add_parser(sub) -> None:
    p = sub.add_parser("synth", help="event simulator throughput at 346x260")
    p.add_argument("--seconds", type=float, default=1.0)
    p.add_argument("--poses", type=int, default=10, help="render A/B: poses per flight")
    p.add_argument("--sequences", type=float, default=0.0,
                   help="S > 0: instead, the E2P preset's sequences one at a time against two at a time (S simulated seconds per flight)")
    p.add_argument("--rounds", type=int, default=1, help="--sequences: interleaved rounds")
    p.set_defaults(fn=bench_synth)
