"""What a pair experiment's stored results depend on (:func:`run_key`), and the merge of an
earlier run's stored variants with this run's (:func:`merge_results`): a result is shown beside
another only when both were made with the same options, data and seed."""
from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Any, Callable, Dict, Optional

from tasks.experiments.generalisation import common

__all__ = ["merge_results", "run_key"]


def run_key(name: str, args: argparse.Namespace, cfg: Any, selection: Optional[str] = None,
            fingerprint: Optional[str] = None) -> Dict[str, Any]:
    """What a variant's results depend on besides the variant: a stored result is shown beside
    this run's only when its key is equal (see :func:`merge_results`). ``selection``: the epoch
    selection rule, where it is not the plain one (see :meth:`PairExperiment.selection_rule`);
    ``fingerprint``: the data's (:func:`tasks.data.fingerprint.data_fingerprint`: generated
    data by its manifest's event digests, real data by the bytes of the files read; ``None``
    only for a world from a generator that recorded no digests, whose path then stands for it).
    A ``--threads`` other than the default is part of it too (training's last bits depend on it)."""
    key = {"experiment": name, "model": args.model, "dataset": args.dataset, "data": str(args.data) if args.data else f"synthetic:{args.work}",
           "data_fingerprint": fingerprint,
           "seed": args.seed, "world_seed": getattr(args, "world_seed", None), "cfg": json.loads(json.dumps(dataclasses.asdict(cfg), default=str))}
    if selection is not None:
        key["selection"] = selection
    key.update(common.threads_override(args))
    return key


def merge_results(stored: Dict[str, Dict], current: Dict[str, Dict], key: Dict[str, Any],
                  log: Callable[[str], None] = print) -> Dict[str, Dict]:
    """This run's variants, plus the stored ones (from an earlier run in the same folder) whose
    ``run_key`` equals ``key``. A stored variant with another key is dropped, naming the
    difference: a 2-epoch seed-1 run is never printed beside a 12-epoch seed-0 baseline."""
    merged = dict(current)
    for v, res in stored.items():
        if v in current:
            continue
        old = res.get("run_key")
        if old == key:
            merged[v] = res
            continue
        diff = "no run key (older run)" if old is None else ", ".join(
            f"{k}: stored {old.get(k)!r} vs now {key[k]!r}" for k in key if old.get(k) != key[k] and k != "cfg")
        if old is not None and old.get("cfg") != key["cfg"]:
            cfg_diff = [f"{k}={old['cfg'].get(k)!r} vs {v2!r}" for k, v2 in key["cfg"].items() if old["cfg"].get(k) != v2]
            diff = ", ".join(filter(None, [diff, "cfg " + "; ".join(cfg_diff)]))
        log(f"note: the stored '{v}' results are not shown ({diff}); rerun that variant with these options to compare")
    return merged
