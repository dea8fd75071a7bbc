"""``python -m tasks bteb-direction RUN``: does a BTEB run's stage-1 flow point the way the
events moved?

BTEB's reconstruction is known only up to the sign the flow gives it (photometric constancy
``C E ~ -grad L . u``): a flow network that predicts the reverse of the true motion teaches the
reconstruction network an inverted image. The synthetic world's files (ECD layout) hold no
per-pixel flow, so the reference is the events themselves: for each window, the constant flow
on a grid that minimises the contrast-maximisation loss the network was trained with
(:func:`adapters.bteb.contrast_loss` with the run's ``flow_loss_norm``, smoothness off, a fixed
dequantisation draw). The probe
compares the network's mean flow over the crop with it: their cosine, and over the windows
where the events moved (a best constant flow other than zero) the shares where the network
points the same way (cosine > 0.5, within 60 degrees), the reverse way (< -0.5) or across.

Windows are spread evenly over the split (``--split train`` or ``val``; never the test
splits), so a sequence whose camera moves one way cannot fill the sample alone.

Output: a table, and ``bteb_direction_<split>.json`` in the run folder.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import numpy as np
import torch

AGREE = 0.5  # cosine of 60 degrees: "the same way"
GRID = tuple(float(v) for v in range(-12, 13, 2))  # px over the window, per axis (13 x 13 flows)
DEQUANTISE_SEED = 0  # the same sub-pixel jitter for every flow scored on a window


def best_constant_flow(events, height: int, width: int, grid: Sequence[float] = GRID,
                       normalise: str = "active") -> Tuple[Tuple[float, float], float, float]:
    """The constant flow ``(ux, uy)`` (px over the window) of ``grid x grid`` with the lowest
    contrast loss (divided as ``normalise`` says) on ``events`` (an :class:`ep2t.EventBatch` of
    one window); returns it, its loss and zero flow's loss. The global RNG is left as it was."""
    from adapters.bteb import contrast_loss

    def loss(ux: float, uy: float) -> float:
        f = torch.zeros(1, 2, height, width)
        f[:, 0], f[:, 1] = ux, uy
        with torch.random.fork_rng():
            torch.manual_seed(DEQUANTISE_SEED)
            return float(contrast_loss(f, events, smooth_weight=0.0, normalise=normalise))

    scored = {(ux, uy): loss(ux, uy) for ux in grid for uy in grid}
    best = min(scored, key=scored.get)
    return best, scored[best], loss(0.0, 0.0)


def _cosine(a: Sequence[float], b: Sequence[float]) -> float:
    na, nb = float(np.hypot(*a)), float(np.hypot(*b))
    return float(np.dot(a, b) / (na * nb)) if na > 0 and nb > 0 else 0.0


def direction(run: Path, split: str, windows: int) -> Dict:
    """The probe's figures (see the module docstring)."""
    from tasks.data.recon_windows import ReconWindows, collate
    from tasks.experiments.generalisation.bteb_probe import load_flow_network
    from tasks.synthetic.cli import RECON_SPLITS

    if split not in ("train", "val"):
        raise SystemExit(f"--split {split}: train or val (the test splits are read once, at the end)")
    if windows < 1:
        raise SystemExit(f"--windows {windows}: probe at least one window")
    args, cfg, root, models = load_flow_network(run, "bteb-direction")
    # centred crops, not the training draw: the same windows for every run probed
    ds = ReconWindows([root / n for n in RECON_SPLITS[split]], cfg, False, args["seed"], "end", 1, span=cfg.flow_span)
    picks = np.unique(np.linspace(0, len(ds) - 1, min(windows, len(ds))).round().astype(int))
    rows: List[Dict] = []
    with torch.no_grad():
        for i in picks:
            b = collate([ds[int(i)]])
            ev = b["events"][0]
            net = models["flow"](ev)[-1].float()
            mean = [float(v) for v in net.mean((2, 3))[0]]
            best, l_best, l_zero = best_constant_flow(ev, cfg.crop, cfg.crop, normalise=cfg.flow_loss_norm)
            rows.append({"window": int(i), "sequence": RECON_SPLITS[split][ds.items[int(i)][0]], "events": int(ev.mask.sum()),
                         "best_constant_flow": list(best), "loss_best": l_best, "loss_zero": l_zero,
                         "network_mean_flow": mean, "cosine": _cosine(mean, best)})
    moved = np.array([r["cosine"] for r in rows if any(r["best_constant_flow"])])
    shares = {k: float(v.mean()) if len(moved) else None
              for k, v in (("agreeing_share", moved > AGREE), ("reversed_share", moved < -AGREE))}
    return {"run": str(run), "data_root": str(root), "split": split, "windows": len(rows), "grid_px": list(GRID),
            "flow_span": cfg.flow_span, "windows_that_moved": len(moved),
            "mean_cosine": float(moved.mean()) if len(moved) else None, **shares, "per_window": rows}


def describe(res: Dict) -> str:
    n = res["windows_that_moved"]
    summary = ("no window's events moved (every best constant flow is zero)" if not n else
               f"over the {n} windows whose events moved: mean cosine with the best constant flow {res['mean_cosine']:.3f}; "
               f"the same way (cosine > {AGREE:g}) in {res['agreeing_share'] * 100:.0f} %, reversed (< -{AGREE:g}) in "
               f"{res['reversed_share'] * 100:.0f} %")
    lines = [f"BTEB flow direction of {res['run']} on {res['windows']} {res['split']} windows (spread evenly; "
             f"flows in px over {res['flow_span']} frame intervals)", summary, "",
             "| window | sequence | events | best constant flow | its loss / zero flow's | network mean flow | cosine |",
             "|---|---|---|---|---|---|---|"]
    for r in res["per_window"]:
        bx, by = r["best_constant_flow"]
        nx, ny = r["network_mean_flow"]
        lines.append(f"| {r['window']} | {r['sequence']} | {r['events']} | ({bx:g}, {by:g}) | {r['loss_best']:.4f} / "
                     f"{r['loss_zero']:.4f} | ({nx:.2f}, {ny:.2f}) | {r['cosine']:.2f} |")
    return "\n".join(lines)


def run_direction(args: argparse.Namespace) -> Dict:
    from tasks.runtime.provenance import provenance
    from tasks.data.fingerprint import data_fingerprint

    torch.set_num_threads(args.threads)
    res = direction(Path(args.run), args.split, args.windows)
    command = f"python -m tasks bteb-direction {args.run} --split {args.split} --windows {args.windows}"
    res = {"command": command, **provenance("cpu"), "data_fingerprint": data_fingerprint(Path(res.pop("data_root"))), **res}
    print(describe(res))
    out = Path(args.run) / f"bteb_direction_{args.split}.json"
    out.write_text(json.dumps(res, indent=2))
    print(f"written: {out}")
    return res


def add_parser(sub) -> None:
    p = sub.add_parser("bteb-direction", help="BTEB: does its stage-1 flow point the way the events moved? (train or val windows)")
    p.add_argument("run", help="a BTEB run's seed folder (holding config.json and flow.ckpt)")
    p.add_argument("--split", choices=("train", "val"), default="train")
    p.add_argument("--windows", type=int, default=24, help="windows to probe, spread evenly over the split (default 24)")
    p.add_argument("--threads", type=int, default=1)
    p.set_defaults(fn=run_direction)
