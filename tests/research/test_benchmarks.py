"""The benchmark scripts stay runnable: the GPU script's CPU-checkable parts."""
from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message of a machine without CUDA")
def test_gpu_benchmark_without_cuda_says_so_and_exits_0():
    r = subprocess.run([sys.executable, "-m", "tasks.benchmark", "gpu"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "no CUDA device here" in r.stdout and "nothing was measured" in r.stdout


def test_gpu_benchmark_models_take_a_bf16_step_on_cpu():
    """Every experiment model the GPU script builds runs one autocast train step (here on CPU)."""
    from tasks.experiments.autocast import experiment_models

    models = experiment_models(torch.device("cpu"))
    assert len(models) == 7
    for name, fwd in models.items():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            loss = fwd()
        loss.backward()
        assert torch.isfinite(loss.detach()), name


def test_speeds_benchmark_prints_drawn_and_timed_spread(tmp_path):
    """``benchmark speeds`` runs on the tiny camera and its timed paths spread less than the drawn ones."""
    import json

    from tasks.synthetic.cli import sequence_plan

    out = tmp_path / "speeds.json"
    r = subprocess.run([sys.executable, "-m", "tasks.benchmark", "speeds", "--seeds", "11", "--presets", "flow", "--tiny",
                        "--duration", "0.5", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "fastest/slowest drawn" in r.stdout and "timed fastest/slowest" in r.stdout
    rows = json.loads(out.read_text())["sequences"]
    assert [q["sequence"] for q in rows] == [n for n, _, _ in sequence_plan("flow", 11)]
    drawn = [q["drawn px/frame"] for q in rows]
    timed = [q["timed px/frame"] for q in rows]
    assert max(timed) / min(timed) < max(drawn) / min(drawn) and all(abs(t / rows[0]["target"] - 1) <= 0.15 for t in timed)


def test_synth_benchmark_render_ab_compares_the_culled_render_with_the_plain_one(capsys):
    """The render A/B of ``benchmark synth`` times the reference and both speed-ups and finds
    their outputs equal."""
    from tasks.benchmarks.synth import render_ab
    from tasks.synthetic.geometry import Pinhole

    rows = render_ab(Pinhole(80, 60, 55.0, 55.0, 40.0, 30.0), n_poses=2, rounds=1)
    assert len(rows) == 1 and rows[0]["bit-identical"] == "yes"
    assert float(rows[0]["plain / culled"]) > 0 and float(rows[0]["plain / culled + fast"]) > 0
    from tasks.synthetic.cli import sequence_plan

    flights = len(sequence_plan("e2p", 0))  # two poses of each flight
    assert f"render A/B: {2 * flights} poses of world 0's {flights} flights" in capsys.readouterr().out


GLIBC = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"


@pytest.mark.skipif(not GLIBC, reason="glibc's malloc settings")
def test_synth_benchmark_malloc_ab_renders_the_same_bits_with_fewer_page_faults(capsys):
    """The malloc A/B runs each side in a child process: glibc's defaults and freed memory kept
    render the same bits; kept, the timed renders fault in (almost) no fresh pages."""
    from tasks.benchmarks.synth import malloc_ab

    rows = malloc_ab(n_poses=1, rounds=1)
    assert len(rows) == 1 and rows[0]["bit-identical"] == "yes"
    before, after = (float(x) for x in rows[0]["page faults / pose"].split(" -> "))
    assert after < 0.1 * before and "malloc A/B" in capsys.readouterr().out


@pytest.mark.skipif(not GLIBC, reason="glibc's malloc settings")
def test_keep_freed_memory_is_applied_once_and_can_be_declined():
    """``tasks.runtime.malloc.keep_freed_memory`` sets glibc's thresholds in the project's processes
    (``python -m tasks`` calls it) and leaves them at glibc's defaults with
    ``EP2T_MALLOC_DEFAULTS=1``."""
    code = "from tasks.runtime.malloc import keep_freed_memory as k; print(k(), k())"
    here = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=dict(os.environ, EP2T_MALLOC_DEFAULTS="0"))
    off = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=dict(os.environ, EP2T_MALLOC_DEFAULTS="1"))
    assert here.returncode == 0 and off.returncode == 0, here.stderr + off.stderr
    assert here.stdout.split() == ["True", "True"] and off.stdout.split() == ["False", "False"]


def test_synth_benchmark_build_ab_builds_the_same_caches_in_process_and_on_a_pool(tmp_path, capsys):
    """``benchmark synth --build``: a tiny world's E2P caches built in process and on a warm
    two-worker pool; both timed, the same SHA-1 (a real comparison: another seed differs)."""
    from tasks.benchmarks.synth import build_ab, cache_sha1
    from tasks.data.cli import build
    from tasks.synthetic.cli import run_preset
    from tasks.experiments.worlds import SPLITS

    run_preset("e2p", tmp_path / "raw", seed=2, tiny=True)
    kw = dict(fen=300, n_points=32, crop=32, train_stride=150, refractory=1e-3, scene_points=8)
    rows = build_ab(tmp_path / "raw", rounds=1, build_kw=kw)
    assert len(rows) == 1 and rows[0]["same caches (SHA-1)"] == "yes" and float(rows[0]["ratio"]) > 0
    assert "E2P build A/B" in capsys.readouterr().out
    build(tmp_path / "raw", tmp_path / "a", SPLITS, seed=0, **kw)
    build(tmp_path / "raw", tmp_path / "b", SPLITS, seed=1, **kw)  # other crops and points
    assert cache_sha1(tmp_path / "a") != cache_sha1(tmp_path / "b") and len(cache_sha1(tmp_path / "a")) == 40


def test_gpu_benchmark_dry_run_runs_every_line_on_the_cpu(tmp_path):
    """``benchmark gpu --dry-run``: the GPU script's whole path (EP2T eager and compiled, every
    experiment model) on the CPU at a tiny size, written as a JSON result file."""
    import json

    out = tmp_path / "gpu.json"
    r = subprocess.run([sys.executable, "-m", "tasks.benchmark", "gpu", "--dry-run", "--repeats", "1", "--json", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    rec = json.loads(out.read_text())
    assert rec["command"] == "python -m tasks.benchmark gpu --dry-run" and rec["device"].startswith("CPU (dry run")
    whats = [row["what"] for row in rec["rows"]]
    for w in ("EP2T inference, eager", "EP2T train step, eager", "EP2T inference, compiled", "EP2T train step, compiled"):
        assert any(x.startswith(w) for x in whats), w
    assert sum("bf16 train step" in w for w in whats) == 7
    assert all(row["result"].startswith("ok") for row in rec["rows"]), rec["rows"]


def test_compile_benchmark_writes_a_result_file(tmp_path):
    """``benchmark ep2t --compile`` at the tiny preset, B = 1 and 2, with the dense reference at
    B = 1: eager, compiled and dense in a process each, a result file with the library's digest."""
    import json

    from tasks.benchmarks.results import ep2t_digest

    out = tmp_path / "compile.json"
    r = subprocess.run([sys.executable, "-m", "tasks.benchmark", "ep2t", "--compile", "--presets", "tiny", "--modes", "inference",
                        "--batches", "1", "2", "--dense", "--repeats", "1", "--dense-repeats", "1", "--json", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    rec = json.loads(out.read_text())
    assert rec["command"].startswith("python -m tasks.benchmark ep2t --compile --presets tiny ")
    assert rec["ep2t_digest"] == ep2t_digest() and [row["B"] for row in rec["rows"]] == [1, 2]
    one, two = rec["rows"]
    assert one["mode"] == "inference" and float(one["compiled s"]) > 0 and float(one["eager s"]) > 0
    assert float(one["dense s"]) > 0 and set(one["raw"]) == {"eager", "compiled", "dense"}
    assert two["dense s"] == "-" and set(two["raw"]) == {"eager", "compiled"}


def test_parts_benchmark_prints_floors_and_writes_a_result_file(tmp_path):
    """``benchmark ep2t --parts`` at a tiny size: every part timed in both modes, a FLOP floor
    for the matmul parts and none for the searches, the whole model's row last."""
    import json

    out = tmp_path / "parts.json"
    r = subprocess.run([sys.executable, "-m", "tasks.benchmark", "ep2t", "--parts", "--centres", "4", "4", "2", "--k", "8",
                        "--points", "512", "--repeats", "1", "--json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    rec = json.loads(out.read_text())
    assert rec["command"].startswith("python -m tasks.benchmark ep2t --parts ")
    rows = {row["part"]: row for row in rec["rows"]}
    assert list(rows)[-1] == "whole model (one call)" and len(rows) == 7
    assert rows["LA kNN (3 metrics)"]["floor ms"] == "-" and float(rows["STA (5 attentions)"]["train floor ms"]) >= 0
    for row in rows.values():
        assert float(row["inference ms"]) > 0 and float(row["train ms"]) > 0
