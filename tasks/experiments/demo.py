"""``python -m tasks demo``: the end-to-end path that exists today.

synthetic world (1 s, MVSEC layout on disk) -> events read back from the HDF5 file ->
FEN windows of 20000 events -> 8192 sampled -> 256x256 centre crop (MVSEC offsets
x=45, y=2) -> E-Statistic (13 ch) and EP2T (77 ch, untrained: shows the data path and
the cost, not a learned representation) -> a figure and a table.

It runs in well under a minute on 2 CPU cores at the default ``--seconds``; the table
states what each step cost.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from tasks.eval.figures import pyplot, save

# three 20000-event windows of the synthetic flight; about 40 s on 2 CPU cores in all
DEFAULT_SECONDS = 1.0


def run_demo(out: Path, seconds: float = DEFAULT_SECONDS, seed: int = 0) -> None:
    import h5py

    plt = pyplot()

    from ep2t import EP2T, EStatistic, EventBatch, fen_windows, sample_events

    from tasks.synthetic.geometry import Pinhole
    from tasks.synthetic.scene import Scene
    from tasks.synthetic.sensors import T_CAM_LIDAR
    from tasks.synthetic.preview import sequence_figure
    from tasks.synthetic.world import Conditions
    from tasks.synthetic.writers import write_mvsec
    from tasks.synthetic.cli import record_sequence_of

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cam = Pinhole()
    cond = Conditions.preset("normal", seconds)
    t0 = time.perf_counter()
    rec = record_sequence_of(Scene.room(seed), cam, cond, seed + 1, "simulating")
    files = write_mvsec(out, "demo_flying", rec["events"], rec["frames"], rec["frame_ts"], rec["poses"], rec["pose_ts"],
                        rec["depth"], rec["frame_ts"], rec["flow"], rec["flow_ts"], rec["scans"], rec["scan_ts"], cam, T_CAM_LIDAR)
    sequence_figure(out / "demo_flying.png", rec, cam, title="synthetic sequence")
    t_sim = time.perf_counter() - t0

    with h5py.File(files["data"]) as f:
        ev = f["davis/left/events"][:]  # float64 [N, 4] x, y, t (ROS epoch s), p
    wins = fen_windows(ev[:, 2], 20_000)
    if len(wins) == 0:
        raise SystemExit(f"only {len(ev)} events simulated: fewer than one 20000-event window; simulate longer")
    x0, y0, size = 45, 2, 256
    samples = []
    for w in range(min(len(wins), 4)):
        win = ev[wins.start[w] : wins.stop[w]]
        win = win[sample_events(len(win), 8192, "random", seed + w)]
        keep = (win[:, 0] >= x0) & (win[:, 0] < x0 + size) & (win[:, 1] >= y0) & (win[:, 1] < y0 + size)
        win = win[keep] - np.array([x0, y0, 0, 0])
        samples.append(win)
    t0s = [ev[wins.start[w], 2] for w in range(len(samples))]
    batch = EventBatch.from_samples(samples, size, size, columns="xytp", time_unit="s", t0=t0s)
    torch.manual_seed(seed)
    model = EP2T().eval()
    with torch.inference_mode():
        t = time.perf_counter()
        estat = EStatistic()(batch)
        t_es = time.perf_counter() - t
        t = time.perf_counter()
        grid = model(batch)
        t_ep = time.perf_counter() - t

    fig, ax = plt.subplots(2, 4, figsize=(14, 7))
    names = model.channel_names
    for i, (title, img) in enumerate([
        ("E-Statistic: SBT frame 1", estat[0, 1]), ("voxel pos bin 2", estat[0, 8]), ("count pos", estat[0, 10]),
        ("latest time neg", estat[0, 11]), ("EP2T feat0", grid[0, 0]), ("EP2T feat1", grid[0, 1]),
        (f"EP2T {names[64]}", grid[0, 64]), (f"EP2T {names[-1]}", grid[0, -1])]):
        a = ax.flat[i]
        a.imshow(img.numpy(), cmap="gray")
        a.set_title(title)
        a.axis("off")
    fig.suptitle("window 0 of the synthetic sequence, 256x256 crop (EP2T untrained)")
    save(fig, out / "demo_grids.png", dpi=80)
    rows = [
        {"step": "simulate + write MVSEC files", "result": f"{len(rec['events']):,} events, {len(rec['frames'])} frames", "seconds": f"{t_sim:.1f}"},
        {"step": "FEN windows (20000) read back", "result": f"{len(wins)} windows, batch of {batch.batch_size} x {batch.max_events}", "seconds": ""},
        {"step": "E-Statistic", "result": f"{tuple(estat.shape)}", "seconds": f"{t_es:.3f}"},
        {"step": "EP2T (fast path, CPU)", "result": f"{tuple(grid.shape)}", "seconds": f"{t_ep:.3f}"},
    ]
    for r in rows:  # step, result, seconds
        print(f"{r['step']:<32} {r['result']:<44} {r['seconds']:>8}")
    print(f"figures: {out / 'demo_flying.png'}, {out / 'demo_grids.png'}")


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="end-to-end: synthetic sequence -> MVSEC file -> EventBatch -> E-Statistic / EP2T grids")
    p.add_argument("--out", type=Path, default=Path("runs/demo"),
                   help="folder for the MVSEC-layout files and the two figures (default: runs/demo)")
    p.add_argument("--seconds", type=float, default=DEFAULT_SECONDS,
                   help=f"simulated duration of the drone flight in seconds (default: {DEFAULT_SECONDS}; "
                        "simulation costs most of the run, roughly proportional to this)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic room and flight (default: 0)")
    p.set_defaults(fn=lambda a: run_demo(a.out, a.seconds, a.seed))
