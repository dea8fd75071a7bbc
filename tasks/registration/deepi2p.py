"""DeepI2P with a grid representation: the model, its batches (scene points with frustum and
cell labels) and its training on the shared engine."""
from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch
from torch import nn

from adapters.deepi2p import DeepI2PNet, deepi2p_loss
from adapters.deepi2p_solver import cell_labels
from adapters.seeding import init_digest, seeded
from ep2t import EP2T, EP2TConfig, EStatistic

from ..engine import EngineConfig, TaskSpec, fit
from .lcd import _collate, _Split
from .profile import DEEPI2P_REPS, Profile


CELL_GRID = (8, 8)


class DeepI2PModel(nn.Module):
    """Representation (as in :class:`LCDModel`) -> grid resized to ``prof.patch`` -> DeepI2P network."""

    def __init__(self, rep: str, prof: Profile, frozen_ep2t: Optional[nn.Module] = None, seed: int = 0) -> None:
        """``frozen_ep2t``: an already trained EP2T (the LCD one) used as a fixed tensoriser
        (no gradients, kept in eval mode); ``None`` trains a new EP2T jointly (the paper).
        ``init_sha256["backbone"]``: the initial network without its input convolution, the
        same for every representation."""
        super().__init__()

        if rep not in DEEPI2P_REPS:
            raise ValueError(f"DeepI2P takes a grid representation, one of {DEEPI2P_REPS}")
        self.rep, self.patch, self.ep2t_frozen = rep, prof.patch, False
        if rep == "estat":
            self.estat = EStatistic()
        if rep == "ep2t":
            if frozen_ep2t is not None:
                self.ep2t = copy.deepcopy(frozen_ep2t).requires_grad_(False).eval()
                self.ep2t_frozen = True
            else:
                with seeded(seed, "ep2t"):
                    self.ep2t = EP2T(EP2TConfig(centres=prof.centres, k=prof.k))
        c = self.ep2t.out_channels if rep == "ep2t" else {"gray": 1, "estat": 13}[rep]
        with seeded(seed, "backbone"):  # its input convolution draws from a stream of its own
            self.net = DeepI2PNet(c, CELL_GRID, width=16)
        self.init_sha256 = {"backbone": init_digest((n, p) for n, p in self.net.named_parameters()
                                                    if n != f"image.{self.net.image.input_conv}.weight")}

    def train(self, mode: bool = True) -> "DeepI2PModel":
        super().train(mode)
        if self.ep2t_frozen:  # a fixed tensoriser keeps its batch-norm statistics
            self.ep2t.eval()
        return self

    def forward(self, b: Dict):
        x = b["frame"] if self.rep == "gray" else (self.estat(b["events_full"]) if self.rep == "estat" else self.ep2t(b["events"]))
        x = nn.functional.interpolate(x, size=(self.patch, self.patch), mode="bilinear", align_corners=False)
        return self.net(x, b["scene_n"])


def _scene_labels(b: Dict, items: List[Dict], prof: Profile) -> None:
    """Add ``scene_n`` (points relative to the prior / radius), ``inside`` and ``cell`` labels to a batch."""
    if "scene_points" not in items[0]:
        raise ValueError("this E2P cache has no scene_points (DeepI2P needs map points inside and outside the frustum); "
                         "rebuild it with python -m tasks e2p-build, or use --frameworks lcd")
    pts = np.stack([it["scene_points"] for it in items]).astype(np.float64)
    prior = np.stack([it["scene_prior"] for it in items]).astype(np.float64)
    labels = [_scene_labels_of(it) for it in items]
    b["scene_n"] = torch.from_numpy(((pts - prior[:, None]) / prof.scene_radius).astype(np.float32))
    b["inside"] = torch.from_numpy(np.stack([l[0] for l in labels]))
    b["cell"] = torch.from_numpy(np.stack([np.maximum(l[1], 0) for l in labels]).astype(np.int64))


def _scene_labels_of(it: Dict):
    """GT ``(inside [P], cell [P])`` of one sample's scene points."""

    crop = it["frame"].shape[0]
    return cell_labels(it["scene_points"].astype(np.float64), it["T_cw"].astype(np.float64), it["K"].astype(np.float64), crop, crop, CELL_GRID)


def _collate_deepi2p(prof: Profile):
    def fn(items: List[Dict]) -> Dict:
        b = _collate(items, prof.grid)
        _scene_labels(b, items, prof)
        return b

    return fn


def _deepi2p_step(ctx, b) -> Dict[str, float]:

    with ctx.autocast():
        fr, cells = ctx.models["deepi2p"](b)
    loss = deepi2p_loss(fr.float(), cells.float(), b["inside"], b["cell"])
    ctx.backward_step(loss, "deepi2p")
    acc = (fr.argmax(-1).bool() == b["inside"]).float().mean().item()
    return {"loss": loss.item(), "frustum_acc": acc}


def train_deepi2p(rep: str, train_items: List[Dict], prof: Profile, seed: int, ckpt: Path, bar=None, dist=None, amp: str = "off",
                  frozen_ep2t: Optional[nn.Module] = None):

    torch.manual_seed(seed)
    model = DeepI2PModel(rep, prof, frozen_ep2t, seed)
    opt = torch.optim.Adam([q for q in model.parameters() if q.requires_grad], lr=prof.lr)
    # a constant rate (no scheduler): with cosine decay the quick profile's 300 steps ended
    # before the classifier had learnt the heading (grayscale test RE mean 39 deg vs 24 deg)
    spec = TaskSpec({"deepi2p": model}, {"deepi2p": opt}, _deepi2p_step, _Split(train_items, prof, seed, True), _collate_deepi2p(prof),
                    config={"experiment": "registration-deepi2p", "rep": rep, "seed": seed, "profile": dataclasses.asdict(prof)})
    fit(spec, EngineConfig(epochs=prof.deepi2p_epochs, batch=prof.batch, seed=seed, amp=amp), ckpt, dist, desc=f"deepi2p {rep}", bar=bar)
    return model
