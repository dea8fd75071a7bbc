"""``python -m tasks synth --preset <e2p|flow|recon|recognition> --out DIR --seed S [--tiny]``.

Presets (the full sizes run on a 2-core CPU; ``--tiny`` shrinks everything for tests):

* ``e2p``: one room; ``indoor_flying1..4`` (normal, 10 s each, as MVSEC's E2P split:
  train 1-3, test 4), ``indoor_flying4_challenging`` (same layout with HDR emitters,
  fast motion, low light), ``indoor_flying5`` (normal: the validation flight, which
  MVSEC lacks, for model selection and calibration), ``indoor_flying6`` /
  ``indoor_flying6_challenging`` (a second test flight per condition, along its own path) and
  ``indoor_flying5_challenging`` (the validation flight under the challenging conditions: the
  baselines' gates on that condition);
  MVSEC HDF5 layout + calibration, the dense map (``.pcd``), and ``vector/``: the first
  sequence in the VECtor layout. The world's contrast threshold is set by a pilot along the
  base path (``tasks.synthetic.world.EventRate``), so that every world gives a comparable
  number of events per flight; the manifest's ``event_rate`` says how.
* ``flow``: seven MVSEC-layout sequences with GT flow, 5 s: ``flow_train``, ``flow_train2``,
  ``flow_train3`` (train), ``flow_val`` (model selection), ``flow_test``, ``flow_test2``,
  ``flow_test3`` (test); :data:`FLOW_SPLITS` names them.
* ``recon``: eight ECD-layout sequence folders, 5 s, in a room textured almost everywhere
  (as ECD's scenes are): ``recon_seq1``, ``recon_seq4``, ``recon_seq5`` (train, as ECD's
  several training sequences), ``recon_seq6`` (validation: model selection), ``recon_seq3``,
  ``recon_seq7``, ``recon_seq8`` (test), ``recon_seq2`` (challenging test);
  :data:`RECON_SPLITS` names them.
  The flow and recon sequences are independent random paths, each retimed to one image speed
  (``tasks.synthetic.world.ImageSpeed``: 1.5 px of mean GT flow per frame at normal speed on
  the DAVIS lens), so that train, validation and test move the image equally fast in every
  world; each sequence's ``image_speed`` and ``gt_flow_px_per_frame`` in the manifest say so.
* ``recognition``: an N-Caltech101-like tree of ``.bin`` files and an N-Cars-like tree of
  ``.dat`` files.
Every preset writes ``manifest.json`` / ``MANIFEST.md`` and a figure per sequence.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from tasks.core.argtypes import nonnegative_int, positive_float
from tasks.runtime import isa
from tasks.runtime.malloc import keep_freed_memory
from tasks.runtime.progress import PlainProgress, progress
from tasks.eval.figures import pyplot, save
from tasks.synthetic.geometry import Pinhole
from tasks.synthetic.render import RENDER_THREADS, render_threads
from tasks.synthetic.scene import Scene
from tasks.synthetic.sensors import T_CAM_LIDAR
from tasks.synthetic.preview import sequence_figure
from tasks.synthetic.world import (Conditions, EventRate, ImageSpeed, flight_trajectory, log_variation, record_sequence,
                    speed_matched_trajectory, write_manifest)
from tasks.synthetic.writers import write_ecd, write_mvsec, write_pcd, write_vector

PRESETS = ("e2p", "flow", "recon", "recognition")

# the (train, val) shares of the N-Caltech101-like set's files (the rest: test); real
# N-Caltech101 is split 70 / 15 / 15
NCALTECH_LIKE_SPLIT = (0.3, 0.1)
NCARS_LIKE_VAL_SHARE = 0.25  # of the N-Cars-like training folder (real N-Cars: tasks.data.recognition.ncars's 0.1)
# the flow preset's sequences per split (train, validation for model selection, test)
FLOW_SPLITS = {"train": ("flow_train", "flow_train2", "flow_train3"), "val": ("flow_val",),
               "test": ("flow_test", "flow_test2", "flow_test3")}
# the recon preset's sequence folders per split
RECON_SPLITS = {"train": ("recon_seq1", "recon_seq4", "recon_seq5"), "val": ("recon_seq6",),
                "test": ("recon_seq3", "recon_seq7", "recon_seq8"), "test_challenging": ("recon_seq2",)}


def tiny_camera() -> Pinhole:
    return Pinhole(64, 48, 42.0, 42.0, 32.0, 24.0)


def _bar(total: float, desc: str):
    if mp.parent_process() is not None:
        # in a worker of run_sequences: plain lines (two processes' tqdm bars would overwrite each other on a terminal)
        return PlainProgress(round(total, 3), desc, unit="sim s", fmt="{:.2f}")
    return progress(round(total, 3), desc, unit="sim s", fmt="{:.2f}",
                    bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} {unit} [{elapsed}<{remaining}]")


def record_sequence_of(scene, camera, cond, seed, desc, base_seed=None, trajectory=None) -> Dict:
    bar = _bar(cond.duration, desc)
    last = [0.0]

    def progress(t):
        bar.update(t - last[0])
        last[0] = t

    rec = record_sequence(scene, camera, cond, seed, progress=progress, base_seed=base_seed, trajectory=trajectory)
    bar.close()
    return rec


def _seq_info(rec: Dict, cond: Conditions) -> Dict:
    ev = rec["events"]
    dur = cond.duration
    return {"conditions": cond.name, "duration_s": dur, "events": int(len(ev)),
            "events_per_s": round(len(ev) / dur), "frames": int(len(rec["frames"])),
            "lidar_scans": len(rec["scans"]), "sim_wall_s": round(rec["stats"]["sim_wall_s"], 1),
            "render_samples": rec["stats"]["accepted"] + rec["stats"]["rejected"],
            "contrast": cond.sim.contrast, "sigma": cond.sim.sigma, "refractory_s": cond.sim.refractory,
            # the same seed must give the same events on every machine: compare these to check
            "events_sha1": events_fingerprint(ev)}


def gt_flow_speed(flow: np.ndarray) -> float:
    """Mean GT flow magnitude (px per frame interval) of ``flow [N, 2, H, W]`` over all
    frames and pixels (the written data's own check of :class:`ImageSpeed`'s pilot)."""
    return round(float(np.hypot(flow[:, 0], flow[:, 1]).mean()), 4) if len(flow) else 0.0


def events_fingerprint(events: np.ndarray) -> str:
    """SHA-1 (first 16 hex digits) of an event array's bytes: equal iff the events are bit-identical."""
    return hashlib.sha1(np.ascontiguousarray(events).tobytes()).hexdigest()[:16]


def sequence_plan(preset: str, seed: int, attempt: int = 0) -> List[Tuple[str, str, int]]:
    """``(name, conditions, path seed)`` of every sequence a sequence preset records, in order."""
    paths = seed + 100_000 * attempt
    if preset == "e2p":
        names = [(f"indoor_flying{i}", "normal", paths * 10 + i) for i in (1, 2, 3, 4)]
        names.append(("indoor_flying4_challenging", "challenging", paths * 10 + 4))
        # the validation flight last, from a seed of its own: flights 1-4 stay those of earlier versions
        names.append(("indoor_flying5", "normal", paths * 10 + 5))
        # a second test flight per condition (a test set of two flights, not one, for power),
        # after the others: flights 1-5 stay those of earlier versions
        names += [("indoor_flying6", "normal", paths * 10 + 6), ("indoor_flying6_challenging", "challenging", paths * 10 + 6)]
        # the validation flight under the challenging conditions, last (the others keep their bits):
        # a baseline's gate is measured on each condition it is tested on
        names.append(("indoor_flying5_challenging", "challenging", paths * 10 + 5))
        return names
    if preset == "flow":
        # the first three as in earlier versions (the same bits); then two more training and two
        # more test paths, each from its own seed: a test set of three sequences, not one, for power
        return [("flow_train", "normal", seed * 10 + 1), ("flow_test", "normal", seed * 10 + 2), ("flow_val", "normal", seed * 10 + 3),
                ("flow_train2", "normal", seed * 10 + 4), ("flow_train3", "normal", seed * 10 + 5),
                ("flow_test2", "normal", seed * 10 + 6), ("flow_test3", "normal", seed * 10 + 7)]
    if preset == "recon":
        return [("recon_seq1", "normal", seed * 10 + 1), ("recon_seq2", "challenging", seed * 10 + 2),
                ("recon_seq3", "normal", seed * 10 + 3), ("recon_seq4", "normal", seed * 10 + 4),
                ("recon_seq5", "normal", seed * 10 + 5), ("recon_seq6", "normal", seed * 10 + 6),
                # two more test paths after the others (seq1-6 keep their bits): three test sequences
                ("recon_seq7", "normal", seed * 10 + 7), ("recon_seq8", "normal", seed * 10 + 8)]
    raise ValueError(f"preset {preset!r} records no sequences (one of 'e2p', 'flow', 'recon')")


def preset_scene(preset: str, seed: int, hdr: bool = False) -> Scene:
    """The room of a sequence preset's world ``seed`` (``hdr``: with the challenging emitters)."""
    # ECD's sequences (shapes, poster, boxes, dynamic) are textured almost everywhere; the
    # reconstruction preset's room is too (posters over ~half of the surface, stronger
    # contrast), so a mean image is no longer a near-perfect guess of every frame.
    texture = dict(patch_level=0.0, stripe_contrast=0.5) if preset == "recon" else {}
    return dataclasses.replace(Scene.room(seed, hdr=hdr), **texture)


def run_preset(preset: str, out: Path, seed: int = 0, tiny: bool = False, duration: Optional[float] = None, attempt: int = 0,
               workers: int = 0, pool=None) -> Dict:
    """Generate ``preset`` into ``out``; returns the manifest.

    ``attempt`` (e2p only) redraws the flights' paths in the same room, deterministically:
    attempt ``k`` of seed ``s`` draws its paths from ``s + 100000 k`` (attempt 0 is the seed's
    own world). A caller that refuses a world (too few queries, no revisited views) asks for
    the next attempt. The files are the same on every machine: rendering runs with a fixed
    thread count (:data:`tasks.synthetic.render.RENDER_THREADS`), set once here, and with
    numpy's and torch's kernels pinned to one instruction set (:mod:`tasks.runtime.isa`): a caller
    that loaded numpy or torch before ``tasks`` (so is not pinned) gets its data from a
    pinned child process, ``python -m tasks synth``. ``manifest.json`` records under ``cpu``
    what the generating process ran. ``workers``: sequences recorded at a time
    (:func:`run_sequences`; 0: :func:`sequence_workers`), or ``pool``: a
    :class:`tasks.runtime.pool.JobPool` to record them on (not used when the data come from a pinned
    child); the files depend on neither."""
    # cheap checks first: is_pinned() reads numpy's and torch's dispatch state
    if isa.pinnable() and not isa.opted_out() and not isa.in_pinned_child() and not isa.is_pinned():
        return _run_in_pinned_child(preset, Path(out), seed, tiny, duration, attempt, workers)
    with render_threads():
        return _run_preset(preset, out, seed, tiny, duration, attempt, workers, pool)


def _run_in_pinned_child(preset: str, out: Path, seed: int, tiny: bool, duration: Optional[float], attempt: int, workers: int = 0) -> Dict:
    """:func:`run_preset` in a fresh interpreter whose numpy and torch load pinned; returns its manifest."""
    cmd = [sys.executable, "-m", "tasks", "synth", "--preset", preset, "--out", str(out), "--seed", str(seed), "--attempt", str(attempt),
           "--workers", str(workers)]
    cmd += ["--tiny"] if tiny else []
    cmd += ["--duration", repr(float(duration))] if duration is not None else []
    env = isa.child_env()
    # the child imports this checkout's ``tasks`` even where the project is not installed
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    done = subprocess.run(cmd, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"generating the synthetic {preset!r} preset in a pinned child process failed (exit {done.returncode}): "
                           f"{' '.join(cmd)}; its error is printed above. EP2T_NATIVE_CPU=1 generates in this process instead "
                           "(data then match only machines of this instruction set)")
    return json.loads((out / "manifest.json").read_text())


def sequence_job(job: Dict) -> Tuple[Dict, Optional[Dict]]:
    """Record one sequence of a sequence preset and write its files, its figure included:
    ``(its manifest entry, {"events", "poses", "pose_ts"} when job["keep"] else None)``.

    ``job``: ``preset``, ``seed``, ``tiny``, ``duration``, ``sensor`` (the world's contrast,
    or ``{}``), ``paths`` (the seed the paths are drawn from), ``name``, ``conditions``,
    ``path_seed``, ``out``, ``keep``. A pure function of ``job``: the scene is rebuilt from
    the seed and every random draw is seeded, so in process or in a worker it writes the same
    bits (renders run at :data:`tasks.synthetic.render.RENDER_THREADS` threads either way).
    The process keeps freed memory for reuse (:func:`tasks.runtime.malloc.keep_freed_memory`: a
    render's large temporaries are not faulted in afresh each time; the same bits)."""
    keep_freed_memory()
    with render_threads():
        preset, out, dur = job["preset"], Path(job["out"]), job["duration"]
        camera = tiny_camera() if job["tiny"] else Pinhole()
        cond = Conditions.preset(job["conditions"], dur)
        if job["sensor"]:
            cond = dataclasses.replace(cond, sim=dataclasses.replace(cond.sim, **job["sensor"]))
        sc = preset_scene(preset, job["seed"], hdr=cond.hdr)
        name, s, speed = job["name"], job["path_seed"], None
        if preset == "e2p":
            # E2P sequences are repeated flights along one base path (as MVSEC's), revisiting its views
            rec = record_sequence_of(sc, camera, cond, s, name, base_seed=job["paths"] * 10 + 7)
        else:
            # independent paths, each retimed to one image speed: train, validation and test
            # (and every world) then differ in what they see, not in how fast it moves
            traj, speed = speed_matched_trajectory(sc, camera, cond, s, ImageSpeed())
            rec = record_sequence_of(sc, camera, cond, s, name, trajectory=traj)
        if preset == "recon":
            write_ecd(out / name, rec["events"], rec["frames"], rec["frame_ts"], rec["poses"], rec["pose_ts"], camera)
        else:
            write_mvsec(out, name, rec["events"], rec["frames"], rec["frame_ts"], rec["poses"], rec["pose_ts"],
                        rec["depth"], rec["frame_ts"], rec["flow"], rec["flow_ts"], rec["scans"], rec["scan_ts"],
                        camera, T_CAM_LIDAR)
        sequence_figure(out / f"{name}.png", rec, camera, title=f"{preset}: {name} ({job['conditions']})")
        seq_info = _seq_info(rec, cond)
        if speed is not None:
            seq_info["image_speed"] = speed
            seq_info["gt_flow_px_per_frame"] = gt_flow_speed(rec["flow"])
        kept = {k: rec[k] for k in ("events", "poses", "pose_ts")} if job["keep"] else None
        return seq_info, kept


def sequence_workers(n_sequences: int) -> int:
    """The default number of sequences recorded at a time: two on any machine with at least two
    cores (a sequence's renders keep about 1.6 of two cores busy, and the event simulation,
    files and figure between them run on one, so a second sequence fills the gaps; more
    would only share the same cores on a 2-core machine), one per
    :data:`~tasks.synthetic.render.RENDER_THREADS` cores where there are more, at most one
    per sequence."""
    from tasks.runtime.parallel import available_cores

    cores = available_cores()
    return max(1, min(n_sequences, 1 if cores < 2 else max(2, cores // RENDER_THREADS)))


def run_sequences(jobs: List[Dict], workers: int = 0, pool=None) -> List[Tuple[Dict, Optional[Dict]]]:
    """:func:`sequence_job` of every job, in order, ``workers`` at a time (0: :func:`sequence_workers`;
    1: in this process), or on ``pool`` (a :class:`tasks.runtime.pool.JobPool` the caller reuses for
    later work; ``workers`` is then ignored). Workers are spawned processes that end with this
    one; they inherit its environment, so their numpy and torch load with the same kernels
    (:mod:`tasks.runtime.isa`), and each sequence is written to the same bits as in process."""
    from tasks.runtime.pool import job_pool, run_jobs

    if pool is not None:
        return run_jobs(sequence_job, jobs, pool)
    workers = workers or sequence_workers(len(jobs))
    with job_pool(min(workers, len(jobs))) as own:
        return run_jobs(sequence_job, jobs, own)


def _run_preset(preset: str, out: Path, seed: int, tiny: bool, duration: Optional[float], attempt: int, workers: int = 0,
                pool=None) -> Dict:
    if preset not in PRESETS:
        raise ValueError(f"preset {preset!r} not in {PRESETS}")
    if attempt and preset != "e2p":
        raise ValueError(f"attempt={attempt}: only the e2p preset redraws its paths")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    camera = tiny_camera() if tiny else Pinhole()
    info: Dict = {"preset": preset, "seed": seed, "tiny": tiny, "sensor": f"{camera.width}x{camera.height}", "attempt": attempt,
                  "cpu": isa.state(),  # the kernels' instruction set: bits match across machines when "pinned"
                  "intrinsics": [camera.fx, camera.fy, camera.cx, camera.cy], "sequences": {}}
    dur = {"e2p": 10.0, "flow": 5.0, "recon": 5.0}.get(preset, 0.0)
    if tiny:
        dur = 1.0
    if duration is not None:
        dur = float(duration)
    if preset in ("e2p", "flow", "recon"):
        scene = preset_scene(preset, seed)
        paths = seed + 100_000 * attempt  # the seed the flights' paths are drawn from
        names = sequence_plan(preset, seed, attempt)
        sensor = {}
        if preset == "e2p":
            # one sensor threshold per world, set by a pilot along the base path, so that every
            # world gives a comparable number of events (E2P windows) per flight
            rate = EventRate()
            base = flight_trajectory(scene, Conditions.preset("normal", dur), 0, base_seed=paths * 10 + 7, base_only=True)
            variation = log_variation(scene, camera, base, dur, rate)
            c = rate.contrast(variation)
            sensor = {"contrast": c, "sigma": rate.sigma_ratio * c}
            info["event_rate"] = {"pilot_log_variation_per_pixel_s": round(variation, 4), "contrast": round(c, 6),
                                  "law": f"{rate.reference_contrast} * (variation / {rate.reference_variation}) ** (1 / {rate.exponent})",
                                  "contrast_range": list(rate.contrast_range), "clipped": c != rate.unclipped(variation)}
        jobs = [dict(preset=preset, seed=seed, tiny=tiny, duration=dur, sensor=sensor, paths=paths, name=name,
                     conditions=cond_name, path_seed=s, out=str(out), keep=i == 0) for i, (name, cond_name, s) in enumerate(names)]
        # a tiny preset (tests) records in process unless told otherwise: a worker's start-up costs more than its sequences
        done = run_sequences(jobs, workers or (1 if tiny else 0), pool)
        for job, (seq_info, _) in zip(jobs, done):
            info["sequences"][job["name"]] = seq_info
        first = done[0][1]
        dense = scene.sample_surface(np.random.default_rng(seed), density=50 if tiny else 400)
        write_pcd(out / "dense_map.pcd", dense)
        info["dense_map_points"] = int(len(dense))
        if preset == "e2p":
            # the first sequence again in the VECtor layout (same sensor size, not 640x480)
            poses_wl = first["poses"] @ T_CAM_LIDAR
            write_vector(out / "vector", "synthetic_room", first["events"], poses_wl, first["pose_ts"], dense, camera, T_CAM_LIDAR)
            info["vector"] = "vector/: indoor_flying1 written in the VECtor layout (events h5 in us, gt.txt LiDAR poses, .pcd map)"

        info["T_cam_lidar"] = T_CAM_LIDAR.tolist()
        info["pose_convention"] = "davis/left/pose holds T_world_cam (camera-to-world), 100 Hz"
    else:
        from tasks.synthetic.recognition import write_ncaltech_like, write_ncars_like

        # 70 per class split 30 / 10 / 60 %: 21 training samples per class (as 70 % of 30 before),
        # 7 validation and 42 test (420 in all: accuracy moves in steps of 0.0024)
        n_cls, per = (3, 4) if tiny else (10, 70)
        size = (48, 36) if tiny else (240, 180)
        with progress(n_cls * per, "N-Caltech101-like", unit="sample") as bar:
            info["ncaltech101"] = write_ncaltech_like(out / "ncaltech101", n_cls, per, seed, size, progress=bar.update)
        info["ncaltech101_frame"] = list(size)  # the largest frame (W, H); the files do not store it
        info["ncaltech101_split"] = list(NCALTECH_LIKE_SPLIT)  # the (train, val) shares the experiment splits it by
        # per class: 160 training samples (100, then 60 appended in v7), a quarter of them the
        # validation split (80 in all: accuracy moves in steps of 0.0125; at 10 % of 100 per class
        # it moved in steps of 0.05), and 200 test samples (400 in all: steps of 0.0025, finer
        # than the paper's +3.4 % on N-Cars)
        tr, te, more = (4, 1, 0) if tiny else (100, 200, 60)
        with progress(2 * (tr + te + more), "N-Cars-like", unit="sample") as bar:
            info["ncars"] = write_ncars_like(out / "ncars", tr, te, seed, progress=bar.update, more_train=more)
        info["ncars_val_share"] = NCARS_LIKE_VAL_SHARE  # the share of n-cars_train the experiment validates on
        _recognition_figure(out)
    info["wall_s"] = round(time.perf_counter() - t_start, 1)
    write_manifest(out, info)
    return info


def _recognition_figure(out: Path) -> None:
    """One event image per class of both sets (ON red, OFF blue)."""
    plt = pyplot()

    from tasks.data.recognition import read_ncaltech_bin, read_ncars_dat

    files = [(d.name, sorted(d.glob("*.bin"))[0], read_ncaltech_bin) for d in sorted((out / "ncaltech101" / "Caltech101").iterdir())]
    files += [(f"n-cars {c}", sorted((out / "ncars" / "n-cars_train" / c).glob("*.dat"))[0], read_ncars_dat) for c in ("cars", "background")]
    fig, ax = plt.subplots(1, len(files), figsize=(2.2 * len(files), 2.4), squeeze=False)
    for a, (name, f, reader) in zip(ax[0], files):
        ev = reader(f)
        img = np.zeros((int(ev["y"].max()) + 1, int(ev["x"].max()) + 1))
        np.add.at(img, (ev["y"], ev["x"]), np.where(ev["p"] > 0, 1.0, -1.0))
        v = max(1.0, np.abs(img).max() / 2)
        a.imshow(img, cmap="bwr", vmin=-v, vmax=v)
        a.set_title(f"{name}\n{len(ev)} ev", fontsize=8)
        a.axis("off")
    save(fig, out / "recognition.png", dpi=80)


def add_parser(sub) -> None:
    p = sub.add_parser("synth", help="generate synthetic data in the real dataset layouts")
    p.add_argument("--preset", choices=PRESETS, default="e2p")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seed", type=nonnegative_int, default=0)
    p.add_argument("--tiny", action="store_true", help="a seconds-long miniature (for tests)")
    p.add_argument("--duration", type=positive_float, default=None, help="seconds per sequence (default: the preset's)")
    p.add_argument("--attempt", type=nonnegative_int, default=0, help="e2p only: redraw the flights' paths in the same room (0: the seed's own)")
    p.add_argument("--workers", type=nonnegative_int, default=0,
                   help="sequences recorded at a time, each in a process (default 0: two on 2 cores, one per two cores on more; "
                        "1: one after the other, in this process); the files do not depend on it")
    p.set_defaults(fn=lambda a: run_preset(a.preset, a.out, a.seed, a.tiny, a.duration, a.attempt, a.workers))
