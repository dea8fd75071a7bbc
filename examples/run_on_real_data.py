"""Run each experiment on a real dataset folder (MVSEC, ECD, N-Caltech101, N-Cars).

Usage with your data::

    python examples/run_on_real_data.py flow --data /data/mvsec          # <seq>_data.hdf5 + <seq>_gt.hdf5
    python examples/run_on_real_data.py reconstruction --data /data/ecd  # one folder per sequence
    python examples/run_on_real_data.py recognition --data /data/N-Caltech101
    python examples/run_on_real_data.py recognition-ncars --data /data/N-Cars

Expected layouts (checked before anything runs; a missing piece is named):

    MVSEC:        DIR/<seq>_data.hdf5, DIR/<seq>_gt.hdf5 (davis/left/flow_dist), camchain-*.yaml
    ECD:          DIR/<seq>/events.txt, images.txt, images/*.png
    N-Caltech101: DIR/Caltech101/<class>/*.bin   (or DIR/<class>/*.bin)
    N-Cars:       DIR/n-cars_train/{cars,background}/*.dat, DIR/n-cars_test/...

Without ``--data`` the script writes a tiny synthetic dataset in exactly these layouts to a
temporary folder and runs every experiment on it for a few steps (this is what the test does).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from tasks.__main__ import main as tasks_main

LAYOUT = {
    "flow": lambda d, a: [d / f"{s}_data.hdf5" for s in a.train_seqs.split(",") + a.test_seqs.split(",")]
    + [d / f"{s}_gt.hdf5" for s in a.train_seqs.split(",") + a.test_seqs.split(",")],
    "reconstruction": lambda d, a: [d / s / f for s in a.train_seqs.split(",") + a.test_seqs.split(",") for f in ("events.txt", "images.txt")],
    "recognition": lambda d, a: [d / "Caltech101" if (d / "Caltech101").is_dir() else d],
    "recognition-ncars": lambda d, a: [d / "n-cars_train", d / "n-cars_test"],
}


def check_layout(experiment: str, data: Path, args) -> None:
    missing = [p for p in LAYOUT[experiment](data, args) if not p.exists()]
    if missing:
        raise SystemExit(f"{experiment}: {data} lacks {', '.join(str(m) for m in missing[:4])} (see the layouts in this script's docstring)")


def run(experiment: str, data: Path, args, extra) -> None:
    check_layout(experiment, data, args)
    if experiment == "flow":
        argv = ["flow", "train", "--dataset", "mvsec", "--train-seqs", args.train_seqs, "--test-seqs", args.test_seqs]
    elif experiment == "reconstruction":
        argv = ["reconstruction", "train", "--dataset", "ecd", "--train-seqs", args.train_seqs, "--test-seqs", args.test_seqs]
    else:
        argv = ["recognition", "train", "--dataset", "ncars" if experiment.endswith("ncars") else "ncaltech101"]
    tasks_main(argv + ["--data", str(data)] + extra)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiment", nargs="?", choices=sorted(LAYOUT))
    p.add_argument("--data", type=Path)
    p.add_argument("--train-seqs", default=None)
    p.add_argument("--test-seqs", default=None)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--work", type=Path, default=None, help="demonstration only: where the tiny synthetic data is written/reused")
    a = p.parse_args(argv)
    if a.data is not None:
        if a.experiment is None:
            p.error("name the experiment")
        defaults = {"flow": ("outdoor_day2", "indoor_flying1"), "reconstruction": ("dynamic_6dof", "shapes_6dof")}
        tr, te = defaults.get(a.experiment, ("", ""))
        a.train_seqs, a.test_seqs = a.train_seqs or tr, a.test_seqs or te
        run(a.experiment, a.data, a, ["--preset", a.preset] + (["--out", str(a.out)] if a.out else []))
        return
    # demonstration: tiny synthetic data written in the real layouts
    from tasks.experiments.generalisation.common import synthetic_root

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        flow, recon, recog = (synthetic_root(p_, a.work or tmp / "data", 0, tiny=True) for p_ in ("flow", "recon", "recognition"))
        jobs = [("flow", flow, "flow_train", "flow_test"), ("reconstruction", recon, "recon_seq1", "recon_seq3"),
                ("recognition", recog / "ncaltech101", "", ""), ("recognition-ncars", recog / "ncars", "", "")]
        for exp, data, tr, te in jobs:
            print(f"--- {exp} on {data} (real-format files written by the simulator)")
            a.train_seqs, a.test_seqs = tr, te
            run(exp, data, a, ["--preset", "tiny", "--no-ep2t", "--out", str(tmp / "runs" / exp)])
    print("every experiment ran on files in the real dataset layouts")


if __name__ == "__main__":
    main(sys.argv[1:])
