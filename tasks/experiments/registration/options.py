"""The registration command's options as data: ``--frameworks`` and ``--reps`` parsed and
checked, ``--config`` files read, the cache's split sequences, and the line that says which
epoch each row kept."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List

from tasks.core.argtypes import read_json_object
from tasks.eval.gates import describe_gate
from tasks.experiments.registration.profile import ABLATIONS, DEFAULT_FRAMEWORKS, DEFAULT_REPS, FRAMEWORKS, REPRESENTATIONS

__all__ = ["parse_frameworks", "parse_reps", "split_sequences", "describe_selection", "describe_gates", "read_json_config"]


def parse_frameworks(spec) -> List[str]:
    """``--frameworks`` as a list: ``"lcd,deepi2p"`` -> ``["lcd", "deepi2p"]``; ``None`` or ``""``
    gives :data:`DEFAULT_FRAMEWORKS`. An unknown or empty name (``"lcd,"``) stops the command, naming the known ones."""
    names = [f.strip() for f in (spec or DEFAULT_FRAMEWORKS).split(",")]
    bad = [f for f in names if f not in FRAMEWORKS]
    if bad:
        raise SystemExit(f"--frameworks {spec!r}: unknown {bad}; choose from {', '.join(FRAMEWORKS)} (comma-separated)")
    return names


def parse_reps(spec, ablation: bool = False) -> List[str]:
    """``--reps`` as a list of LCD rows: ``None`` or ``""`` gives :data:`DEFAULT_REPS` (with
    ``ablation``: every variant of :data:`ABLATIONS`); ``"all"`` every row of Table 1
    (:data:`REPRESENTATIONS`; with ``ablation`` the same as the default). An unknown, empty
    (``"gray,"``) or repeated name stops the command, naming the known ones."""
    if not spec:
        return list(ABLATIONS if ablation else DEFAULT_REPS)
    if spec.strip() == "all":
        return list(ABLATIONS if ablation else REPRESENTATIONS)
    names = [r.strip() for r in spec.split(",")]
    known = list(dict.fromkeys(REPRESENTATIONS + ABLATIONS))
    bad = [r for r in names if r not in known]
    if bad:
        raise SystemExit(f"--reps {spec!r}: unknown {bad}; choose from {', '.join(known)} (comma-separated), or all")
    if len(set(names)) < len(names):
        raise SystemExit(f"--reps {spec!r}: a row is named twice")
    return names


def split_sequences(cache: Path, splits: List[str]) -> Dict[str, Any]:
    """``{split: [sequence names]}`` from the cache's manifest (``None`` per split without one)."""
    f = Path(cache) / "manifest.json"
    recorded = json.loads(f.read_text()).get("splits", {}) if f.exists() else {}
    return {s: recorded.get(s, {}).get("sequences") for s in splits}


def describe_selection(selected: Dict[str, Any], val_sequences, n_val: int) -> str:
    """One line: which epoch each row kept, chosen on which validation windows."""
    if not any(selected.values()):
        return "model selection: none (no validation split): every row is its last epoch"
    rows = ", ".join(f"{v} epoch {r['epoch'] + 1} ({r['metric']} {r['value']:.3g})" for v, r in selected.items() if r)
    src = f"{n_val} windows of {', '.join(val_sequences)}" if val_sequences else f"{n_val} windows"
    # each framework's criterion, for the frameworks that ran (rows are "framework:representation")
    criteria = {"lcd": "LCD: retrieval success", "deepi2p": "DeepI2P: loss"}
    ran = {v.split(":")[0] for v in selected}
    how = "; ".join(c for f, c in criteria.items() if f in ran)
    return f"model selection on the validation split ({src}; {how}; epochs from 1): {rows}"


def describe_gates(gates: Dict[str, Any]) -> str:
    """A line (with its leading newline) per row that has a gate: passed or failed, and its figures."""
    return "".join(f"\n{describe_gate(v, g, '.3g')}" for v, g in gates.items() if g)


def read_json_config(path: Path) -> Dict[str, Any]:
    """A ``--config`` file's object, or a clear error (missing file, not JSON, not an object)."""
    return read_json_object(path, "--config", "profile fields")
