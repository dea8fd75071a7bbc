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
custom functions are eager-only). ``--batches 1 4`` repeats every configuration at each batch
size (B copies of the window); ``--dense`` adds the dense reference (``impl="dense"``, plain
autograd) at B = 1. Where the project sets a target for a configuration (``TARGETS``: the
paper preset's inference and training step), the table prints it and eager's distance to it.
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
# (preset, mode, B) -> (seconds, MB): the speed and memory the project aims at on 2 CPU cores
TARGETS = {("paper", "inference", 1): (0.40, 150), ("paper", "train", 1): (1.0, 300), ("paper", "train", 4): (3.6, 1229)}


def run_child(preset: str, mode: str, variant: str, repeats: int, device: str, batch_size: int = 1) -> Dict[str, float]:
    """One configuration in this process: first-call and steady-state seconds, peak memory.
    ``variant``: ``eager``, ``compiled`` or ``dense`` (the reference implementation, eager)."""
    from ep2t import EP2T, EP2TConfig, EventBatch

    centres, k, points = PRESETS[preset]
    torch.manual_seed(0)
    dev = torch.device(device)
    model = EP2T(EP2TConfig(centres=centres, k=k, recompute=variant != "dense")).to(dev)
    model.train(mode == "train")
    one = window_batch("edges", 20_000, points, 256)
    batch = EventBatch.from_tensors([one.events[0]] * batch_size, 256, 256).to(dev)
    if variant == "compiled":
        fn = torch.compile(model, fullgraph=True)
    elif variant == "dense":
        def fn(b):
            return model(b, impl="dense")
    else:
        fn = model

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


def _child(args: argparse.Namespace, preset: str, mode: str, variant: str, b: int) -> Dict[str, float]:
    reps = args.dense_repeats if variant == "dense" else args.repeats
    cmd = [sys.executable, "-m", "tasks.benchmark", "ep2t", "--device", args.device,
           "--compile-child", preset, mode, variant, str(reps), str(b)]
    # the compiler's on-disk caches off: the first call pays the whole compilation
    env = {**os.environ, "TORCHINDUCTOR_FORCE_DISABLE_CACHES": "1"}
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _row(preset: str, mode: str, b: int, res: Dict[str, Dict[str, float]]) -> Dict[str, object]:
    e, c = res["eager"], res["compiled"]
    centres, k, points = PRESETS[preset]
    row: Dict[str, object] = {"preset": f"{preset} ({'x'.join(map(str, centres))}, K={k}, {points})", "mode": mode, "B": b}
    if "dense" in res:
        d = res["dense"]
        row.update({"dense s": f"{d['steady_s']:.2f}", "dense MB": f"{d['peak_bytes'] / 2**20:.0f}",
                    "dense/eager": f"{d['steady_s'] / e['steady_s']:.1f}x"})
    row.update({"eager s": f"{e['steady_s']:.3f}", "eager MB": f"{e['peak_bytes'] / 2**20:.0f}",
                "compile (first call) s": f"{c['first_s']:.1f}", "compiled s": f"{c['steady_s']:.3f}",
                "compiled MB": f"{c['peak_bytes'] / 2**20:.0f}", "speed-up": f"{e['steady_s'] / c['steady_s']:.2f}x"})
    target = TARGETS.get((preset, mode, b))
    if target:
        t, mb = target
        best = min(e["steady_s"], c["steady_s"])
        row.update({"target": f"{t:.2f} s, {mb} MB",
                    "best / target": f"{best / t:.2f}x time, {e['peak_bytes'] / 2**20 / mb:.2f}x memory (eager)"})
    row["_raw"] = res
    return row


def bench_compile(args: argparse.Namespace) -> List[Dict[str, object]]:
    """Every (preset, mode, B) eager and compiled (and dense at B = 1 with ``--dense``), one
    process each; prints one table."""
    if args.compile_child:
        preset, mode, variant, reps, b = args.compile_child
        print(json.dumps(run_child(preset, mode, variant, int(reps), args.device, int(b))))
        return []
    print(f"EP2T eager vs torch.compile(fullgraph=True) on {args.device}, 256x256, "
          f"{torch.get_num_threads()} CPU threads; each configuration in its own process")
    rows: List[Dict[str, object]] = []
    for preset in args.presets:
        for mode in args.modes:
            for b in args.batches:
                variants = ("eager", "compiled") + (("dense",) if args.dense and b == 1 else ())
                rows.append(_row(preset, mode, b, {v: _child(args, preset, mode, v, b) for v in variants}))
    cols = list(dict.fromkeys(c for r in rows for c in r if not c.startswith("_")))
    rows = [{c: r.get(c, "-") for c in cols} | {"_raw": r["_raw"]} for r in rows]
    print(format_table(rows, cols))
    if args.json:
        import ep2t

        doc = {"command": "python -m tasks.benchmark " + " ".join(sys.argv[1:]), **provenance(args.device),
               "ep2t": ep2t.__version__, "data": "moving edges, 20000-event window, seed 0; B copies of it",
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
    p.add_argument("--dense", action="store_true", help="with --compile: also the dense reference, at B = 1")
    p.add_argument("--json", help="with --compile or --parts: also write the table as a result file")
    p.add_argument("--compile-child", nargs=5, metavar=("PRESET", "MODE", "VARIANT", "REPEATS", "B"), help=argparse.SUPPRESS)
