"""What the three generalisation experiments (flow, reconstruction, recognition) share:
the command line, presets and config files, synthetic data generation, the EP2T module of a
preset, output folders and the Table 3 layout.

Command line (each experiment)::

    python -m tasks <flow|reconstruction|recognition> <train|eval> --model M [--ep2t | --no-ep2t]
        [--dataset synthetic|...] [--data PATH] [--preset cpu|tiny|paper] [--config FILE.json]
        [--epochs E] [--batch B] [--seed S | --seeds 0,1,2] [--world-seed W] [--amp off|bf16|fp16] [--sync-bn] [--threads N] [--workers N] [--out DIR]

Without ``--ep2t`` / ``--no-ep2t`` both variants (baseline, baseline + EP2T) are run and shown
side by side. ``train`` trains (resuming from the checkpoint in the output folder if there is
one) and then evaluates; ``eval`` evaluates the saved weights only. ``--seeds`` repeats the
run per training seed and adds the spread, a paired confidence interval and a verdict per
metric (:mod:`tasks.experiments.generalisation.seeds`); the synthetic data stay those of ``--world-seed``.
On a CPU every variant trains on ``--threads`` torch threads (:data:`VARIANT_THREADS` by default),
so its numbers do not depend on the machine's core count; with ``--workers 2`` (the default where
the cores hold two variants at ``--threads`` each) the two variants train side by side, with the
same numbers.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any, Dict, List, Sequence, Tuple

import torch

from tasks.core.seeding import init_digest, seeded

from tasks.core.argtypes import check_override, nonnegative_int, positive_int
from tasks.core.checkpoint import write_failed

PRESETS = ("cpu", "tiny", "paper")


# every option of the three experiments' command lines, with its default: the parsers below
# take their defaults from here, and ``options`` builds an experiment's options in process
# (``python -m tasks generalisation``) without a command line
DEFAULTS: Dict[str, Any] = {"action": "train", "variant": "both", "data": None, "preset": "cpu", "config": None, "epochs": None,
                            "batch": None, "seed": 0, "seeds": None, "world_seed": 0, "amp": "off", "sync_bn": False, "device": "auto",
                            "ckpt_every": 0, "out": None, "work": Path("runs/data"), "threads": None,
                            "workers": None}

# torch threads per variant on a CPU when ``--threads`` is not given. Training's last bits depend
# on the thread count (a reduction split over more threads adds in another order), so a table
# reproduces bit for bit only at the thread count it was made with, whatever the machine's core
# count: 2 is the count of the 2-core machines every published generalisation table came from
# (torch's default there), so on those machines the pin changes nothing.
VARIANT_THREADS = 2


def variant_threads(args: argparse.Namespace) -> int:
    """The torch thread count each variant trains and is evaluated with on a CPU (``--threads``)."""
    n = getattr(args, "threads", None)
    if n is None:
        return VARIANT_THREADS
    if n < 1:
        raise SystemExit(f"--threads {n}: give a positive number of torch threads (default {VARIANT_THREADS})")
    return int(n)


def threads_override(args: argparse.Namespace) -> Dict[str, int]:
    """``{"threads": N}`` when ``--threads`` is not the default, else ``{}``: what the run key, the
    checkpoints' config and the wall-time record add (their earlier values stay equal)."""
    n = variant_threads(args)
    return {} if n == VARIANT_THREADS else {"threads": n}


def options(models: Sequence[str], datasets: Sequence[str], extra: Dict[str, Any], **over: Any) -> argparse.Namespace:
    """An experiment's options as its parser would give them: :data:`DEFAULTS`, the
    experiment's ``extra`` defaults, ``model`` / ``dataset`` defaulting to the first choice,
    then ``over``. Unknown names are refused (a typo must not fall back to a default)."""
    known = {**DEFAULTS, "model": models[0], "dataset": datasets[0], **extra}
    bad = sorted(set(over) - set(known))
    if bad:
        raise TypeError(f"unknown options {bad}; known: {sorted(known)}")
    return argparse.Namespace(**{**known, **over})


def add_common_args(p: argparse.ArgumentParser, models: Sequence[str], datasets: Sequence[str]) -> None:
    D = DEFAULTS
    p.add_argument("action", choices=["train", "eval"])
    p.add_argument("--model", choices=list(models), default=models[0])
    g = p.add_mutually_exclusive_group()
    g.add_argument("--ep2t", dest="variant", action="store_const", const="ep2t", help="only baseline + EP2T")
    g.add_argument("--no-ep2t", dest="variant", action="store_const", const="baseline", help="only the baseline")
    p.set_defaults(variant=D["variant"])
    p.add_argument("--dataset", choices=list(datasets), default=datasets[0])
    p.add_argument("--data", type=Path, default=D["data"], help="dataset root (real data); synthetic data is generated when omitted")
    p.add_argument("--preset", choices=PRESETS, default=D["preset"],
                   help="cpu: minutes on 2 cores (labelled in outputs); tiny: tests; paper: the paper's sizes (GPU)")
    p.add_argument("--config", type=Path, default=D["config"], help="JSON file of preset overrides (keys as in config.json)")
    p.add_argument("--epochs", type=positive_int, default=D["epochs"])
    p.add_argument("--batch", type=positive_int, default=D["batch"], help="global batch (split over torchrun processes)")
    p.add_argument("--seed", type=nonnegative_int, default=D["seed"], help="training seed (initialisation, data order, augmentation)")
    p.add_argument("--seeds", default=D["seeds"], help="several training seeds (0,1,2 or 0-2): mean +- sd, paired CI and verdict per metric")
    p.add_argument("--world-seed", type=nonnegative_int, default=D["world_seed"], help="the synthetic data's seed (fixed across training seeds)")
    p.add_argument("--amp", choices=["off", "bf16", "fp16"], default=D["amp"], help="autocast (bf16 on CPU, fp16/bf16 on CUDA)")
    p.add_argument("--sync-bn", action="store_true", default=D["sync_bn"], help="SyncBatchNorm under torchrun (CUDA)")
    p.add_argument("--device", default=D["device"])
    p.add_argument("--threads", type=positive_int, default=D["threads"],
                   help=f"torch threads per variant on a CPU (default {VARIANT_THREADS}, whatever the core count: training's "
                        "last bits depend on it, so a table reproduces only at the same count; another count is part of the run key)")
    p.add_argument("--workers", type=positive_int, default=D["workers"],
                   help="variants trained side by side in worker processes (default: as many as the cores hold at --threads "
                        "each, at most 2; 1 on a GPU): the numbers are the same for any count")
    p.add_argument("--ckpt-every", type=nonnegative_int, default=D["ckpt_every"], help="also checkpoint every N steps (default: each epoch)")
    p.add_argument("--out", type=Path, default=D["out"], help="output folder (default runs/<experiment>/<dataset>-<model>-<preset>)")
    p.add_argument("--work", type=Path, default=D["work"], help="where synthetic data is generated and reused")


def resolve_config(preset_cfg: Any, args: argparse.Namespace) -> Any:
    """Preset dataclass, then ``--config`` JSON overrides, then explicit CLI flags."""
    cfg = preset_cfg
    if args.config is not None:
        if not args.config.is_file():
            raise SystemExit(f"--config {args.config}: file not found")
        try:
            over = json.loads(args.config.read_text())
        except json.JSONDecodeError as e:
            raise SystemExit(f"--config {args.config}: not valid JSON ({e})") from None
        known = {f.name for f in dataclasses.fields(cfg)}
        bad = sorted(set(over) - known)
        if bad:
            raise SystemExit(f"--config {args.config}: unknown keys {bad}; known: {sorted(known)}")
        types = {f.name: f.type for f in dataclasses.fields(cfg)}
        for k, v in over.items():
            check_override(f"--config {args.config}: {k!r}", getattr(cfg, k), v, types[k])
        cfg = dataclasses.replace(cfg, **{k: (tuple(v) if isinstance(v, list) else v) for k, v in over.items()})
    if args.epochs is not None:
        cfg = dataclasses.replace(cfg, epochs=args.epochs)
    if args.batch is not None:
        cfg = dataclasses.replace(cfg, batch=args.batch)
    return cfg


def engine_config(cfg: Any, args: argparse.Namespace):
    from tasks.core.engine import EngineConfig

    return EngineConfig(epochs=cfg.epochs, batch=cfg.batch, seed=args.seed, ckpt_every=args.ckpt_every, amp=args.amp,
                        sync_bn=args.sync_bn, device=args.device,
                        max_steps_per_epoch=getattr(cfg, "max_steps", 0))


def synthetic_root(preset: str, work: Path, seed: int, tiny: bool) -> Path:
    """Generate (once) and return the synthetic data of a ``tasks.synthetic`` preset."""
    from tasks.synthetic.cli import run_preset

    # bump a preset's version when its generator changes, so stale caches are not reused
    # recognition v2: classes distinguishable under the augmentations; v3: the manifest records the
    # N-Caltech101-like frame size (for the ceiling oracle); v4: cluttered N-Cars-like scenes with
    # shot noise and a larger test split; flow v2, recon v4: a validation sequence; flow v3,
    # recon v5: every path retimed to one image speed (``tasks.synthetic.world.ImageSpeed``);
    # recognition v5: 400 N-Cars-like test samples (was 200; the training samples unchanged);
    # flow v4: three training and three test sequences (the first three sequences unchanged);
    # recon v6: three test sequences (seq1-6 unchanged); recognition v6: 70 N-Caltech101-like
    # samples per class split 30 / 10 / 60 % (420 test samples; 21 training samples per class as before);
    # recognition v7: 60 more N-Cars-like training samples per class, a quarter of the 160 the validation split
    version = {"flow": 4, "recon": 6, "recognition": 7}.get(preset, 1)
    root = Path(work) / f"{preset}_{'tiny' if tiny else 'full'}_seed{seed}_v{version}"
    if not (root / "manifest.json").exists():
        if int(os.environ.get("RANK", "0")) == 0:
            print(f"generating synthetic '{preset}' data in {root} ...")
            run_preset(preset, root, seed=seed, tiny=tiny)
        else:  # other torchrun ranks wait for rank 0's data
            while not (root / "manifest.json").exists():
                time.sleep(0.5)
    return root


def make_ep2t(cfg: Any, seed: int):
    """The EP2T of a preset (``cfg.ep2t_centres``, ``cfg.ep2t_k``); it works on any grid size.
    Built from its own stream (``tasks.core.seeding``): the backbone does not see it."""
    from ep2t import EP2T, EP2TConfig

    with seeded(seed, "ep2t"):
        return EP2T(EP2TConfig(centres=tuple(cfg.ep2t_centres), k=cfg.ep2t_k))


def shared_parameters(models: Dict[str, Any]) -> List[Tuple[str, Any]]:
    """``(name, tensor)`` of the parameters an A/B pair shares: every model of the dict in key
    order; an injected network contributes its native representation and backbone as the
    plain baseline has them (never EP2T)."""
    named = []
    for key in sorted(models):
        m = models[key]
        items = m.shared_parameters() if hasattr(m, "shared_parameters") else list(m.named_parameters())
        named += [(f"{key}.{n}", p) for n, p in items]
    return named


def shared_init_digest(models: Dict[str, Any]) -> str:
    """SHA-256 of :func:`shared_parameters` (``backbone_init_sha256``)."""
    return init_digest(shared_parameters(models))


def variants(args: argparse.Namespace) -> List[str]:
    return ["baseline", "ep2t"] if args.variant == "both" else [args.variant]


def out_dir(args: argparse.Namespace, experiment: str) -> Path:
    return args.out if args.out is not None else Path("runs") / experiment / f"{args.dataset}-{args.model}-{args.preset}"


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as JSON, atomically (a full disk says so and leaves no partial file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    try:
        tmp.write_text(json.dumps(obj, indent=2, default=str))
    except OSError as e:
        raise write_failed(path, tmp, e) from None
    os.replace(tmp, path)


def table3(rows: List[Dict[str, Any]]) -> str:
    """Rows ``{experiment, dataset, model, metric, reference, baseline, ep2t, better}`` -> a Markdown
    table in the layout of the paper's Table 3 (baseline and + EP2T side by side)."""
    lines = ["| experiment | dataset | model | metric | trivial reference | baseline | + EP2T |", "|---|---|---|---|---|---|---|"]

    def f(v):
        return "-" if v is None else (v if isinstance(v, str) else f"{v:.4g}")

    for r in rows:
        lines.append(f"| {r['experiment']} | {r['dataset']} | {r['model']} | {r['metric']} | {f(r.get('reference'))} | {f(r.get('baseline'))} | {f(r.get('ep2t'))} |")
    return "\n".join(lines)


def param_count(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


SCHEDULES = ("step", "cosine")


def adam_optimisers(models: Dict[str, torch.nn.Module], lr: float, epochs: int, schedule: str = "step"):
    """One Adam per model (pix2pix betas (0.5, 0.999) when a discriminator is present) and a
    per-epoch learning-rate schedule: ``"step"`` halves the rate every third of the run,
    ``"cosine"`` decays it to 0 over the run (so the last epochs, among which validation picks,
    move the weights little). Returns ``(optimisers, schedulers)``."""
    if schedule not in SCHEDULES:
        raise SystemExit(f"schedule={schedule!r} must be one of {', '.join(SCHEDULES)}")
    betas = (0.5, 0.999) if "disc" in models else (0.9, 0.999)
    opts = {k: torch.optim.Adam(m.parameters(), lr=lr, betas=betas) for k, m in models.items()}
    if schedule == "cosine":
        return opts, {k: torch.optim.lr_scheduler.CosineAnnealingLR(o, T_max=max(epochs, 1)) for k, o in opts.items()}
    return opts, {k: torch.optim.lr_scheduler.StepLR(o, step_size=max(epochs // 3, 1), gamma=0.5) for k, o in opts.items()}
