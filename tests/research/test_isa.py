"""The instruction-set pin (tasks.runtime.isa): who gets pinned, and that an unpinned caller still gets
the pinned data."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tasks.runtime import isa

ROOT = Path(__file__).resolve().parents[2]
needs_pin = pytest.mark.skipif(not isa.pinnable(), reason="not an x86-64 machine with AVX2 and FMA: nothing can be pinned")


def _fresh_env(**extra):
    """This process's environment without the pin's variables (a user's plain shell)."""
    env = {k: v for k, v in os.environ.items() if k not in isa.PINNED_ENV and k not in (isa.OPT_OUT, "EP2T_PINNED_CHILD")}
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(extra)
    return env


def _state(code: str, **extra) -> dict:
    """``isa.state()`` (and ATEN_CPU_CAPABILITY) of a fresh interpreter that runs ``code`` first."""
    out = subprocess.run([sys.executable, "-c", code + "\nimport json, os\nfrom tasks.runtime import isa\n"
                          "print(json.dumps(dict(isa.state(), aten=os.environ.get('ATEN_CPU_CAPABILITY'))))"],
                         env=_fresh_env(**extra), capture_output=True, text=True, check=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


@needs_pin
def test_this_test_process_is_pinned():
    # conftest imports tasks before numpy and torch
    st = isa.state()
    assert st["pinned"] and st["torch_cpu_capability"] == "AVX2", st


@needs_pin
def test_import_tasks_first_pins_numpy_and_torch():
    st = _state("import tasks")
    assert st["pinned"] and st["aten"] == "avx2" and st["torch_cpu_capability"] == "AVX2"
    assert not any("512" in t for t in st["numpy_dispatch"]), st


@needs_pin
def test_too_late_or_opted_out_is_not_pinned_and_says_so():
    late = _state("import numpy, tasks")  # numpy loaded before tasks: its kernels are the machine's
    assert not late["pinned"] and late["aten"] is None
    native = _state("import tasks", EP2T_NATIVE_CPU="1")
    assert not native["pinned"] and native["native_requested"] and native["aten"] is None


@needs_pin
def test_unpinned_caller_gets_the_pinned_data(tmp_path):
    """A caller that loaded numpy first (and even torch's slowest kernels) gets its data from a
    pinned child: the events are bit-identical to this (pinned) process's."""
    from tasks.synthetic.cli import run_preset

    here = run_preset("flow", tmp_path / "here", seed=3, tiny=True)
    code = ("import numpy, torch\nfrom tasks.synthetic.cli import run_preset\n"
            f"run_preset('flow', {str(tmp_path / 'there')!r}, seed=3, tiny=True)")
    subprocess.run([sys.executable, "-c", code], env=_fresh_env(ATEN_CPU_CAPABILITY="default"), check=True, cwd=ROOT,
                   capture_output=True)
    there = json.loads((tmp_path / "there" / "manifest.json").read_text())
    assert here["cpu"]["pinned"] and there["cpu"]["pinned"]
    sha = {n: q["events_sha1"] for n, q in here["sequences"].items()}
    assert sha == {n: q["events_sha1"] for n, q in there["sequences"].items()} and all(q["events"] > 0 for q in here["sequences"].values())


def test_a_failing_child_names_its_command(tmp_path, monkeypatch):
    from tasks.synthetic import cli

    with pytest.raises(RuntimeError, match="pinned child process failed.*synth --preset nonsense"):
        cli._run_in_pinned_child("nonsense", tmp_path, 0, True, None, 0)


def test_no_pin_where_the_kernels_cannot_run(monkeypatch):
    """ARM (or x86 without AVX2/FMA): nothing is set, so numpy and torch keep their own kernels."""
    monkeypatch.setattr(isa.platform, "machine", lambda: "arm64")
    assert not isa.pinnable()
    monkeypatch.setattr(isa.platform, "machine", lambda: "x86_64")
    monkeypatch.setattr(isa, "cpu_flags", lambda: {"sse4_2", "avx"})
    assert not isa.pinnable()
    monkeypatch.setattr(isa, "cpu_flags", lambda: {"avx2", "fma", "avx512f"})
    assert isa.pinnable()
    # numpy and torch are loaded in this process: too late to pin, and os.environ is left alone
    monkeypatch.delenv("ATEN_CPU_CAPABILITY", raising=False)
    assert not isa.pin_process() and "ATEN_CPU_CAPABILITY" not in os.environ
