"""``python -m tasks.benchmark ep2t --compile``: eager against ``torch.compile``d EP2T.

For each preset (``fast``: 10x10x3 centres, K = 16, 2048 events; ``paper``: 30x30x5, K = 64,
8192 events; both on 256x256 windows of moving edges) and each mode (``inference``: eval
under ``inference_mode``; ``train``: train mode, forward + ``out.pow(2).mean().backward()``),
eager and compiled run in processes of their own. Memory is one steady-state call's peak
increase (RSS on CPU, allocated memory on CUDA), so the compiler's own footprint is left out. Compiled means ``torch.compile(model, fullgraph=True)``: the static-shape
paths of :mod:`ep2t.traceable` (no graph break). Its first call, which compiles, is timed
apart from the steady state (median of ``--repeats`` calls after it).

Eager training uses the default configuration (the lean backward of ``recompute=True``);
compiled training uses plain autograd through the compiled graph (the lean backward's
custom functions are eager-only).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List

import torch

from tasks.benchmarks.events import window_batch
from tasks.benchmarks.results import provenance
from tasks.benchmarks.timing import format_table, median_time, peak_memory

# centres, K, events; "tiny" exists for the test of this script
PRESETS = {"fast": ((10, 10, 3), 16, 2048), "paper": ((30, 30, 5), 64, 8192), "tiny": ((4, 4, 2), 8, 512)}
MODES = ("inference", "train")


def run_child(preset: str, mode: str, variant: str, repeats: int, device: str) -> Dict[str, float]:
    """One configuration in this process: first-call and steady-state seconds, peak memory."""
    from ep2t import EP2T, EP2TConfig, EventBatch



    centres, k, points = PRESETS[preset]
    torch.manual_seed(0)
    dev = torch.device(device)
    model = EP2T(EP2TConfig(centres=centres, k=k)).to(dev)
    model.train(mode == "train")
    one = window_batch("edges", 20_000, points, 256)
    batch = EventBatch.from_tensors([one.events[0]], 256, 256).to(dev)
    fn = torch.compile(model, fullgraph=True) if variant == "compiled" else model

    def call():
        if mode == "train":
            model.zero_grad(set_to_none=True)
            fn(batch).pow(2).mean().backward()
        else:
            with torch.inference_mode():
                fn(batch)

    t0 = time.perf_counter()
    call()
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    first = time.perf_counter() - t0
    steady = median_time(call, repeats, warmup=1, device=dev)
    # one steady-state call's peak increase (the compiler's own memory is not the model's)
    return {"first_s": first, "steady_s": steady, "peak_bytes": float(peak_memory(call, device=dev))}


def bench_compile(args: argparse.Namespace) -> List[Dict[str, object]]:
    """Every (preset, mode) eager and compiled, one process each; prints one table."""
    if args.compile_child:
        preset, mode, variant, reps = args.compile_child
        print(json.dumps(run_child(preset, mode, variant, int(reps), args.device)))
        return []
    print(f"EP2T eager vs torch.compile(fullgraph=True) on {args.device}, B=1, 256x256, "
          f"{torch.get_num_threads()} CPU threads; each configuration in its own process")
    rows: List[Dict[str, object]] = []
    for preset in args.presets:
        for mode in args.modes:
            res = {}
            for variant in ("eager", "compiled"):
                cmd = [sys.executable, "-m", "tasks.benchmark", "ep2t", "--device", args.device,
                       "--compile-child", preset, mode, variant, str(args.repeats)]
                # the compiler's on-disk caches off: the first call pays the whole compilation
                env = {**os.environ, "TORCHINDUCTOR_FORCE_DISABLE_CACHES": "1"}
                out = subprocess.run(cmd, capture_output=True, text=True, env=env)
                if out.returncode != 0:
                    raise SystemExit(f"{' '.join(cmd)} failed:\n{out.stderr[-3000:]}")
                res[variant] = json.loads(out.stdout.strip().splitlines()[-1])
            e, c = res["eager"], res["compiled"]
            centres, k, points = PRESETS[preset]
            rows.append({"preset": f"{preset} ({'x'.join(map(str, centres))}, K={k}, {points})", "mode": mode,
                         "eager s": f"{e['steady_s']:.3f}", "eager MB": f"{e['peak_bytes'] / 2**20:.0f}",
                         "compile (first call) s": f"{c['first_s']:.1f}", "compiled s": f"{c['steady_s']:.3f}",
                         "compiled MB": f"{c['peak_bytes'] / 2**20:.0f}",
                         "speed-up": f"{e['steady_s'] / c['steady_s']:.2f}x", "_raw": res})
    cols = [c for c in rows[0] if not c.startswith("_")]
    print(format_table(rows, cols))
    if args.json:
        import ep2t

        doc = {"command": "python -m tasks.benchmark ep2t --compile " + " ".join(sys.argv[3:]), **provenance(args.device),
               "ep2t": ep2t.__version__, "data": "moving edges, 20000-event window, seed 0",
               "rows": [{**{k: v for k, v in r.items() if k != "_raw"}, "raw": r["_raw"]} for r in rows]}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {args.json}")
    return rows


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``--compile`` options of ``python -m tasks.benchmark ep2t``."""
    p.add_argument("--compile", action="store_true", help="eager against torch.compile(fullgraph=True), per preset and mode")
    p.add_argument("--presets", nargs="+", default=["fast", "paper"], choices=list(PRESETS), help="presets of --compile")
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES), help="modes of --compile")
    p.add_argument("--json", help="with --compile: also write the table as a result file")
    p.add_argument("--compile-child", nargs=4, metavar=("PRESET", "MODE", "VARIANT", "REPEATS"), help=argparse.SUPPRESS)
