"""LCD with a chosen input representation: the model, its batches and training step (trained on
the shared engine by ``tasks.experiments.registration.experiment``) and descriptor extraction."""
from __future__ import annotations

import time
from typing import Dict, List, Optional

import numpy as np
import torch
from torch import nn

from adapters.lcd import PatchNet, PointFeatureEncoder, PointNetAE, lcd_loss, normalise_points, same_place_mask
from adapters.inject import Injected
from tasks.core.seeding import init_digest, seeded
from ep2t import EP2T

from tasks.data.e2p import Split, collate_e2p, e2p_events
from tasks.core.engine import to_device
from tasks.experiments.registration.inputs import PointFeatureInput, row_input
from tasks.experiments.registration.profile import Profile


class LCDModel(nn.Module):
    """2D branch (the row's input representation -> PatchNet, or EP2T's point features ->
    point-feature encoder for "EP2T w/o TR") + PointNet AE (3D branch).

    The 2D branch is ``adapters.inject.Injected(row_input(rep), PatchNet)``: the row's
    representation is the native input, as a baseline's is in Table 3."""

    def __init__(self, rep: str, prof: Profile, seed: int = 0) -> None:
        """Each part draws from its own ``(seed, part)`` stream (``tasks.core.seeding``), so the
        parts two representations share start identical (see :meth:`init_digests`)."""
        super().__init__()

        self.rep = rep
        with seeded(seed, "pointnet"):
            self.pointnet = PointNetAE(256, n_out=prof.points)
        inp = row_input(rep, prof, seed)
        with seeded(seed, "image"):
            if isinstance(inp, PointFeatureInput):
                self.point_input, self.point_enc = inp, PointFeatureEncoder(inp.tensoriser.config.feature_dim, 256)
            else:
                self.image = Injected(inp, PatchNet(inp.out_channels, 256, prof.patch))
        self.init_sha256 = self.init_digests()

    @property
    def ep2t(self) -> Optional[nn.Module]:
        """The row's EP2T (``None`` for grayscale and E-Statistic)."""
        t = self.point_input.tensoriser if hasattr(self, "point_input") else self.image.native.tensoriser
        return t if isinstance(t, EP2T) else None

    def init_digests(self) -> Dict[str, str]:
        """SHA-256 of the parameters shared across representations: ``backbone`` (the 3D
        branch, in every row) and ``image_branch`` (PatchNet's layers that do not depend on
        the input channels; rows with a PatchNet)."""
        out = {"backbone": init_digest(self.pointnet.named_parameters())}
        if hasattr(self, "image"):
            out["image_branch"] = init_digest(self.image.backbone.shared_parameters())
        return out

    def forward(self, batch: Dict):
        """One call for both branches (DDP wants one forward per backward):
        ``(d2 [B, 256], rec2, target2, d3 [B, 256], rec3 [B, P, 3])``."""
        d2, rec2, tgt2 = self.encode_2d(batch)
        d3, rec3 = self.pointnet(batch["points_n"])
        return d2, rec2, tgt2, d3, rec3

    def encode_2d(self, batch: Dict):
        """``(descriptor [B, 256], reconstruction or None, its target or None)``."""
        if hasattr(self, "image"):
            return self.image(batch)
        return self.point_enc(*self.point_input(batch)), None, None


def collate_lcd(items: List[Dict], grid: int = 0) -> Dict:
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


def lcd_step(ctx, b, same_place: bool = True, mining: str = "all") -> Dict[str, float]:

    with ctx.autocast():
        d2, rec2, tgt2, d3, rec3 = ctx.models["lcd"](b)
    # samples of one place (the flights share a path; windows overlap) are not each other's negatives
    same = same_place_mask(b["T_cw"]) if same_place else None
    loss = lcd_loss(d2.float(), d3.float(), rec2 if rec2 is None else rec2.float(), tgt2, rec3.float(), b["points_n"],
                    same_place=same, mining=mining)["loss"]
    ctx.backward_step(loss, "lcd")
    return {"loss": loss.item()}


@torch.no_grad()
def describe(model: LCDModel, items: List[Dict], prof: Profile, side: str, seed: int = 0):
    """``(descriptors [N, 256] (numpy), seconds per item)`` of ``items``' 2D side (the row's
    input) or 3D side (their point clouds), on the model's device, in eval mode."""
    model.eval()
    ds, dev = Split(items, prof, seed, False), next(model.parameters()).device
    out, t_total = [], 0.0
    for s in range(0, len(items), prof.batch):
        if side == "3d":  # only the point clouds: no event batch to build (most of the time a batch costs)
            b = {"points_n": normalise_points(torch.from_numpy(np.stack([it["points"] for it in items[s:s + prof.batch]]))).to(dev)}
        else:
            b = to_device(collate_lcd([ds[i] for i in range(s, min(s + prof.batch, len(items)))], prof.grid), dev)
        t0 = time.perf_counter()
        d = model.encode_2d(b)[0] if side == "2d" else model.pointnet.encode(b["points_n"])
        t_total += time.perf_counter() - t0
        out.append(d.float().cpu().numpy())
    return np.concatenate(out), t_total / max(len(items), 1)
