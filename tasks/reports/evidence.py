"""The evidence runs' per-sample values, kept in the repository, and the evidence table made
from them.

``python -m tasks evidence add DIR --name NAME --command "..."`` keeps what a finished
``--seeds`` run (registration, or one generalisation experiment) needs to recompute its table:
every seed's per-sample values and the few per-row fields the table reads, with the command,
the commit, the data fingerprint, the machine and the CPU kernels, as
``results/evidence/NAME.json.gz``. ``python -m tasks report`` (or ``evidence table``)
recomputes every kept run's comparisons with :mod:`tasks.eval.stats` (the same functions the runs
print with) into ``docs/results.md`` and the README's "results at a glance" (the current runs'
primary comparisons). A run's status is computed, not typed: ``current`` for the newest world of
its experiment, ``superseded`` for older worlds of the same experiment.
"""
from __future__ import annotations

import argparse
import gzip
import json
import platform
import re
import subprocess
from pathlib import Path
from typing import Dict, Iterator, List, Optional

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "results" / "evidence"
DOC = ROOT / "docs" / "results.md"
HISTORY = RESULTS / "history-percentile-bootstrap.json"
README = ROOT / "README.md"
_MARKS = ("<!-- results:start -->", "<!-- results:end -->")
# per-row fields the registration and generalisation tables read besides the per-sample values
_KEEP = ("per_sample", "TE_median", "ep2t_frozen", "train_wall_s", "queries", "gate")


def _find(x, key: str, kind: type = str):
    """The first value of ``key`` (of type ``kind``) anywhere in the nested ``x``."""
    if isinstance(x, dict):
        if key in x and isinstance(x[key], kind):
            return x[key]
        for v in x.values():
            found = _find(v, key, kind)
            if found:
                return found
    if isinstance(x, list):
        for v in x:
            found = _find(v, key, kind)
            if found:
                return found
    return None


def _slim(results: Dict) -> Dict:
    """``{split or variant: {row: kept fields}}`` or ``{variant: kept fields}``."""
    out = {}
    for k, v in results.items():
        if not isinstance(v, dict):
            continue
        if "per_sample" in v or any(f in v for f in _KEEP[1:]):
            out[k] = {f: v[f] for f in _KEEP if f in v}
        else:
            out[k] = _slim(v)
    return out


def _machine() -> str:
    cpu = ""
    try:
        cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                    if line.startswith("model name")), "")
    except OSError:
        pass
    return f"{platform.machine()}, {cpu or platform.processor() or 'unknown CPU'}"


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def check_name(name: str) -> None:
    """Refuse a result file name that is not letters, digits, '-', '_' and '.' (no path)."""
    if not name.replace("-", "").replace("_", "").replace(".", "").isalnum():
        raise SystemExit(f"--name {name!r}: use letters, digits, '-', '_' and '.' only")


def run_records(run_dir: Path, m: Dict) -> List[Dict]:
    """A run's ``metrics.json`` (``m``) and its seeds' (``seed*/metrics.json``): where its own
    fields (data fingerprint, kernels, label) are recorded."""
    return [m] + [json.loads(f.read_text()) for f in sorted(Path(run_dir).glob("seed*/metrics.json"))]


def first_field(records: List[Dict], key: str, kind: type = str, default=None):
    """The first value of ``key`` found in ``records`` (see :func:`_find`), else ``default``."""
    return next((f for f in (_find(x, key, kind) for x in records) if f), default)


def keep(run_dir: Path, name: str, command: str, commit: Optional[str] = None, world_seed: Optional[int] = None,
         wall_s: Optional[float] = None, notes: str = "") -> Path:
    """Write ``results/evidence/<name>.json.gz`` from the ``--seeds`` run in ``run_dir``;
    ``wall_s`` replaces the run's own where it was made in parts (``notes`` say how)."""
    check_name(name)
    m = json.loads((Path(run_dir) / "metrics.json").read_text())
    if len(m.get("seeds", [])) < 2:
        raise SystemExit(f"{run_dir}: not a --seeds run of two or more seeds")
    registration = not any("rows" in r for r in m["per_seed"].values())  # generalisation seeds carry their table rows
    per_seed = {}
    for s, r in m["per_seed"].items():
        if registration:
            per_seed[s] = {**{k: _slim(r.get(k, {})) for k in ("results", "results_deepi2p")}, "gates": r.get("gates", {})}
        else:
            per_seed[s] = {"rows": [{k: v for k, v in row.items() if not k.startswith("_")} for row in r["rows"]],
                           "results": _slim(r["results"])}
    from tasks.runtime import isa

    # the run's own fingerprint and kernels, as it recorded them (in the seeds' folders for a registration run)
    sources = run_records(run_dir, m)
    fingerprint = first_field(sources, "data_fingerprint", default="unknown")
    cpu = first_field(sources, "cpu", dict)
    record = {"name": name, "kind": "registration" if registration else "generalisation", "command": command, "commit": commit or _commit(),
              "data_fingerprint": fingerprint, "machine": _machine(), "kernels": isa.describe(cpu) if cpu else "unknown",
              "world_seed": m.get("world_seed", world_seed), "seeds": m["seeds"], "ablation": m.get("ablation", False),
              "wall_s": m.get("wall_s") if wall_s is None else float(wall_s), "per_seed": per_seed}
    if notes:
        record["notes"] = notes
    RESULTS.mkdir(parents=True, exist_ok=True)
    dest = RESULTS / f"{name}.json.gz"
    return _write(record, dest)


def _write(record: Dict, dest: Path) -> Path:
    """``record`` to ``dest`` (gzip, mtime 0: the same bytes for the same content), atomically."""
    tmp = dest.with_suffix(".partial")
    with gzip.GzipFile(tmp, "wb", mtime=0) as f:
        f.write(json.dumps(record, sort_keys=True).encode())
    tmp.replace(dest)
    return dest


def supersede(name: str, by: str, rename: str, why: str) -> Path:
    """Keep run ``name`` as ``rename``, marked superseded by run ``by`` (``why``: what changed):
    a rerun on the same world under the same name (new data or settings) then leaves the old
    figures in the results, never in the current table."""
    src, dest = RESULTS / f"{name}.json.gz", RESULTS / f"{rename}.json.gz"
    if not src.exists():
        raise SystemExit(f"{src}: no kept run of that name")
    if dest.exists():
        raise SystemExit(f"{dest}: already kept; choose another --rename")
    rec = load(src)
    rec.update(name=rename, superseded_by=f"{by} ({why})" if why else by)
    _write(rec, dest)
    src.unlink()
    return dest


def load(path: Path) -> Dict:
    with gzip.open(path, "rt") as f:
        return json.load(f)


def experiment_tag(rec: Dict) -> str:
    """The experiment a kept run belongs to: its name without the world suffix (``-w12``)."""
    return re.sub(r"-w\d+$", "", rec["name"])


def statuses(recs: List[Dict]) -> Dict[str, str]:
    """``{name: "current" | "superseded"}``: within one experiment, the run on the newest world is
    current and every older world's is superseded, as is a run marked ``superseded_by`` (the
    file keeps its figures)."""
    newest: Dict[str, int] = {}
    for r in recs:
        if not r.get("superseded_by"):
            tag = experiment_tag(r)
            newest[tag] = max(newest.get(tag, -1), int(r.get("world_seed") or 0))
    return {r["name"]: "current" if not r.get("superseded_by") and int(r.get("world_seed") or 0) == newest.get(experiment_tag(r))
            else "superseded" for r in recs}


def comparisons(rec: Dict) -> Iterator[Dict]:
    """One kept run's comparisons, as its own ``--seeds`` table computes them."""
    per_seed = {int(s): r for s, r in rec["per_seed"].items()}
    if rec["kind"] == "registration":
        from tasks.experiments.registration.seeds import summary_rows

        for p in summary_rows(per_seed, rec.get("ablation", False))["pairs"]:
            yield {"comparison": f"registration, {p['framework']}, {p['split']}: {p['B']} vs {p['A']}", "metric": p["metric"],
                   "trivial reference": "-", "A": p["A mean"], "B": p["B mean"], "difference [95 % CI]": f"{p['B - A']} {p['95 % CI']}", "p": p["p"],
                   "detectable (80 %)": p["detectable (80 %)"], "paper": p["paper"], "block": p["block"], "role": p["role"],
                   "baseline gate (val)": p.get("A gate (val)", "not measured"), "verdict": p["verdict"]}
    else:
        from tasks.experiments.generalisation.seeds import seed_rows

        for r in seed_rows(per_seed):
            if r["verdict"] == "-":
                continue
            ref = r.get("reference")
            yield {"comparison": f"{r['experiment']}, {r['model']} ({r['dataset']}): + EP2T vs baseline", "metric": r["metric"],
                   "trivial reference": ref if isinstance(ref, str) else f"{ref:.4g}", "A": r["baseline"], "B": r["ep2t"], "difference [95 % CI]": f"{r['difference']} {r['95 % CI']}", "p": r["p"],
                   "detectable (80 %)": r["detectable"], "paper": r["paper"], "block": r["block"], "role": r["role"],
                   "baseline gate (val)": r.get("gate", "not measured"), "verdict": r["verdict"]}


def document(paths: Optional[List[Path]] = None) -> str:
    """``docs/results.md``: every kept run's comparisons, recomputed from its per-sample values."""
    paths = sorted(RESULTS.glob("*.json.gz")) if paths is None else paths
    recs = [load(p) for p in paths]
    status = statuses(recs)
    out = ["# Results, recomputed from the kept per-sample values", "",
           "Generated by `python -m tasks report` from `results/evidence/*.json.gz`; do not edit.",
           "Each comparison: B - A on the same test samples over training seeds, its 95 % interval (Banerjee's, over seeds",
           "and test samples, the block of correlated samples read from the data), p (Holm-adjusted over the experiment's",
           "primary metrics, the paper's own; unadjusted for exploratory ones), the effect the run detects with 80 % power",
           "(relative to A), the paper's effect for the same comparison (relative to A) and the verdict. The trivial",
           "reference (zero flow, the mean training frame, chance) says whether the baseline has learned its task at all.", ""]
    for rec in recs:
        rows = list(comparisons(rec))
        out += [f"## {rec['name']} ({status[rec['name']]})", "",
                f"- command: `{rec['command']}`", f"- commit {rec['commit']}, world seed {rec['world_seed']}, training seeds "
                f"{','.join(map(str, rec['seeds']))}, data fingerprint `{rec['data_fingerprint']}`",
                f"- machine: {rec['machine']}; kernels: {rec['kernels']}"]
        out += [f"- how it was made: {rec['notes']}"] if rec.get("notes") else []
        out += [f"- superseded by {rec['superseded_by']}"] if rec.get("superseded_by") else []
        out.append("")
        cols = list(rows[0]) if rows else []
        out += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        out += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
        out.append("")
    if paths and HISTORY.exists():  # earlier sessions' rows, kept as data, never current
        old = json.loads(HISTORY.read_text())
        cols = ["status"] + list(old["rows"][0])
        out += ["## Earlier sessions' table (superseded)", "", f"{old['source']}. {old['notes']}", "",
                "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        out += ["| superseded | " + " | ".join(str(r.get(c, "")) for c in cols[1:]) + " |" for r in old["rows"]] + [""]
    return "\n".join(out)


def glance(paths: Optional[List[Path]] = None) -> str:
    """The README's "results at a glance": every current run's primary comparisons against the
    paper's headline alternative (E-Statistic in registration, the baseline elsewhere), one line each."""
    paths = sorted(RESULTS.glob("*.json.gz")) if paths is None else paths
    recs = [load(p) for p in paths]
    status = statuses(recs)
    lines = ["| run | comparison | metric | B - A [95 % CI] | detectable (80 %) | paper | verdict |", "|" + "---|" * 7]
    for rec in recs:
        if status[rec["name"]] != "current":
            continue
        for r in comparisons(rec):
            headline = rec["kind"] != "registration" or r["comparison"].endswith("vs E-Statistic")
            if r["role"].startswith("primary") and headline:
                lines.append(f"| {rec['name']} | {r['comparison']} | {r['metric']} | {r['difference [95 % CI]']} |"
                             f" {r['detectable (80 %)']} | {r['paper']} | {r['verdict']} |")
    return "\n".join(lines) if len(lines) > 2 else "(no kept run yet)"


def readme_text(readme: str) -> str:
    """``readme`` with its results block replaced by :func:`glance`."""
    start, end = readme.index(_MARKS[0]), readme.index(_MARKS[1])
    return readme[: start + len(_MARKS[0])] + "\n" + glance() + "\n" + readme[end:]


def run(args: argparse.Namespace) -> None:
    if args.action == "supersede":
        print(f"written: {supersede(args.name, args.by, args.rename, args.why)}")
        return
    if args.action == "add":
        dest = keep(Path(args.dir), args.name, args.command, args.commit, args.world_seed, args.wall_s, args.notes)
        print(f"written: {dest} ({dest.stat().st_size / 1024:.0f} kB)")
        return
    text, readme = document(), readme_text(README.read_text())
    if args.check:
        stale = [str(p) for p, want in ((DOC, text), (README, readme)) if not p.exists() or p.read_text() != want]
        if stale:
            raise SystemExit(f"not current: {', '.join(stale)}; run python -m tasks report")
        print(f"{DOC} and {README}'s results are current")
        return
    DOC.parent.mkdir(parents=True, exist_ok=True)
    DOC.write_text(text)
    README.write_text(readme)
    print(text)
    print(f"written: {DOC}, {README} (results at a glance)")


def add_parser(sub) -> None:
    p = sub.add_parser("evidence", help="keep a --seeds run's per-sample values in results/evidence; write docs/results.md from them")
    act = p.add_subparsers(dest="action", required=True)
    a = act.add_parser("add", help="keep a finished --seeds run's per-sample values")
    a.add_argument("dir", help="the run's --out folder (with metrics.json)")
    a.add_argument("--name", required=True, help="the result file's name, e.g. registration-w12")
    a.add_argument("--command", required=True, help="the command that made the run (recorded with it)")
    a.add_argument("--commit", default=None, help="the commit whose code made the run (default: the checkout's HEAD)")
    a.add_argument("--world-seed", type=int, default=None, help="the run's world seed where its metrics.json does not record it")
    a.add_argument("--wall-s", type=float, default=None, help="the run's wall time (s) where it was made in parts (default: its metrics.json's)")
    a.add_argument("--notes", default="", help="how the run was made, where its command alone does not say (e.g. seeds run in two processes)")
    u = act.add_parser("supersede", help="keep a run under another name, marked superseded by a newer one")
    u.add_argument("name", help="the kept run's name")
    u.add_argument("--by", required=True, help="the run that supersedes it")
    u.add_argument("--rename", required=True, help="the name it is kept under (e.g. registration-lcd-w12-v7)")
    u.add_argument("--why", default="", help="what changed (recorded with it)")
    t = act.add_parser("table", help="recompute every kept run's comparisons into docs/results.md")
    t.add_argument("--check", action="store_true", help="only say whether docs/results.md is current")
    p.set_defaults(fn=run)
