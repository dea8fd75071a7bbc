"""``python -m tasks registration``: event-to-point-cloud registration (paper Sec. 4.1, Table 1).

The quick profile (the README's main job) runs end to end on a 2-core CPU:

1. synthetic E2P data (four short flights revisiting one base path in one room, train 1-3 /
   test 4, plus a challenging version of 4), generated once, checked to be a fair benchmark
   (test queries, retrieval oracle: :mod:`tasks.worlds`, redrawn if not) and reused
   (``runs/registration/data_*``);
2. E2P caches (FEN windows, crops, frames, frustum points) via ``tasks.data.e2p``;
3. for each representation (grayscale frame, E-Statistic, EP2T, EP2T w/o TR) an LCD model
   trained with its representation (EP2T's parameters train jointly);
4. retrieval evaluation: the gallery is point-cloud descriptors of the training
   trajectories' samples (their GT poses), queries are test event windows; the predicted
   pose is the top-1 gallery pose. Reported over all queries: mean/median
   RE (deg) and TE (m), success rate (TE < 0.5 m and RE < 5 deg), Recall@1/5/10 with the
   same joint threshold, runtime per query; on the normal and the challenging test split;
5. a table in the paper's layout, ``metrics.json``, ``config.json`` and figures (map points
   projected with the GT and the predicted pose over the event image).

``--protocol official-top10-min`` adds the authors' lenient figure (min RE and min TE taken
independently over the top-10 retrieved poses), labelled as such.

DeepI2P (``--frameworks``, default ``lcd,deepi2p``) is trained with the grid representations
on the samples' scene points (map points near a position prior, inside and outside the
frustum) and evaluated by the pose stage of ``adapters.deepi2p_solver.solve_pose``: an
orientation search at the prior, then robust Levenberg-Marquardt in rotation and translation
(the inverse camera projection). The stage is calibrated per labeller on training-split
windows the network did not train on (:func:`calibrate_pose_stage`: cell error scale, label
weight, prior noise). Both tables carry trivial references: random retrieval and the position
prior with a random heading; the DeepI2P table also the same pose stage fed the ground-truth
frustum and cell labels (its ceiling).

What the quick profile changes to fit 2 CPU cores (``Profile``; the paper profile keeps the
paper's choices): event grids are built at 64x64 (``EventBatch.downsample``: PatchNet reads
64x64 anyway), EP2T uses 8x8x3 centres and 1024 events per window, and DeepI2P + EP2T reads
the EP2T trained with LCD, frozen, instead of training a second one jointly.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import json
import time
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
from torch import nn

from adapters.geometry import SUCCESS_RE_DEG, SUCCESS_TE_M, pose_errors
from adapters.seeding import init_digest, seeded

from .data.e2p import retrieval_oracle
from .progress import progress
from .worlds import WorldBounds

REPRESENTATIONS = ("gray", "estat", "ep2t", "ep2t_wo_tr")
# Table 2: EP2T with parts switched off (LCD); "w/o all" is E-Statistic by construction
ABLATIONS = ("ep2t", "ep2t_nosep", "ep2t_nosta", "ep2t_nolafp", "ep2t_none")
ABLATION_FLAGS = {"ep2t": {}, "ep2t_nosep": {"sta_separation": False}, "ep2t_nosta": {"use_sta": False},
                  "ep2t_nolafp": {"use_la_fp": False}, "ep2t_none": {"use_sta": False, "use_la_fp": False}}
LABELS = {"gray": "Grayscale image", "estat": "E-Statistic", "ep2t": "EP2T (E2PNet)", "ep2t_wo_tr": "EP2T w/o TR",
          "ep2t_nosep": "EP2T w/o S-T separation in STA", "ep2t_nosta": "EP2T w/o STA", "ep2t_nolafp": "EP2T w/o LA+FP",
          "ep2t_none": "EP2T w/o LA+STA+FP", "random": "(reference) random retrieval",
          "prior": "(reference) position prior, random heading", "gt_labels": "(reference) GT frustum + cell labels, same pose stage"}


@dataclasses.dataclass
class Profile:
    name: str
    seconds: float  # per synthetic trajectory
    fen: int
    points: int  # map points per sample
    ep2t_points: int  # events EP2T sees per window
    centres: tuple
    k: int
    epochs: int
    batch: int
    lr: float
    patch: int  # PatchNet input size
    max_train: int = 0  # training samples per epoch, evenly spread over the train split (0 = all); the gallery keeps all
    deepi2p_epochs: int = 5
    # DeepI2P scene points: the map within this radius of the position prior (also their scale
    # for the network); 6 m reaches the walls of the synthetic room from anywhere in it
    scene_radius: float = 6.0
    # DeepI2P pose (adapters.deepi2p_solver.solve_pose): an orientation search at the position prior
    # (solver_yaw headings x solver_pitches pitches spread over the training cameras' pitches: pitch_grid),
    # then robust LM in rotation and translation from its solver_starts best orientations, solver_iterations steps
    solver_yaw: int = 72
    solver_pitches: int = 4
    solver_starts: int = 4
    solver_iterations: int = 15
    # calibration of the pose stage per labeller, on training-split windows the network did not train on
    # (solver_calib of them; the training windows when there are none): the cell error scale, and the
    # label weight among solver_weights with the lowest mean normalised pose error
    solver_calib: int = 48
    solver_weights: tuple = (1.0, 0.3, 0.1, 0.03, 0.01)
    grid: int = 0  # event grids (EP2T, E-Statistic) are built at this width (0: the crop's); see _collate
    # DeepI2P's EP2T: "joint" trains its own with DeepI2P (the paper); "lcd" reuses the EP2T
    # trained with LCD in the same run, frozen (a fixed learned tensoriser: the CPU budget)
    deepi2p_ep2t: str = "joint"
    # LCD's triplet: other views of the same place in a batch (within the success thresholds)
    # are not negatives (adapters.lcd.same_place_mask); False = every other sample is one
    same_place: bool = True
    mining: str = "all"  # LCD triplet negatives: "all" violating pairs, or the "hardest" per anchor (adapters.lcd.triplet_loss)
    # per-pixel refractory filter (s) on every stream before the FEN windows (tasks.data.filters):
    # bursts at HDR emitter edges would otherwise fill the challenging flight's windows
    refractory: float = 1e-3
    # a synthetic world is accepted only when every test split has this many queries and retrieval oracle (tasks.worlds)
    world_bounds: WorldBounds = dataclasses.field(default_factory=WorldBounds)

    def __post_init__(self) -> None:
        if self.mining not in ("all", "hardest"):
            raise ValueError(f"mining={self.mining!r} must be 'all' or 'hardest'")
        if self.deepi2p_ep2t not in ("joint", "lcd"):
            raise ValueError(f"deepi2p_ep2t={self.deepi2p_ep2t!r} must be 'joint' or 'lcd'")
        if self.grid < 0 or (self.grid and self.grid % 16):
            raise ValueError(f"grid={self.grid} must be 0 (the crop's size) or a positive multiple of 16 (PatchNet's strides)")

    @staticmethod
    def get(name: str) -> "Profile":
        if name == "quick":
            # grid 64: EP2T/E-Statistic tensorise at PatchNet's input size; 8x8x3 centres and 1024
            # events per window: an EP2T step costs ~0.6 s on 2 cores, so 12 epochs (240 steps) fit the budget
            # DeepI2P: 15 epochs (300 steps); at 100 the classifier had not learnt the heading yet
            return Profile("quick", 3.0, 20000, 512, 1024, (8, 8, 3), 16, 12, 8, 1e-3, 64, max_train=160, grid=64, deepi2p_ep2t="lcd",
                           deepi2p_epochs=15)
        if name == "paper":
            return Profile("paper", 10.0, 20000, 4096, 8192, (30, 30, 5), 64, 50, 8, 1e-3, 64, deepi2p_epochs=50, solver_yaw=144,
                           solver_starts=8, solver_iterations=30)
        raise ValueError(f"profile {name!r} must be 'quick' or 'paper'")


# ---------------------------------------------------------------- metrics
def retrieval_metrics(q_desc: np.ndarray, g_desc: np.ndarray, q_pose: np.ndarray, g_pose: np.ndarray,
                      te_thr: float = SUCCESS_TE_M, re_thr: float = SUCCESS_RE_DEG, official: bool = False) -> Dict[str, float]:
    d = ((q_desc[:, None, :] - g_desc[None]) ** 2).sum(-1)
    order = np.argsort(d, axis=1, kind="stable")
    re, te = pose_errors(q_pose[:, None], g_pose[order[:, :10]])  # [Q, 10]
    ok = (te < te_thr) & (re < re_thr)
    out = {"RE_mean": float(re[:, 0].mean()), "RE_median": float(np.median(re[:, 0])),
           "TE_mean": float(te[:, 0].mean()), "TE_median": float(np.median(te[:, 0])),
           "success": float(ok[:, 0].mean()), "R@1": float(ok[:, :1].any(1).mean()),
           "R@5": float(ok[:, :5].any(1).mean()), "R@10": float(ok[:, :10].any(1).mean()), "queries": int(len(q_desc))}
    # retrieval collapse ("hubs"): how many different gallery samples the queries' top-1 hits
    out["distinct_top1"] = int(len(np.unique(order[:, 0])))
    # the best any retrieval could do: some gallery pose within the thresholds
    out["oracle_success"] = retrieval_oracle(q_pose, g_pose, te_thr, re_thr)
    if official:
        out["official_top10_min_RE"] = float(re.min(1).mean())
        out["official_top10_min_TE"] = float(te.min(1).mean())
    return out


# ---------------------------------------------------------------- models
def cross_condition_match(q_desc: np.ndarray, q_pose: np.ndarray, ref_desc: np.ndarray, ref_pose: np.ndarray,
                          te_thr: float = SUCCESS_TE_M, re_thr: float = SUCCESS_RE_DEG) -> Dict[str, float]:
    """Does a representation look the same under other conditions? For each query (e.g. a
    challenging-flight window) take the nearest *reference query* (e.g. a normal-flight window)
    in the 2D descriptor space; ``xcond_success`` = share whose poses agree within the
    thresholds. No point cloud is involved: this separates "the 2D branch is
    condition-invariant" from "the 2D-3D alignment works". ``xcond_oracle``: share with
    any agreeing reference; ``xcond_random``: the expected share for a random pick."""
    nn_idx = ((q_desc[:, None, :] - ref_desc[None]) ** 2).sum(-1).argmin(1)
    re_all, te_all = pose_errors(q_pose[:, None], ref_pose[None])
    ok_all = (te_all < te_thr) & (re_all < re_thr)  # [queries, references]
    return {"xcond_success": float(ok_all[np.arange(len(q_desc)), nn_idx].mean()), "xcond_oracle": float(ok_all.any(1).mean()),
            "xcond_random": float(ok_all.mean())}


class LCDModel(nn.Module):
    """2D branch (representation -> PatchNet or point-feature encoder) + PointNet AE."""

    def __init__(self, rep: str, prof: Profile, seed: int = 0) -> None:
        """Each part draws from its own ``(seed, part)`` stream (``adapters.seeding``), so the
        parts two representations share start identical (see :meth:`init_digests`)."""
        super().__init__()
        from adapters.lcd import PatchNet, PointFeatureEncoder, PointNetAE
        from ep2t import EP2T, EP2TConfig, EStatistic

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
        from ep2t import sample_events

        from .engine import derive_seed

        it = self.items[i]
        pick = sample_events(len(it["events"]), self.prof.ep2t_points, "random", derive_seed(self.seed, self.epoch if self.train else -1, i, "reg") % (1 << 31))
        return dict(it, events_sub=it["events"][pick])


def _collate(items: List[Dict], grid: int = 0) -> Dict:
    """``collate_e2p`` batch; ``events`` is EP2T's subset, ``events_full`` all events, ``points_n`` unit-sphere points.

    ``grid`` > 0: both event batches are downsampled to a ``grid``-pixel-wide sensor
    (``EventBatch.downsample``), so EP2T and E-Statistic tensorise straight at the size
    the 2D networks read (PatchNet pools every input to ``Profile.patch`` anyway)."""
    from adapters.lcd import normalise_points

    from .data.e2p import collate_e2p, e2p_events

    b = collate_e2p(items)
    crop = items[0]["frame"].shape[1]
    factor = max(1, crop // grid) if grid else 1
    b["events_full"] = b["events"].downsample(factor)
    b["events"] = e2p_events([it["events_sub"] for it in items], items[0]["frame"].shape).downsample(factor)
    b["points_n"] = normalise_points(b["points"])
    b.pop("seq")
    return b


def _lcd_step(ctx, b, same_place: bool = True, mining: str = "all") -> Dict[str, float]:
    from adapters.lcd import lcd_loss, same_place_mask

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
    from .engine import EngineConfig, TaskSpec, fit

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


DEEPI2P_REPS = ("gray", "estat", "ep2t")  # grid representations (DeepI2P needs an image-like input)
CELL_GRID = (8, 8)


class DeepI2PModel(nn.Module):
    """Representation (as in :class:`LCDModel`) -> grid resized to ``prof.patch`` -> DeepI2P network."""

    def __init__(self, rep: str, prof: Profile, frozen_ep2t: Optional[nn.Module] = None, seed: int = 0) -> None:
        """``frozen_ep2t``: an already trained EP2T (the LCD one) used as a fixed tensoriser
        (no gradients, kept in eval mode); ``None`` trains a new EP2T jointly (the paper).
        ``init_sha256["backbone"]``: the initial network without its input convolution, the
        same for every representation."""
        super().__init__()
        from adapters.deepi2p import DeepI2PNet
        from ep2t import EP2T, EP2TConfig, EStatistic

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
    from adapters.deepi2p_solver import cell_labels

    crop = it["frame"].shape[0]
    return cell_labels(it["scene_points"].astype(np.float64), it["T_cw"].astype(np.float64), it["K"].astype(np.float64), crop, crop, CELL_GRID)


def _collate_deepi2p(prof: Profile):
    def fn(items: List[Dict]) -> Dict:
        b = _collate(items, prof.grid)
        _scene_labels(b, items, prof)
        return b

    return fn


def _deepi2p_step(ctx, b) -> Dict[str, float]:
    from adapters.deepi2p import deepi2p_loss

    with ctx.autocast():
        fr, cells = ctx.models["deepi2p"](b)
    loss = deepi2p_loss(fr.float(), cells.float(), b["inside"], b["cell"])
    ctx.backward_step(loss, "deepi2p")
    acc = (fr.argmax(-1).bool() == b["inside"]).float().mean().item()
    return {"loss": loss.item(), "frustum_acc": acc}


def train_deepi2p(rep: str, train_items: List[Dict], prof: Profile, seed: int, ckpt: Path, bar=None, dist=None, amp: str = "off",
                  frozen_ep2t: Optional[nn.Module] = None):
    from .engine import EngineConfig, TaskSpec, fit

    torch.manual_seed(seed)
    model = DeepI2PModel(rep, prof, frozen_ep2t, seed)
    opt = torch.optim.Adam([q for q in model.parameters() if q.requires_grad], lr=prof.lr)
    # a constant rate (no scheduler): with cosine decay the quick profile's 300 steps ended
    # before the classifier had learnt the heading (grayscale test RE mean 39 deg vs 24 deg)
    spec = TaskSpec({"deepi2p": model}, {"deepi2p": opt}, _deepi2p_step, _Split(train_items, prof, seed, True), _collate_deepi2p(prof),
                    config={"experiment": "registration-deepi2p", "rep": rep, "seed": seed, "profile": dataclasses.asdict(prof)})
    fit(spec, EngineConfig(epochs=prof.deepi2p_epochs, batch=prof.batch, seed=seed, amp=amp), ckpt, dist, desc=f"deepi2p {rep}", bar=bar)
    return model


def pitch_grid(T_cw: np.ndarray, n: int) -> Tuple[float, ...]:
    """``n`` pitches (rad) evenly spread between the 5th and 95th percentile of the pitches of
    the cameras ``T_cw [N, 4, 4]`` (the training split): the search's pitch grid. The
    synthetic flights look ~18 deg down (0-27); a fixed grid around level missed them."""
    from adapters.deepi2p_solver import camera_pitch

    lo, hi = np.quantile([camera_pitch(T) for T in T_cw], [0.05, 0.95])
    return tuple(float(p) for p in np.linspace(lo, hi, n)) if n > 1 else (float((lo + hi) / 2),)


@dataclasses.dataclass
class PoseCalibration:
    """What the pose stage knows about one labeller (a trained network, or the ground truth),
    measured on training-split data only (:func:`calibrate_pose_stage`): the pixel scale of
    its cell errors, the weight of its labels against the prior, and the prior's noise."""

    cell_scale: np.ndarray  # [2] px (u, v)
    label_weight: float
    prior_sigma: np.ndarray  # [3] m, per world axis
    inside_fraction: float  # training share of scene points in view (the search's tau)
    pitches: Tuple[float, ...]  # the search's pitch grid (pitch_grid)


def _pose_stage(it: Dict, prob: np.ndarray, cell: np.ndarray, prof: Profile, cal: PoseCalibration) -> np.ndarray:
    """One query's ``T_cw`` from per-point ``prob [P]`` (p inside) and ``cell [P]`` (argmax
    cell): :func:`adapters.deepi2p_solver.solve_pose` (orientation search at the prior, then
    robust LM in rotation and translation) with the labeller's calibration ``cal``."""
    from adapters.deepi2p_solver import solve_pose

    crop = it["frame"].shape[0]
    T, _ = solve_pose(it["scene_points"].astype(np.float64), prob, cell, it["K"].astype(np.float64), crop, crop,
                      it["scene_prior"].astype(np.float64), cal.inside_fraction, cal.pitches, CELL_GRID, n_yaw=prof.solver_yaw,
                      starts=prof.solver_starts, iterations=prof.solver_iterations, cell_scale=cal.cell_scale,
                      label_weight=cal.label_weight, prior_sigma=cal.prior_sigma)
    return T


def _pose_metrics(items: List[Dict], T_pred: np.ndarray) -> Dict[str, float]:
    """RE/TE mean and median and the success rate of ``T_pred [N, 4, 4]`` against the items' GT."""
    T_gt = np.stack([it["T_cw"] for it in items]).astype(np.float64)
    re, te = pose_errors(T_gt, T_pred)
    return {"RE_mean": float(re.mean()), "RE_median": float(np.median(re)), "TE_mean": float(te.mean()), "TE_median": float(np.median(te)),
            "success": float(((te < SUCCESS_TE_M) & (re < SUCCESS_RE_DEG)).mean()), "queries": len(items)}


def gt_labeller(items: List[Dict]) -> Tuple[np.ndarray, np.ndarray]:
    """The ground-truth labels as a labeller: ``(p [N, P]`` 0.95 inside / 0.05 outside, ``cell [N, P])``."""
    labels = [_scene_labels_of(it) for it in items]
    return np.stack([np.where(l[0], 0.95, 0.05) for l in labels]), np.stack([np.maximum(l[1], 0) for l in labels])


def network_labeller(model: "DeepI2PModel", prof: Profile, seed: int = 0):
    """A trained DeepI2P network as a labeller: ``items -> (p [N, P], cell [N, P])``."""

    @torch.no_grad()
    def fn(items: List[Dict]) -> Tuple[np.ndarray, np.ndarray]:
        model.eval()
        ds = _Split(items, prof, seed, False)
        probs, cells = [], []
        for s in range(0, len(items), prof.batch):
            b = _collate_deepi2p(prof)([ds[i] for i in range(s, min(s + prof.batch, len(items)))])
            fr, cl = model(b)
            probs.append(fr.float().softmax(-1)[..., 1].numpy().astype(np.float64))
            cells.append(cl.argmax(-1).numpy())
        return np.concatenate(probs), np.concatenate(cells)

    return fn


def pose_stage_context(train: List[Dict], trained_on: List[Dict], prof: Profile) -> Tuple[float, Tuple[float, ...], List[Dict]]:
    """What the pose stage takes from the training split: the share of scene points in view
    over the windows trained on (the search's ``inside_fraction``), the search's pitch grid
    (:func:`pitch_grid` of their cameras) and the calibration windows (:func:`calibration_items`)."""
    inside_fraction = float(np.mean([_scene_labels_of(it)[0].mean() for it in trained_on]))
    pitches = pitch_grid(np.stack([it["T_cw"] for it in trained_on]).astype(np.float64), prof.solver_pitches)
    return inside_fraction, pitches, calibration_items(train, trained_on, prof.solver_calib)


def training_subset(train: List[Dict], prof: Profile) -> List[Dict]:
    """The training windows the networks train on: ``prof.max_train`` of them evenly spread (all when 0)."""
    if prof.max_train and len(train) > prof.max_train:
        return [train[i] for i in np.linspace(0, len(train) - 1, prof.max_train).round().astype(int)]
    return list(train)


def calibration_items(train: List[Dict], trained_on: List[Dict], n: int) -> List[Dict]:
    """Up to ``n`` training-split windows the networks did not train on (evenly spread), for
    calibrating the pose stage; the training windows themselves when every one was used."""
    used = {id(it) for it in trained_on}
    rest = [it for it in train if id(it) not in used] or list(trained_on)
    return [rest[i] for i in np.unique(np.linspace(0, len(rest) - 1, min(n, len(rest))).round().astype(int))]


def calibrate_pose_stage(labeller, calib: List[Dict], train: List[Dict], prof: Profile, inside_fraction: float,
                         pitches: Tuple[float, ...]) -> PoseCalibration:
    """Measure the pose stage's settings for one labeller on training-split data (never a test split):

    * ``prior_sigma``: the RMS offset of the position prior from the true camera centre, per
      axis, over the training windows (what a user knows of their GPS / odometry);
    * ``cell_scale``: :func:`adapters.deepi2p_solver.cell_error_scale` of the labeller on ``calib``
      (one cell width when no calibration point is both in view and labelled inside);
    * ``label_weight``: of ``prof.solver_weights``, the one whose poses on ``calib`` have the
      lowest mean of ``TE / 0.5 m + RE / 5 deg`` (each clipped at 10: the success thresholds'
      units); ties keep the first (the largest weight)."""
    from adapters.deepi2p_solver import cell_error_scale

    C = np.stack([-it["T_cw"][:3, :3].T.astype(np.float64) @ it["T_cw"][:3, 3] for it in train])
    prior_sigma = np.sqrt(((np.stack([it["scene_prior"] for it in train]).astype(np.float64) - C) ** 2).mean(0))
    prior_sigma = np.maximum(prior_sigma, 1e-3)
    prob, cell = labeller(calib)
    crop = calib[0]["frame"].shape[0]
    try:
        scale = cell_error_scale([it["scene_points"] for it in calib], [it["T_cw"].astype(np.float64) for it in calib], prob, cell,
                                 [it["K"].astype(np.float64) for it in calib], crop, crop, CELL_GRID)
    except ValueError:  # no calibration point both in view and labelled inside: nothing to measure, one cell width
        scale = np.array([crop / CELL_GRID[0], crop / CELL_GRID[1]], np.float64)
    best, best_err = None, np.inf
    for w in prof.solver_weights:
        cal = PoseCalibration(scale, float(w), prior_sigma, inside_fraction, pitches)
        T = np.stack([_pose_stage(it, prob[j], cell[j], prof, cal) for j, it in enumerate(calib)])
        re, te = pose_errors(np.stack([it["T_cw"] for it in calib]).astype(np.float64), T)
        err = float((np.minimum(te / SUCCESS_TE_M, 10) + np.minimum(re / SUCCESS_RE_DEG, 10)).mean())
        if err < best_err:
            best, best_err = cal, err
    return best


def eval_pose_stage(labeller, items: List[Dict], prof: Profile, cal: PoseCalibration) -> Tuple[Dict[str, float], np.ndarray]:
    """Labels of every query -> pose by :func:`_pose_stage` -> metrics over all queries (and
    ``T_pred [N, 4, 4]``); with the calibration in the metrics."""
    t0 = time.perf_counter()
    prob, cell = labeller(items)
    T_pred = np.stack([_pose_stage(it, prob[j], cell[j], prof, cal) for j, it in enumerate(items)])
    m = _pose_metrics(items, T_pred)
    labels = np.stack([_scene_labels_of(it)[0] for it in items])
    m.update({"frustum_acc": float(((prob >= 0.5) == labels).mean()), "frustum_auc": roc_auc(prob.ravel(), labels.ravel()),
              "label_weight": cal.label_weight, "cell_scale_px": [float(x) for x in cal.cell_scale],
              "prior_sigma_m": [float(x) for x in cal.prior_sigma], "ms_per_query": 1e3 * (time.perf_counter() - t0) / max(len(items), 1)})
    return m, T_pred


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve of ``scores [N]`` for bool ``labels [N]`` (Mann-Whitney U, ties
    counted half): 0.5 = no ranking ability, 1 = every inside point scored above every outside
    one. Unlike accuracy it is not fooled by the ~90 % of points outside the frustum. NaN
    when one class is absent."""
    from scipy.stats import rankdata

    labels = np.asarray(labels, bool)
    n1, n0 = int(labels.sum()), int((~labels).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    r = rankdata(scores)
    return float((r[labels].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def reference_metrics(q_items: List[Dict], g_pose: np.ndarray, seed: int = 0) -> Dict[str, Dict[str, float]]:
    """Trivial references: uniformly random retrieval (exact expectation over the gallery) and
    the position prior with a random heading (DeepI2P's input without any learning)."""
    q_pose = np.stack([it["T_cw"] for it in q_items]).astype(np.float64)
    re, te = pose_errors(q_pose[:, None], g_pose[None])
    ok = (te < SUCCESS_TE_M) & (re < SUCCESS_RE_DEG)
    rnd = {"RE_mean": float(re.mean()), "RE_median": float(np.median(re)), "TE_mean": float(te.mean()), "TE_median": float(np.median(te)),
           "success": float(ok.mean()), "R@1": float(ok.mean()),
           "R@5": float((1 - (1 - ok.mean(1)) ** 5).mean()), "R@10": float((1 - (1 - ok.mean(1)) ** 10).mean()),
           "oracle_success": float(ok.any(1).mean()), "queries": len(q_items), "ms_per_query": 0.0}
    out = {"random": rnd}
    if "scene_prior" in q_items[0]:
        from adapters.deepi2p_solver import oriented_pose

        rng = np.random.default_rng(seed)
        T = np.stack([oriented_pose(it["scene_prior"], rng.uniform(0, 2 * np.pi)) for it in q_items])
        out["prior"] = {**_pose_metrics(q_items, T), "ms_per_query": 0.0}
    return out


def projection_figure(path: Path, query: Dict, T_pred: np.ndarray, world_map: np.ndarray, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .data.e2p import frustum_mask

    h, w = query["frame"].shape
    img = np.zeros((h, w))
    e = query["events"]
    np.add.at(img, (e[:, 1].astype(int), e[:, 0].astype(int)), e[:, 3])
    fig, ax = plt.subplots(1, 2, figsize=(8, 4))
    for a, T, name in ((ax[0], query["T_cw"], "GT pose"), (ax[1], T_pred, "predicted pose")):
        pc = world_map.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        sel = frustum_mask(pc, query["K"].astype(np.float64), w, h)
        pc = pc[sel][:: max(1, sel.sum() // 3000)]
        uv = pc[:, :2] / pc[:, 2:3] * [query["K"][0, 0], query["K"][1, 1]] + query["K"][:2, 2]
        v = max(1.0, np.abs(img).max() / 2)
        a.imshow(img, cmap="gray_r", vmin=-v, vmax=v)
        a.scatter(uv[:, 0], uv[:, 1], c=pc[:, 2], s=0.4, cmap="jet", alpha=0.6)
        a.set_xlim(0, w)
        a.set_ylim(h, 0)
        a.set_title(name)
        a.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    plt.close(fig)


def format_table(results: Dict[str, Dict[str, Dict[str, float]]], official: bool) -> str:
    cols = ["RE mean", "RE med", "TE mean", "TE med", "succ %", "R@1", "R@5", "R@10", "oracle %", "distinct top-1", "2D->2D %", "ms/query"]
    if official:
        cols += ["official top10-min RE", "TE"]
    lines = []
    for split, per_rep in results.items():
        lines.append(f"\n{split} split (LCD retrieval, strict protocol: top-1 pose, all queries; success = TE < 0.5 m and RE < 5 deg)")
        lines.append("| representation | " + " | ".join(cols) + " |")
        lines.append("|" + "---|" * (len(cols) + 1))
        for rep, m in per_rep.items():
            row = [f"{m['RE_mean']:.2f}", f"{m['RE_median']:.2f}", f"{m['TE_mean']:.3f}", f"{m['TE_median']:.3f}",
                   f"{100 * m['success']:.1f}", f"{100 * m['R@1']:.1f}", f"{100 * m['R@5']:.1f}", f"{100 * m['R@10']:.1f}",
                   f"{100 * m['oracle_success']:.1f}", f"{m['distinct_top1']} / {m['queries']}" if "distinct_top1" in m else "-",
                   f"{100 * m['xcond_success']:.1f}" if "xcond_success" in m else "-", f"{m['ms_per_query']:.1f}"]
            if official:
                row += [f"{m['official_top10_min_RE']:.2f}", f"{m['official_top10_min_TE']:.3f}"] if "official_top10_min_RE" in m else ["-", "-"]
            lines.append(f"| {LABELS[rep]} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def format_deepi2p_table(results: Dict[str, Dict[str, Dict[str, float]]]) -> str:
    cols = ["RE mean", "RE med", "TE mean", "TE med", "succ %", "frustum acc %", "frustum AUC", "label w", "cell scale px", "ms/query"]
    lines = []
    for split, per_rep in results.items():
        lines.append(f"\n{split} split (DeepI2P: per-point frustum/cell classification + inverse camera projection; all queries;"
                     " frustum AUC: 0.5 = no better than chance at ranking points inside;"
                     " pose = orientation search at the position prior, then robust LM in rotation and translation;"
                     " label w, cell scale = the pose stage's calibration for that labeller, measured on training-split windows;"
                     " GT frustum labels = the ceiling of this pose stage)")
        lines.append("| representation | " + " | ".join(cols) + " |")
        lines.append("|" + "---|" * (len(cols) + 1))
        for rep, m in per_rep.items():
            row = [f"{m['RE_mean']:.2f}", f"{m['RE_median']:.2f}", f"{m['TE_mean']:.3f}", f"{m['TE_median']:.3f}", f"{100 * m['success']:.1f}",
                   f"{100 * m['frustum_acc']:.1f}" if "frustum_acc" in m else "-",
                   f"{m['frustum_auc']:.3f}" if "frustum_auc" in m else "-",
                   f"{m['label_weight']:g}" if "label_weight" in m else "-",
                   " / ".join(f"{x:.0f}" for x in m["cell_scale_px"]) if "cell_scale_px" in m else "-", f"{m['ms_per_query']:.1f}"]
            lines.append(f"| {LABELS[rep]} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def data_fingerprint(raw: Path) -> Optional[str]:
    """One hex string for the generated sequences (their ``events_sha1`` in the manifest):
    two runs with equal fingerprints trained and tested on bit-identical events."""
    import hashlib

    try:
        seqs = json.loads((raw / "manifest.json").read_text())["sequences"]
        parts = [f"{name}:{seqs[name]['events_sha1']}" for name in sorted(seqs)]
    except (OSError, KeyError, ValueError):
        return None  # data made by an older generator (no fingerprints)
    return hashlib.sha1(",".join(parts).encode()).hexdigest()[:12]


def run(args: argparse.Namespace) -> Dict:
    from .data.e2p import E2PDataset, map_from_scans
    from .data.mvsec import MVSECSequence
    from .worlds import build_kwargs, describe_checks, prepare_world, split_checks

    prof = Profile.get(args.profile)
    if args.epochs is not None:
        prof.epochs = args.epochs
    if getattr(args, "min_queries", None) is not None or getattr(args, "min_oracle", None) is not None:
        prof.world_bounds = dataclasses.replace(prof.world_bounds, **{k: v for k, v in (("min_queries", getattr(args, "min_queries", None)),
                                                                                       ("min_oracle", getattr(args, "min_oracle", None))) if v is not None})
    reps = args.reps.split(",") if args.reps else list(ABLATIONS if getattr(args, "ablation", False) else REPRESENTATIONS)
    bad = [r for r in reps if r not in LABELS]
    if bad:
        raise SystemExit(f"unknown representations {bad}; choose from {sorted(LABELS)}")
    from .engine import Dist

    dist = Dist()
    if dist.distributed and not args.out:
        raise SystemExit("under torchrun pass --out DIR (every process must use the same folder)")
    out = Path(args.out) if args.out else Path("runs/registration") / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    world = None
    if args.data:
        cache = Path(args.data)
    else:  # a synthetic world, checked to be a well-posed benchmark (redrawn if not); rank 0 generates it
        if not dist.main:
            dist.barrier()
        world = prepare_world(prof.name, args.seed, Path(args.work), prof.seconds, build_kwargs(prof), prof.world_bounds, generate=dist.main)
        if dist.main:
            dist.barrier()  # the data is ready for the other ranks
        cache = world.cache
    splits = {s: E2PDataset(cache / f"{s}.h5") for s in ("train", "test", "test_challenging") if (cache / f"{s}.h5").exists()}
    if "train" not in splits or "test" not in splits:
        raise SystemExit(f"{cache}: needs train.h5 and test.h5 (build with python -m tasks e2p-build)")
    items = {s: [ds[i] for i in range(len(ds))] for s, ds in splits.items()}
    # the world (synthetic data) follows --seed; initialisation and sampling follow --train-seed
    tseed = args.seed if getattr(args, "train_seed", None) is None else args.train_seed
    fingerprint = data_fingerprint(world.raw) if world else None
    config = {"profile": dataclasses.asdict(prof), "representations": reps, "seed": args.seed, "train_seed": tseed, "data": str(cache),
              "data_fingerprint": fingerprint, "world_attempt": world.attempt if world else None,
              "world_checks": world.checks if world else split_checks(cache) if (cache / "manifest.json").exists() else None,
              "protocol": args.protocol, "label": f"{prof.name} profile, synthetic data" if not args.data else prof.name}
    (out / "config.json").write_text(json.dumps(config, indent=2))
    results: Dict[str, Dict[str, Dict[str, float]]] = {s: {} for s in items if s != "train"}
    world_maps = {}
    train_items = training_subset(items["train"], prof)
    frameworks = args.frameworks.split(",") if getattr(args, "frameworks", None) else ["lcd", "deepi2p"]
    d_reps = [r for r in reps if r in DEEPI2P_REPS] if "deepi2p" in frameworks and not getattr(args, "ablation", False) else []
    if "lcd" not in frameworks:
        reps = []
    results_d: Dict[str, Dict[str, Dict[str, float]]] = {s: {} for s in results}
    total = (len(reps) * prof.epochs + len(d_reps) * prof.deepi2p_epochs) * (len(train_items) // prof.batch)
    with progress(total, "registration", unit="step", disable=not dist.main) as bar:
        lcd_ep2t = None  # the LCD-trained EP2T, reused by DeepI2P when prof.deepi2p_ep2t == "lcd"
        init_sha: Dict[str, Dict[str, Dict[str, str]]] = {"lcd": {}, "deepi2p": {}}  # initial shared parameters per row
        for rep in reps:
            model = train_model(rep, train_items, prof, tseed, out / f"{rep}.ckpt", bar, dist, args.amp)
            init_sha["lcd"][rep] = model.init_sha256
            if rep == "ep2t":
                lcd_ep2t = model.ep2t
            if not dist.main:
                continue
            g_desc, _ = describe(model, items["train"], prof, "3d")
            g_pose = np.stack([it["T_cw"] for it in items["train"]]).astype(np.float64)
            queries = {}  # split -> (2D descriptors, poses), for the cross-condition match below
            for split in results:
                q_desc, t_q = describe(model, items[split], prof, "2d")
                q_pose = np.stack([it["T_cw"] for it in items[split]]).astype(np.float64)
                queries[split] = (q_desc, q_pose)
                m = retrieval_metrics(q_desc, g_desc, q_pose, g_pose, official=args.protocol == "official-top10-min")
                t0 = time.perf_counter()
                ((q_desc[:, None] - g_desc[None]) ** 2).sum(-1).argmin(1)
                m["ms_per_query"] = 1e3 * (t_q + (time.perf_counter() - t0) / max(len(q_desc), 1))
                results[split][rep] = m
                # figures: the map with the GT and the predicted pose, first and middle query
                if world:
                    seq = items[split][0]["seq"]
                    if seq not in world_maps:
                        world_maps[seq] = map_from_scans(MVSECSequence(world.raw / f"{seq}_data.hdf5"))
                    d = ((q_desc[:, None] - g_desc[None]) ** 2).sum(-1).argmin(1)
                    for qi in sorted({0, len(q_desc) // 2}):
                        re, te = pose_errors(q_pose[qi], g_pose[d[qi]])
                        projection_figure(out / f"fig_{split}_{rep}_{qi}.png", items[split][qi], g_pose[d[qi]], world_maps[seq],
                                          f"{LABELS[rep]} | {split} query {qi}: RE {re:.1f} deg, TE {te:.2f} m")
            if "test_challenging" in queries and "test" in queries:
                results["test_challenging"][rep].update(cross_condition_match(*queries["test_challenging"], *queries["test"]))
        if d_reps:
            inside_fraction, pitches, calib = pose_stage_context(items["train"], train_items, prof)
        for rep in d_reps:
            frozen = lcd_ep2t if rep == "ep2t" and prof.deepi2p_ep2t == "lcd" else None
            if rep == "ep2t" and prof.deepi2p_ep2t == "lcd" and frozen is None:
                print("DeepI2P + EP2T: no LCD-trained EP2T in this run (ep2t not among the LCD representations): training it jointly")
            model = train_deepi2p(rep, train_items, prof, tseed, out / f"deepi2p_{rep}.ckpt", bar, dist, args.amp, frozen)
            init_sha["deepi2p"][rep] = model.init_sha256
            if not dist.main:
                continue
            labeller = network_labeller(model, prof, args.seed)
            cal = calibrate_pose_stage(labeller, calib, items["train"], prof, inside_fraction, pitches)
            for split in results_d:
                m, T_pred = eval_pose_stage(labeller, items[split], prof, cal)
                results_d[split][rep] = m
                if world:
                    seq = items[split][0]["seq"]
                    if seq not in world_maps:
                        world_maps[seq] = map_from_scans(MVSECSequence(world.raw / f"{seq}_data.hdf5"))
                    qi = len(items[split]) // 2
                    re, te = pose_errors(items[split][qi]["T_cw"].astype(np.float64), T_pred[qi])
                    projection_figure(out / f"fig_{split}_deepi2p_{rep}_{qi}.png", items[split][qi], T_pred[qi], world_maps[seq],
                                      f"DeepI2P + {LABELS[rep]} | {split} query {qi}: RE {re:.1f} deg, TE {te:.2f} m")
    g_pose_all = np.stack([it["T_cw"] for it in items["train"]]).astype(np.float64)
    gt_cal = calibrate_pose_stage(gt_labeller, calib, items["train"], prof, inside_fraction, pitches) if d_reps and dist.main else None
    for split in results:
        refs = reference_metrics(items[split], g_pose_all, args.seed)
        if reps:
            results[split]["random"] = refs["random"]
            x = next((m for m in results[split].values() if "xcond_random" in m), None)
            if x is not None:  # a random pick among the normal-split queries
                results[split]["random"]["xcond_success"] = x["xcond_random"]
        if d_reps and "prior" in refs:
            results_d[split]["gt_labels"] = eval_pose_stage(gt_labeller, items[split], prof, gt_cal)[0]
            results_d[split]["prior"] = refs["prior"]
    if not dist.main:
        dist.close()
        return {}
    dist.close()
    table = format_table(results, args.protocol == "official-top10-min") if reps else ""
    if d_reps:
        table += "\n" + format_deepi2p_table(results_d)
    table += ("\n\noracle % = queries for which some gallery pose meets the joint threshold (the ceiling of retrieval);"
              " distinct top-1 = different gallery samples retrieved first over all queries (few = collapse onto 'hub' descriptors);"
              " 2D->2D % (challenging split) = challenging queries whose nearest normal-split query in the 2D descriptor space is within"
              " the success thresholds: does the representation look the same under the challenging conditions (no point cloud involved;"
              " random row: a random normal-split query);"
              " paper (real MVSEC-E2P, LCD): grayscale 6.335 deg / 1.347 m, E-Statistic 4.968 / 1.297, EP2T 3.606 / 0.821 (mean RE / TE);"
              " DeepI2P: grayscale 7.922 / 0.370, E-Statistic 6.748 / 0.250, EP2T 5.127 / 0.164")
    wall = time.perf_counter() - t_start
    (out / "metrics.json").write_text(json.dumps({"results": results, "results_deepi2p": results_d, "backbone_init_sha256": init_sha,
                                                      "wall_s": wall, "config": config}, indent=2))
    (out / "table.md").write_text(table + "\n")
    print(f"\nE2P registration, {config['label']}: {len(train_items)} training samples, {len(items['train'])} in the gallery, "
          + ", ".join(f"{len(items[s])} {s} queries" for s in results) + f"; {wall:.0f} s in all"
          + (f"; data fingerprint {fingerprint}" if fingerprint else "")
          + (f"\nworld seed {args.seed}" + (f" (redraw {world.attempt})" if world and world.attempt else "") + ": "
             + describe_checks(config["world_checks"]) if config["world_checks"] else ""))
    print(table)
    print(f"\nwritten: {out}/metrics.json, table.md, config.json, fig_*.png")
    return {"results": results, "results_deepi2p": results_d, "out": str(out)}


def add_parser(sub) -> None:
    p = sub.add_parser("registration", help="E2P registration benchmark (LCD; synthetic data by default)")
    p.add_argument("--profile", choices=["quick", "paper"], default="quick")
    p.add_argument("--data", default=None, help="an E2P cache folder (train.h5, test.h5[, test_challenging.h5]) instead of synthetic data")
    p.add_argument("--out", default=None)
    p.add_argument("--work", default="runs/registration", help="where synthetic data is generated and reused")
    p.add_argument("--reps", default=None, help=f"comma-separated subset of {','.join(REPRESENTATIONS)}")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--protocol", choices=["strict", "official-top10-min"], default="strict")
    p.add_argument("--ablation", action="store_true", help="the Table 2 layout: EP2T with parts switched off (LCD)")
    p.add_argument("--seed", type=int, default=0, help="the synthetic world's seed (and the training seed unless --train-seed)")
    p.add_argument("--train-seed", type=int, default=None, help="initialisation / sampling seed on the same data (run-to-run spread)")
    p.add_argument("--min-queries", type=int, default=None, help="refuse (and redraw) a synthetic world with fewer test queries per split (default 100)")
    p.add_argument("--min-oracle", type=float, default=None,
                   help="refuse (and redraw) a synthetic world whose retrieval oracle is below this share on a test split (default 0.5)")
    p.add_argument("--frameworks", default="lcd,deepi2p", help="lcd (retrieval), deepi2p (classification + pose solve), or both")
    p.add_argument("--amp", choices=["off", "bf16", "fp16"], default="off", help="autocast (bf16 on CPU, fp16/bf16 on CUDA)")
    p.set_defaults(fn=run)
