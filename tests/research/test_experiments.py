"""The generalisation experiments end to end on tiny synthetic data in the real file formats
(MVSEC HDF5, ECD txt/PNG, N-Caltech101 .bin, N-Cars .dat), the training engine's exact
resume after a real SIGKILL, checkpoint damage, and DDP with two gloo processes."""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Dict

import pytest
import torch

from tasks.__main__ import main as tasks_main
from tasks.core.engine import CheckpointError, load_checkpoint

ROOT = Path(__file__).resolve().parents[2]


def _run(argv, work, out):
    tasks_main(argv + ["--preset", "tiny", "--work", str(work), "--out", str(out)])
    return json.loads((out / "metrics.json").read_text())


@pytest.mark.parametrize("model", ["evflownet", "cgan"])
def test_flow_experiment(work, tmp_path, model):
    m = _run(["flow", "train", "--model", model], work, tmp_path / "f")
    metrics = {(r["experiment"], r["metric"]) for r in m["rows"]}
    assert metrics == {("flow dt=1", "AEE (px)"), ("flow dt=1", "outliers % (EE > 3 px)"), ("flow dt=4", "AEE (px)"), ("flow dt=4", "outliers % (EE > 3 px)")}
    for r in m["rows"]:
        assert all(isinstance(r[k], float) and r[k] == r[k] for k in ("reference", "baseline", "ep2t"))
    for v in ("baseline", "ep2t"):
        assert (tmp_path / "f" / v / "flow_dt1.png").stat().st_size > 5000
        assert (tmp_path / "f" / v / "last.ckpt").exists()
        assert (tmp_path / "f" / v / "best.pt").exists() and m["results"][v]["selection_split"] == "val"  # selected on flow_val
        # each epoch's validation row keeps each dt's AEE beside the score, their mean
        rows = [json.loads(line) for line in (tmp_path / "f" / v / "log.jsonl").read_text().splitlines()]
        val = [r for r in rows if "val_AEE" in r]
        assert val and all(r["val_AEE"] == pytest.approx((r["val_dt1_AEE"] + r["val_dt4_AEE"]) / 2) for r in val)
    assert m["results"]["ep2t"]["parameters"]["net"] > m["results"]["baseline"]["parameters"]["net"]
    # eval reloads the weights and reproduces the numbers
    m2 = _run(["flow", "eval", "--model", model], work, tmp_path / "f")
    assert m2["rows"] == m["rows"]


def test_generalisation_runner_writes_one_table(work, tmp_path, capsys):
    """``python -m tasks generalisation``: all six (baseline, + EP2T) pairs, one combined table."""
    tasks_main(["generalisation", "--preset", "tiny", "--work", str(work), "--out", str(tmp_path / "g")])
    table = (tmp_path / "g" / "table.md").read_text()
    for exp, model, dataset in (("flow dt=1", "evflownet", "synthetic"), ("flow dt=4", "cgan", "synthetic"),
                                ("reconstruction test", "cgan", "synthetic"), ("reconstruction test", "bteb", "synthetic"),
                                ("recognition", "est", "ncaltech101"), ("recognition", "est", "ncars")):
        assert any(line.startswith(f"| {exp}") and f"| {dataset} | {model} |" in line for line in table.splitlines()), (exp, model)
    assert table.count("| synthetic |") + table.count("| ncaltech101 |") + table.count("| ncars |") >= 6
    assert "wall time per experiment" in table and "all generalisation experiments" in capsys.readouterr().out


def test_generalisation_suite_records_interrupted_parts_and_sums_them(tmp_path, monkeypatch):
    """An interrupted suite records the interrupted experiment's seconds; the rerun that
    finishes it reports the sum of both parts (and 2 parts), a clean one 1 part."""
    from tasks.experiments.generalisation import suite

    calls = []

    def fake(run, a, exp):
        calls.append((exp, a.model, a.dataset))
        if len(calls) == 2:  # the second experiment of the first invocation
            raise KeyboardInterrupt
        return {"rows": []}

    monkeypatch.setattr(suite, "run_seeds", fake)
    args = argparse.Namespace(preset="tiny", seed=0, seeds="0,1", world_seed=0, work=tmp_path / "w", out=str(tmp_path / "g"))
    with pytest.raises(KeyboardInterrupt):
        suite.run_all(args)
    parts = json.loads((tmp_path / "g" / "wall.json").read_text())
    assert [len(v) for v in parts.values()] == [1, 1] and [p[0]["finished"] for p in parts.values()] == [True, False]
    suite.run_all(args)
    log = suite.WallLog(tmp_path / "g")
    key = next(k for k in log.parts if k.startswith("flow/cgan/"))
    assert [p["finished"] for p in log.parts[key]] == [False, True]
    assert log.cost(key) == (pytest.approx(sum(p["s"] for p in log.parts[key])), 2)
    table = (tmp_path / "g" / "table.md").read_text()
    assert "| flow | cgan | synthetic |" in table and " | 2 | " in table.split("| flow | cgan | synthetic |")[1].splitlines()[0]
    # a third invocation of a finished experiment does not add to what the result cost
    first = log.cost(key)
    suite.run_all(args)
    assert suite.WallLog(tmp_path / "g").cost(key) == first


def test_generalisation_suite_runs_the_named_pairs_in_its_order(tmp_path, monkeypatch):
    """``--pairs`` runs only the named pairs, in the suite's order whatever the order given;
    an unknown name stops before anything runs, listing the known ones."""
    from tasks.experiments.generalisation import suite

    calls = []
    monkeypatch.setattr(suite, "run_seeds", lambda run, a, exp: calls.append((exp, a.model, a.dataset)) or {"rows": []})
    args = argparse.Namespace(preset="tiny", seed=0, seeds=None, world_seed=0, work=tmp_path / "w", out=str(tmp_path / "g"),
                              pairs="recognition/ncars,flow/cgan")
    suite.run_all(args)
    assert calls == [("flow", "cgan", "synthetic"), ("recognition", "est", "ncars")]
    # a subset's table has its own name: the six-pair table.md is never overwritten with fewer rows
    assert not (tmp_path / "g" / "table.md").exists()
    assert "pairs flow/cgan,recognition/ncars" in (tmp_path / "g" / "table.flow-cgan+recognition-ncars.md").read_text()
    (tmp_path / "g" / "table.md").write_text("six pairs")
    args.pairs = "recognition/ncars"
    suite.run_all(args)
    assert (tmp_path / "g" / "table.md").read_text() == "six pairs"
    assert (tmp_path / "g" / "table.recognition-ncars.md").exists()
    calls.clear()
    args.pairs = ",".join(suite.pair_name(q) for q in reversed(suite.PAIRS))  # all six named: the whole suite's table
    suite.run_all(args)
    assert len(calls) == 6 and (tmp_path / "g" / "table.md").read_text() != "six pairs"
    assert [suite.pair_name(q) for q in suite.select_pairs(None)] == [suite.pair_name(q) for q in suite.PAIRS]
    calls.clear()
    args.pairs = "flow/cgan,flow/unet"
    with pytest.raises(SystemExit, match=r"unknown \['flow/unet'\].*flow/evflownet"):
        suite.run_all(args)
    assert calls == []


@pytest.mark.parametrize("model", ["cgan", "bteb"])
def test_reconstruction_experiment(work, tmp_path, model):
    m = _run(["reconstruction", "train", "--model", model], work, tmp_path / "r")
    rows = {(r["experiment"], r["metric"]): r for r in m["rows"]}
    for split in ("test", "test_challenging"):
        for metric in ("MSE", "SSIM"):
            # BTEB is evaluated after a per-frame affine fit (its output has no absolute scale), labelled so
            r = rows[(f"reconstruction {split}", metric if model == "cgan" else f"{metric} (affine-fitted)")]
            assert all(isinstance(r[k], float) for k in ("reference", "baseline", "ep2t"))
        assert "unavailable" in str(rows[(f"reconstruction {split}", "LPIPS")]["baseline"]) or isinstance(rows[(f"reconstruction {split}", "LPIPS")]["baseline"], float)
    assert (tmp_path / "r" / "ep2t" / "recon_test.png").stat().st_size > 5000
    assert m["results"]["ep2t"]["selection_split"] == "val" and m["results"]["ep2t"]["selected"]["metric"] == "MSE"
    if model == "bteb":
        # the flow network (no EP2T in it) is trained once and shared by both variants
        assert (tmp_path / "r" / "flow.ckpt").exists() and (tmp_path / "r" / "ep2t" / "recon.ckpt").exists()
        assert not (tmp_path / "r" / "ep2t" / "flow.ckpt").exists()
        train = m["train"]
        assert train["baseline/flow"]["steps_this_run"] > 0 and train["ep2t/flow"]["steps_this_run"] == 0
        # the collapse probe reads the run's flow network and training windows only
        tasks_main(["bteb-probe", str(tmp_path / "r"), "--windows", "4"])
        probe = json.loads((tmp_path / "r" / "bteb_probe.json").read_text())
        assert probe["split"] == "train" and probe["windows"] == 4 and probe["flow_px_per_interval"] >= 0
        for r in probe["losses"].values():
            assert r["constant"] > 0 and r["best_frame"] > 0 and 0 <= r["frame_wins_batches"] <= r["batches"]
        with pytest.raises(SystemExit, match="--windows 0: probe at least one"):
            tasks_main(["bteb-probe", str(tmp_path / "r"), "--windows", "0"])
    else:
        with pytest.raises(SystemExit, match="a 'cgan' run"):
            tasks_main(["bteb-probe", str(tmp_path / "r")])



def test_lpips_is_unavailable_without_weights(tmp_path, monkeypatch):
    from tasks.eval.lpips_metric import make_lpips

    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    fn, why = make_lpips(None)
    assert fn is None and "no ImageNet AlexNet weights" in why and "random backbone" in why
    fn, why = make_lpips(tmp_path / "nope.pth")
    assert fn is None and "not found" in why


def test_lpips_loads_a_local_alexnet_file(tmp_path, monkeypatch):
    """With a local torchvision AlexNet state dict LPIPS is built with no download attempted
    (the file's keys are mapped onto lpips' backbone, which would fail on a wrong file);
    identical images score 0, different ones more."""
    import torchvision

    from tasks.eval import lpips_metric

    sd = torchvision.models.alexnet(weights=None).state_dict()
    torch.save(sd, tmp_path / "alexnet-owt-local.pth")
    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", lambda *a, **k: pytest.fail("LPIPS tried to download"))
    import socket

    monkeypatch.setattr(socket.socket, "connect", lambda *a, **k: pytest.fail("LPIPS opened a network connection"))
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "empty_hub"))
    fn, why = lpips_metric.make_lpips(tmp_path / "alexnet-owt-local.pth")
    assert fn is not None, why
    x, y = torch.rand(2, 1, 32, 32), torch.rand(2, 1, 32, 32)
    assert torch.equal(fn(x, x), torch.zeros(2)) and (fn(x, y) > 0).all()
    # the torch hub cache is searched too
    (tmp_path / "hub" / "checkpoints").mkdir(parents=True)
    torch.save(sd, tmp_path / "hub" / "checkpoints" / "alexnet-owt-7be5be79.pth")
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    assert lpips_metric.find_alexnet_weights()[0].name == "alexnet-owt-7be5be79.pth"


@pytest.mark.parametrize("dataset", ["ncaltech101", "ncars"])
def test_recognition_experiment(work, tmp_path, dataset):
    m = _run(["recognition", "train", "--dataset", dataset], work, tmp_path / "c")
    (row,) = m["rows"]
    assert row["metric"] == "top-1 accuracy" and 0 <= row["baseline"] <= 1 and 0 <= row["ep2t"] <= 1
    assert (tmp_path / "c" / "ep2t" / "confusion.png").exists()
    assert (tmp_path / "c" / "baseline" / "best.pt").exists()  # selected on validation
    stored = json.loads((tmp_path / "c" / "baseline" / "metrics.json").read_text())
    assert stored["selection_split"] == "val" and stored["selected"]["metric"] == "accuracy" and stored["selected"]["split"] == "val"
    # ties of the validation accuracy are broken by the validation loss: the kept epoch has the
    # lowest loss among the epochs with the best accuracy (read back from the training log)
    assert stored["selected"]["tie_metric"] == "loss" and "ties: lower val loss" in stored["run_key"]["selection"]
    epochs = [r for r in map(json.loads, (tmp_path / "c" / "baseline" / "log.jsonl").read_text().splitlines()) if "val_accuracy" in r]
    top = max(r["val_accuracy"] for r in epochs)
    assert stored["selected"]["value"] == top
    assert stored["selected"]["tie_value"] == min(r["val_loss"] for r in epochs if r["val_accuracy"] == top)


def test_config_file_and_errors(work, tmp_path):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"crop": 16, "no_such_key": 1}))
    with pytest.raises(SystemExit, match="unknown keys"):
        _run(["flow", "train", "--no-ep2t", "--config", str(cfg)], work, tmp_path / "x")
    cfg.write_text(json.dumps({"crop": 64, "max_steps": 1}))
    with pytest.raises(ValueError, match="larger than"):
        _run(["flow", "train", "--no-ep2t", "--config", str(cfg)], work, tmp_path / "x")
    with pytest.raises(SystemExit, match="no checkpoint"):
        _run(["recognition", "eval", "--no-ep2t"], work, tmp_path / "y")


def test_truncated_checkpoint_is_reported(work, tmp_path):
    out = tmp_path / "t"
    _run(["flow", "train", "--model", "evflownet", "--no-ep2t"], work, out)
    ck = out / "baseline" / "last.ckpt"
    data = ck.read_bytes()
    ck.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(ck)
    with pytest.raises(SystemExit, match="truncated or corrupt"):
        _run(["flow", "train", "--model", "evflownet", "--no-ep2t"], work, out)


def _cmd(work, out, *extra):
    return [sys.executable, "-m", "tasks", "flow", "train", "--model", "cgan", "--no-ep2t", "--preset", "tiny", "--epochs", "2",
            "--batch", "2", "--work", str(work), "--out", str(out), *extra]


def _weights(path: Path):
    return load_checkpoint(path)["models"]


def _timeless(path: Path) -> Dict:
    """A variant's metrics.json without its timings (the one thing a resume may change)."""
    def strip(d):
        if isinstance(d, dict):
            return {k: strip(v) for k, v in d.items() if not (k.endswith("wall_s") or k.startswith("ms_per"))}
        return d

    return strip(json.loads(path.read_text()))


@pytest.fixture(scope="module")
def uninterrupted(work, tmp_path_factory):
    out = tmp_path_factory.mktemp("uninterrupted")
    cfg = out / "cfg.json"
    cfg.write_text(json.dumps({"max_steps": 5}))
    subprocess.run(_cmd(work, out / "run", "--config", str(cfg)), check=True, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                   cwd=ROOT, capture_output=True)
    return out / "run", cfg


@pytest.mark.parametrize("kill_at", ["step:1:2", "log:0:0", "ckpt:0:0"], ids=["mid-epoch", "between-log-and-checkpoint", "after-checkpoint"])
def test_sigkill_and_resume_is_byte_identical(work, tmp_path, uninterrupted, kill_at):
    """SIGKILL a training subprocess at one of three points (mid-epoch, two steps after its last
    checkpoint; after an epoch's log row but before its checkpoint; right after a checkpoint),
    rerun the same command: weights, log.jsonl and the metrics equal an uninterrupted run's."""
    ref, cfg = uninterrupted
    out = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=str(ROOT), EP2T_ENGINE_KILL_AT=kill_at)
    proc = subprocess.run(_cmd(work, out, "--config", str(cfg), "--ckpt-every", "2"), env=env, cwd=ROOT, capture_output=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-1000:]
    state = load_checkpoint(out / "baseline" / "last.ckpt")
    if kill_at.startswith("step"):
        assert (state["epoch"], state["step"]) == (1, 2)   # the interrupted epoch's third step must be redone
        assert state["partial_sums"]["steps"] == 2
    else:
        assert (state["epoch"], state["step"]) == ((0, 4) if kill_at.startswith("log") else (1, 0))
    env.pop("EP2T_ENGINE_KILL_AT")
    subprocess.run(_cmd(work, out, "--config", str(cfg)), check=True, env=env, cwd=ROOT, capture_output=True)
    a, b = _weights(ref / "baseline" / "last.ckpt"), _weights(out / "baseline" / "last.ckpt")
    for net in a:
        for k in a[net]:
            assert torch.equal(a[net][k], b[net][k]), f"{net}.{k} differs after resume"
    assert (out / "baseline" / "log.jsonl").read_bytes() == (ref / "baseline" / "log.jsonl").read_bytes()
    assert len((ref / "baseline" / "log.jsonl").read_text().splitlines()) == 2
    assert _timeless(out / "baseline" / "metrics.json") == _timeless(ref / "baseline" / "metrics.json")


def test_resume_refuses_other_engine_options(work, tmp_path, uninterrupted):
    ref, cfg = uninterrupted
    out = tmp_path / "run"
    shutil.copytree(ref, out)
    ck = out / "baseline" / "last.ckpt"
    state = load_checkpoint(ck)
    state["epoch"] = 1  # pretend the run stopped after one epoch
    torch.save(state, ck)
    # --amp changes the numerics but not the task's configuration: the engine's own check refuses it
    r = subprocess.run(_cmd(work, out, "--config", str(cfg), "--amp", "bf16"), env=dict(os.environ, PYTHONPATH=str(ROOT)),
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode != 0 and "other engine options" in r.stderr and "'amp': ('off', 'bf16')" in r.stderr, r.stderr[-800:]


def test_checkpoint_with_a_flipped_byte_is_refused(tmp_path):
    from tasks.core.engine import save_atomic

    ck = tmp_path / "c.ckpt"
    save_atomic({"format": "ep2t-train-v1", "models": {"w": torch.arange(4096, dtype=torch.float32)}}, ck)
    raw = bytearray(ck.read_bytes())
    blob = torch.arange(4096, dtype=torch.float32).numpy().tobytes()
    i = bytes(raw).index(blob[4000:4016]) + 5   # a byte inside the weight's stored data
    raw[i] ^= 0x01
    ck.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="CRC mismatch"):
        load_checkpoint(ck)


def test_ddp_two_gloo_processes(work, tmp_path):
    """torchrun with 2 CPU processes: both ranks end with identical weights, equal (to float
    rounding of the gradient all-reduce) to a single process with the same global batch.
    BatchNorm is off here: with it each rank normalises its local half-batch (SyncBatchNorm
    needs CUDA), which changes the gradients by design."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"max_steps": 3, "norm": False}))
    args = ["flow", "train", "--model", "evflownet", "--no-ep2t", "--preset", "tiny", "--batch", "4", "--work", str(work), "--config", str(cfg)]
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "tasks", *args,
                    "--out", str(tmp_path / "ddp")], check=True, env={**env, "TASKS_RANK_WEIGHTS_DIR": str(tmp_path / "ranks")},
                   cwd=ROOT, capture_output=True, timeout=300)
    subprocess.run([sys.executable, "-m", "tasks", *args, "--out", str(tmp_path / "single")],
                   check=True, env={**env, "TASKS_RANK_WEIGHTS_DIR": str(tmp_path / "one")}, cwd=ROOT, capture_output=True, timeout=300)
    r0 = torch.load(tmp_path / "ranks" / "rank0.pt", weights_only=True)["net"]
    r1 = torch.load(tmp_path / "ranks" / "rank1.pt", weights_only=True)["net"]
    single = torch.load(tmp_path / "one" / "rank0.pt", weights_only=True)["net"]
    for k in r0:
        assert torch.equal(r0[k], r1[k]), f"ranks differ in {k}"
    from tasks.experiments.generalisation.flow import FlowConfig, build_model

    torch.manual_seed(0)
    init = build_model("evflownet", dataclasses.replace(FlowConfig.preset("tiny"), norm=False), False)["net"].state_dict()
    keys = [k for k in r0 if r0[k].is_floating_point() and "running" not in k]

    def dist(a, b):
        return sum(float((a[k].float() - b[k].float()).norm() ** 2) for k in keys) ** 0.5

    # training moved the weights, and DDP ended much nearer the single-process weights than that
    assert dist(single, init) > 0
    assert dist(r0, single) < 1e-3 * dist(single, init), (dist(r0, single), dist(single, init))
    m = json.loads((tmp_path / "ddp" / "metrics.json").read_text())
    assert m["rows"]


def test_affine_align_fits_offset_and_scale():
    import numpy as np

    from tasks.eval.metrics import affine_align

    rng = np.random.default_rng(0)
    t = rng.uniform(0.2, 0.8, (16, 16)).astype(np.float32)
    np.testing.assert_allclose(affine_align(3.0 * t + 7.0, t), t, atol=1e-5)  # any a > 0, b is undone
    # an inverted image is not the frame up to scale (polarity fixes the sign): the best a >= 0 is 0
    np.testing.assert_allclose(affine_align(-3.0 * t + 7.0, t), np.full_like(t, t.mean()), atol=1e-5)
    flat = affine_align(np.zeros_like(t), t)  # no structure: the best constant, the frame's mean
    np.testing.assert_allclose(flat, np.full_like(t, t.mean()), atol=1e-5)


def test_a_stored_variant_with_other_options_is_never_merged(work, tmp_path, capsys):
    """A variant stored by an earlier run in the same folder is shown beside this run's only when
    its experiment, data, seed and config equal this run's; otherwise it is dropped, naming why."""
    from tasks.experiments.generalisation.runner import merge_results

    out = tmp_path / "f"
    _run(["flow", "train", "--model", "evflownet", "--no-ep2t"], work, out)
    same = _run(["flow", "train", "--model", "evflownet", "--ep2t"], work, out)
    assert set(same["results"]) == {"baseline", "ep2t"}  # same options: the pair is shown
    capsys.readouterr()
    shutil.rmtree(out / "ep2t")  # its checkpoint is for other options (the engine refuses to resume it): retrain it
    other = _run(["flow", "train", "--model", "evflownet", "--ep2t", "--seed", "1", "--epochs", "2"], work, out)
    assert set(other["results"]) == {"ep2t"}  # the seed-0 baseline is not put beside a seed-1 EP2T run
    assert all("baseline" not in r for r in other["rows"])  # its column is empty
    printed = capsys.readouterr().out
    assert "stored 'baseline' results are not shown" in printed and "seed: stored 0 vs now 1" in printed and "epochs=" in printed
    key = {"seed": 0, "cfg": {"epochs": 1}}
    kept = merge_results({"a": {"run_key": key}, "b": {"run_key": dict(key, seed=2)}, "c": {}}, {}, key, log=lambda m: None)
    assert set(kept) == {"a"}


def test_results_and_checkpoints_from_other_data_are_never_reused(work, tmp_path, capsys):
    """The data fingerprint is part of the run key and of every checkpoint's config: after the
    data change (here one sequence's recorded events digest, as a regenerated or differently
    built world would), the stored baseline is not shown beside a new EP2T run, and its
    checkpoint is refused rather than resumed."""
    from tasks.data.fingerprint import data_fingerprint

    src = next(work.glob("flow_tiny_seed0_v*"))
    w2 = tmp_path / "w"
    shutil.copytree(src, w2 / src.name)
    out = tmp_path / "f"
    base = _run(["flow", "train", "--model", "evflownet", "--no-ep2t"], w2, out)
    before = data_fingerprint(w2 / src.name)
    assert before and base["results"]["baseline"]["run_key"]["data_fingerprint"] == before
    assert f"data fingerprint {before}" in capsys.readouterr().out
    manifest = w2 / src.name / "manifest.json"
    m = json.loads(manifest.read_text())
    m["sequences"]["flow_train"]["events_sha1"] = "0" * 16
    manifest.write_text(json.dumps(m))
    after = data_fingerprint(w2 / src.name)
    assert after != before
    other = _run(["flow", "train", "--model", "evflownet", "--ep2t"], w2, out)
    assert set(other["results"]) == {"ep2t"}
    assert f"data_fingerprint: stored {before!r} vs now {after!r}" in capsys.readouterr().out
    with pytest.raises(SystemExit, match=f"another configuration \\(data_fingerprint: checkpoint '{before}' vs now '{after}'\\)"):
        _run(["flow", "train", "--model", "evflownet", "--no-ep2t"], w2, out)


def test_real_data_is_fingerprinted_by_the_bytes_of_the_files_read(work, tmp_path, capsys):
    """Real data has no manifest: the fingerprint is the SHA-1 of the files the run reads (for
    MVSEC the named sequences' data and ground-truth HDF5 and the calibration), named relative
    to ``--data``. It survives a copy to another folder and ignores files the run does not read;
    one changed byte of a ground-truth file changes it, and the checkpoint is then refused."""
    import argparse

    from tasks.experiments.generalisation.flow import mvsec_files
    from tasks.data.fingerprint import data_fingerprint

    src = next(work.glob("flow_tiny_seed0_v*"))
    real = tmp_path / "mvsec"
    real.mkdir()
    for f in src.iterdir():  # the MVSEC files only: no generator manifest
        if f.name.endswith(".hdf5") or f.name.endswith(".yaml"):
            shutil.copy(f, real / f.name)
    seqs = dict(train_seqs="flow_train", val_seqs="flow_val", test_seqs="flow_test")
    argv = ["flow", "train", "--model", "evflownet", "--no-ep2t", "--dataset", "mvsec", "--data", str(real),
            "--train-seqs", "flow_train", "--val-seqs", "flow_val", "--test-seqs", "flow_test"]
    m = _run(argv, work, tmp_path / "f")
    files = mvsec_files(argparse.Namespace(data=real, **seqs))
    assert [f.name for f in files] == [f"flow_{s}_{k}.hdf5" for s in ("train", "val", "test") for k in ("data", "gt")] + ["camchain-imucam-flow.yaml"]
    fp = data_fingerprint(real, files)
    assert fp and m["results"]["baseline"]["run_key"]["data_fingerprint"] == fp
    assert f"data fingerprint {fp}" in capsys.readouterr().out
    (real / "notes.txt").write_text("not read by the run")
    assert data_fingerprint(real, files) == fp and data_fingerprint(real) != fp  # the whole folder counts the note
    moved = tmp_path / "elsewhere"
    shutil.copytree(real, moved)
    assert data_fingerprint(moved, mvsec_files(argparse.Namespace(data=moved, **seqs))) == fp
    gt = real / "flow_test_gt.hdf5"
    raw = bytearray(gt.read_bytes())
    raw[len(raw) // 2] ^= 1
    gt.write_bytes(bytes(raw))
    after = data_fingerprint(real, files)
    assert after != fp
    with pytest.raises(SystemExit, match=f"another configuration \\(data_fingerprint: checkpoint '{fp}' vs now '{after}'\\)"):
        _run(argv, work, tmp_path / "f")


def _flip_a_byte(path: Path) -> None:
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 1
    path.write_bytes(bytes(raw))


def test_real_ecd_and_ncars_folders_are_fingerprinted_by_their_bytes(work, tmp_path, capsys):
    """The other real-data readers end to end: ECD sequence folders (reconstruction) and an
    N-Cars folder (recognition), copied without the generator's manifest. The run key holds
    the fingerprint of the files read (ECD: the named sequences only; N-Cars: the whole folder)
    and the summary line prints it; one flipped byte of a test file changes it and the
    checkpoint trained on the old bytes is refused."""
    from tasks.data.fingerprint import data_fingerprint

    src = next(work.glob("recon_tiny_seed0_v*"))
    ecd = tmp_path / "ecd"
    ecd.mkdir()
    for name in ("recon_seq1", "recon_seq3", "recon_seq6", "recon_seq2"):  # seq2 is not named below
        shutil.copytree(src / name, ecd / name)
    argv = ["reconstruction", "train", "--model", "cgan", "--no-ep2t", "--dataset", "ecd", "--data", str(ecd),
            "--train-seqs", "recon_seq1", "--val-seqs", "recon_seq6", "--test-seqs", "recon_seq3"]
    m = _run(argv, work, tmp_path / "r")
    named = [ecd / n for n in ("recon_seq1", "recon_seq3", "recon_seq6")]
    fp = data_fingerprint(ecd, named)
    assert fp and m["results"]["baseline"]["run_key"]["data_fingerprint"] == fp
    assert f"data fingerprint {fp}" in capsys.readouterr().out
    _flip_a_byte(ecd / "recon_seq2" / "events.txt")  # a sequence the run does not read
    assert data_fingerprint(ecd, named) == fp
    _flip_a_byte(ecd / "recon_seq3" / "events.txt")
    after = data_fingerprint(ecd, named)
    assert after != fp
    with pytest.raises(SystemExit, match=f"another configuration \\(data_fingerprint: checkpoint '{fp}' vs now '{after}'\\)"):
        _run(argv, work, tmp_path / "r")

    cars = tmp_path / "ncars"
    shutil.copytree(next(work.glob("recognition_tiny_seed0_v*")) / "ncars", cars)
    argv = ["recognition", "train", "--dataset", "ncars", "--no-ep2t", "--data", str(cars)]
    m = _run(argv, work, tmp_path / "c")
    fp = data_fingerprint(cars)
    assert fp and m["results"]["baseline"]["run_key"]["data_fingerprint"] == fp
    assert f"data fingerprint {fp}" in capsys.readouterr().out
    _flip_a_byte(sorted((cars / "n-cars_test").rglob("*.dat"))[0])
    after = data_fingerprint(cars)
    assert after != fp
    with pytest.raises(SystemExit, match=f"another configuration \\(data_fingerprint: checkpoint '{fp}' vs now '{after}'\\)"):
        _run(argv, work, tmp_path / "c")


def test_files_fingerprint_names_paths_relative_to_the_root(tmp_path):
    """Folders stand for the files under them, except hidden ones and the experiments' cached
    ``ceiling_*.json``; a missing path is skipped; nothing found gives ``None``; the same bytes
    under another name give another fingerprint."""
    from tasks.data.fingerprint import files_fingerprint

    d = tmp_path / "data"
    (d / "seq").mkdir(parents=True)
    (d / "seq" / "events.txt").write_text("0.1 1 2 1\n")
    (d / "seq" / "images.txt").write_text("0.0 images/frame_0.png\n")
    fp = files_fingerprint(d, [d / "seq", d / "missing"])
    assert fp and len(fp) == 12
    (d / "seq" / ".DS_Store").write_bytes(b"x")
    (d / "seq" / "ceiling_test_split0.json").write_text("{}")
    assert files_fingerprint(d, [d / "seq"]) == fp
    assert files_fingerprint(d, [d / "seq" / "events.txt", d / "seq" / "images.txt"]) == fp
    (d / "seq" / "events.txt").rename(d / "seq" / "events2.txt")
    assert files_fingerprint(d, [d / "seq"]) != fp
    assert files_fingerprint(d, [d / "missing"]) is None


def test_flow_over_two_training_seeds_writes_the_paired_table(work, tmp_path, capsys):
    """``flow train --seeds 0,1``: one run per seed in ``seed<S>/``, the table with the spread,
    the paired interval and a verdict per metric, the data fingerprint in its head, and the
    per-seed, per-sample values in ``metrics.json`` (the table can be recomputed from them)."""
    from tasks.experiments.generalisation.seeds import table_from_metrics
    from tasks.data.fingerprint import data_fingerprint

    out = tmp_path / "f"
    m = _run(["flow", "train", "--model", "evflownet", "--seeds", "0,1"], work, out)
    assert m["seeds"] == [0, 1] and (out / "seed0" / "metrics.json").exists() and (out / "seed1" / "metrics.json").exists()
    fp = data_fingerprint(next(work.glob("flow_tiny_seed0_v*")))
    head = (out / "table.md").read_text().splitlines()[0]
    assert "training seeds 0,1" in head and f"data fingerprint {fp};" in head
    from tasks.eval.stats import VERDICTS

    # a verdict, or (the tiny preset's baselines learn little) the gate's refusal to give one
    assert all(r["verdict"] in VERDICTS or r["verdict"].startswith("baseline has not learned the task (gate: ")
               for r in m["rows"] if r["verdict"] != "-")
    assert all(r["gate"] in ("passed", "failed (seed 0)", "failed (seed 1)", "failed (seed 0, 1)") for r in m["rows"] if r["verdict"] != "-")
    aee = next(r for r in m["rows"] if r["metric"].startswith("AEE") and r["experiment"] == "flow dt=1")
    assert aee["role"] == "primary (Holm)" and aee["paper"] == "-3.3 %"  # EV-FlowNet, Table 3: 0.478 -> 0.462
    assert table_from_metrics(out / "metrics.json") == (out / "table.md").read_text().split("\n\n", 1)[1].rstrip("\n")


def test_pair_numbers_do_not_depend_on_the_callers_thread_count(work, tmp_path, capsys):
    """Each variant trains on ``--threads`` torch threads (default 2) whatever the caller's count,
    so a 1-thread process and a 3-thread one give the same per-frame errors; ``--threads 1`` is
    another run key (its numbers may differ in the last bits) and is not merged beside them."""
    from tasks.experiments.generalisation.common import VARIANT_THREADS

    old = torch.get_num_threads()
    runs = {}
    try:
        for n in (1, 3):
            torch.set_num_threads(n)
            runs[n] = _run(["flow", "train", "--model", "evflownet", "--no-ep2t"], work, tmp_path / f"t{n}")
            assert torch.get_num_threads() == n  # restored after the run
    finally:
        torch.set_num_threads(old)
    a, b = (runs[n]["results"]["baseline"] for n in (1, 3))
    assert a["torch_threads"] == b["torch_threads"] == VARIANT_THREADS
    assert a["per_sample"] == b["per_sample"] and runs[1]["rows"] == runs[3]["rows"]
    out = tmp_path / "t3"
    one = _run(["flow", "train", "--model", "evflownet", "--ep2t", "--threads", "1"], work, out)
    assert one["results"]["ep2t"]["torch_threads"] == 1 and one["results"]["ep2t"]["run_key"]["threads"] == 1
    assert set(one["results"]) == {"ep2t"} and "threads: stored None vs now 1" in capsys.readouterr().out
    with pytest.raises(SystemExit):  # refused when parsed, before any work
        _run(["flow", "train", "--model", "evflownet", "--threads", "0"], work, tmp_path / "t0")
    assert "--threads: 0 is below 1" in capsys.readouterr().err


def test_pair_variants_side_by_side_give_the_numbers_of_one_after_the_other(work, tmp_path, capsys):
    """``--workers 2``: the two variants train at once in worker processes, with the per-frame
    errors of the in-process run; BTEB's shared flow stage is trained once, by the baseline,
    before + EP2T starts (it reads the checkpoint and trains no step of it)."""
    opts = ["--threads", "1"]
    one = _run(["flow", "train", "--model", "evflownet", *opts, "--workers", "1"], work, tmp_path / "w1")
    two = _run(["flow", "train", "--model", "evflownet", *opts, "--workers", "2"], work, tmp_path / "w2")
    for v in ("baseline", "ep2t"):
        assert two["results"][v]["per_sample"] == one["results"][v]["per_sample"]
        assert two["results"][v]["backbone_init_sha256"] == one["results"][v]["backbone_init_sha256"]
    assert two["rows"] == one["rows"]
    # one bar over both variants' steps, advanced by the workers to its end
    assert re.search(r"flow evflownet: (\d+)/\1 step \(100%\)", capsys.readouterr().err)
    b = _run(["reconstruction", "train", "--model", "bteb", *opts, "--workers", "2"], work, tmp_path / "b")
    assert b["train"]["ep2t/flow"]["steps_this_run"] == 0 < b["train"]["baseline/flow"]["steps_this_run"]
    assert b["train"]["ep2t/recon"]["steps_this_run"] > 0
    capsys.readouterr()
    with pytest.raises(SystemExit):  # refused when parsed, before any work
        _run(["flow", "train", "--model", "evflownet", "--workers", "0"], work, tmp_path / "w0")
    assert "--workers: 0 is below 1" in capsys.readouterr().err


def test_recognition_fingerprint_reads_the_sample_files_only(work, tmp_path):
    """Recognition data (no sequences in the manifest): every sample file's bytes count, the
    files an experiment caches beside them do not."""
    from tasks.data.fingerprint import data_fingerprint

    src = next(work.glob("recognition_tiny_seed0_v*"))
    root = tmp_path / src.name
    shutil.copytree(src, root)
    fp = data_fingerprint(root)
    assert fp and fp == data_fingerprint(src)
    (root / "ncaltech101" / "ceiling_test_split0.json").write_text("{}")
    assert data_fingerprint(root) == fp
    sample = sorted(root.rglob("*.bin"))[0]
    raw = bytearray(sample.read_bytes())
    raw[-1] ^= 1
    sample.write_bytes(bytes(raw))
    assert data_fingerprint(root) != fp
    assert data_fingerprint(tmp_path / "none") is None


@pytest.mark.parametrize("name", ["flow", "reconstruction", "recognition"])
def test_in_process_options_equal_the_command_line_defaults(name):
    """``python -m tasks generalisation`` builds each experiment's options without a command
    line (``common.options``); they must be what ``python -m tasks <name> train`` parses."""
    from tasks.experiments.generalisation.suite import EXPERIMENTS, experiment_args

    parser = argparse.ArgumentParser()
    EXPERIMENTS[name].add_parser(parser.add_subparsers(dest="command"))
    parsed = vars(parser.parse_args([name, "train"]))
    parsed.pop("command"), parsed.pop("fn")
    assert vars(experiment_args(name)) == parsed
    with pytest.raises(TypeError, match="unknown options"):
        experiment_args(name, seedz=1)


def test_tune_chooses_on_validation_and_never_reads_the_test_split(work, tmp_path, capsys, monkeypatch):
    """``python -m tasks tune``: one run per value and seed, scored by the validation split's
    epoch-selection score; the test split's evaluation is never called."""
    from tasks.experiments.generalisation import flow

    def no_test(self, models):
        raise AssertionError("tune evaluated the test split")

    monkeypatch.setattr(flow.FlowExperiment, "test", no_test)
    out = tmp_path / "t"
    tasks_main(["tune", "flow", "--set", "dt_weight=true,false", "--seeds", "0,1", "--preset", "tiny", "--work", str(work), "--out", str(out)])
    res = json.loads((out / "tune.json").read_text())
    assert res["split"] == "val" and res["metric"] == "AEE" and set(res["scores"]) == {"true", "false"}
    for label, per in res["scores"].items():
        assert set(per) == {"0", "1"}
        for seed, rows in per.items():  # each score is the run's own selection record
            assert rows == {"baseline": json.loads((out / f"dt_weight={label}" / f"seed{seed}" / "baseline" / "best.json").read_text())}
    assert res["best"] == min(res["means"], key=res["means"].get)
    # each run's gate, measured on validation at the chosen epoch, is kept and summarised
    for label, per in res["gates"].items():
        assert set(per) == {"0", "1"} and all(set(g["values"]) >= {"dt1 AEE", "dt1 zero-flow AEE"} for g in per.values())
        passed = sum(g["passed"] for g in per.values())
        assert f"passed {passed}/2" in (out / "tune.md").read_text().split(f"| {label}", 1)[1].split("\n", 1)[0]
    text = capsys.readouterr().out
    assert "no test split was read" in text and "(best)" in text and "gate (val, chosen epoch)" in text
    with pytest.raises(SystemExit, match="unknown keys"):
        tasks_main(["tune", "flow", "--set", "dt_wieght=true,false", "--preset", "tiny", "--work", str(work), "--out", str(tmp_path / "u")])
    with pytest.raises(SystemExit, match="at least two values"):
        tasks_main(["tune", "flow", "--set", "dt_weight=true", "--preset", "tiny", "--work", str(work), "--out", str(tmp_path / "u")])
    base = tmp_path / "base.json"
    base.write_text(json.dumps({"dt_weight": False}))
    with pytest.raises(SystemExit, match="the setting being tuned"):
        tasks_main(["tune", "flow", "--set", "dt_weight=true,false", "--base", str(base), "--preset", "tiny", "--work", str(work),
                    "--out", str(tmp_path / "u")])



def test_eval_refuses_weights_of_another_seed(work, tmp_path, capsys):
    """``eval --seed 7`` on a seed-0 run would evaluate seed 0's weights and record seed 7: refused,
    naming the field that differs."""
    out = tmp_path / "e"
    _run(["flow", "train", "--model", "evflownet", "--no-ep2t"], work, out)
    with pytest.raises(SystemExit, match=r"written for another configuration \(seed: checkpoint 0 vs now 7\); cannot evaluate"):
        _run(["flow", "eval", "--model", "evflownet", "--no-ep2t", "--seed", "7"], work, out)
    _run(["flow", "eval", "--model", "evflownet", "--no-ep2t"], work, out)  # its own seed evaluates
