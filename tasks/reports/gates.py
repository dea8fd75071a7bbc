"""The baseline gates, measured on validation: kept per run, and the document made from them.

A comparison says something about EP2T only when its baseline has learned the task
(:mod:`tasks.eval.gates`). ``python -m tasks gates add DIR --name NAME --command "..."`` keeps
the gate of every training seed of a finished ``--seeds`` run (a generalisation experiment, one
or both variants; or registration, every row) as ``results/gates/NAME.json``, with the command,
commit, world seed, data fingerprint and machine; a baseline-only run (``--no-ep2t``) is enough
to measure a gate. ``python -m tasks report`` writes ``docs/gates.md``: one row per run, row
and seed, from those files and from the kept evidence runs (``results/evidence``), after a
summary of the seeds passing per run; ``python -m tasks gates supersede NAME --by NEW --why
"..."`` moves a run an earlier preset made out of the current table into its own section.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Dict, Iterable, List, Optional

from tasks.reports import evidence

RESULTS = evidence.ROOT / "results" / "gates"
DOC = evidence.ROOT / "docs" / "gates.md"

__all__ = ["seed_gates", "keep", "supersede", "summary", "document", "add_parser"]


def seed_gates(metrics: Dict) -> List[Dict]:
    """``[{"seed", "row", "rule", "values", "passed"}]`` of a ``--seeds`` run's ``metrics.json``
    (its ``per_seed``): a generalisation run's baseline gate, or each registration row's; a
    one-seed registration run (the main job) gives its rows' gates under its training seed."""
    out = []
    per_seed = metrics.get("per_seed")
    if per_seed is None and "gates" in metrics:  # one registration run, not a --seeds one
        per_seed = {str(metrics.get("config", {}).get("train_seed", 0)): metrics}
    for s, r in sorted((per_seed or {}).items(), key=lambda kv: int(kv[0])):
        if "gates" in r:  # registration: one gate per row, keyed "framework:rep"
            items = [(k, g) for k, g in sorted(r["gates"].items()) if g]
        else:
            g = r.get("results", {}).get("baseline", {}).get("gate")
            items = [("baseline", g)] if g else []
        out += [{"seed": int(s), "row": k, "rule": g["rule"], "values": g["values"], "passed": bool(g["passed"])} for k, g in items]
    return sorted(out, key=lambda g: (g["row"], g["seed"]))


def keep(run_dir: Path, name: str, command: str, commit: Optional[str] = None, notes: str = "") -> Path:
    """Write ``results/gates/<name>.json`` from the ``--seeds`` run in ``run_dir`` (``commit``:
    the code that made it, default the checkout's HEAD; ``notes``: what the command does not say)."""
    evidence.check_name(name)
    path = Path(run_dir) / "metrics.json"
    if not path.is_file():
        raise SystemExit(f"{run_dir}: no metrics.json (give the --out folder of a finished --seeds run)")
    m = json.loads(path.read_text())
    gates = seed_gates(m)
    world = m.get("world_seed", m.get("config", {}).get("seed") if "gates" in m else None)
    if not gates:
        raise SystemExit(f"{run_dir}: no seed recorded a gate (a run without a validation split measures none)")
    sources = evidence.run_records(run_dir, m)
    fingerprint = evidence.first_field(sources, "data_fingerprint", default="unknown")
    label = evidence.first_field(sources, "label", default="")
    record = {"name": name, "command": command, "commit": commit or evidence._commit(), "world_seed": world,
              "data_fingerprint": fingerprint, "machine": evidence._machine(), "label": label, "notes": notes, "gates": gates}
    RESULTS.mkdir(parents=True, exist_ok=True)
    return _write(RESULTS / f"{name}.json", record)


def _write(dest: Path, record: Dict) -> Path:
    """``record`` as ``dest``, whole or not at all (a temporary file, then a rename)."""
    tmp = dest.with_name(dest.name + ".partial")
    tmp.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, dest)
    return dest


def supersede(name: str, by: str, why: str, folder: Optional[Path] = None) -> Path:
    """Mark ``results/gates/<name>.json`` as superseded by the kept run ``by`` (an earlier preset
    or data, say which in ``why``): it stays on file and in its own section of the document,
    out of the current table and its count."""
    folder = RESULTS if folder is None else folder
    path, new = folder / f"{name}.json", folder / f"{by}.json"
    for p in (path, new):
        if not p.is_file():
            raise SystemExit(f"{p}: no such kept gate run (python -m tasks gates add keeps one)")
    if name == by:
        raise SystemExit(f"{name} cannot supersede itself")
    if not why.strip():
        raise SystemExit("--why: say what changed (e.g. the preset's loss)")
    rec = json.loads(path.read_text())
    rec["superseded_by"], rec["superseded_why"] = by, why
    return _write(path, rec)


def summary(rows: List[Dict]) -> List[str]:
    """One line per kept run and row: the seeds that pass of those measured."""
    per: Dict[tuple, List[str]] = {}
    for r in rows:
        per.setdefault((r["run"], r["world"], r["row"]), []).append(r["passed"])
    out = ["| run | world | row | seeds passing |", "|---|---|---|---|"]
    for (run, world, row), passed in per.items():
        n = sum(p == "yes" for p in passed)
        out.append(f"| {run} | {world} | {row} | {n}/{len(passed)}{'' if n == len(passed) else ' (**fails**)'} |")
    return out


def _figures(values: Dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.4g}" for k, v in values.items())


def _rows(name: str, world, gates: Iterable[Dict], source: str, notes: str = "") -> List[Dict]:
    return [{"run": name, "world": world, "row": g["row"], "seed": g["seed"], "passed": "yes" if g["passed"] else "**no**",
             "figures (validation)": _figures(g["values"]), "rule": g["rule"], "source": source, "notes": notes} for g in gates]


def document(folder: Path = RESULTS) -> str:
    """``docs/gates.md``: every kept gate, one row per run, row and seed."""
    out = ["# Baseline gates", "", "Generated by `python -m tasks report` from `results/gates/*.json` and the current",
           "runs of `results/evidence/`; do not edit. Each gate is measured on the validation split for the epoch the",
           "run keeps (`tasks.eval.gates`), never on a test split; a comparison whose baseline fails in any seed prints",
           "`baseline has not learned the task` in place of its verdict. `python -m tasks gates add DIR --name NAME",
           "--command ...` keeps a run's gates.", ""]
    rows: List[Dict] = []
    old: List[Dict] = []
    for path in sorted(folder.glob("*.json")):
        rec = json.loads(path.read_text())
        kept = _rows(rec["name"], rec.get("world_seed"), rec["gates"], f"results/gates, commit {rec['commit']}, data {rec['data_fingerprint']}",
                     rec.get("notes", ""))
        if rec.get("superseded_by"):
            old += [dict(r, notes=f"superseded by {rec['superseded_by']}: {rec['superseded_why']}") for r in kept]
        else:
            rows += kept
    recs = [evidence.load(p) for p in sorted(evidence.RESULTS.glob("*.json.gz"))]
    status = evidence.statuses(recs)
    for rec in recs:
        if status[rec["name"]] != "current":
            continue
        rows += _rows(rec["name"], rec.get("world_seed"), seed_gates(rec), f"results/evidence, commit {rec['commit']}, data {rec['data_fingerprint']}")
    if not rows:
        return "\n".join(out + ["(no gate kept yet)", ""])
    failed = sum(r["passed"] != "yes" for r in rows)
    out += [f"{len(rows)} gates kept, {failed} failed" + (f" (and {len(old)} of superseded runs, listed last)." if old else "."), ""]
    out += summary(rows) + [""]

    def table(rs: List[Dict]) -> List[str]:
        cols = list(rs[0])
        return ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)] + ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rs]

    out += table(rows)
    if old:
        out += ["", "## Superseded runs", "", "Kept on file; an earlier preset or data, replaced by the run named in their notes.", ""]
        out += table(old)
    return "\n".join(out + [""])


def run(args: argparse.Namespace) -> None:
    if args.action == "add":
        print(f"written: {keep(Path(args.dir), args.name, args.command, args.commit, args.notes)}")
    elif args.action == "supersede":
        print(f"written: {supersede(args.name, args.by, args.why)}")


def add_parser(sub) -> None:
    p = sub.add_parser("gates", help="keep a --seeds run's baseline gates (validation) in results/gates; python -m tasks report writes docs/gates.md")
    act = p.add_subparsers(dest="action", required=True)
    a = act.add_parser("add", help="keep the gates of a finished --seeds run")
    a.add_argument("dir", help="the run's --out folder (with metrics.json)")
    a.add_argument("--name", required=True, help="the result file's name, e.g. flow-evflownet-w12")
    a.add_argument("--command", required=True, help="the command that made the run (recorded with it)")
    a.add_argument("--commit", default=None, help="the commit whose code made the run (default: the checkout's HEAD)")
    a.add_argument("--notes", default="", help="what the command does not say (e.g. the preset it ran has since changed)")
    s = act.add_parser("supersede", help="mark a kept gate run as replaced by another (an earlier preset or data)")
    s.add_argument("name", help="the kept run replaced, e.g. recon-bteb-w12")
    s.add_argument("--by", required=True, help="the kept run that replaces it")
    s.add_argument("--why", required=True, help="what changed between them")
    p.set_defaults(fn=run)
