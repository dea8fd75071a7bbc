"""LCD with a chosen input representation: the model, its training on the shared engine
(``tasks.engine``) and descriptor extraction."""
from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch
from torch import nn

from adapters.lcd import PatchNet, PointFeatureEncoder, PointNetAE, lcd_loss, normalise_points, same_place_mask
from adapters.seeding import init_digest, seeded
from ep2t import EP2T, EP2TConfig, EStatistic, sample_events

from ..data.e2p import collate_e2p, e2p_events
from ..engine import EngineConfig, TaskSpec, derive_seed, fit
from .profile import ABLATION_FLAGS, ABLATIONS, Profile


class LCDModel(nn.Module):
    """2D branch (representation -> PatchNet or point-feature encoder) + PointNet AE."""

    def __init__(self, rep: str, prof: Profile, seed: int = 0) -> None:
        """Each part draws from its own ``(seed, part)`` stream (``adapters.seeding``), so the
        parts two representations share start identical (see :meth:`init_digests`)."""
        super().__init__()

        self.rep = rep
        with seeded(seed, "pointnet"):
            self.pointnet = PointNetAE(256, n_out=prof.points)
        if rep.startswith("ep2t"):
            flags = ABLATION_FLAGS.get(rep, {})
            with seeded(seed, "ep2t"):
                self.ep2t = EP2T(EP2TConfig(centres=prof.centres, k=prof.k, **flags))
        if rep == "estat":
            self.estat = EStatistic()
        with seeded(seed, "image"):
            if rep == "gray":
                self.patch = PatchNet(1, 256, prof.patch)
            elif rep == "estat":
                self.patch = PatchNet(13, 256, prof.patch)
            elif rep in ABLATIONS:
                self.patch = PatchNet(self.ep2t.out_channels, 256, prof.patch)
            else:
                self.point_enc = PointFeatureEncoder(self.ep2t.config.feature_dim, 256)
        self.init_sha256 = self.init_digests()

    def init_digests(self) -> Dict[str, str]:
        """SHA-256 of the parameters shared across representations: ``backbone`` (the 3D
        branch, in every row) and ``image_branch`` (PatchNet's layers that do not depend on
        the input channels; rows with a PatchNet)."""
        out = {"backbone": init_digest(self.pointnet.named_parameters())}
        if hasattr(self, "patch"):
            out["image_branch"] = init_digest(self.patch.shared_parameters())
        return out

    def forward(self, batch: Dict):
        """One call for both branches (DDP wants one forward per backward):
        ``(d2 [B, 256], rec2, target2, d3 [B, 256], rec3 [B, P, 3])``."""
        d2, rec2, tgt2 = self.encode_2d(batch)
        d3, rec3 = self.pointnet(batch["points_n"])
        return d2, rec2, tgt2, d3, rec3

    def encode_2d(self, batch: Dict):
        if self.rep == "gray":
            return self.patch(batch["frame"])
        if self.rep == "estat":
            return self.patch(self.estat(batch["events_full"]))
        if self.rep in ABLATIONS:
            return self.patch(self.ep2t(batch["events"]))
        ev = batch["events"]
        return self.point_enc(self.ep2t.point_features(ev), ev.mask), None, None


class _Split(torch.utils.data.Dataset):
    """E2P samples plus, per item, the random subset of events EP2T sees: a pure function of
    ``(seed, epoch, index)`` (``set_epoch``), so training resumes exactly and evaluation is
    deterministic (``train=False`` uses epoch -1)."""

    def __init__(self, items: List[Dict], prof: Profile, seed: int, train: bool) -> None:
        self.items, self.prof, self.seed, self.train, self.epoch = items, prof, seed, train, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> Dict:


        it = self.items[i]
        pick = sample_events(len(it["events"]), self.prof.ep2t_points, "random", derive_seed(self.seed, self.epoch if self.train else -1, i, "reg") % (1 << 31))
        return dict(it, events_sub=it["events"][pick])


def _collate(items: List[Dict], grid: int = 0) -> Dict:
    """``collate_e2p`` batch; ``events`` is EP2T's subset, ``events_full`` all events, ``points_n`` unit-sphere points.

    ``grid`` > 0: both event batches are downsampled to a ``grid``-pixel-wide sensor
    (``EventBatch.downsample``), so EP2T and E-Statistic tensorise straight at the size
    the 2D networks read (PatchNet pools every input to ``Profile.patch`` anyway)."""


    b = collate_e2p(items)
    crop = items[0]["frame"].shape[1]
    factor = max(1, crop // grid) if grid else 1
    b["events_full"] = b["events"].downsample(factor)
    b["events"] = e2p_events([it["events_sub"] for it in items], items[0]["frame"].shape).downsample(factor)
    b["points_n"] = normalise_points(b["points"])
    b.pop("seq")
    return b


def _lcd_step(ctx, b, same_place: bool = True, mining: str = "all") -> Dict[str, float]:

    with ctx.autocast():
        d2, rec2, tgt2, d3, rec3 = ctx.models["lcd"](b)
    # samples of one place (the flights share a path; windows overlap) are not each other's negatives
    same = same_place_mask(b["T_cw"]) if same_place else None
    loss = lcd_loss(d2.float(), d3.float(), rec2 if rec2 is None else rec2.float(), tgt2, rec3.float(), b["points_n"],
                    same_place=same, mining=mining)["loss"]
    ctx.backward_step(loss, "lcd")
    return {"loss": loss.item()}


def train_model(rep: str, train_items: List[Dict], prof: Profile, seed: int, ckpt: Path, bar=None, dist=None, amp: str = "off") -> LCDModel:
    """Train (or resume from ``ckpt``) one LCD model on the shared engine (``tasks.engine``:
    atomic checkpoints every epoch, exact resume, DDP under torchrun)."""

    torch.manual_seed(seed)
    model = LCDModel(rep, prof, seed)
    opt = torch.optim.Adam(model.parameters(), lr=prof.lr)
    # cosine decay over the epochs: the last epochs move the model little, so the evaluated
    # model does not depend on where in a noisy trajectory training happened to stop
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(prof.epochs, 1))
    spec = TaskSpec({"lcd": model}, {"lcd": opt}, functools.partial(_lcd_step, same_place=prof.same_place, mining=prof.mining), _Split(train_items, prof, seed, True), functools.partial(_collate, grid=prof.grid),
                    schedulers={"lcd": sched}, config={"experiment": "registration", "rep": rep, "seed": seed, "profile": dataclasses.asdict(prof)})
    fit(spec, EngineConfig(epochs=prof.epochs, batch=prof.batch, seed=seed, amp=amp), ckpt, dist, desc=f"registration {rep}", bar=bar)
    return model


@torch.no_grad()
def describe(model: LCDModel, items: List[Dict], prof: Profile, side: str, seed: int = 0):
    model.eval()
    ds = _Split(items, prof, seed, False)
    out, t_total = [], 0.0
    for s in range(0, len(items), prof.batch):
        b = _collate([ds[i] for i in range(s, min(s + prof.batch, len(items)))], prof.grid)
        t0 = time.perf_counter()
        d = model.encode_2d(b)[0] if side == "2d" else model.pointnet(b["points_n"])[0]
        t_total += time.perf_counter() - t0
        out.append(d.numpy())
    return np.concatenate(out), t_total / max(len(items), 1)
