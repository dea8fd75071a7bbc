"""``python -m tasks.benchmark ep2t --parts``: EP2T's time per part beside its FLOP floor.

Each part runs alone on the inputs a real forward pass gives it (the paper's EP2T by default,
B = 1, edges events), in inference (no autograd) and as a training step (train mode, forward
and the backward of ``sum(out * w)`` for a fixed random ``w``, gradients reaching the part's
inputs where the model sends them). The floor of a part is its matmul work (multiply-adds of
every ``Linear``, 1x1 convolution and attention product; backward: twice the forward) at the
rate this machine's float32 GEMM reaches (a 2048^3 ``mm`` timed first, same threads).
Neighbour searches, gathers, scatters and normalisations have no FLOP floor ("-"): they are
memory-bound work whose minimum is not a matmul count.
"""
from __future__ import annotations

import argparse
import sys
import time
from typing import Callable, Dict, List, Optional, Tuple

import torch

from tasks.benchmarks.events import window_batch
from tasks.benchmarks.timing import format_table, median_time


def gemm_rate(n: int = 2048, repeats: int = 3) -> float:
    """Multiply-adds per second of a square float32 ``mm`` (the best of ``repeats``)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t)
    return n ** 3 / best


def _mlp_macs(c_in: int, widths) -> int:
    total, c = 0, c_in
    for w in widths:
        total, c = total + c * w, w
    return total


def part_macs(cfg, batch_size: int, events: int) -> Dict[str, Optional[int]]:
    """Forward multiply-adds per part (``None``: no FLOP floor)."""
    m = cfg.centres[0] * cfg.centres[1] * cfg.centres[2]
    c = cfg.la_channels[-1]
    d = max(1, c // cfg.qk_ratio)
    la = 3 * batch_size * m * cfg.k * _mlp_macs(7, cfg.la_channels)
    # five offset attentions: q and k (one projection, two inputs), v and the output
    # transform (1x1 convolutions), scores q.k and the weighted sum of v
    sta = 5 * batch_size * (m * c * (2 * d + 2 * c) + m * m * (d + c))
    fp_k = cfg.fp_k if cfg.fp_k is not None else m
    head = (_mlp_macs(c + 4, cfg.fp_channels) + fp_k * c
            + _mlp_macs(cfg.fp_channels[-1], (cfg.head_hidden, cfg.feature_dim)) + cfg.feature_dim)
    return {"LA kNN (3 metrics)": None, "LA MLP + max (3)": la, "STA (5 attentions)": sta,
            "FP kNN": None, "FP + head (kNN included)": batch_size * events * head, "tensorisers": None}


def _parts(model, batch) -> Dict[str, Callable[[], object]]:
    """Closures running one part each on the inputs of a real forward pass."""
    from ep2t.neighbors import event_centre_knn
    from ep2t.tensorize import feature_image

    pts, pol = model._points(batch)
    mask = batch.mask
    centres = model.grid.coords(pts.device, pts.dtype)
    with torch.no_grad():
        idx = [la.neighbours(pts, mask, centres, "fast") for la in model.la]
        f3 = [la.aggregate(pts, pol, mask, centres, i) for la, i in zip(model.la, idx)]
        f = model.sta(*f3)
        feats, weights = model._features_and_weights(batch, None)
    grad = model.training

    def need(x):
        return x.detach().requires_grad_(grad)

    def heads():
        per_event = model.fp(pts, pol, mask, need(f))
        h = model.head(per_event.reshape(-1, per_event.shape[-1]), mask.reshape(-1))
        return torch.sigmoid(model.weight_head(torch.nn.functional.normalize(h, dim=-1))).sum() + h.sum()

    def grids():
        fe, we = need(feats), need(weights)
        cfg = model.config
        return torch.cat([feature_image(batch, fe) if t == "feature" else model.estat.block(t, batch, we)
                          for t in cfg.tensorizers], 1)

    parts = {
        "LA kNN (3 metrics)": lambda: [la.neighbours(pts, mask, centres, "fast") for la in model.la],
        "LA MLP + max (3)": lambda: torch.stack([la.aggregate(pts, pol, mask, centres, i) for la, i in zip(model.la, idx)]),
        "STA (5 attentions)": lambda: model.sta(*(need(x) for x in f3)),
        "FP kNN": lambda: event_centre_knn(pts.float(), model.grid, model.config.fp_k),
        "FP + head (kNN included)": heads,
        "tensorisers": grids,
    }
    if model.config.fp_k is None:  # FP weighs every centre: no search
        del parts["FP kNN"]
    return parts


def _step(fn: Callable[[], object], train: bool) -> Callable[[], None]:
    if not train:
        return fn
    weights: Dict[Tuple[int, ...], torch.Tensor] = {}

    def run() -> None:
        out = fn()
        outs = out if isinstance(out, (list, tuple)) else [out]
        loss = 0
        for o in outs:
            if isinstance(o, torch.Tensor) and o.requires_grad:
                w = weights.setdefault(tuple(o.shape), torch.randn(o.shape, generator=torch.Generator().manual_seed(0)))
                loss = loss + (o * w.to(o.dtype)).sum()
        if isinstance(loss, torch.Tensor):
            loss.backward()
    return run


def bench_parts(args: argparse.Namespace) -> List[Dict[str, object]]:
    from ep2t import EP2T, EP2TConfig, EventBatch

    torch.manual_seed(0)
    cfg = EP2TConfig(centres=tuple(args.centres), k=args.k)
    b = args.batches[0]
    one = window_batch("edges", 20_000, args.points, 256)
    batch = EventBatch.from_tensors([one.events[0]] * b, 256, 256)
    rate = gemm_rate()
    macs = part_macs(cfg, b, args.points)
    print(f"EP2T per part, {'x'.join(map(str, cfg.centres))} centres, K={cfg.k}, {args.points} events, B={b}, "
          f"{torch.get_num_threads()} CPU threads; float32 GEMM rate {rate * 2 / 1e9:.0f} GFLOP/s (2048^3 mm)")
    times: Dict[str, Dict[str, float]] = {}
    totals: Dict[str, float] = {}
    for mode in ("inference", "train"):
        model = EP2T(cfg).train(mode == "train")
        with torch.set_grad_enabled(mode == "train"):
            parts = _parts(model, batch)
            for name, fn in parts.items():
                times.setdefault(name, {})[mode] = median_time(_step(fn, mode == "train"), args.repeats, warmup=1)
            whole = (lambda: model(batch).pow(2).mean().backward()) if mode == "train" else (lambda: model(batch))
            totals[mode] = median_time(whole, args.repeats, warmup=1)
    rows: List[Dict[str, object]] = []
    for name, t in times.items():
        mac = macs[name]
        floor_inf = None if mac is None else mac / rate
        floor_train = None if mac is None else 3 * mac / rate
        rows.append({"part": name, "inference ms": f"{t['inference'] * 1e3:.0f}",
                     "floor ms": "-" if floor_inf is None else f"{floor_inf * 1e3:.0f}",
                     "x floor": "-" if floor_inf is None else f"{t['inference'] / floor_inf:.1f}",
                     "train ms": f"{t['train'] * 1e3:.0f}",
                     "train floor ms": "-" if floor_train is None else f"{floor_train * 1e3:.0f}",
                     "train x floor": "-" if floor_train is None else f"{t['train'] / floor_train:.1f}"})
    floor_all = sum(v for v in macs.values() if v is not None) / rate
    rows.append({"part": "whole model (one call)", "inference ms": f"{totals['inference'] * 1e3:.0f}",
                 "floor ms": f"{floor_all * 1e3:.0f}", "x floor": f"{totals['inference'] / floor_all:.1f}",
                 "train ms": f"{totals['train'] * 1e3:.0f}", "train floor ms": f"{3 * floor_all * 1e3:.0f}",
                 "train x floor": f"{totals['train'] / (3 * floor_all):.1f}"})
    print(format_table(rows, list(rows[0].keys())))
    if args.json:
        import json
        from pathlib import Path

        import ep2t
        from tasks.benchmarks.results import provenance

        doc = {"command": "python -m tasks.benchmark " + " ".join(sys.argv[1:]), **provenance("cpu"), "ep2t": ep2t.__version__,
               "data": f"moving edges, 20000-event window, seed 0; B = {b}", "gemm_gflops": round(rate * 2 / 1e9, 1),
               "rows": rows}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {args.json}")
    return rows
