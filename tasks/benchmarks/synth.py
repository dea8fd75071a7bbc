"""``python -m tasks.benchmark synth``: renderer and event-simulator throughput at 346x260.

First the renderer, reference against candidates in this process: the plain render (every
ray against every box, plain arithmetic), the culled one (each box against its projected
rectangle's rays) and the culled one with the fast exact arithmetic (the default),
interleaved over the poses of world 0's flights; it prints ms per pose, the ratios and
whether every output is bit-identical to the reference's. Then the same renders with glibc's
default malloc settings against freed memory kept for reuse (:mod:`tasks.runtime.malloc`), each in a
child process of its own: ms, page faults and system time per pose. Then simulated seconds
per wall second and events per wall second for the 'normal' and 'challenging' conditions of
the E2P preset.

``--sequences S``: instead, world 0's whole E2P preset (its eight flights of ``S`` simulated
seconds, the pilot, files and figures) written one sequence at a time in this process (the
reference) and two at a time in worker processes (the default on 2 cores,
:func:`tasks.synthetic.cli.run_sequences`), in ``--rounds`` interleaved rounds; it prints the
wall times, their ratio and whether every flight's events have the same SHA-1.

``--build S``: instead, the E2P caches of world 0 (flights of ``S`` simulated seconds, generated
first on a two-worker pool; ``--raw DIR`` reuses a generated world) built in this process, one
split after another (the reference), against on the same pool, warm, two splits at a time (as
the main job builds them after the flights, :func:`tasks.data.cli.build` with ``pool``), in
``--rounds`` interleaved rounds; it prints the wall times, their ratio and whether the caches
are the same bits (a SHA-1 of every split file's datasets and attributes but its build id).
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import time
from typing import Dict, List

import numpy as np

from tasks.benchmarks.timing import format_table, median_time


def bench_synth(args: argparse.Namespace) -> List[Dict[str, object]]:
    if args.sequences:
        return sequences_ab(args.sequences, args.rounds)
    if args.build or args.raw:
        return build_ab(args.raw, args.build or 3.0, args.rounds)
    from tasks.synthetic.geometry import Pinhole
    from tasks.synthetic.render import Renderer
    from tasks.synthetic.scene import Scene
    from tasks.synthetic.world import Conditions, record_sequence

    cam = Pinhole()
    if args.render_child:
        return render_child(cam, args.poses, args.render_child)
    render_ab(cam, args.poses)
    malloc_ab(args.poses, args.rounds_malloc)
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
    from tasks.synthetic.geometry import look_at

    T = look_at(np.array([0.0, 0.0, 1.8]), np.array([3.0, 1.0, 1.0]))
    t_render = median_time(lambda: r.render(T), 5)
    print(f"synthetic world benchmark, {cam.width}x{cam.height}, render {t_render * 1e3:.1f} ms per sample (CPU)")
    print(format_table(rows, list(rows[0].keys())))
    return rows


def render_ab(cam, n_poses: int, rounds: int = 2) -> List[Dict[str, object]]:
    """The render's reference against its two speed-ups, in ``rounds`` interleaved rounds:

    * plain: every ray against every box, with the plain arithmetic
      (:func:`tasks.synthetic.geometry.reference_arithmetic`): the reference;
    * culled: each box against its projected rectangle's rays, plain arithmetic;
    * culled + fast arithmetic: also the short row sums as column additions
      (:func:`~tasks.synthetic.geometry.column_sum`): the renderer's default.

    ms per pose (median of three passes over ``n_poses`` poses per flight of world 0, both
    conditions), the speed-ups over the reference, and whether every output is
    bit-identical to the reference's."""
    from tasks.synthetic.geometry import reference_arithmetic
    from tasks.synthetic.render import RENDER_THREADS, Renderer

    views = _world0_views(n_poses)
    scenes = {id(sc): sc for sc, _ in views}

    def timed(cull: bool, fast: bool):
        renderers = {k: Renderer(sc, cam, cull=cull) for k, sc in scenes.items()}
        with contextlib.nullcontext() if fast else reference_arithmetic():
            # timed passes keep no output (held outputs change what the heap does); an untimed
            # pass then digests every output for the bit comparison
            sec = median_time(lambda: [renderers[id(sc)].render(T) for sc, T in views], 3)
            digests = [hashlib.sha1(b"".join(v.tobytes() for v in renderers[id(sc)].render(T).values())).hexdigest() for sc, T in views]
        return sec / len(views), digests

    rows = []
    for r in range(rounds):
        (plain, ref), (culled, d_culled), (fast, d_fast) = timed(False, False), timed(True, False), timed(True, True)
        rows.append({"round": r + 1, "plain (reference) ms / pose": f"{plain * 1e3:.2f}", "culled ms / pose": f"{culled * 1e3:.2f}",
                     "culled + fast arithmetic ms / pose": f"{fast * 1e3:.2f}",
                     "plain / culled": f"{plain / culled:.2f}", "plain / culled + fast": f"{plain / fast:.2f}",
                     "culled / culled + fast": f"{culled / fast:.2f}",
                     "bit-identical": "yes" if d_culled == ref and d_fast == ref else "NO"})
    print(f"render A/B: {len(views)} poses of world 0's {_flights()} flights, {cam.width}x{cam.height}, CPU, "
          f"{RENDER_THREADS} torch threads in the renders")
    print(format_table(rows, list(rows[0].keys())))
    return rows


def _flights() -> int:
    """How many flights the E2P preset records."""
    from tasks.synthetic.cli import sequence_plan

    return len(sequence_plan("e2p", 0))


def _world0_views(n_poses: int):
    """``(scene, T_wc)`` at ``n_poses`` times of each of world 0's flights (3 s each)."""
    from tasks.synthetic.cli import preset_scene, sequence_plan
    from tasks.synthetic.world import Conditions, flight_trajectory

    views = []
    for name, cond_name, path_seed in sequence_plan("e2p", 0):
        cond = Conditions.preset(cond_name, 3.0)
        scene = preset_scene("e2p", 0, hdr=cond.hdr)
        traj = flight_trajectory(scene, cond, path_seed, base_seed=7)
        views += [(scene, traj.pose(float(t))) for t in np.linspace(0, cond.duration, n_poses)]
    return views


def render_child(cam, n_poses: int, mode: str) -> Dict[str, object]:
    """In a child process of :func:`malloc_ab`: with ``mode`` "kept", freed memory kept
    (:func:`tasks.runtime.malloc.keep_freed_memory`), with "defaults" glibc's own settings; renders
    the views once (warm-up), then times a second pass and prints one JSON line: ms, minor
    page faults and system ms per pose, and a SHA-1 of every output."""
    import json
    import resource

    from tasks.runtime.malloc import keep_freed_memory
    from tasks.synthetic.render import Renderer

    kept = keep_freed_memory() if mode == "kept" else False
    views = _world0_views(n_poses)
    renderers = {id(sc): Renderer(sc, cam) for sc, _ in views}
    digest = hashlib.sha1()
    for sc, T in views:  # warm-up, and the outputs' digest
        digest.update(b"".join(v.tobytes() for v in renderers[id(sc)].render(T).values()))
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for sc, T in views:
        renderers[id(sc)].render(T)
    wall, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
    n = len(views)
    out = {"mode": mode, "kept": kept, "ms": wall / n * 1e3, "faults": (r1.ru_minflt - r0.ru_minflt) / n,
           "sys_ms": (r1.ru_stime - r0.ru_stime) / n * 1e3, "sha1": digest.hexdigest()}
    print(json.dumps(out))
    return out


def malloc_ab(n_poses: int, rounds: int = 2) -> List[Dict[str, object]]:
    """Renders with glibc's default malloc settings (the reference) against freed memory kept
    for reuse (:mod:`tasks.runtime.malloc`, what the project's processes run with). The setting holds
    for a whole process, so each side runs in a child process of its own
    (:func:`render_child`), ``rounds`` rounds of (defaults, kept); it prints ms, page faults and
    system time per pose, the ratio, and whether both rendered the same bits."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[2])
    rows = []
    for r in range(rounds):
        res = {}
        for mode in ("defaults", "kept"):
            env = dict(os.environ, EP2T_MALLOC_DEFAULTS="1" if mode == "defaults" else "0")
            env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
            done = subprocess.run([sys.executable, "-m", "tasks.benchmark", "synth", "--render-child", mode, "--poses", str(n_poses)],
                                  env=env, capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError(f"the {mode!r} render child failed (exit {done.returncode}):\n{done.stderr[-2000:]}")
            res[mode] = json.loads(done.stdout.strip().splitlines()[-1])
        d, k = res["defaults"], res["kept"]
        rows.append({"round": r + 1, "glibc defaults (reference) ms / pose": f"{d['ms']:.2f}", "freed memory kept ms / pose": f"{k['ms']:.2f}",
                     "ratio": f"{d['ms'] / k['ms']:.2f}", "page faults / pose": f"{d['faults']:.0f} -> {k['faults']:.0f}",
                     "system ms / pose": f"{d['sys_ms']:.1f} -> {k['sys_ms']:.1f}",
                     "bit-identical": "yes" if d["sha1"] == k["sha1"] else "NO"})
        if not k["kept"]:
            rows[-1]["bit-identical"] += " (not applied here: not glibc)"
    print(f"malloc A/B: the same renders, each side in a child process, {rounds} rounds")
    print(format_table(rows, list(rows[0].keys())))
    return rows


def sequences_ab(seconds: float, rounds: int = 1, workers: int = 2) -> List[Dict[str, object]]:
    """World 0's E2P preset written with one sequence at a time (in process) against
    ``workers`` at a time, ``rounds`` rounds of (one, then ``workers``) into a temporary folder:
    wall seconds each, the ratio, and whether every flight's event SHA-1s are equal."""
    import tempfile
    from pathlib import Path

    from tasks.synthetic.cli import run_preset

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
    print(f"E2P preset A/B: world 0, {_flights()} flights of {seconds:g} s, one sequence at a time against {workers}, CPU")
    print(format_table(rows, list(rows[0].keys())))
    return rows


def cache_sha1(folder) -> str:
    """SHA-1 of an E2P cache folder's split files (``tasks.data.cli.build``): every dataset's
    name, dtype, shape and bytes and every attribute but the build id, split by split."""
    from pathlib import Path

    import h5py

    h = hashlib.sha1()
    for f in sorted(Path(folder).glob("*.h5")):
        with h5py.File(f, "r") as g:
            h.update(f.name.encode())
            for k in sorted(g):
                a = g[k][()]
                h.update(f"{k}:{a.dtype}:{a.shape}".encode())
                h.update(np.ascontiguousarray(a).tobytes())
            for k in sorted(g.attrs):
                if k != "build_id":
                    h.update(f"{k}={g.attrs[k]!r}".encode())
    return h.hexdigest()


def build_ab(raw=None, seconds: float = 3.0, rounds: int = 1, workers: int = 2, build_kw=None) -> List[Dict[str, object]]:
    """The E2P caches of the world in ``raw`` (None: world 0's E2P preset with flights of
    ``seconds``, generated first on the pool) built in process against on a warm pool of
    ``workers``, ``rounds`` rounds of (in process, on the pool), into a temporary folder:
    wall seconds each, the ratio and whether the caches' :func:`cache_sha1` agree.
    ``build_kw``: :func:`tasks.data.cli.build`'s settings (default: the quick registration
    profile's, :func:`tasks.experiments.worlds.build_kwargs`)."""
    import tempfile
    from pathlib import Path

    from tasks.data.cli import build
    from tasks.runtime.pool import job_pool
    from tasks.experiments.registration.profile import Profile
    from tasks.synthetic.cli import run_preset
    from tasks.experiments.worlds import SPLITS, build_kwargs

    kw = build_kw if build_kw is not None else build_kwargs(Profile.get("quick"))
    rows = []
    with tempfile.TemporaryDirectory(prefix="ep2t-bench-build-") as tmp, job_pool(workers) as pool:
        label = f"world 0 (flights of {seconds:g} s)" if raw is None else str(raw)
        if raw is None:
            raw = Path(tmp) / "raw"
            run_preset("e2p", raw, seed=0, duration=seconds, pool=pool)  # also warms the pool's workers
        else:
            from tasks.runtime.pool import run_jobs

            run_jobs(_warm, list(range(workers)), pool)  # the workers' imports, as after the flights
        for r in range(rounds):
            wall, sha = {}, {}
            for side, p in (("in process", None), ("pool", pool)):
                out = Path(tmp) / f"cache_r{r}_{side.replace(' ', '_')}"
                t0 = time.perf_counter()
                build(Path(raw), out, SPLITS, seed=0, pool=p, **kw)
                wall[side] = time.perf_counter() - t0
                sha[side] = cache_sha1(out)
            rows.append({"round": r + 1, "in process, one split after another (reference) s": f"{wall['in process']:.1f}",
                         f"warm pool of {workers}, splits side by side s": f"{wall['pool']:.1f}",
                         "ratio": f"{wall['in process'] / wall['pool']:.2f}",
                         "same caches (SHA-1)": "yes" if sha["in process"] == sha["pool"] else "NO"})
    print(f"E2P build A/B: {label}, in process against a warm pool of {workers}, CPU")
    print(format_table(rows, list(rows[0].keys())))
    return rows


def _warm(_) -> int:
    """A pool job that loads what a flight worker has loaded (the E2P build's modules)."""
    from tasks.data import cli, e2p  # noqa: F401
    from tasks.synthetic import cli as synth_cli  # noqa: F401

    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("synth", help="event simulator throughput at 346x260")
    p.add_argument("--seconds", type=float, default=1.0)
    p.add_argument("--poses", type=int, default=10, help="render A/B: poses per flight")
    p.add_argument("--sequences", type=float, default=0.0,
                   help="S > 0: instead, the E2P preset's sequences one at a time against two at a time (S simulated seconds per flight)")
    p.add_argument("--rounds", type=int, default=1, help="--sequences, --build: interleaved rounds")
    p.add_argument("--build", type=float, default=0.0,
                   help="S > 0: instead, world 0's E2P caches (flights of S simulated seconds) built in process against on a warm pool of two")
    p.add_argument("--raw", default=None, help="--build: the generated world to build from (a folder of python -m tasks synth --preset e2p)")
    p.add_argument("--rounds-malloc", type=int, default=2, help="malloc A/B: rounds of (glibc defaults, freed memory kept)")
    p.add_argument("--render-child", choices=("defaults", "kept"), default=None, help=argparse.SUPPRESS)
    p.set_defaults(fn=bench_synth)
