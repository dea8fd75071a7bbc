"""The packages each install of the README asks for: the main job's (`.[registration]`) is
enough for `python -m tasks registration`, the full research install includes it, and both
install the releases pinned in ``constraints.txt``, which the library's own ranges admit."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from packaging.requirements import Requirement  # installed with pytest

tomllib = pytest.importorskip("tomllib")  # Python 3.11+

ROOT = Path(__file__).resolve().parents[2]
# distribution name -> the top-level module it installs, where they differ
IMPORT_NAMES = {"scikit-image": "skimage"}


def _project():
    """``pyproject.toml``'s ``[project]`` table."""
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def _extras():
    """Per extra: its requirements' distribution names (``"h5py>=3.7"`` -> ``"h5py"``)."""
    return {extra: {Requirement(r).name for r in reqs} for extra, reqs in _project()["optional-dependencies"].items()}


def _pins():
    """``constraints.txt`` as ``{distribution: version}`` (every line ``name==version``)."""
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, sep, version = line.partition("==")
            assert sep and version, f"constraints.txt: {line!r} is not an exact pin (name==version)"
            pins[name.strip()] = version.strip()
    return pins


def test_the_pins_lie_in_the_librarys_ranges_and_both_commands_use_them():
    pins = _pins()
    assert {"torch", "numpy"} <= set(pins)
    project = _project()
    reqs = [Requirement(r) for r in project["dependencies"] + [r for rs in project["optional-dependencies"].values() for r in rs]]
    for r in reqs:
        if r.name in pins:  # a pin outside a range would make the README's installs unsatisfiable
            assert r.specifier.contains(pins[r.name]), f"constraints.txt pins {r.name}=={pins[r.name]}, outside {r}"
    readme = (ROOT / "README.md").read_text()
    commands = [line for line in readme.splitlines() if line.startswith("python3 -m venv .venv")]
    assert len(commands) == 2 and all("-c constraints.txt" in c for c in commands), commands
    assert commands[1] in (ROOT / ".ci" / "run").read_text()  # CI runs the test command verbatim


def test_the_research_install_holds_the_registration_jobs_packages():
    extras = _extras()
    assert extras["registration"] and extras["registration"] <= extras["experiments"]


# Put first on sys.path (PYTHONPATH), this sitecustomize hides the named top-level modules from
# the path finder, in the process and in every worker it spawns (they inherit the environment):
# `import` raises ModuleNotFoundError and importlib.util.find_spec gives None, as when the
# package is not installed (torch probes optional packages with find_spec).
_BLOCKER = """
from importlib.machinery import PathFinder

BLOCKED = set({blocked!r})
_find_spec = PathFinder.find_spec.__func__


def _hidden(cls, name, path=None, target=None):
    if name.split(".")[0] in BLOCKED:
        return None
    return _find_spec(cls, name, path, target)


PathFinder.find_spec = classmethod(_hidden)
"""

# The main job's path at a tiny size: a world's flights and its E2P caches on two workers,
# LCD's three default rows and DeepI2P's on two row workers, and the report.
_JOB = """
import argparse, importlib, json, sys
from pathlib import Path

tmp = Path(sys.argv[1])
for name in {blocked!r}:
    try:
        importlib.import_module(name)
    except ModuleNotFoundError:
        continue
    raise SystemExit(f"the blocker let {{name}} through")
from tasks.data.cli import build
from tasks.experiments.registration import run
from tasks.synthetic.cli import run_preset

run_preset("e2p", tmp / "raw", seed=0, tiny=True, duration=0.6, workers=2)
build(tmp / "raw", tmp / "cache", {{"train": ["indoor_flying1", "indoor_flying2", "indoor_flying3"], "val": ["indoor_flying5"],
                                   "test": ["indoor_flying4"]}}, fen=400, n_points=64, crop=32, scene_points=128, workers=2)
(tmp / "cfg.json").write_text(json.dumps({{"deepi2p_epochs": 1, "solver_calib": 4, "solver_weights": [1.0, 0.1]}}))
run(argparse.Namespace(profile="quick", data=str(tmp / "cache"), out=str(tmp / "run"), work=str(tmp), reps="gray,estat,ep2t",
                       epochs=1, protocol="strict", seed=0, ablation=False, amp="off", train_seed=None,
                       frameworks="lcd,deepi2p", config=str(tmp / "cfg.json"), workers=2))
"""


def test_the_registration_job_runs_without_the_other_experiments_packages(tmp_path):
    """Every package of ``experiments`` (and ``test``) that ``registration`` does not list is
    made unimportable; the job's path (CLI included) must still run, on its worker processes
    too, and write its table, metrics and figures. (It catches a module-level import: the
    command line once loaded scipy through the recognition experiment's options.)"""
    extras = _extras()
    others = (extras["experiments"] | extras["test"]) - extras["registration"]
    blocked = sorted(IMPORT_NAMES.get(d, d.replace("-", "_")) for d in others)
    assert {"scipy", "skimage", "torchvision"} <= set(blocked)
    (tmp_path / "block").mkdir()
    (tmp_path / "block" / "sitecustomize.py").write_text(_BLOCKER.format(blocked=blocked))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path / "block"), str(ROOT)]))
    # the command line itself: `python -m tasks registration` parses its options with every subcommand registered
    cli = subprocess.run([sys.executable, "-m", "tasks", "registration", "--help"], cwd=ROOT, env=env, capture_output=True, text=True)
    assert cli.returncode == 0 and "--frameworks" in cli.stdout, cli.stderr[-3000:]
    job = subprocess.run([sys.executable, "-c", textwrap.dedent(_JOB.format(blocked=blocked)), str(tmp_path)], cwd=ROOT, env=env,
                         capture_output=True, text=True)
    assert job.returncode == 0, job.stderr[-3000:]
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["workers"] == 2  # the rows ran in spawned workers, which loaded the blocker too
    assert set(metrics["results"]["test"]) >= {"gray", "estat", "ep2t"} and set(metrics["results_deepi2p"]["test"]) >= {"gray", "estat", "ep2t"}
    assert (tmp_path / "run" / "table.md").exists()
    # figures (matplotlib): the flights' and the splits' (a --data run draws no projection figures)
    assert list((tmp_path / "raw").glob("*.png")) and list((tmp_path / "cache").glob("samples_*.png"))
