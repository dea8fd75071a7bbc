"""``python -m tasks registration``: the command line; the run is
:class:`tasks.experiments.registration.experiment.RegistrationExperiment` on the one runner
(:func:`tasks.core.experiment.run`), per training seed with ``--seeds``."""
from __future__ import annotations

import argparse
from typing import Dict

from tasks.core.argtypes import fraction, nonnegative_int, positive_int
from tasks.core.experiment import run as run_experiment
from tasks.runtime.parallel import auto_workers
from tasks.experiments.registration.experiment import RegistrationExperiment
from tasks.experiments.registration.profile import DEFAULT_FRAMEWORKS, DEFAULT_REPS, PROFILES, REPRESENTATIONS
from tasks.experiments.registration.seeds import run_seeds


def run(args: argparse.Namespace) -> Dict:
    """One training seed: train, evaluate and report every row (see the package docstring),
    ``args.workers`` rows at a time (default: one per CPU core, at most one per row; 1 on a GPU)."""
    exp = RegistrationExperiment(args)
    workers = getattr(args, "workers", None)
    if workers is not None and workers < 1:
        raise SystemExit(f"--workers {workers}: give at least 1 (rows run in process with 1)")
    exp.workers = workers or auto_workers(len(exp.variants()), exp.dist.device, exp.dist.distributed)
    return run_experiment(exp, exp.workers)


def add_parser(sub) -> None:
    p = sub.add_parser("registration", help="E2P registration benchmark (LCD; synthetic data by default)")
    p.add_argument("--profile", choices=PROFILES, default="quick")
    p.add_argument("--data", default=None, help="an E2P cache folder (train.h5, test.h5[, test_challenging.h5]) instead of synthetic data")
    p.add_argument("--out", default=None)
    p.add_argument("--work", default="runs/registration", help="where synthetic data is generated and reused")
    p.add_argument("--reps", default=None,
                   help=f"LCD rows: a comma-separated subset of {','.join(REPRESENTATIONS)} (or of the ablations), or all: Table 1's "
                        f"{len(REPRESENTATIONS)} rows (default: {','.join(DEFAULT_REPS)}; with --ablation every ablation; "
                        "EP2T w/o TR costs as much as an EP2T row)")
    p.add_argument("--config", default=None, help="JSON file of profile overrides (fields of tasks.experiments.registration.Profile, as in config.json)")
    p.add_argument("--epochs", type=positive_int, default=None)
    p.add_argument("--protocol", choices=["strict", "official-top10-min"], default="strict")
    p.add_argument("--ablation", action="store_true", help="the Table 2 layout: EP2T with parts switched off (LCD)")
    p.add_argument("--seed", "--world-seed", dest="seed", type=nonnegative_int, default=0,
                   help="the synthetic world's seed (and the training seed unless --train-seed / --seeds)")
    p.add_argument("--train-seed", type=nonnegative_int, default=None, help="initialisation / sampling seed on the same data (run-to-run spread)")
    p.add_argument("--seeds", default=None,
                   help="several training seeds (0,1,2 or 0-2) on the same world: mean +- sd per row, paired CIs and verdicts between rows")
    p.add_argument("--min-queries", type=positive_int, default=None, help="refuse (and redraw) a synthetic world with fewer test queries per split (default 100)")
    p.add_argument("--min-oracle", type=fraction, default=None,
                   help="refuse (and redraw) a synthetic world whose retrieval oracle is below this share on a test split (default 0.5)")
    p.add_argument("--frameworks", default=DEFAULT_FRAMEWORKS,
                   help=f"lcd (retrieval), deepi2p (classification + pose solve), or both: lcd,deepi2p, the whole of Table 1 "
                        f"(default: {DEFAULT_FRAMEWORKS}; DeepI2P's rows about double the training time)")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="rows trained side by side, each in a process of one torch thread (default: one per CPU core, at most "
                        "one per row; 1 on a GPU); the numbers do not depend on it")
    p.add_argument("--amp", choices=["off", "bf16", "fp16"], default="off", help="autocast (bf16 on CPU, fp16/bf16 on CUDA)")
    p.set_defaults(fn=lambda a: run_seeds(run, a))
