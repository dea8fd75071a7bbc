"""``python -m tasks bteb-probe RUN``: why a BTEB run's reconstruction collapses, measured on
its training windows (no validation or test split is read).

BTEB's reconstruction network is trained only through :func:`adapters.bteb.reconstruction_loss`
(event-based photometric constancy ``|C E + grad L . u|`` plus total variation), with ``u`` the
frozen stage-1 flow. If that loss, with that flow, does not score the true image lower than a
constant one, a network that outputs a constant image is at the loss's minimum, and no
training length fixes it. The probe measures, on ``--windows`` training windows of the run's
data and preset:

1. **Flow scale**: the stage-1 network's mean flow magnitude per frame interval, against the
   mean image speed the synthetic world recorded for the training sequences
   (``gt_flow_px_per_frame`` in the data manifest; absent for real data).
2. **The loss's preference**: the single-window loss (exactly the training loss's terms for
   one window) of a constant image, and the lowest loss of ``a * log(frame + eps)`` over a grid
   of scales ``a`` (both signs: the loss fixes the sign convention, not the probe). It is
   reported with the network's flow, and with that flow rescaled to the recorded image speed
   (``--rescale``), which separates "the flow is too small" from "the loss prefers a flat
   image whatever the flow".

Output: a table, and ``bteb_probe.json`` in the run folder.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch

SCALES = (-1.0, -0.25, -0.06, 0.03, 0.06, 0.12, 0.25, 0.5, 1.0, 2.0)
LOG_EPS = 1e-3  # the event simulator's eps in L = log(I + eps), I in [0, 1]


def _config(run: Path):
    from tasks.experiments.generalisation.reconstruction import ReconConfig

    cfg_file = run / "config.json"
    if not cfg_file.exists():
        raise SystemExit(f"{run}: no config.json; pass a BTEB run's seed folder (e.g. runs/gates/recon-bteb-w12/seed0)")
    conf = json.loads(cfg_file.read_text())
    if conf.get("args", {}).get("model") != "bteb":
        raise SystemExit(f"{run}: a {conf.get('args', {}).get('model')!r} run; the probe reads BTEB's stage-1 flow network")
    # a run from before these settings existed trained with the paper's loss (L1, TV 0.1)
    fields = {"photometric": "l1", "tv_weight": 0.1, **conf["cfg"]}
    fields["ep2t_centres"] = tuple(fields["ep2t_centres"])
    return conf["args"], ReconConfig(**fields)


def load_flow_network(run: Path, command: str):
    """A synthetic-data BTEB run's ``(args, cfg, data root, models)``, its stage-1 flow network
    in eval mode, as stage 2 read it: the epoch chosen on validation (``flow.best.pt``) where the
    run chose one (``flow_selection: val``), else ``flow.ckpt``'s last; ``command`` names the
    caller in the errors."""
    from tasks.core.checkpoint import load_checkpoint, load_weights
    from tasks.experiments.generalisation import common
    from tasks.experiments.generalisation.reconstruction import build_model

    args, cfg = _config(run)
    if args.get("dataset") != "synthetic":
        raise SystemExit(f"{command} reads the synthetic world's sequences; real-data runs are not supported")
    root = Path(args["data"]) if args.get("data") else common.synthetic_root("recon", Path(args["work"]), args["world_seed"],
                                                                           tiny=args.get("preset") == "tiny")
    flow_ckpt = run / "flow.ckpt"
    if not flow_ckpt.exists():
        raise SystemExit(f"{flow_ckpt}: missing; the run has not finished its flow stage")
    models = build_model("bteb", cfg, False, args["seed"])
    if cfg.flow_selection == "val" and (run / "flow.best.pt").exists():
        models["flow"].load_state_dict(load_weights(run / "flow.best.pt")["flow"])
    else:
        models["flow"].load_state_dict(load_checkpoint(flow_ckpt)["models"]["flow"])
    models["flow"].eval()
    return args, cfg, root, models


def single_window_loss(rec: torch.Tensor, flow: torch.Tensor, events, contrast: float, tv_weight: float = 0.1,
                       photometric: str = "l1") -> float:
    """The training loss of one window (photometric constancy + total variation), batch mean."""
    from adapters.bteb import reconstruction_loss

    return float(reconstruction_loss([rec], [flow], [events], contrast=contrast, tv_weight=tv_weight, photometric=photometric))


def probe(run: Path, windows: int, rescale: bool = True, photometric: Optional[str] = None, tv_weight: Optional[float] = None) -> Dict:
    """The probe's figures (see the module docstring); ``photometric`` / ``tv_weight`` score the
    same windows and flow with another loss than the run trained with."""
    from tasks.data.recon_windows import ReconWindows, collate
    from tasks.synthetic.cli import RECON_SPLITS

    if windows < 1:
        raise SystemExit(f"--windows {windows}: probe at least one training window")
    args, cfg, root, models = load_flow_network(run, "bteb-probe")
    ds = ReconWindows([root / n for n in RECON_SPLITS["train"]], cfg, True, args["seed"], "end", 1, flow_span=cfg.flow_span)
    manifest = json.loads((root / "manifest.json").read_text())
    speeds = [manifest["sequences"][n].get("gt_flow_px_per_frame") for n in RECON_SPLITS["train"]]
    recorded = float(np.mean(speeds)) if all(s is not None for s in speeds) else None
    per_batch: List[Dict] = []
    # the run's own loss, or the one asked for
    terms = (cfg.contrast, cfg.tv_weight if tv_weight is None else tv_weight, cfg.photometric if photometric is None else photometric)
    with torch.no_grad():
        for s in range(0, min(windows, len(ds)), cfg.batch):
            b = collate([ds[i] for i in range(s, min(s + cfg.batch, windows, len(ds)))])
            # the flow the reconstruction stage reads: over flow_span intervals, per interval
            flow = models["flow"](b["flow_events"][0])[-1].float() / cfg.flow_span
            log_frame = torch.log(b["frames"][:, 0] + LOG_EPS)
            mag = float(flow.norm(dim=1).mean())
            row = {"flow_px_per_interval": mag}
            variants = {"network flow": flow}
            if rescale and recorded is not None and mag > 0:
                variants["flow rescaled to the recorded speed"] = flow * (recorded / mag)
            for name, u in variants.items():
                const = single_window_loss(torch.zeros_like(log_frame), u, b["events"][0], *terms)
                scored = {a: single_window_loss(a * log_frame, u, b["events"][0], *terms) for a in SCALES}
                best = min(scored, key=scored.get)
                row[name] = {"constant": const, "best_frame": scored[best], "best_scale": best}
            per_batch.append(row)
    out = {"run": str(run), "data_root": str(root), "windows": min(windows, len(ds)), "split": "train",
           "recorded_px_per_frame": recorded, "flow_px_per_interval": float(np.mean([r["flow_px_per_interval"] for r in per_batch])),
           "scales": list(SCALES), "log_eps": LOG_EPS, "photometric": terms[2], "tv_weight": terms[1],
           "loss_of_the_run": photometric is None and tv_weight is None, "losses": {}}
    for name in (k for k in per_batch[0] if k != "flow_px_per_interval"):
        c = [r[name]["constant"] for r in per_batch]
        f = [r[name]["best_frame"] for r in per_batch]
        out["losses"][name] = {"constant": float(np.mean(c)), "best_frame": float(np.mean(f)),
                               "frame_wins_batches": int(sum(x < y for x, y in zip(f, c))), "batches": len(per_batch),
                               "best_scales": [r[name]["best_scale"] for r in per_batch]}
    return out


def describe(res: Dict) -> str:
    rec = res["recorded_px_per_frame"]
    lines = [f"BTEB probe of {res['run']} on {res['windows']} training windows (no validation or test split read); "
             f"{'its' if res['loss_of_the_run'] else 'scored with another'} loss: {res['photometric']} photometric residual, "
             f"TV weight {res['tv_weight']:g}",
             f"stage-1 flow: {res['flow_px_per_interval']:.3f} px per frame interval; the world recorded "
             + (f"{rec:.3f} px per frame" if rec is not None else "no image speed"), "",
             "| flow | loss of a constant image | lowest loss of a * log(frame) | batches where the frame wins | best a per batch |",
             "|---|---|---|---|---|"]
    for name, r in res["losses"].items():
        lines.append(f"| {name} | {r['constant']:.5f} | {r['best_frame']:.5f} | {r['frame_wins_batches']}/{r['batches']} | "
                     f"{', '.join(f'{a:g}' for a in r['best_scales'])} |")
    return "\n".join(lines)


def run_probe(args: argparse.Namespace) -> Dict:
    from tasks.runtime.provenance import provenance
    from tasks.data.fingerprint import data_fingerprint

    torch.set_num_threads(args.threads)
    res = probe(Path(args.run), args.windows, photometric=args.photometric, tv_weight=args.tv_weight)
    command = ["python -m tasks bteb-probe", args.run, f"--windows {args.windows}"]
    if args.photometric is not None:
        command.append(f"--photometric {args.photometric}")
    if args.tv_weight is not None:
        command.append(f"--tv-weight {args.tv_weight:g}")
    res = {"command": " ".join(command), **provenance("cpu"), "data_fingerprint": data_fingerprint(Path(res.pop("data_root"))), **res}
    print(describe(res))
    name = "bteb_probe.json" if res["loss_of_the_run"] else f"bteb_probe_{res['photometric']}_tv{res['tv_weight']:g}.json"
    (Path(args.run) / name).write_text(json.dumps(res, indent=2))
    print(f"written: {args.run}/{name}")
    return res


def add_parser(sub) -> None:
    from adapters.bteb import PHOTOMETRIC_NORMS

    p = sub.add_parser("bteb-probe", help="BTEB: does its training loss, with its stage-1 flow, prefer the true image to a flat one? (training windows)")
    p.add_argument("run", help="a BTEB run's seed folder (holding config.json and flow.ckpt)")
    p.add_argument("--windows", type=int, default=48, help="training windows to probe (default 48)")
    p.add_argument("--photometric", choices=PHOTOMETRIC_NORMS, default=None, help="score with this photometric norm (default: the run's)")
    p.add_argument("--tv-weight", type=float, default=None, help="score with this total-variation weight (default: the run's)")
    p.add_argument("--threads", type=int, default=1)
    p.set_defaults(fn=run_probe)
