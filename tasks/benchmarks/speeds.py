"""``python -m tasks.benchmark speeds --seeds 0-9``: do the flow and reconstruction presets'
sequences move the image equally fast in every world?

For each world seed and each of the two presets, every sequence's path is timed as the preset
times it (:func:`tasks.synthetic.world.speed_matched_trajectory`) and the mean GT flow per
frame interval of its recording is measured on every frame
(:func:`tasks.synthetic.world.recording_speed`, the written GT flow's mean), beside the same
path flown at its drawn speed (as the presets flew it before the timing; flow data v2,
reconstruction data v4). Per world and preset it prints the slowest and fastest sequence
and their ratio; no events are simulated, so a world takes seconds, not minutes. Challenging
sequences are divided by their speed factor, so every sequence is compared at normal speed.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Dict, List

from tasks.eval.stats import parse_seeds
from tasks.benchmarks.timing import format_table


def speed_rows(seed: int, preset: str, tiny: bool = False, duration: float = 5.0) -> List[Dict[str, object]]:
    """One row per sequence of ``preset`` in world ``seed``: the drawn and the timed path's
    pilot image speed (px per frame interval, at normal speed) and the target."""
    from tasks.synthetic.cli import tiny_camera, preset_scene, sequence_plan
    from tasks.synthetic.geometry import Pinhole
    from tasks.synthetic.world import Conditions, ImageSpeed, flight_trajectory, recording_speed, speed_matched_trajectory

    camera = tiny_camera() if tiny else Pinhole()
    spec = ImageSpeed()
    rows = []
    for name, cond_name, path_seed in sequence_plan(preset, seed):
        cond = Conditions.preset(cond_name, duration)
        scene = preset_scene(preset, seed, hdr=cond.hdr)
        drawn = recording_speed(scene, camera, flight_trajectory(scene, cond, path_seed), cond)
        _, info = speed_matched_trajectory(scene, camera, cond, path_seed, spec)
        rows.append({"seed": seed, "preset": preset, "sequence": name, "drawn px/frame": round(drawn / cond.speed, 3),
                     "timed px/frame": round(info["recording_px_per_frame"] / cond.speed, 3),
                     "target": round(info["target_px_per_frame"] / cond.speed, 3), "refine steps": info["refine_steps"],
                     "clipped": info["clipped"]})
    return rows


def spread(rows: List[Dict[str, object]], key: str) -> float:
    """Fastest / slowest sequence of ``rows`` by ``key``."""
    v = [float(r[key]) for r in rows]
    return max(v) / max(min(v), 1e-12)


def bench_speeds(args: argparse.Namespace) -> List[Dict[str, object]]:
    from tasks.runtime.progress import progress
    from tasks.synthetic.world import ImageSpeed

    seeds = parse_seeds(args.seeds)
    t0 = time.perf_counter()
    per_seq: List[Dict[str, object]] = []
    summary: List[Dict[str, object]] = []
    with progress(len(seeds) * len(args.presets), "worlds x presets", unit="preset") as bar:
        for seed in seeds:
            for preset in args.presets:
                rows = speed_rows(seed, preset, args.tiny, args.duration)
                per_seq += rows
                summary.append({"seed": seed, "preset": preset, "sequences": len(rows),
                                "drawn min-max px/frame": f"{min(r['drawn px/frame'] for r in rows):.2f}-{max(r['drawn px/frame'] for r in rows):.2f}",
                                "drawn fastest/slowest": f"{spread(rows, 'drawn px/frame'):.2f}",
                                "timed min-max px/frame": f"{min(r['timed px/frame'] for r in rows):.2f}-{max(r['timed px/frame'] for r in rows):.2f}",
                                "timed fastest/slowest": f"{spread(rows, 'timed px/frame'):.2f}",
                                "refined": sum(r["refine steps"] > 0 for r in rows), "clipped": sum(bool(r["clipped"]) for r in rows)})
                bar.update(1)
    print(f"\nimage speed of the flow / reconstruction presets' sequences (mean GT flow over all pixels and frames of "
          f"the recording, px per frame interval at normal speed; target {per_seq[0]['target']}, accepted within "
          f"{100 * ImageSpeed().tolerance:.0f} %; refined: sequences whose first timing missed it); {time.perf_counter() - t0:.0f} s")
    print(format_table(summary, list(summary[0])))
    for preset in args.presets:
        rs = [r for r in per_seq if r["preset"] == preset]
        print(f"{preset}: over all worlds' sequences, fastest/slowest drawn {spread(rs, 'drawn px/frame'):.2f}, "
              f"timed {spread(rs, 'timed px/frame'):.2f}")
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"sequences": per_seq, "summary": summary}, indent=2))
        print(f"written: {out}")
    return summary


def add_parser(sub) -> None:
    p = sub.add_parser("speeds", help="flow / reconstruction presets: image speed of every sequence over world seeds, drawn vs timed")
    p.add_argument("--seeds", default="0-9", help="world seeds: 0-9, 0,3,5 or 0-2,7")
    p.add_argument("--presets", nargs="+", choices=["flow", "recon"], default=["flow", "recon"])
    p.add_argument("--duration", type=float, default=5.0, help="recording length (s); the presets record 5 s")
    p.add_argument("--tiny", action="store_true", help="the --tiny presets' 64x48 camera (for tests)")
    p.add_argument("--out", default="runs/benchmarks/speeds.json", help="per-sequence rows as JSON ('' for none)")
    p.set_defaults(fn=bench_speeds)
