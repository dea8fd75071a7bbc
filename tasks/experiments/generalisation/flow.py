"""``python -m tasks flow train|eval --model evflownet|cgan``: optical flow (paper Table 3).

Data: MVSEC-layout sequences with GT flow (``davis/left/flow_dist``). Synthetic default: the
``flow`` preset of ``tasks.synthetic`` (three training sequences, ``flow_val``, three test sequences:
``tasks.synthetic.cli.FLOW_SPLITS``); real data:
``--dataset mvsec --data DIR`` with ``--train-seqs`` / ``--test-seqs`` [/ ``--val-seqs``] names in DIR.
Model selection: after every epoch the validation AEE (every 4th window, mean over the dts)
is measured and the best epoch's network is evaluated on test (``FlowExperiment.validate``;
without a validation sequence, the last epoch). One network serves both dts, so one epoch
is chosen for both; the plain mean of their AEEs weighs dt=4 more, in proportion to its
larger flows (about 4x the pixels), i.e. it ranks epochs by the mean endpoint error over all
validation samples of both dts.

Samples are the events between grayscale frames ``i`` and ``i + dt`` (dt = 1 and dt = 4
frame intervals, both used for training), cropped (random crop + horizontal flip for
training, the centre crop for evaluation; MVSEC's y=2, x=45 when the crop is 256 on a
346x260 sensor). Metrics (the EV-FlowNet protocol): AEE over valid pixels (an event in the window, GT
finite and non-zero), per frame then averaged; outliers = EE > 3 px. Reference: zero flow.

Losses: supervised multi-scale EPE where GT exists (the synthetic default, ``--loss auto``)
or EV-FlowNet's self-supervised photometric + smoothness loss (``--loss photometric``);
cGAN: pix2pix (adversarial + 100 x L1 to the GT flow).
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
from torch import nn

from tasks.core.seeding import seeded

from tasks.data.flow_windows import FlowWindows, collate
from tasks.eval.gates import flow_gate
from tasks.eval.metrics import flow_metrics
from tasks.eval.figures import flow_figure
from tasks.experiments.generalisation import common
from tasks.experiments.generalisation.runner import PairExperiment, Training, run_pair
from tasks.experiments.generalisation.seeds import run_seeds

MODELS = ("evflownet", "cgan")
DATASETS = ("synthetic", "mvsec")
# the options of ``python -m tasks flow`` besides ``common.DEFAULTS``
EXTRA_DEFAULTS = {"train_seqs": "outdoor_day2", "test_seqs": "indoor_flying1,indoor_flying2,indoor_flying3,outdoor_day1", "val_seqs": None}


@dataclasses.dataclass(frozen=True)
class FlowConfig:
    crop: int = 128
    dts: Tuple[int, ...] = (1, 4)
    base: int = 16  # network width (64 = the papers)
    norm: bool = True  # EV-FlowNet normalisation layers (off: DDP on CPU matches one process exactly; SyncBatchNorm needs CUDA)
    # which, when norm is on: "batch" (EV-FlowNet's BatchNorm) or "group" (GroupNorm, per-sample
    # statistics, so evaluation sees the network training saw): adapters.evflownet.NORMS
    norm_layer: str = "batch"
    # training windows: "hflip" (a random horizontal flip, flow x negated) or "dihedral" (one of
    # the crop's eight flips / transposes, tasks.data.dihedral, the flow's vectors turned with it)
    augment: str = "hflip"
    # EV-FlowNet's heads give tanh(.) * max_flow px: the published 256 px bounds flows of a
    # 256-px crop (the paper preset); 32 px, a gentler slope at zero for the few-px flows of the
    # 128-px crops, chosen on validation (results/tune/flow-max-flow.json)
    max_flow: float = 32.0
    cgan_depth: int = 7
    cgan_norm: str = "batch"  # or "instance" (pix2pix at batch size 1)
    # 12 epochs over the three training sequences, chosen on validation against 8
    # (results/tune/flow-epochs.json)
    epochs: int = 12
    batch: int = 8
    lr: float = 1e-3
    schedule: str = "step"  # the learning rate over the epochs: common.adam_optimisers
    ep2t_points: int = 2048
    ep2t_centres: Tuple[int, int, int] = (8, 8, 2)
    ep2t_k: int = 16
    loss: str = "auto"  # auto | supervised | photometric
    # Scale each window's supervised error by 1/dt (a dt=4 window's errors are ~4x larger). Off
    # for both models, chosen on the validation sequence (results/tune/flow-dt-weight.json)
    dt_weight: bool = False
    max_steps: int = 0
    label: str = "CPU preset: 128x128 crops, widths x1/4, small EP2T"

    def __post_init__(self) -> None:
        if self.norm_layer not in ("batch", "group"):
            raise SystemExit(f"norm_layer={self.norm_layer!r}: one of batch, group (norm=false turns normalisation off)")
        if self.augment not in ("hflip", "dihedral"):
            raise SystemExit(f"augment={self.augment!r}: one of hflip, dihedral")

    @staticmethod
    def preset(name: str) -> "FlowConfig":
        if name == "tiny":
            return FlowConfig(crop=32, base=4, cgan_depth=5, epochs=1, batch=2, ep2t_points=256, ep2t_centres=(3, 3, 2), ep2t_k=4,
                              max_steps=2, label="tiny preset (tests)")
        if name == "paper":
            return FlowConfig(crop=256, base=64, max_flow=256.0, cgan_depth=8, epochs=30, batch=8, lr=3e-4, ep2t_points=8192,
                              ep2t_centres=(30, 30, 5), ep2t_k=64, label="paper sizes")
        return FlowConfig()


def build_model(name: str, cfg: FlowConfig, with_ep2t: bool, seed: int = 0) -> Dict[str, nn.Module]:
    """``{"net": Injected(...)}`` (+ ``"disc"`` for cGAN). Each part draws from its own
    ``(seed, part)`` stream, so both variants start from the same backbone (and discriminator)."""
    from adapters.cgan import PatchDiscriminator, UNetGenerator
    from adapters.evflownet import EVFlowNet
    from adapters.inject import Injected
    from adapters.representations import CountTimestamp, EventStack

    ep2t = common.make_ep2t(cfg, seed) if with_ep2t else None
    with seeded(seed, "backbone"):
        if name == "evflownet":
            return {"net": Injected(CountTimestamp(), EVFlowNet(4, cfg.base, max_flow=cfg.max_flow, norm=cfg.norm_layer if cfg.norm else False), ep2t)}
        net = Injected(EventStack(3, "time"), UNetGenerator(3, 2, cfg.base, cfg.cgan_depth, output="linear", norm=cfg.cgan_norm), ep2t)
    with seeded(seed, "disc"):
        return {"net": net, "disc": PatchDiscriminator(2 + 3, cfg.base)}


def predict(models: Dict[str, nn.Module], name: str, batch: Dict) -> torch.Tensor:
    out = models["net"](batch["events"], ep2t_events=batch["ep2t_events"])
    return out[-1] if name == "evflownet" else out


def make_step(name: str, cfg: FlowConfig):
    from adapters.cgan import discriminator_loss, generator_loss
    from adapters.evflownet import epe_loss, photometric_loss

    supervised = cfg.loss in ("auto", "supervised")
    weighted = cfg.dt_weight

    def step(ctx, b) -> Dict[str, float]:
        net = ctx.models["net"]
        valid = torch.isfinite(b["flow"]).all(1, keepdim=True)
        gt = torch.nan_to_num(b["flow"])
        # per-window scale of the supervised error (1/dt, or 1): see FlowConfig.dt_weight
        scale = 1.0 / b["dt"].to(gt)[:, None, None, None] if weighted else torch.ones_like(gt[:, :1, :1, :1])
        with ctx.autocast():
            out = net(b["events"], ep2t_events=b["ep2t_events"])
        if name == "evflownet":
            out = [o.float() for o in out]
            loss = epe_loss([o * scale for o in out], gt * scale, valid) if supervised else photometric_loss(out, b["prev"], b["next"])
            ctx.backward_step(loss, "net")
            return {"loss": loss.item()}
        disc = ctx.models["disc"]
        cond = net.module.native(b["events"]) if hasattr(net, "module") else net.native(b["events"])
        fake = out.float()
        with ctx.autocast():
            d_both = disc(torch.cat([gt, fake.detach()]), torch.cat([cond, cond]))
        d_real, d_fake = d_both.float().chunk(2)
        ld = discriminator_loss(d_real, d_fake)
        ctx.backward_step(ld, "disc")
        with ctx.autocast():
            d_g = disc(fake, cond)
        lg = generator_loss(d_g.float(), fake * scale, gt * scale, 100.0, valid.float())
        ctx.backward_step(lg, "net")
        return {"loss_g": lg.item(), "loss_d": ld.item()}

    return step


@torch.no_grad()
def evaluate(models: Dict[str, nn.Module], name: str, ds: FlowWindows, batch: int, device) -> Dict:
    """Per dt: AEE / outliers of the model and of zero flow, plus a few examples for figures."""
    for m in models.values():
        m.eval()
    res: Dict = {}
    for dt in ds.cfg.dts:
        idx = [k for k, it in enumerate(ds.items) if it[2] == dt]
        aee, out_, z_aee, z_out, examples = [], [], [], [], []
        frame_aee, frame_out = [], []  # per test frame, in order (NaN: no valid pixel), for paired comparisons
        t_model = 0.0
        for s in range(0, len(idx), batch):
            items = [ds[k] for k in idx[s : s + batch]]
            b = collate(items)
            b = {k: (v.to(device) if hasattr(v, "to") else v) for k, v in b.items()}
            t0 = time.perf_counter()
            pred = predict(models, name, b).float().cpu().numpy()
            t_model += time.perf_counter() - t0
            for j, it in enumerate(items):
                mask = np.zeros(it["flow"].shape[1:], bool)
                e = it["events"]
                mask[e[:, 1].astype(int), e[:, 0].astype(int)] = True
                a, o, n = flow_metrics(pred[j], it["flow"], mask)
                za, zo, _ = flow_metrics(np.zeros_like(pred[j]), it["flow"], mask)
                if n:
                    aee.append(a), out_.append(o), z_aee.append(za), z_out.append(zo)
                frame_aee.append(a), frame_out.append(100 * o)
                if len(examples) < 3 and (s + j) % max(1, len(idx) // 3) == 0:
                    examples.append((it, pred[j]))
        res[f"dt{dt}"] = {"AEE": float(np.mean(aee)), "outlier_pct": 100 * float(np.mean(out_)), "frames": len(aee),
                          "zero_flow_AEE": float(np.mean(z_aee)), "zero_flow_outlier_pct": 100 * float(np.mean(z_out)),
                          "ms_per_window": 1e3 * t_model / max(len(idx), 1)}
        res[f"_examples_dt{dt}"] = examples
        res.setdefault("per_sample", {}).update({f"dt{dt}/AEE": frame_aee, f"dt{dt}/outlier_pct": frame_out})
    return res


VAL_EVERY = 4  # validation reads every 4th window of its sequence: an epoch-selection signal at a quarter of the cost


def datasets(args: argparse.Namespace, cfg: FlowConfig) -> Tuple[FlowWindows, Optional[FlowWindows], FlowWindows]:
    """Train, validation (``None`` when real data names no ``--val-seqs``) and test windows."""
    if args.dataset == "synthetic":
        root = common.synthetic_root("flow", args.work, args.world_seed, tiny=args.preset == "tiny") if args.data is None else args.data
        from tasks.synthetic.cli import FLOW_SPLITS

        train, val, test = ([root / f"{n}_data.hdf5" for n in FLOW_SPLITS[k]] for k in ("train", "val", "test"))
    else:
        if args.data is None:
            raise SystemExit("--dataset mvsec needs --data DIR (the folder of <seq>_data.hdf5 / <seq>_gt.hdf5)")
        train = [args.data / f"{s}_data.hdf5" for s in args.train_seqs.split(",")]
        val = [args.data / f"{s}_data.hdf5" for s in args.val_seqs.split(",")] if args.val_seqs else None
        test = [args.data / f"{s}_data.hdf5" for s in args.test_seqs.split(",")]
    val_ds = None
    if val is not None:
        val_ds = FlowWindows(val, cfg, False, args.seed)
        val_ds.items = val_ds.items[::VAL_EVERY]
    return FlowWindows(train, cfg, True, args.seed), val_ds, FlowWindows(test, cfg, False, args.seed)


def mvsec_files(args: argparse.Namespace) -> List[Path]:
    """The MVSEC files a real-data run reads: every named sequence's ``_data`` and ``_gt`` HDF5
    and the calibration the reader picks beside them (what its data fingerprint covers)."""
    seqs = [s for part in (args.train_seqs, args.val_seqs, args.test_seqs) if part for s in part.split(",")]
    files = [args.data / f"{s}_{kind}.hdf5" for s in dict.fromkeys(seqs) for kind in ("data", "gt")]
    return files + sorted(Path(args.data).glob("camchain*.yaml"))[:1]


class FlowExperiment(PairExperiment):
    """EV-FlowNet or E-cGAN, with and without EP2T: AEE and outliers per dt (the protocol of
    :class:`tasks.core.experiment.Experiment`; epoch chosen on the validation sequence's AEE)."""

    name = "flow"
    val_metric, val_higher = "AEE", False

    def __init__(self, args: argparse.Namespace) -> None:
        cfg = common.resolve_config(FlowConfig.preset(args.preset), args)
        if cfg.loss not in ("auto", "supervised", "photometric"):
            raise SystemExit(f"loss={cfg.loss!r} must be auto, supervised or photometric")
        super().__init__(args, cfg)
        self.train_ds, self.val_ds, self.test_ds = datasets(args, cfg)
        # the folder read: a generated world's (its manifest gives the fingerprint) or --data's
        self.data_root = args.data if args.data is not None else common.synthetic_root("flow", args.work, args.world_seed, tiny=args.preset == "tiny")
        if args.dataset != "synthetic":
            self.data_files = mvsec_files(args)

    def make_models(self, with_ep2t: bool) -> Dict[str, nn.Module]:
        return build_model(self.args.model, self.cfg, with_ep2t, self.args.seed)

    def training(self, models: Dict[str, nn.Module]) -> List[Training]:
        return [Training("train", list(models), make_step(self.args.model, self.cfg), self.train_ds, collate)]

    def optimisers(self, models: Dict[str, nn.Module]):
        return common.adam_optimisers(models, self.cfg.lr, self.cfg.epochs, self.cfg.schedule)

    def has_validation(self) -> bool:
        return self.val_ds is not None

    def validate(self, models: Dict[str, nn.Module]) -> float:
        """Mean over the dts of the validation AEE."""
        res = evaluate(models, self.args.model, self.val_ds, self.cfg.batch, self.device(models))
        self.val_details = {f"dt{dt}_AEE": res[f"dt{dt}"]["AEE"] for dt in self.cfg.dts}  # each dt's part, in the log
        return float(np.mean(list(self.val_details.values())))

    def gate(self, models: Dict[str, nn.Module]) -> Dict:
        """AEE at every dt against zero flow's, on the validation windows."""
        return flow_gate(evaluate(models, self.args.model, self.val_ds, self.cfg.batch, self.device(models)))

    def test(self, models: Dict[str, nn.Module]) -> Dict:
        return evaluate(models, self.args.model, self.test_ds, self.cfg.batch, self.device(models))

    def rows(self, results: Dict[str, Dict]) -> List[Dict]:
        args = self.args
        rows = []
        any_res = next(iter(results.values()))
        for dt in (k for k in any_res if k.startswith("dt")):
            for metric, key, ref in (("AEE (px)", "AEE", "zero_flow_AEE"), ("outliers % (EE > 3 px)", "outlier_pct", "zero_flow_outlier_pct")):
                # key / higher: the per-frame values behind the row, and lower is better
                rows.append({"experiment": f"flow dt={dt[2:]}", "dataset": args.dataset, "model": args.model, "metric": metric,
                             "reference": any_res[dt][ref], **{v: r[dt][key] for v, r in results.items()},
                             "key": f"{dt}/{key}", "higher": False})
        return rows

    def draw(self, out: Path, variant: str, res: Dict) -> None:
        args = self.args
        for k in [k for k in res if k.startswith("_examples")]:
            flow_figure(out / f"flow_{k[len('_examples_'):]}.png", res[k], f"{args.model} ({variant}), {args.dataset}, {k[len('_examples_'):]}")


def run(args: argparse.Namespace) -> Dict:
    """``python -m tasks flow ...`` with one training seed."""
    return run_pair(FlowExperiment(args))


def add_parser(sub) -> None:
    p = sub.add_parser("flow", help="optical flow: EV-FlowNet / cGAN, with and without EP2T (Table 3)")
    common.add_common_args(p, MODELS, DATASETS)
    p.add_argument("--train-seqs", default=EXTRA_DEFAULTS["train_seqs"], help="MVSEC training sequences (names in --data)")
    p.add_argument("--test-seqs", default=EXTRA_DEFAULTS["test_seqs"])
    p.add_argument("--val-seqs", default=EXTRA_DEFAULTS["val_seqs"],
                   help="MVSEC validation sequences for epoch selection (default: none, the last epoch is evaluated; synthetic data has its own)")
    p.set_defaults(fn=lambda a: run_seeds(run, a, "flow"))
