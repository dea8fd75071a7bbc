"""``python -m tasks recognition train|eval --model est --dataset ncaltech101|ncars``: object
recognition (Table 3) with EST (learned quantisation + ResNet-34).

Data: N-Caltech101 (``.bin`` files, one folder per class) or N-Cars (``.dat``,
``n-cars_train`` / ``n-cars_test``), read by :mod:`tasks.data.recognition`; the synthetic
default writes both layouts (``tasks.synthetic`` ``recognition`` preset). Model selection:
the epoch with the best validation accuracy (never the test split) is kept in
``best.pt`` and evaluated on test. References: chance (1 / classes), the majority class and,
on the synthetic sets, the accuracy ceiling estimated by an oracle that knows the generator:
its shapes on the N-Caltech101-like set (:mod:`tasks.experiments.generalisation.recognition_ceiling`),
the car and the ego-motion on the N-Cars-like set
(:mod:`tasks.experiments.generalisation.ncars_ceiling`); "not measured" on real data.
Figure: the test confusion matrix.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import time
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
import torch
from torch import nn

from tasks.core.seeding import seeded

from tasks.data.recognition import Recognition, ncaltech101, ncars
from tasks.data.recognition import collate_recognition as collate
from tasks.eval.metrics import top1_correct
from tasks.eval.figures import confusion_figure
from tasks.eval.gates import recognition_gate
from tasks.experiments.generalisation import common
from tasks.experiments.generalisation import ncars_ceiling
from tasks.experiments.generalisation.recognition_ceiling import oracle_accuracy
from tasks.experiments.generalisation.runner import PairExperiment, Training, run_pair
from tasks.experiments.generalisation.seeds import run_seeds

MODELS = ("est",)
DATASETS = ("ncaltech101", "ncars")
EXTRA_DEFAULTS: dict = {}  # no options besides ``common.DEFAULTS``


@dataclasses.dataclass(frozen=True)
class RecogConfig:
    input_size: int = 96  # the paper resizes to 224
    width: int = 16  # ResNet-34 base width (64 = torchvision's)
    bins: int = 9
    max_events: int = 20000  # events per sample given to EST (random subset)
    epochs: int = 12  # CPU preset: about 13 min for both variants on 2 cores
    batch: int = 8
    lr: float = 1e-3
    ep2t_points: int = 2048
    ep2t_centres: Tuple[int, int, int] = (8, 8, 2)
    ep2t_k: int = 16
    weights: str = ""  # optional local ResNet-34 ImageNet state dict
    max_steps: int = 0
    label: str = "CPU preset: 96x96 input, ResNet-34 widths x1/4, small EP2T"

    @staticmethod
    def preset(name: str) -> "RecogConfig":
        if name == "tiny":
            return RecogConfig(input_size=32, width=8, bins=3, max_events=2000, epochs=1, batch=2, ep2t_points=256,
                               ep2t_centres=(3, 3, 2), ep2t_k=4, max_steps=2, label="tiny preset (tests)")
        if name == "paper":
            return RecogConfig(input_size=224, width=64, max_events=100000, epochs=60, batch=8, lr=1e-4, ep2t_points=8192,
                               ep2t_centres=(30, 30, 5), ep2t_k=64, label="paper sizes")
        return RecogConfig()


def build_model(cfg: RecogConfig, classes: int, height: int, width: int, with_ep2t: bool, seed: int = 0) -> Dict[str, nn.Module]:
    from adapters.est import QuantizationLayer, est_classifier
    from adapters.inject import Injected

    ep2t = common.make_ep2t(cfg, seed) if with_ep2t else None
    with seeded(seed, "backbone"):  # the same quantisation MLP and classifier in both variants
        q = QuantizationLayer(cfg.bins)
        net = est_classifier(q.out_channels, classes, cfg.input_size, cfg.weights or None, cfg.width)
        return {"net": Injected(q, net, ep2t)}


def step(ctx, b) -> Dict[str, float]:
    with ctx.autocast():
        logits = ctx.models["net"](b["events"], ep2t_events=b["ep2t_events"]).float()
    loss = nn.functional.cross_entropy(logits, b["label"])
    ctx.backward_step(loss, "net")
    return {"loss": loss.item(), "acc": (logits.argmax(1) == b["label"]).float().mean().item()}


@torch.no_grad()
def predict(net: nn.Module, ds: Recognition, batch: int, device) -> Tuple[np.ndarray, np.ndarray, float]:
    """``(logits [N, K] float32, labels [N] int, ms per sample)`` of ``net`` in eval mode."""
    net.eval()
    logits, labels, t = [], [], 0.0
    for s in range(0, len(ds), batch):
        b = collate([ds[i] for i in range(s, min(s + batch, len(ds)))])
        t0 = time.perf_counter()
        logits.append(net(b["events"].to(device), ep2t_events=b["ep2t_events"].to(device)).float().cpu().numpy())
        t += time.perf_counter() - t0
        labels.append(b["label"].numpy())
    return np.concatenate(logits), np.concatenate(labels), 1e3 * t / max(len(ds), 1)


def mean_cross_entropy(logits: np.ndarray, labels: np.ndarray) -> float:
    """The mean cross-entropy (nats) of ``logits`` [N, K] for integer ``labels`` [N]."""
    return float(nn.functional.cross_entropy(torch.from_numpy(logits).double(), torch.from_numpy(labels).long()))


class RecognitionExperiment(PairExperiment):
    """EST with and without EP2T: top-1 accuracy on the test split, the epoch chosen on the
    validation split's accuracy, ties broken by the validation loss (the protocol of
    :class:`tasks.core.experiment.Experiment`)."""

    name = "recognition"
    val_metric, val_higher = "accuracy", True
    # the validation split is small (20 N-Cars-like samples): its accuracy often reaches 1.0 at
    # several epochs, and the validation loss tells those epochs apart
    val_tie_metric = "loss"

    def __init__(self, args: argparse.Namespace) -> None:
        super().__init__(args, common.resolve_config(RecogConfig.preset(args.preset), args))
        if args.data is None:
            root = common.synthetic_root("recognition", args.work, args.world_seed, tiny=args.preset == "tiny")
            data = root / ("ncaltech101" if args.dataset == "ncaltech101" else "ncars")
            self.data_root = root
        else:
            data = self.data_root = args.data
        # the synthetic sets name their splits in the manifest: N-Caltech101's (train, val) shares
        # (more test samples, the training set of earlier versions' size), N-Cars' validation share
        # (larger than real data's 10 %); real data keeps the readers' defaults
        manifest = json.loads((root / "manifest.json").read_text()) if args.data is None else {}
        if args.dataset == "ncaltech101":
            shares = manifest.get("ncaltech101_split")
            make = functools.partial(ncaltech101, fractions=tuple(shares)) if shares else ncaltech101
        else:
            share = manifest.get("ncars_val_share")
            make = functools.partial(ncars, val_share=share) if share else ncars
        # the split follows the data's seed, not the training seed: every training seed is tested on the same samples
        self.splits = {s: Recognition(make(data, s, seed=args.world_seed), self.cfg, s == "train", args.seed) for s in ("train", "val", "test")}
        self.classes = self.splits["train"].base.classes
        # a synthetic set's accuracy ceiling, estimated by an oracle that knows its generator (a
        # reference like chance: it reads the test samples but chooses nothing), and the same
        # oracle on the validation split for the baseline gate
        self.ceiling = self.val_ceiling = None
        if args.data is None and args.dataset == "ncaltech101":
            frame = json.loads((root / "manifest.json").read_text())["ncaltech101_frame"]
            self.ceiling = oracle_accuracy(self.splits["test"].base, tuple(frame),
                                           data / f"ceiling_test_split{args.world_seed}.json")["accuracy"]
            self.val_ceiling = oracle_accuracy(self.splits["val"].base, tuple(frame),
                                               data / f"ceiling_val_split{args.world_seed}.json")["accuracy"]
        elif args.data is None and args.dataset == "ncars":  # its one threshold is fitted on the training split
            acc = ncars_ceiling.oracle_accuracy(self.splits["train"].base, {s: self.splits[s].base for s in ("val", "test")},
                                                data, args.world_seed)
            self.ceiling, self.val_ceiling = acc["test"]["accuracy"], acc["val"]["accuracy"]

    def make_models(self, with_ep2t: bool) -> Dict[str, nn.Module]:
        tr = self.splits["train"]
        return build_model(self.cfg, len(self.classes), tr.height, tr.width, with_ep2t, self.args.seed)

    def training(self, models: Dict[str, nn.Module]) -> List[Training]:
        return [Training("train", list(models), step, self.splits["train"], collate)]

    def optimisers(self, models: Dict[str, nn.Module]):
        return _optimisers(models, self.cfg)

    def has_validation(self) -> bool:
        return True

    def validate(self, models: Dict[str, nn.Module]) -> Tuple[float, float]:
        """``(accuracy, mean cross-entropy)`` on the validation split."""
        z, y, _ = predict(models["net"], self.splits["val"], self.cfg.batch, self.device(models))
        return float((z.argmax(1) == y).mean()), mean_cross_entropy(z, y)

    def gate(self, models: Dict[str, nn.Module]) -> Dict:
        """Validation top-1 against chance and the validation split's ceiling."""
        z, y, _ = predict(models["net"], self.splits["val"], self.cfg.batch, self.device(models))
        return recognition_gate(float((z.argmax(1) == y).mean()), 1.0 / len(self.classes), self.val_ceiling)

    def test(self, models: Dict[str, nn.Module]) -> Dict:
        z, y, ms = predict(models["net"], self.splits["test"], self.cfg.batch, self.device(models))
        p = z.argmax(1)
        k = len(self.classes)
        cm = np.zeros((k, k), int)
        np.add.at(cm, (y, p), 1)
        counts = np.bincount(y, minlength=k)
        return {"test": {"accuracy": float((p == y).mean()), "chance": 1.0 / k, "majority": float(counts.max() / counts.sum()),
                         "ceiling_oracle": self.ceiling, "test_samples": int(len(y)), "ms_per_sample": ms},
                "per_sample": {"test/accuracy": top1_correct(p, y).tolist()},  # per test sample: correct or not
                "_cm": cm, "_classes": self.classes}

    def draw(self, vdir: Path, variant: str, res: Dict) -> None:
        confusion_figure(vdir / "confusion.png", res["_cm"], res["_classes"],
                         f"EST ({variant}) {self.args.dataset}: test accuracy {res['test']['accuracy']:.3f}")

    def rows(self, results: Dict[str, Dict]) -> List[Dict]:
        r0 = next(iter(results.values()))["test"]
        return [{"experiment": "recognition", "dataset": self.args.dataset, "model": "est", "metric": "top-1 accuracy",
                 "reference": f"chance {r0['chance']:.3f} / majority {r0['majority']:.3f} / ceiling "
                              + (f"{r0['ceiling_oracle']:.3f} (oracle)" if r0.get("ceiling_oracle") is not None else "not measured"),
                 **{v: r["test"]["accuracy"] for v, r in results.items()},
                 "key": "test/accuracy", "higher": True}]


def run(args: argparse.Namespace) -> Dict:
    """``python -m tasks recognition ...`` with one training seed."""
    return run_pair(RecognitionExperiment(args))


def _optimisers(models, cfg: RecogConfig):
    opts = {k: torch.optim.Adam(m.parameters(), lr=cfg.lr) for k, m in models.items()}
    return opts, {k: torch.optim.lr_scheduler.StepLR(o, step_size=10, gamma=0.5) for k, o in opts.items()}


def add_parser(sub) -> None:
    p = sub.add_parser("recognition", help="object recognition: EST with and without EP2T (Table 3)")
    common.add_common_args(p, MODELS, DATASETS)
    p.set_defaults(fn=lambda a: run_seeds(run, a, "recognition"))
