"""The training engine every experiment trains on (flow, reconstruction, recognition and
registration, each through the stages it hands ``tasks.core.experiment.run``, the one runner):
single process or ``torchrun`` + DistributedDataParallel, exact resume, atomic checkpoints,
optional autocast, rank-0 progress bar.

What "exact resume" rests on (the kill-and-resume test checks it bit for bit):

* the sample order of epoch ``e`` is ``DistributedSampler(shuffle=True, seed, drop_last)``
  with ``set_epoch(e)``: a pure function of ``(seed, e)``, cut into global batches of
  ``batch`` indices; rank ``r`` of ``W`` takes ``global_batch[r::W]``. With ``W = 1`` the
  batches are the same global batches, so a single process and a DDP run see the same data
  per step (DDP averages gradients of equal-sized local means = the global mean);
* every random draw of a step (dropout, augmentation) comes from seeds derived from
  ``(seed, epoch, step, rank)``: :meth:`StepContext.generator` and ``torch.manual_seed`` at
  the start of each step; datasets get ``(seed, epoch)`` through ``set_epoch``;
* the checkpoint holds every model, optimiser and scheduler state plus ``(epoch, step)``
  (the next step to run) and the RNG states; it is written to ``<name>.partial``, flushed
  and renamed, so a kill leaves either the old or the new file, never half of one.

A task plugs in with a :class:`TaskSpec`: models, optimisers, schedulers and a
``train_step(ctx, batch) -> dict of floats`` that calls :meth:`StepContext.backward_step`.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import signal
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import torch
from torch import nn

from tasks.core.checkpoint import CheckpointError, load_checkpoint, save_atomic  # re-exported: the engine's checkpoints
from tasks.runtime.progress import progress

__all__ = ["EngineConfig", "TaskSpec", "StepContext", "Dist", "CheckpointError", "save_atomic", "load_checkpoint", "fit", "derive_seed", "steps_per_epoch", "planned_steps"]


def derive_seed(*parts: Any) -> int:
    """A 63-bit seed from any tuple of ints/strings (stable across processes and runs)."""
    h = hashlib.blake2b(repr(parts).encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") >> 1


@dataclasses.dataclass
class EngineConfig:
    epochs: int = 10
    batch: int = 8  # global batch (split over ranks)
    seed: int = 0
    ckpt_every: int = 0  # also checkpoint every this many steps (0: at epoch ends only)
    amp: str = "off"  # off | bf16 | fp16 (fp16 only on CUDA, with a GradScaler)
    sync_bn: bool = False  # convert nn.BatchNorm*d to SyncBatchNorm under DDP (CUDA only)
    device: str = "auto"
    workers: int = 0
    max_steps_per_epoch: int = 0  # 0 = the whole epoch

    def __post_init__(self) -> None:
        if self.amp not in ("off", "bf16", "fp16"):
            raise ValueError(f"amp={self.amp!r} must be off, bf16 or fp16")
        if self.batch < 1 or self.epochs < 0:
            raise ValueError("batch must be >= 1 and epochs >= 0")


class Dist:
    """Process-group facts, read from the ``torchrun`` environment (RANK, WORLD_SIZE, LOCAL_RANK)."""

    def __init__(self, device: str = "auto") -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        cuda = torch.cuda.is_available() if device == "auto" else device.startswith("cuda")
        if self.world > 1 and cuda:
            self.device = torch.device("cuda", self.local_rank)
            torch.cuda.set_device(self.device)
        else:
            self.device = torch.device("cuda" if cuda else "cpu") if device == "auto" else torch.device(device)
        self.initialised_here = False
        if self.world > 1 and not torch.distributed.is_initialized():
            torch.distributed.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
            self.initialised_here = True

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.distributed:
            torch.distributed.barrier()

    def mean(self, values: Dict[str, float]) -> Dict[str, float]:
        """Average scalar metrics over ranks (for logging)."""
        if not self.distributed or not values:
            return values
        keys = sorted(values)
        t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=self.device)
        torch.distributed.all_reduce(t)
        return {k: float(v) / self.world for k, v in zip(keys, t.tolist())}

    def close(self) -> None:
        if self.initialised_here:
            torch.distributed.destroy_process_group()


@dataclasses.dataclass
class TaskSpec:
    """What a training experiment hands the engine.

    ``models``: named modules (all trained; wrapped in DDP when distributed);
    ``optimizers`` / ``schedulers``: built by the task from the *unwrapped* models
    (schedulers step once per epoch); ``train_step(ctx, batch)`` does one step and returns
    float metrics; ``dataset`` is map-style, ``collate`` turns a list of items into a batch.
    """

    models: Dict[str, nn.Module]
    optimizers: Dict[str, torch.optim.Optimizer]
    train_step: Callable[["StepContext", Any], Dict[str, float]]
    dataset: Any
    collate: Callable[[List[Any]], Any]
    schedulers: Dict[str, Any] = dataclasses.field(default_factory=dict)
    config: Dict[str, Any] = dataclasses.field(default_factory=dict)  # stored in checkpoints, checked on resume
    on_epoch_end: Optional[Callable[[int], Dict[str, float]]] = None  # e.g. validation; runs on rank 0


class StepContext:
    """Handed to ``train_step``: the (possibly DDP-wrapped) models, autocast and the backward step."""

    def __init__(self, models: Dict[str, nn.Module], optimizers, cfg: EngineConfig, dist: Dist, scaler) -> None:
        self.models, self.optimizers, self.cfg, self.dist, self.scaler = models, optimizers, cfg, dist, scaler
        self.epoch = 0
        self.step = 0

    @property
    def device(self) -> torch.device:
        return self.dist.device

    def generator(self, salt: str = "") -> torch.Generator:
        """A CPU generator seeded from ``(seed, epoch, step, rank, salt)``."""
        return torch.Generator().manual_seed(derive_seed(self.cfg.seed, self.epoch, self.step, self.dist.rank, salt))

    def autocast(self):
        if self.cfg.amp == "off":
            return contextlib.nullcontext()
        dtype = torch.bfloat16 if self.cfg.amp == "bf16" else torch.float16
        return torch.autocast(self.device.type, dtype=dtype)

    def backward_step(self, loss: torch.Tensor, opt_name: str) -> None:
        """zero_grad, backward (scaled under fp16), step of one optimiser."""
        opt = self.optimizers[opt_name]
        opt.zero_grad(set_to_none=True)
        if not torch.isfinite(loss.detach()).all():
            raise FloatingPointError(f"non-finite loss {loss.item()} at epoch {self.epoch} step {self.step}; lower the learning rate or disable --amp")
        if self.scaler is not None:
            self.scaler.scale(loss).backward()
            self.scaler.step(opt)
            self.scaler.update()
        else:
            loss.backward()
            opt.step()


# Fault injection for the kill-and-resume tests: EP2T_ENGINE_KILL_AT="<point>:<epoch>:<step>"
# makes the process SIGKILL itself there. Points: "step" (after a step and its checkpoint, if
# one was due), "log" (after an epoch's log row, before its checkpoint), "ckpt" (after the
# end-of-epoch checkpoint). Unset (always, outside the tests) it costs one dict lookup.
_KILL_ENV = "EP2T_ENGINE_KILL_AT"
# a DDP check: when set, every rank writes its final weights to <dir>/rank<r>.pt (tests compare them)
_RANK_WEIGHTS_ENV = "TASKS_RANK_WEIGHTS_DIR"


def _fault_point(point: str, epoch: int, step: int) -> None:
    if os.environ.get(_KILL_ENV) == f"{point}:{epoch}:{step}":
        os.kill(os.getpid(), signal.SIGKILL)


def _write_log(log: Path, history: List[Dict[str, float]]) -> None:
    """``log.jsonl`` rewritten whole from the checkpoint's history (atomically): after a resume
    it holds exactly one row per finished epoch, whatever point the interruption hit."""
    tmp = log.with_name(log.name + ".partial")
    tmp.write_text("".join(json.dumps(row) + "\n" for row in history))
    os.replace(tmp, log)


def check_task_config(state: Dict[str, Any], config: Dict[str, Any], ckpt: Path, action: str = "resume") -> None:
    """Refuse a checkpoint written for another task configuration (experiment, seed, data
    fingerprint, preset ...), naming each field that differs."""
    now_cfg = json.loads(json.dumps(config))
    if state.get("task_config") != now_cfg:
        old_cfg = state.get("task_config") or {}
        differ = ", ".join(f"{k}: checkpoint {old_cfg.get(k)!r} vs now {now_cfg.get(k)!r}"
                           for k in sorted(set(old_cfg) | set(now_cfg), key=str) if old_cfg.get(k) != now_cfg.get(k))
        raise CheckpointError(f"{ckpt}: written for another configuration ({differ}); cannot {action} it: use the run's "
                              f"own options, a new --out, or delete it\n  checkpoint: {state.get('task_config')}\n"
                              f"  now:        {config}")


def _numerics(cfg: "EngineConfig", dist: "Dist", models: Dict[str, nn.Module]) -> Dict[str, Any]:
    """The engine options that change the numbers a run computes; a resume must match them."""
    return {"amp": cfg.amp, "batch": cfg.batch, "seed": cfg.seed, "world_size": dist.world,
            "max_steps_per_epoch": cfg.max_steps_per_epoch, "device_type": dist.device.type,
            "dtypes": {k: next((str(p.dtype) for p in m.parameters()), "none") for k, m in models.items()}}


def _convert_sync_bn(module: nn.Module) -> nn.Module:
    """Replace exact ``nn.BatchNorm1d/2d/3d`` (not subclasses such as EP2T's masked BN,
    whose forward takes a mask) by ``nn.SyncBatchNorm``, keeping the statistics."""
    for name, child in list(module.named_children()):
        if type(child) in (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d):
            sync = nn.SyncBatchNorm(child.num_features, child.eps, child.momentum, child.affine, child.track_running_stats)
            sync.load_state_dict(child.state_dict())
            setattr(module, name, sync)
        else:
            _convert_sync_bn(child)
    return module


def steps_per_epoch(n: int, cfg: EngineConfig) -> int:
    """Optimiser steps in one epoch of ``n`` samples: whole global batches (the last partial one
    is dropped), at most ``cfg.max_steps_per_epoch`` when it is set."""
    steps = n // cfg.batch
    return min(steps, cfg.max_steps_per_epoch) if cfg.max_steps_per_epoch else steps


def planned_steps(n: int, cfg: EngineConfig) -> int:
    """Optimiser steps of a whole :func:`fit` over ``n`` samples (every epoch, from the start)."""
    return cfg.epochs * steps_per_epoch(n, cfg)


def _batches(n: int, cfg: EngineConfig, dist: Dist, epoch: int) -> List[List[int]]:
    """This rank's index lists for every step of ``epoch`` (see the module docstring)."""
    from torch.utils.data.distributed import DistributedSampler

    if n < cfg.batch:
        raise ValueError(f"dataset has {n} samples < global batch {cfg.batch}; lower --batch")
    if cfg.batch % dist.world:
        raise ValueError(f"global batch {cfg.batch} is not divisible by {dist.world} processes")
    # the permutation of DistributedSampler is the same for any number of replicas
    sampler = DistributedSampler(range(n), num_replicas=1, rank=0, shuffle=True, seed=cfg.seed, drop_last=True)
    sampler.set_epoch(epoch)
    order = list(sampler)
    steps = steps_per_epoch(n, cfg)
    return [order[s * cfg.batch : (s + 1) * cfg.batch][dist.rank :: dist.world] for s in range(steps)]


def _broadcast_buffers(models: Dict[str, nn.Module], dist: Dist) -> None:
    """Give every rank rank 0's buffers (BatchNorm running statistics). DDP does this at the
    start of each forward anyway; doing it at epoch ends makes all ranks hold identical state."""
    if not dist.distributed:
        return
    for m in models.values():
        for b in m.buffers():
            torch.distributed.broadcast(b, 0)


def to_device(x: Any, device: torch.device) -> Any:
    if hasattr(x, "to") and callable(x.to):
        return x.to(device)
    if isinstance(x, dict):
        return {k: to_device(v, device) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(to_device(v, device) for v in x)
    return x


def fit(spec: TaskSpec, cfg: EngineConfig, ckpt: Optional[Path], dist: Optional[Dist] = None, desc: str = "train",
        log: Optional[Path] = None, bar=None) -> Dict[str, Any]:
    """Train ``spec`` for ``cfg.epochs``, resuming from ``ckpt`` if it exists.

    Returns ``{"history": [per-epoch dict], "steps": total steps run here, "resumed_from": (epoch, step) or None}``.
    The models in ``spec.models`` are trained in place (and left unwrapped). ``bar``: an
    outer tqdm bar to advance one per step instead of this call's own bar.
    """
    dist = dist or Dist(cfg.device)
    device = dist.device
    raw = {k: m.to(device) for k, m in spec.models.items()}
    if cfg.sync_bn and dist.distributed:
        if device.type != "cuda":
            raise ValueError("--sync-bn needs CUDA (torch's SyncBatchNorm has no CPU kernel); on CPU each rank normalises its local batch")
        raw = {k: _convert_sync_bn(m) for k, m in raw.items()}
    # optimisers were built on the CPU modules: parameters moved in place keep their identity
    history: List[Dict[str, float]] = []
    start_epoch, start_step, resumed = 0, 0, None
    if ckpt is not None and Path(ckpt).exists():
        state = load_checkpoint(Path(ckpt))
        check_task_config(state, spec.config, Path(ckpt))
        now = json.loads(json.dumps(_numerics(cfg, dist, raw)))
        if state.get("numerics") != now:
            diff = {k: (state.get("numerics", {}).get(k), v) for k, v in now.items() if state.get("numerics", {}).get(k) != v}
            raise CheckpointError(f"{ckpt}: written with other engine options {diff} (checkpoint, now); resume with the "
                                  "same options (--amp, --batch, the number of processes), or use a new --out")
        for k, m in raw.items():
            m.load_state_dict(state["models"][k])
        for k, o in spec.optimizers.items():
            o.load_state_dict(state["optimizers"][k])
        for k, s in spec.schedulers.items():
            s.load_state_dict(state["schedulers"][k])
        start_epoch, start_step = int(state["epoch"]), int(state["step"])
        history = list(state.get("history", []))
        partial = state.get("partial_sums") or {"sums": {}, "steps": 0}
        torch.set_rng_state(state["rng_torch"])
        resumed = (start_epoch, start_step)
    else:
        partial = {"sums": {}, "steps": 0}
    if log is not None and dist.main:
        _write_log(Path(log), history)
    models = raw
    if dist.distributed:
        ddp_kw = {"device_ids": [device.index]} if device.type == "cuda" else {}
        models = {k: nn.parallel.DistributedDataParallel(m, find_unused_parameters=True, **ddp_kw) for k, m in raw.items()}
    scaler = torch.amp.GradScaler(device.type) if cfg.amp == "fp16" and device.type == "cuda" else None
    if cfg.amp == "fp16" and device.type != "cuda":
        raise ValueError("amp=fp16 needs CUDA; use amp=bf16 on CPU")
    ctx = StepContext(models, spec.optimizers, cfg, dist, scaler)
    n = len(spec.dataset)
    plan = [_batches(n, cfg, dist, e) for e in range(cfg.epochs)]
    total = sum(len(p) for p in plan)
    done = sum(len(p) for p in plan[:start_epoch]) + start_step
    steps_here = 0

    numerics = _numerics(cfg, dist, raw)

    def checkpoint(epoch: int, step: int, sums: Dict[str, float], n_done: int) -> None:
        if ckpt is None or not dist.main:
            return
        save_atomic({"format": "ep2t-train-v1", "task_config": json.loads(json.dumps(spec.config)), "numerics": numerics,
                     "partial_sums": {"sums": dict(sums), "steps": n_done},
                     "models": {k: m.state_dict() for k, m in raw.items()},
                     "optimizers": {k: o.state_dict() for k, o in spec.optimizers.items()},
                     "schedulers": {k: s.state_dict() for k, s in spec.schedulers.items()},
                     "epoch": epoch, "step": step, "history": history, "rng_torch": torch.get_rng_state()}, Path(ckpt))

    own_bar = bar is None
    if own_bar:
        bar = progress(total, desc, unit="step", initial=done, disable=not dist.main, leave=False)
    else:
        bar.update(done)
    try:
        for epoch in range(start_epoch, cfg.epochs):
            if hasattr(spec.dataset, "set_epoch"):
                spec.dataset.set_epoch(epoch)
            for m in models.values():
                m.train()
            batches = plan[epoch][start_step if epoch == start_epoch else 0 :]
            first = start_step if epoch == start_epoch else 0
            # the running epoch's sums come back from the checkpoint, so its logged mean is
            # the same whether or not the epoch was interrupted
            resumed_here = epoch == start_epoch and first > 0
            sums: Dict[str, float] = dict(partial["sums"]) if resumed_here else {}
            n_done = int(partial["steps"]) if resumed_here else 0
            loader = torch.utils.data.DataLoader(spec.dataset, batch_sampler=batches, collate_fn=spec.collate,
                                                 num_workers=cfg.workers)
            for i, batch in enumerate(loader):
                step = first + i
                ctx.epoch, ctx.step = epoch, step
                torch.manual_seed(derive_seed(cfg.seed, epoch, step, dist.rank, "step"))
                metrics = spec.train_step(ctx, to_device(batch, device))
                for k, v in metrics.items():
                    sums[k] = sums.get(k, 0.0) + float(v)
                n_done += 1
                steps_here += 1
                bar.update(1)
                bar.set_postfix(run=desc, epoch=epoch, **{k: f"{v:.3g}" for k, v in list(metrics.items())[:3]})
                if cfg.ckpt_every and (step + 1) % cfg.ckpt_every == 0 and step + 1 < len(plan[epoch]):
                    checkpoint(epoch, step + 1, sums, n_done)
                _fault_point("step", epoch, step)
            for s in spec.schedulers.values():
                s.step()
            row = dist.mean({k: v / max(n_done, 1) for k, v in sums.items()})
            row["epoch"] = epoch
            if spec.on_epoch_end is not None and dist.main:
                for m in models.values():
                    m.eval()
                row.update(spec.on_epoch_end(epoch))
            history.append(row)
            _broadcast_buffers(raw, dist)
            if log is not None and dist.main:
                with open(log, "a") as f:
                    f.write(json.dumps(row) + "\n")
            _fault_point("log", epoch, 0)
            checkpoint(epoch + 1, 0, {}, 0)
            _fault_point("ckpt", epoch, 0)
            dist.barrier()
    finally:
        if own_bar:
            bar.close()
    for m in raw.values():
        m.eval()
    dump = os.environ.get(_RANK_WEIGHTS_ENV)
    if dump:
        Path(dump).mkdir(parents=True, exist_ok=True)
        save_atomic({k: m.state_dict() for k, m in raw.items()}, Path(dump) / f"rank{dist.rank}.pt")
    return {"history": history, "steps": steps_here, "resumed_from": resumed}
