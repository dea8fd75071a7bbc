"""``python -m tasks.benchmark ep2t``: EP2T fast path vs dense reference.

Paper settings: B = 1, 8192 events sampled from a 20000-event window, 256x256, 4500
centres, K = 64, inference (eval, no autograd). Reported: median latency and peak memory
of both implementations in one process, and their ratios; the fast path's time for
growing N; the paper's Table 5 sweep (sampling points, FEN).

``--train``: the training step users pay for (train mode, forward +
``out.pow(2).mean().backward()``) at B = 1 and 4, of three variants: ``lean`` (the fast path
with its memory-lean backward, the default ``EP2TConfig``), ``plain`` (the fast path under
plain autograd, ``recompute=False``) and ``dense`` (the reference). Each configuration runs
in a process of its own, so its peak RSS increase (the process's peak resident memory minus
its resident memory before the first step) belongs to it alone.

Two event distributions: "uniform" (events uniform in x, y, t) and "edges" (events
along a dozen moving edges plus 10% noise, the structure real event windows have).
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
from typing import Dict, List

import torch

from tasks.benchmarks.compiled import add_arguments as add_compile_arguments
from tasks.benchmarks.compiled import bench_compile
from tasks.benchmarks.events import window_batch
from tasks.benchmarks.parts import bench_parts
from tasks.benchmarks.timing import format_table, median_time, peak_memory


def _rss_now() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096


TRAIN_VARIANTS = {"lean": ("fast", True), "plain": ("fast", False), "dense": ("dense", False)}  # (impl, recompute)


def _config(args: argparse.Namespace, recompute: bool = True):
    from ep2t import EP2TConfig

    return EP2TConfig(centres=tuple(args.centres), k=args.k, recompute=recompute)


def _setting(args: argparse.Namespace) -> str:
    paper = tuple(args.centres) == (30, 30, 5) and args.k == 64 and args.points == 8192
    return (f"{'paper' if paper else 'custom'} settings: {'x'.join(map(str, args.centres))} centres, K={args.k}, "
            f"{args.points} of 20000 events, 256x256")


def train_step_child(args: argparse.Namespace, variant: str, batch_size: int, repeats: int) -> Dict[str, float]:
    """One configuration's train-step time (median) and peak memory increase, in this process."""
    from ep2t import EP2T, EventBatch

    impl, recompute = TRAIN_VARIANTS[variant]
    torch.manual_seed(0)
    dev = torch.device(args.device)
    model = EP2T(_config(args, recompute)).train().to(dev)
    one = window_batch("edges", 20_000, args.points, 256)
    batch = EventBatch.from_tensors([one.events[0]] * batch_size, 256, 256).to(dev)

    def step():
        model.zero_grad(set_to_none=True)
        model(batch, impl=impl).pow(2).mean().backward()

    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
        base = torch.cuda.memory_allocated(dev)
    else:
        base = _rss_now()
    t = median_time(step, repeats, warmup=1, device=dev)
    if dev.type == "cuda":
        peak = torch.cuda.max_memory_allocated(dev) - base
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base  # ru_maxrss is in KiB on Linux
    return {"seconds": t, "peak_bytes": float(peak)}


def bench_train(args: argparse.Namespace) -> List[Dict[str, object]]:
    """Lean, plain and dense train steps at each batch size, one process per configuration."""
    print(f"EP2T train step on {args.device}, {_setting(args)}, {torch.get_num_threads()} CPU threads; "
          "each configuration in its own process")
    variants = [v for v in args.variants if not (v == "dense" and args.skip_dense)]
    res: Dict[tuple, Dict[str, float]] = {}
    for b in args.batches:
        for v in variants:
            reps = args.dense_repeats if v == "dense" else args.repeats
            cmd = [sys.executable, "-m", "tasks.benchmark", "ep2t", "--device", args.device, "--k", str(args.k),
                   "--points", str(args.points), "--centres", *map(str, args.centres), "--train-child", v, str(b), str(reps)]
            out = subprocess.run(cmd, capture_output=True, text=True)
            if out.returncode != 0:
                raise SystemExit(f"{' '.join(cmd)} failed:\n{out.stderr[-2000:]}")
            res[(v, b)] = json.loads(out.stdout.strip().splitlines()[-1])
    rows: List[Dict[str, object]] = []
    for b in args.batches:
        row: Dict[str, object] = {"B": b}
        for v in variants:
            r = res[(v, b)]
            row[f"{v} s"] = f"{r['seconds']:.2f}"
            row[f"{v} MB"] = f"{r['peak_bytes'] / 2**20:.0f}"
        if "lean" in variants:
            lean = res[("lean", b)]
            for v in variants:
                if v != "lean":
                    r = res[(v, b)]
                    row[f"{v}/lean time"] = f"{r['seconds'] / lean['seconds']:.2f}x"
                    row[f"{v}/lean memory"] = f"{r['peak_bytes'] / max(lean['peak_bytes'], 1):.2f}x"
        rows.append(row)
    print(format_table(rows, list(rows[0].keys())))
    return rows


def bench_ep2t(args: argparse.Namespace) -> List[Dict[str, object]]:
    from ep2t import EP2T

    args.batches = args.batches or ([1, 4] if args.train else [1])
    if args.compile or args.compile_child:
        return bench_compile(args)
    if args.train_child:
        impl, b, reps = args.train_child
        print(json.dumps(train_step_child(args, impl, int(b), int(reps))))
        return []
    if args.parts:
        return bench_parts(args)
    if args.train:
        return bench_train(args)
    torch.manual_seed(0)
    dev = torch.device(args.device)
    model = EP2T(_config(args)).eval().to(dev)
    rows: List[Dict[str, object]] = []

    def measure(batch, impl, repeats):
        batch = batch.to(dev)
        with torch.inference_mode():
            t = median_time(lambda: model(batch, impl=impl), repeats, warmup=1, device=dev)
            mem = peak_memory(lambda: model(batch, impl=impl), device=dev)
        return t, mem

    print(f"EP2T benchmark on {dev} ({torch.get_num_threads()} CPU threads), {_setting(args)}, B=1, inference")
    for kind in args.kinds:
        b = window_batch(kind, 20_000, args.points, 256)
        t_f, m_f = measure(b, "fast", args.repeats)
        row = {"events": kind, "fast ms": f"{t_f * 1e3:.0f}", "fast MB": f"{m_f / 2**20:.0f}"}
        if not args.skip_dense:
            t_d, m_d = measure(b, "dense", args.dense_repeats)
            row.update({"dense ms": f"{t_d * 1e3:.0f}", "dense MB": f"{m_d / 2**20:.0f}",
                        "speed-up": f"{t_d / t_f:.1f}x", "memory ratio": f"{m_d / max(m_f, 1):.1f}x"})
        rows.append(row)
    print(format_table(rows, list(rows[0].keys())))

    scale: List[Dict[str, object]] = []
    base = None
    for n in args.scaling:
        b = window_batch("edges", n, n, 256)
        t, m = measure(b, "fast", max(1, args.repeats // 2))
        base = base or (n, t)
        scale.append({"N events": f"{n:,}", "fast ms": f"{t * 1e3:.0f}", "MB": f"{m / 2**20:.0f}",
                      "time ratio": f"{t / base[1]:.2f}", "N ratio": f"{n / base[0]:.0f}",
                      "ms per 1k events": f"{t * 1e6 / n:.1f}"})
    if scale:
        print("\nFast path scaling (edges, all N events are points):")
        print(format_table(scale, list(scale[0].keys())))

    sweep: List[Dict[str, object]] = []
    for fen, pts in [(20_000, 512), (20_000, 4096), (20_000, 8192), (20_000, 16384), (8192, 8192), (60_000, 8192)]:
        if not args.sweep:
            break
        b = window_batch("edges", fen, pts, 256)
        t, m = measure(b, "fast", max(1, args.repeats // 2))
        sweep.append({"FEN": f"{fen:,}", "sampling points": f"{pts:,}", "fast ms": f"{t * 1e3:.0f}", "MB": f"{m / 2**20:.0f}"})
    if sweep:
        print("\nTable 5 sweep (edges, fast path):")
        print(format_table(sweep, list(sweep[0].keys())))
    return rows + scale + sweep


def add_parser(sub) -> None:
    p = sub.add_parser("ep2t", help="EP2T fast path vs dense reference, scaling, Table 5 sweep")
    p.add_argument("--device", default="cpu")
    p.add_argument("--kinds", nargs="+", default=["edges", "uniform"], choices=["edges", "uniform"])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--dense-repeats", type=int, default=2)
    p.add_argument("--skip-dense", action="store_true")
    p.add_argument("--scaling", type=int, nargs="*", default=[2048, 8192, 32768, 131072])
    p.add_argument("--no-sweep", dest="sweep", action="store_false")
    p.add_argument("--centres", type=int, nargs=3, default=[30, 30, 5], metavar=("NX", "NY", "NT"),
                   help="centre grid (default: the paper's 30 30 5)")
    p.add_argument("--k", type=int, default=64, help="LA neighbours per centre (default: the paper's 64)")
    p.add_argument("--points", type=int, default=8192, help="events sampled from each 20000-event window (default: 8192)")
    p.add_argument("--train", action="store_true", help="train step (forward + backward) instead of inference")
    p.add_argument("--batches", type=int, nargs="+", default=None,
                   help="batch sizes of --train (default 1 4) and --compile (default 1); --parts takes the first (default 1)")
    p.add_argument("--variants", nargs="+", default=list(TRAIN_VARIANTS), choices=list(TRAIN_VARIANTS),
                   help="train-step variants of --train: lean (default config), plain (recompute=False), dense (reference)")
    p.add_argument("--parts", action="store_true",
                   help="each part's inference and train-step time beside its FLOP floor (batch: the first of --batches)")
    p.add_argument("--train-child", nargs=3, metavar=("VARIANT", "B", "REPEATS"), help=argparse.SUPPRESS)
    add_compile_arguments(p)
    p.set_defaults(fn=bench_ep2t)
