"""``python -m tasks autocast-check``: one bf16-autocast train step of every experiment's model
with EP2T injected (EV-FlowNet, E-cGAN for flow and for reconstruction, BTEB, EST, LCD,
DeepI2P) at the CPU presets' sizes, on random events; a row per model with its time, peak
memory (CUDA) and whether the loss is finite. ``python -m tasks.benchmark gpu`` runs it.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Callable, Dict, List

import numpy as np
import torch


def _loss(out) -> torch.Tensor:
    """Sum of the means of every floating tensor in a model's output (any nesting)."""
    if isinstance(out, torch.Tensor):
        return out.float().mean() if out.is_floating_point() else out.new_zeros((), dtype=torch.float32)
    if isinstance(out, dict):
        out = list(out.values())
    if isinstance(out, (list, tuple)):
        parts = [_loss(o) for o in out if o is not None]
        return sum(parts[1:], parts[0]) if parts else torch.zeros(())
    return torch.zeros(())


def _events(b: int, h: int, w: int, n: int, seed: int = 0):
    from ep2t import EventBatch

    rng = np.random.default_rng(seed)
    samples = [np.stack([rng.integers(0, w, n), rng.integers(0, h, n), np.sort(rng.uniform(0, 0.05, n)),
                         rng.choice([-1.0, 1.0], n)], 1) for _ in range(b)]
    return EventBatch.from_samples(samples, h, w)


def experiment_models(dev: torch.device) -> Dict[str, Callable[[], torch.Tensor]]:
    """name -> a closure running one forward of that model on random inputs, returning its loss."""
    from tasks.experiments.generalisation import flow, reconstruction, recognition
    from tasks.experiments.registration import DeepI2PModel, LCDModel, Profile

    out: Dict[str, Callable[[], torch.Tensor]] = {}
    fcfg = flow.FlowConfig.preset("cpu")
    ev_f = _events(2, fcfg.crop, fcfg.crop, 2000).to(dev)
    for name in ("evflownet", "cgan"):
        net = flow.build_model(name, fcfg, True)["net"].to(dev).train()
        out[f"flow {name} + EP2T"] = lambda net=net: _loss(net(ev_f))
    rcfg = reconstruction.ReconConfig.preset("cpu")
    ev_r = _events(2, rcfg.crop, rcfg.crop, 2000).to(dev)
    for name in ("cgan", "bteb"):
        net = reconstruction.build_model(name, rcfg, True)["net"].to(dev).train()
        out[f"reconstruction {name} + EP2T"] = lambda net=net: _loss(net(ev_r))
    gcfg = recognition.RecogConfig.preset("cpu")
    ev_g = _events(2, 180, 240, 2000).to(dev)
    net = recognition.build_model(gcfg, 10, 180, 240, True)["net"].to(dev).train()
    out["recognition EST + EP2T"] = lambda net=net: _loss(net(ev_g))
    prof = Profile.get("quick")
    ev_e = _events(2, 64, 64, prof.ep2t_points).to(dev)
    lcd = LCDModel("ep2t", prof).to(dev).train()
    pts = torch.rand(2, prof.points, 3, device=dev) * 2 - 1
    out["registration LCD + EP2T"] = lambda: _loss(lcd({"events": ev_e, "points_n": pts}))
    d = DeepI2PModel("ep2t", prof).to(dev).train()
    scene = torch.rand(2, 256, 3, device=dev) * 2 - 1
    out["registration DeepI2P + EP2T"] = lambda: _loss(d({"events": ev_e, "scene_n": scene}))
    return out


def _seconds(fn: Callable[[], object], dev: torch.device, repeats: int) -> float:
    """Median seconds of ``fn()`` after one warm-up call (synchronised on CUDA)."""
    fn()
    times = []
    for _ in range(repeats):
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t0 = time.perf_counter()
        fn()
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def model_rows(dev: torch.device, repeats: int = 2) -> List[Dict[str, object]]:
    """A row per experiment model: its bf16-autocast train step's seconds, peak MB, result."""
    rows: List[Dict[str, object]] = []
    for name, fwd in experiment_models(dev).items():
        def step(fwd=fwd):
            with torch.autocast(dev.type, dtype=torch.bfloat16):
                loss = fwd()
            loss.backward()
            return loss

        try:
            t = _seconds(step, dev, repeats)
            peak = "-"
            if dev.type == "cuda":
                torch.cuda.reset_peak_memory_stats(dev)
                base = torch.cuda.memory_allocated(dev)
                step()
                peak = f"{(torch.cuda.max_memory_allocated(dev) - base) / 2**20:.0f}"
            res = "ok (finite)" if torch.isfinite(step().detach()) else "NON-FINITE loss"
            rows.append({"what": f"{name}, bf16 train step", "B": 2, "first call s": "", "seconds": f"{t:.4f}",
                         "peak MB": peak, "result": res})
        except Exception as e:  # one failing model must not hide the others' figures
            rows.append({"what": f"{name}, bf16 train step", "B": 2, "first call s": "", "seconds": "", "peak MB": "",
                         "result": f"FAILED {type(e).__name__}: {str(e)[:80]}"})
    return rows


def run(args: argparse.Namespace) -> None:
    rows = model_rows(torch.device(args.device), args.repeats)
    if args.rows_json:
        print(json.dumps(rows))
        return
    for r in rows:
        print(f"{r['what']}: {r['result']} ({r['seconds']} s)")


def add_parser(sub) -> None:
    p = sub.add_parser("autocast-check", help="one bf16-autocast train step of every experiment's model with EP2T")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--rows-json", action="store_true", help="print the rows as one JSON line (for the GPU benchmark)")
    p.set_defaults(fn=run)
