"""Baseline gates: has a baseline learned its task, measured on the validation split?

An A/B comparison between a baseline that has not learned its task and the same baseline +
EP2T says nothing about EP2T. Each experiment therefore states its trivial reference and a
gate against it, measured on the validation split (never the test split) for the epoch the run
keeps; a pair whose baseline fails its gate in any training seed prints
``baseline has not learned the task (gate: ...)`` in place of its verdict.

Each gate returns ``{"rule": str, "values": {name: float}, "passed": bool}``.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence

__all__ = ["flow_gate", "reconstruction_gate", "recognition_gate", "retrieval_gate", "pose_gate", "gate_verdict", "gate_status", "describe_gate", "gate_figures",
           "FLOW_FACTOR", "RECON_MSE_FACTOR", "RECON_SSIM_MARGIN", "RECOGNITION_SHARE", "RETRIEVAL_FACTOR", "POSE_FACTOR"]

FLOW_FACTOR = 0.6  # AEE at every dt at most this share of zero flow's
RECON_MSE_FACTOR, RECON_SSIM_MARGIN = 0.7, 0.1  # MSE vs the mean training frame's; SSIM above the mean frame's
RECOGNITION_SHARE = 0.75  # accuracy at least chance + this share of (ceiling - chance)
RETRIEVAL_FACTOR = 3.0  # retrieval success at least this multiple of random retrieval's
POSE_FACTOR = 0.7  # median TE at most this share of the position prior's


def _gate(rule: str, values: Dict[str, float], passed: bool) -> Dict:
    return {"rule": rule, "values": {k: float(v) for k, v in values.items()}, "passed": bool(passed)}


def flow_gate(val: Dict[str, Dict[str, float]]) -> Dict:
    """``val``: ``{"dt1": {"AEE", "zero_flow_AEE"}, ...}`` on the validation windows."""
    dts = sorted(k for k in val if k.startswith("dt"))
    values = {}
    for dt in dts:
        values[f"{dt} AEE"], values[f"{dt} zero-flow AEE"] = val[dt]["AEE"], val[dt]["zero_flow_AEE"]
    ok = all(val[dt]["AEE"] <= FLOW_FACTOR * val[dt]["zero_flow_AEE"] for dt in dts)
    return _gate(f"val AEE <= {FLOW_FACTOR} x zero flow's at {', '.join(dts)}", values, ok and bool(dts))


def reconstruction_gate(mse: float, ssim: float, mean_mse: float, mean_ssim: float) -> Dict:
    """The model's validation MSE and SSIM against the mean training frame's."""
    ok = mse <= RECON_MSE_FACTOR * mean_mse and ssim >= mean_ssim + RECON_SSIM_MARGIN
    return _gate(f"val MSE <= {RECON_MSE_FACTOR} x the mean training frame's and SSIM >= its + {RECON_SSIM_MARGIN}",
                 {"MSE": mse, "mean-frame MSE": mean_mse, "SSIM": ssim, "mean-frame SSIM": mean_ssim}, ok)


def recognition_gate(accuracy: float, chance: float, ceiling: Optional[float]) -> Dict:
    """Validation top-1 against chance and the accuracy ceiling (1.0 where none is measured)."""
    top = 1.0 if ceiling is None else ceiling
    need = chance + RECOGNITION_SHARE * (top - chance)
    where = "measured ceiling" if ceiling is not None else "ceiling not measured: 1.0"
    return _gate(f"val top-1 >= chance + {RECOGNITION_SHARE} x (ceiling - chance) ({where})",
                 {"accuracy": accuracy, "chance": chance, "ceiling": top, "needed": need}, accuracy >= need)


def retrieval_gate(success: float, random_success: float, split: str = "val") -> Dict:
    """LCD's retrieval success on a validation split (``val``, or ``val_challenging``: the
    validation flight under the challenging conditions) against uniformly random retrieval's."""
    return _gate(f"{split} success >= {RETRIEVAL_FACTOR:g} x random retrieval's",
                 {"success": success, "random success": random_success}, success >= RETRIEVAL_FACTOR * random_success)


def pose_gate(te_median: float, prior_te_median: float) -> Dict:
    """DeepI2P's validation median TE against the position prior's (the position solved)."""
    return _gate(f"val median TE <= {POSE_FACTOR} x the position prior's",
                 {"TE median": te_median, "prior TE median": prior_te_median}, te_median <= POSE_FACTOR * prior_te_median)


def gate_verdict(gates: Sequence[Optional[Dict]], seeds: Sequence[int]) -> Optional[str]:
    """The text that replaces a verdict when the baseline failed its gate in some seed; ``None``
    when it passed in every seed. A seed without a gate record makes it ``"gate not measured"``."""
    if not gates:
        return None
    if any(g is None for g in gates):
        return None
    failed: List[int] = [s for s, g in zip(seeds, gates) if not g["passed"]]
    if not failed:
        return None
    return f"baseline has not learned the task (gate: {gates[0]['rule']}; failed in seed {', '.join(map(str, failed))})"


def gate_status(gates: Sequence[Optional[Dict]], seeds: Sequence[int]) -> str:
    """One cell for a table: passed in every seed, failed in which, or not measured."""
    if not gates or any(g is None for g in gates):
        return "not measured"
    failed = [s for s, g in zip(seeds, gates) if not g["passed"]]
    return "passed" if not failed else f"failed (seed {', '.join(map(str, failed))})"


def gate_figures(gate: Dict, fmt: str = ".4g") -> str:
    """A gate's measured figures: ``"MSE 0.0083, SSIM 0.51, ..."``."""
    return ", ".join(f"{k} {x:{fmt}}" for k, x in gate["values"].items())


def describe_gate(name: str, gate: Dict, fmt: str = ".4g") -> str:
    """One line: ``name gate (rule): passed|FAILED (figures)``."""
    return f"{name} gate ({gate['rule']}): {'passed' if gate['passed'] else 'FAILED'} ({gate_figures(gate, fmt)})"
