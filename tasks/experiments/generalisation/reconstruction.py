"""``python -m tasks reconstruction train|eval --model cgan|bteb``: event-to-image reconstruction (Table 3).

Data: ECD-layout sequence folders (events.txt, images.txt + images/). Synthetic default: the
``recon`` preset (``recon_seq1,4,5`` train, ``recon_seq6`` validation, ``recon_seq3,7,8`` test,
``recon_seq2`` a challenging test: fast motion, HDR, low light); real data: ``--dataset ecd
--data DIR --train-seqs a,b --test-seqs c [--val-seqs d]``. Model selection: after every
epoch the validation MSE is measured and the best epoch's network is evaluated on test
(``ReconstructionExperiment.validate``; without a validation sequence, the last epoch).

* cGAN (supervised, pix2pix): the window is centred on a frame's timestamp (one frame
  interval long) and the target is that frame.
* BTEB (self-supervised): windows run between consecutive frames; stage 1 trains the flow
  network by contrast maximisation on windows of ``flow_span`` frame intervals (the events
  must have moved a few pixels for the loss to see the motion), stage 2 the recurrent
  reconstruction network (flow frozen, read over the same span and divided by it) unrolled
  over ``unroll`` windows, with the loss of ``ReconConfig.photometric`` / ``tv_weight`` (the CPU
  preset's differs from the paper's; see there). At evaluation the recurrent network runs over
  the whole test sequence in order; its output (log intensity up to offset/scale) is mapped
  to [0, 1] per image by its 1st/99th percentiles. Reconstructions are matched to frames
  exactly (windows end at frame timestamps, well within the protocol's 1 ms).

Metrics (the E2VID protocol): MSE on [0, 1], SSIM (``skimage.metrics.structural_similarity``,
``data_range=1``, per image), LPIPS (AlexNet; "unavailable" without local ImageNet weights,
see :mod:`.lpips_metric`). Reference: the mean training frame.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import time
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
import torch
from torch import nn

from tasks.core.seeding import seeded

from tasks.data.recon_windows import ReconWindows, collate
from tasks.eval.gates import reconstruction_gate
from tasks.eval.metrics import affine_align, image_metrics
from tasks.eval.figures import recon_figure
from tasks.experiments.generalisation import common
from tasks.experiments.generalisation.recon_steps import bteb_flow_step, flow_validation_loss, make_bteb_recon_step, make_cgan_step
from tasks.experiments.generalisation.runner import PairExperiment, Training, run_pair
from tasks.experiments.generalisation.seeds import run_seeds

MODELS = ("cgan", "bteb")
ALIGNMENT = {"cgan": "none (absolute intensities)",
             "bteb": "per-frame least-squares affine fit to the frame, scale >= 0 (model and mean-image reference alike)"}
DATASETS = ("synthetic", "ecd")
FLOW_SELECTIONS = ("last", "val")  # ReconConfig.flow_selection
# the options of ``python -m tasks reconstruction`` besides ``common.DEFAULTS``
EXTRA_DEFAULTS = {"lpips_weights": None, "train_seqs": "dynamic_6dof,boxes_6dof,poster_6dof", "test_seqs": "shapes_6dof", "val_seqs": None}


@dataclasses.dataclass(frozen=True)
class ReconConfig:
    crop: int = 128
    base: int = 16
    cgan_depth: int = 7
    cgan_norm: str = "batch"  # or "instance" (pix2pix at batch size 1)
    epochs: int = 20
    flow_epochs: int = 3  # BTEB stage 1
    # BTEB stage 1 windows span this many frame intervals: contrast maximisation needs events
    # that moved a few pixels (over one interval they move ~1 px, and zero flow scores as
    # well as the true one); stage 2 reads the flow of the window over the same span, / span
    flow_span: int = 4
    # BTEB stage 1's training windows: "dihedral" moves each by a random flip / transpose
    # (tasks.data.dihedral), so a world whose camera mostly moves one way cannot teach that
    # direction as a prior
    flow_augment: str = "none"
    # BTEB stage 1: the Charbonnier smoothness term's weight beside the contrast loss (the paper's 0.1)
    flow_smooth_weight: float = 0.1
    # BTEB stage 1's contrast loss divides by the pixels the warped events reach ("active", as
    # Hagenaars et al.) or by those the events hold before warping ("unwarped", a constant of
    # the window: a flow that spreads events across the motion no longer pays); adapters.bteb.contrast_loss
    flow_loss_norm: str = "active"
    # BTEB stage 1's kept epoch: "last", or "val": the lowest stage-1 loss on the validation
    # sequence's windows (``flow_validation_loss``; a run without validation keeps the last)
    flow_selection: str = "last"
    augment: str = "none"  # the same, for the reconstruction network's training windows (cGAN; BTEB stage 2)
    unroll: int = 3  # BTEB stage 2 (the paper: 20)
    unroll_stride: int = 3  # start frames of consecutive stage-2 sequences (1: every frame)
    bteb_epochs: int = 10  # BTEB stage 2
    batch: int = 8
    lr: float = 1e-3
    # the cGAN's learning rate over its ``epochs`` (common.adam_optimisers): "step" halves it every
    # third of them, "cosine" decays it to 0. BTEB keeps "step" (its stages' schedulers count
    # ``epochs``, not their own stage's)
    schedule: str = "step"
    ep2t_points: int = 2048
    ep2t_centres: Tuple[int, int, int] = (8, 8, 2)
    ep2t_k: int = 16
    # cGAN: the L1 term's weight beside the adversarial one. 1000 chosen on validation against 300
    # and pix2pix's 100 (results/tune/recon-cgan-l1.json: at 100 no seed passed the SSIM gate);
    # the paper preset keeps 100
    l1_weight: float = 1000.0
    contrast: float = 0.2  # BTEB: assumed contrast threshold of the photometric-constancy loss
    # BTEB's reconstruction loss: the photometric residual's norm (adapters.bteb.PHOTOMETRIC_NORMS)
    # and the total variation's weight. The paper's L1 and 0.1 make a flat image the loss's
    # minimum on these windows (under one event per pixel; ``python -m tasks bteb-probe``), and
    # every seed collapsed to one; L2 with 0.001 chosen on validation against 0.01
    # (results/tune/recon-bteb-tv.json); the paper preset keeps the paper's
    photometric: str = "l2"
    tv_weight: float = 0.001
    max_steps: int = 0
    label: str = "CPU preset: 128x128 crops, widths x1/4, small EP2T"

    def __post_init__(self) -> None:
        from adapters.bteb import CONTRAST_NORMS, PHOTOMETRIC_NORMS
        from tasks.data.dihedral import AUGMENTS

        if self.photometric not in PHOTOMETRIC_NORMS:
            raise SystemExit(f"photometric={self.photometric!r}: one of {', '.join(PHOTOMETRIC_NORMS)}")
        if not self.tv_weight >= 0:
            raise SystemExit(f"tv_weight={self.tv_weight!r}: must be >= 0")
        if not self.flow_smooth_weight >= 0:
            raise SystemExit(f"flow_smooth_weight={self.flow_smooth_weight!r}: must be >= 0")
        if self.schedule not in common.SCHEDULES:
            raise SystemExit(f"schedule={self.schedule!r}: one of {', '.join(common.SCHEDULES)}")
        if self.flow_loss_norm not in CONTRAST_NORMS:
            raise SystemExit(f"flow_loss_norm={self.flow_loss_norm!r}: one of {', '.join(CONTRAST_NORMS)}")
        if self.flow_selection not in FLOW_SELECTIONS:
            raise SystemExit(f"flow_selection={self.flow_selection!r}: one of {', '.join(FLOW_SELECTIONS)}")
        for key in ("flow_augment", "augment"):
            if getattr(self, key) not in AUGMENTS:
                raise SystemExit(f"{key}={getattr(self, key)!r}: one of {', '.join(AUGMENTS)}")

    @staticmethod
    def preset(name: str) -> "ReconConfig":
        if name == "tiny":
            return ReconConfig(crop=32, base=4, cgan_depth=5, epochs=1, flow_epochs=1, bteb_epochs=1, unroll=2, batch=2, ep2t_points=256,
                               ep2t_centres=(3, 3, 2), ep2t_k=4, max_steps=2, label="tiny preset (tests)")
        if name == "paper":
            return ReconConfig(crop=256, base=64, cgan_depth=8, epochs=30, flow_epochs=30, bteb_epochs=30, unroll=20, unroll_stride=1, batch=8, lr=2e-4,
                               ep2t_points=8192, ep2t_centres=(30, 30, 5), ep2t_k=64, photometric="l1", tv_weight=0.1, l1_weight=100.0,
                               label="paper sizes")
        return ReconConfig()


def build_model(name: str, cfg: ReconConfig, with_ep2t: bool, seed: int = 0) -> Dict[str, nn.Module]:
    from adapters.bteb import RecurrentReconstruction
    from adapters.cgan import PatchDiscriminator, UNetGenerator
    from adapters.evflownet import EVFlowNet
    from adapters.inject import Injected
    from adapters.representations import EventStack, VoxelGrid

    ep2t = common.make_ep2t(cfg, seed) if with_ep2t else None
    # each part from its own (seed, part) stream: both variants start from the same networks
    if name == "cgan":
        with seeded(seed, "backbone"):
            net = Injected(EventStack(3, "time"), UNetGenerator(3, 1, cfg.base, cfg.cgan_depth, output="image", norm=cfg.cgan_norm), ep2t)
        with seeded(seed, "disc"):
            return {"net": net, "disc": PatchDiscriminator(1 + 3, cfg.base)}
    # BTEB: the flow network keeps its native input; EP2T is added to the reconstruction network
    with seeded(seed, "flow"):
        flow = Injected(VoxelGrid(5), EVFlowNet(5, cfg.base, max_flow=64.0))
    with seeded(seed, "backbone"):
        return {"flow": flow, "net": Injected(VoxelGrid(5), RecurrentReconstruction(5, cfg.base), ep2t)}


@torch.no_grad()
def reconstruct(models: Dict[str, nn.Module], name: str, ds: ReconWindows, batch: int, device) -> Tuple[np.ndarray, np.ndarray, float]:
    """All test reconstructions ``[F, h, w]`` (cGAN: in [0, 1]; BTEB: log intensity up to offset
    and scale), the matching frames, and ms per window."""
    preds, targets, t_model = [], [], 0.0
    if name == "cgan":
        for s in range(0, len(ds), batch):
            b = collate([ds[i] for i in range(s, min(s + batch, len(ds)))])
            t0 = time.perf_counter()
            out = models["net"](b["events"][0].to(device), ep2t_events=b["ep2t_events"][0].to(device)).float().cpu()
            t_model += time.perf_counter() - t0
            preds.append(out[:, 0].numpy()), targets.append(b["frames"][:, 0, 0].numpy())
    else:  # recurrent: one pass over each test sequence in time order
        state, last_seq = None, None
        for i in range(len(ds)):
            it = ds[i]
            if it["index"][0] != last_seq:
                state, last_seq = None, it["index"][0]
            b = collate([it])
            t0 = time.perf_counter()
            rec, state = models["net"](b["events"][0].to(device), state, ep2t_events=b["ep2t_events"][0].to(device))
            t_model += time.perf_counter() - t0
            preds.append(rec.float().cpu()[:, 0].numpy()), targets.append(b["frames"][:, 0, 0].numpy())
    return np.concatenate(preds), np.concatenate(targets), 1e3 * t_model / max(len(ds), 1)


def frame_metrics(name: str, preds: np.ndarray, targets: np.ndarray, mean_image: np.ndarray):
    """``(preds, refs, metrics, ref_metrics)``: per-frame ``(MSE, SSIM)`` of the reconstructions
    and of the mean training frame (BTEB: both after the same per-frame affine fit)."""
    refs = np.broadcast_to(mean_image, targets.shape)
    if name == "bteb":  # up to offset and scale: the same per-frame affine fit for model and reference
        preds = np.stack([affine_align(p, t) for p, t in zip(preds, targets)])
        refs = np.stack([affine_align(mean_image, t) for t in targets])
    return preds, refs, [image_metrics(p, t) for p, t in zip(preds, targets)], [image_metrics(r, t) for r, t in zip(refs, targets)]


def evaluate(models, name: str, tests: Dict[str, ReconWindows], mean_image: np.ndarray, batch: int, device, lpips_path=None) -> Dict:
    from tasks.eval.lpips_metric import make_lpips

    lp, why = make_lpips(lpips_path, str(device))
    res: Dict = {"lpips_status": "computed (AlexNet, local ImageNet weights)" if lp else f"unavailable: {why}",
                 "alignment": ALIGNMENT[name]}
    for split, ds in tests.items():
        preds, targets, ms = reconstruct(models, name, ds, batch, device)
        preds, refs, m, ref = frame_metrics(name, preds, targets, mean_image)
        r = {"MSE": float(np.mean([a for a, _ in m])), "SSIM": float(np.mean([b for _, b in m])),
             "mean_image_MSE": float(np.mean([a for a, _ in ref])), "mean_image_SSIM": float(np.mean([b for _, b in ref])),
             "frames": len(preds), "ms_per_window": ms}
        if lp is not None:
            P, T = torch.from_numpy(preds)[:, None], torch.from_numpy(targets)[:, None]
            lpips_frames = torch.cat([lp(P[i : i + 16], T[i : i + 16]) for i in range(0, len(P), 16)]).flatten().tolist()
            r["LPIPS"] = float(np.mean(lpips_frames))
            M = torch.from_numpy(np.ascontiguousarray(refs))[:, None]
            r["mean_image_LPIPS"] = float(torch.cat([lp(M[i : i + 16], T[i : i + 16]) for i in range(0, len(T), 16)]).mean())
        res[split] = r
        per = res.setdefault("per_sample", {})  # per test frame, in order, for paired comparisons
        per[f"{split}/MSE"], per[f"{split}/SSIM"] = [float(a) for a, _ in m], [float(b) for _, b in m]
        if lp is not None:
            per[f"{split}/LPIPS"] = lpips_frames
        pick = np.linspace(0, len(preds) - 1, 3).round().astype(int)
        res[f"_examples_{split}"] = [(ds[i]["events"][0], preds[i], targets[i]) for i in pick]
    return res


class ReconstructionExperiment(PairExperiment):
    """E-cGAN or BTEB, with and without EP2T: MSE, SSIM, LPIPS per test split, the epoch
    chosen on the validation sequence's MSE (the protocol of :class:`tasks.core.experiment.Experiment`)."""

    name = "reconstruction"
    val_metric, val_higher = "MSE", False

    def __init__(self, args: argparse.Namespace) -> None:
        super().__init__(args, common.resolve_config(ReconConfig.preset(args.preset), args))
        cfg = self.cfg
        if args.model == "bteb" and cfg.schedule != "step":
            raise SystemExit(f"schedule={cfg.schedule!r}: BTEB's two stages keep the step schedule; cosine is for the cGAN")
        if args.dataset == "synthetic":
            root = args.data or common.synthetic_root("recon", args.work, args.world_seed, tiny=args.preset == "tiny")
            from tasks.synthetic.cli import RECON_SPLITS

            train_f, val_f = ([root / n for n in RECON_SPLITS[k]] for k in ("train", "val"))
            test_f = {k: [root / n for n in RECON_SPLITS[k]] for k in ("test", "test_challenging")}
            self.data_root = root
        else:
            if args.data is None:
                raise SystemExit("--dataset ecd needs --data DIR holding the ECD sequence folders")
            train_f = [args.data / s for s in args.train_seqs.split(",")]
            test_f = {"test": [args.data / s for s in args.test_seqs.split(",")]}
            val_f = [args.data / s for s in args.val_seqs.split(",")] if args.val_seqs else None
            self.data_root = args.data
            self.data_files = sorted(set(train_f + test_f["test"] + (val_f or [])))  # the sequence folders read
        align = "centre" if args.model == "cgan" else "end"
        self.train_ds = ReconWindows(train_f, cfg, True, args.seed, align, 1, augment=cfg.augment)
        self.flow_ds = ReconWindows(train_f, cfg, True, args.seed, "end", 1, span=cfg.flow_span,
                                    augment=cfg.flow_augment) if args.model == "bteb" else None
        self.tests = {k: ReconWindows(v, cfg, False, args.seed, align) for k, v in test_f.items()}
        self.val_ds = ReconWindows(val_f, cfg, False, args.seed, align) if val_f is not None else None
        # BTEB stage 1 chosen on validation: the validation sequence's windows as stage 1 reads them
        self.flow_val_ds = (ReconWindows(val_f, cfg, False, args.seed, "end", 1, span=cfg.flow_span)
                            if args.model == "bteb" and cfg.flow_selection == "val" and val_f is not None else None)
        c = cfg.crop
        h, w = self.train_ds.frames[0].shape[1:]
        self.mean_image = np.concatenate([f[:, (h - c) // 2 : (h - c) // 2 + c, (w - c) // 2 : (w - c) // 2 + c].astype(np.float32) / 255
                                          for f in self.train_ds.frames]).mean(0)  # over all training frames
        self.seq_ds = ReconWindows(train_f, cfg, True, args.seed, "end", cfg.unroll, stride=cfg.unroll_stride,
                                   flow_span=cfg.flow_span, augment=cfg.augment) if args.model == "bteb" else None

    def make_models(self, with_ep2t: bool) -> Dict[str, nn.Module]:
        return build_model(self.args.model, self.cfg, with_ep2t, self.args.seed)

    def optimisers(self, models: Dict[str, nn.Module]):
        return common.adam_optimisers(models, self.cfg.lr, self.cfg.epochs, self.cfg.schedule)

    def shares_a_stage(self) -> bool:
        """BTEB's flow network (no EP2T input) is trained once and read by both variants."""
        return self.args.model == "bteb"

    def training(self, models: Dict[str, nn.Module]) -> List[Training]:
        if self.args.model != "bteb":
            return [Training("train", list(models), make_cgan_step(self.cfg), self.train_ds, collate)]
        flow_step = functools.partial(bteb_flow_step, smooth_weight=self.cfg.flow_smooth_weight, normalise=self.cfg.flow_loss_norm)
        return [Training("flow", ["flow"], flow_step, self.flow_ds, collate, self.cfg.flow_epochs, shared=True,
                         validate=self.flow_validation if self.flow_val_ds is not None else None, val_metric="loss_cm"),
                Training("recon", ["net"], make_bteb_recon_step(models, self.cfg), self.seq_ds, collate, self.cfg.bteb_epochs)]

    def has_validation(self) -> bool:
        return self.val_ds is not None

    def flow_validation(self, models: Dict[str, nn.Module]) -> float:
        """BTEB stage 1's score on the validation windows (``flow_selection: val``)."""
        return flow_validation_loss(models["flow"], self.flow_val_ds, self.cfg, next(models["flow"].parameters()).device)

    def validate(self, models: Dict[str, nn.Module]) -> float:
        """Mean per-frame validation MSE (BTEB: after the same affine fit as the test metrics)."""
        preds, targets, _ = reconstruct(models, self.args.model, self.val_ds, self.cfg.batch, self.device(models))
        if self.args.model == "bteb":
            preds = np.stack([affine_align(p, t) for p, t in zip(preds, targets)])
        return float(np.mean([image_metrics(p, t)[0] for p, t in zip(preds, targets)]))

    def gate(self, models: Dict[str, nn.Module]) -> Dict:
        """MSE and SSIM against the mean training frame's, on the validation sequence."""
        preds, targets, _ = reconstruct(models, self.args.model, self.val_ds, self.cfg.batch, self.device(models))
        _, _, m, ref = frame_metrics(self.args.model, preds, targets, self.mean_image)
        mse, ssim = (float(np.mean([x[i] for x in m])) for i in (0, 1))
        mean_mse, mean_ssim = (float(np.mean([x[i] for x in ref])) for i in (0, 1))
        return reconstruction_gate(mse, ssim, mean_mse, mean_ssim)

    def test(self, models: Dict[str, nn.Module]) -> Dict:
        return evaluate(models, self.args.model, self.tests, self.mean_image, self.cfg.batch, self.device(models), self.args.lpips_weights)

    def rows(self, results: Dict[str, Dict]) -> List[Dict]:
        args = self.args
        rows = []
        any_res = next(iter(results.values()))
        for split in (k for k in any_res if k.startswith("test")):
            for metric, key, ref in (("MSE", "MSE", "mean_image_MSE"), ("SSIM", "SSIM", "mean_image_SSIM"), ("LPIPS", "LPIPS", "mean_image_LPIPS")):
                if key == "LPIPS" and "LPIPS" not in any_res[split]:
                    rows.append({"experiment": f"reconstruction {split}", "dataset": args.dataset, "model": args.model, "metric": "LPIPS",
                                 "reference": "unavailable", **{v: "unavailable (no local AlexNet weights)" for v in results}})
                    continue
                label = f"{metric} (affine-fitted)" if args.model == "bteb" else metric  # see ALIGNMENT
                rows.append({"experiment": f"reconstruction {split}", "dataset": args.dataset, "model": args.model, "metric": label,
                             "reference": any_res[split][ref], **{v: r[split][key] for v, r in results.items()},
                             "key": f"{split}/{key}", "higher": key == "SSIM"})  # per-frame values
        return rows

    def draw(self, out: Path, variant: str, res: Dict) -> None:
        args = self.args
        for k in [k for k in res if k.startswith("_examples_")]:
            split = k[len("_examples_"):]
            recon_figure(out / f"recon_{split}.png", res[k], f"{args.model} ({variant}), {args.dataset} {split}")


def run(args: argparse.Namespace) -> Dict:
    """``python -m tasks reconstruction ...`` with one training seed."""
    return run_pair(ReconstructionExperiment(args))


def add_parser(sub) -> None:
    p = sub.add_parser("reconstruction", help="event-to-image reconstruction: cGAN / BTEB, with and without EP2T (Table 3)")
    common.add_common_args(p, MODELS, DATASETS)
    p.add_argument("--lpips-weights", type=Path, default=EXTRA_DEFAULTS["lpips_weights"], help="torchvision AlexNet ImageNet state dict (alexnet-owt-*.pth) for LPIPS")
    p.add_argument("--train-seqs", default=EXTRA_DEFAULTS["train_seqs"], help="ECD sequence folders for training (in --data)")
    p.add_argument("--test-seqs", default=EXTRA_DEFAULTS["test_seqs"])
    p.add_argument("--val-seqs", default=EXTRA_DEFAULTS["val_seqs"], help="ECD validation sequences for epoch selection (default: none, the last epoch is evaluated)")
    p.set_defaults(fn=lambda a: run_seeds(run, a, "reconstruction"))
