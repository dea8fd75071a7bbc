"""Synthetic E2P worlds are checked (queries, retrieval oracle per test split) and redrawn
deterministically when they miss the bounds; repeated flights revisit the base path's views."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from tasks.experiments.worlds import WORLD_VERSION, WorldBounds, prepare_world, world_problems

TINY_BUILD = dict(fen=400, n_points=64, crop=32, scene_points=128, train_stride=200, strides={"test": 200, "test_challenging": 200})


def test_world_checks_are_computed_and_a_world_missing_the_bounds_is_redrawn_then_refused(tmp_path):
    from tasks.core.geometry import pose_errors
    from tasks.data.e2p import E2PDataset

    w = prepare_world("tiny", 0, tmp_path, 1.0, TINY_BUILD, WorldBounds(min_queries=1, min_oracle=0.0), tiny=True, log=lambda m: None)
    assert w.attempt == 0 and set(w.checks) == {"val", "val_challenging", "test", "test_challenging"}
    # the manifest's oracle is the brute-force one over the cached poses
    train = E2PDataset(w.cache / "train.h5")
    g = np.stack([train[i]["T_cw"] for i in range(len(train))]).astype(np.float64)
    for split, c in w.checks.items():
        ds = E2PDataset(w.cache / f"{split}.h5")
        assert c["queries"] == len(ds) > 0
        q = np.stack([ds[i]["T_cw"] for i in range(len(ds))]).astype(np.float64)
        re, te = pose_errors(q[:, None], g[None])  # [Q, G]: every query against every training pose
        assert c["oracle_success"] == pytest.approx(((re < 5.0) & (te < 0.5)).any(1).mean(), abs=1e-4)
    assert world_problems(w.checks, WorldBounds(min_queries=10 ** 6, min_oracle=0.0))  # the check can fail
    # bounds no attempt can meet: attempt 0 (already built) is refused, attempt 1 is drawn and refused too
    logs = []
    with pytest.raises(SystemExit, match=r"(?s)attempt 0: test: \d+ queries < 1000000.*attempt 1:"):
        prepare_world("tiny", 0, tmp_path, 1.0, TINY_BUILD, WorldBounds(min_queries=10 ** 6), max_attempts=2, tiny=True, log=logs.append)
    assert any("redrawing its paths as attempt 1" in m for m in logs)
    a0 = json.loads((tmp_path / f"data_tiny_seed0_{WORLD_VERSION}" / "raw" / "manifest.json").read_text())
    a1 = json.loads((tmp_path / f"data_tiny_seed0_{WORLD_VERSION}_redraw1" / "raw" / "manifest.json").read_text())
    assert a1["attempt"] == 1 and a0["attempt"] == 0
    assert a0["sequences"]["indoor_flying4"]["events_sha1"] != a1["sequences"]["indoor_flying4"]["events_sha1"]  # another path
    # no generation allowed: reading a world that does not exist is a clear error
    with pytest.raises(SystemExit, match="not generated"):
        prepare_world("tiny", 5, tmp_path, 1.0, TINY_BUILD, tiny=True, generate=False)


def test_repeated_flights_revisit_the_base_views():
    from tasks.synthetic.geometry import Trajectory
    from tasks.synthetic.world import RepeatedFlights, repeated_flight

    rng = np.random.default_rng(0)
    lo, hi = np.array([-3.0, -2.0, 0.5]), np.array([3.0, 2.0, 2.5])
    base = Trajectory.random(rng, lo / 2, hi / 2, 10.0, 4, look_spread=0.6)
    base.targets[1] = base.waypoints[1] + [0.05, 0.02, -0.01]  # a target right at the camera: no longer a hazard
    fl = RepeatedFlights()
    mean = repeated_flight(base, None, lo, hi, fl)
    dirs = []
    for s in range(20):
        f = repeated_flight(base, np.random.default_rng(s), lo, hi, fl)
        d = f.targets - f.waypoints
        assert np.allclose(np.linalg.norm(d, axis=1), fl.look_distance)  # targets at a fixed distance
        dirs.append(d / fl.look_distance)
        assert np.abs(f.waypoints - mean.waypoints).max() < 1.0
    m = (mean.targets - mean.waypoints) / fl.look_distance
    ang = np.degrees(np.arccos(np.clip((np.stack(dirs) * m).sum(-1), -1, 1)))
    # heading and pitch each turn by at most 2 std = 2 deg: at most ~2.9 deg from the base
    assert ang.max() <= 2 * np.sqrt(2) * fl.angle_jitter + 1e-6 and ang.max() > 0.5
    pitch = np.degrees(np.arcsin(m[:, 2]))
    assert (pitch >= fl.pitch_range[0] - 1e-9).all() and (pitch <= fl.pitch_range[1] + 1e-9).all()


def test_retime_sets_the_mean_speed():
    from tasks.synthetic.geometry import Trajectory

    base = Trajectory.random(np.random.default_rng(3), np.array([-2.0, -2, 0.5]), np.array([2.0, 2, 2.0]), 10.0, 4)
    base.retime(1.8, 3.0)
    p = base.position(np.linspace(0, 3.0, 3001))
    assert np.linalg.norm(np.diff(p, axis=0), axis=1).sum() == pytest.approx(1.8, rel=1e-3)
    total = base.arc_length(len(base.waypoints) - 1)
    base.retime(total * 10, 3.0)  # longer than the path: flown whole in 3 s
    assert base.duration == pytest.approx(3.0)


def test_registration_runs_on_a_checked_synthetic_world(tmp_path, capsys):
    """The main job's path: no --data, the world comes from prepare_world (here a tiny one made
    beforehand), its checks are printed in the summary and recorded in config.json."""
    import argparse

    from tasks.experiments.registration import run

    prepare_world("quick", 0, tmp_path, 1.0, TINY_BUILD, WorldBounds(min_queries=1, min_oracle=0.0), tiny=True, log=lambda m: None)
    args = argparse.Namespace(profile="quick", data=None, out=str(tmp_path / "run"), work=str(tmp_path), reps="gray", epochs=1,
                              protocol="strict", seed=0, ablation=False, amp="off", train_seed=None, frameworks="lcd",
                              min_queries=1, min_oracle=0.0)
    run(args)
    out = capsys.readouterr().out
    assert "world seed 0: test:" in out and "oracle" in out and "test_challenging:" in out
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["world_attempt"] == 0 and set(config["world_checks"]) == {"val", "val_challenging", "test", "test_challenging"}
    # the epoch is chosen on the validation flight, which the world names
    assert config["selection_split"] == "val" and config["splits"]["val"] == ["indoor_flying5"]
    stored = json.loads((tmp_path / "run" / "metrics.json").read_text())
    # the row's gate on each validation flight: the normal one, and the challenging one that gates test_challenging
    gates = stored["gates"]
    assert gates["lcd:gray"]["rule"].startswith("val success") and gates["lcd:gray@val_challenging"]["rule"].startswith("val_challenging success")
    assert 0 <= gates["lcd:gray@val_challenging"]["values"]["success"] <= 1 and "lcd:gray@val_challenging gate" in out
    assert stored["selected"]["lcd:gray"]["split"] == "val" and stored["selected"]["lcd:gray"]["epoch"] == 0
    assert "model selection on the validation split" in out and "test (validation)" not in out and "val (validation)" in out
    assert list((tmp_path / "run").glob("fig_test_gray_*.png"))  # figures read the world's map
    # every checkpoint names the world's data fingerprint (the one the summary line prints)
    from tasks.core.engine import load_checkpoint

    fp = config["data_fingerprint"]
    assert fp and f"data fingerprint {fp}" in out
    assert load_checkpoint(tmp_path / "run" / "gray.ckpt")["task_config"]["data_fingerprint"] == fp


def test_worlds_benchmark_prints_a_row_per_seed(tmp_path, capsys, monkeypatch):
    """The sweep's figures on a tiny world made beforehand (the quick profile's folder name, so
    the sweep reuses it): queries and oracle per split, the random floor, the GT-label ceiling."""
    import argparse

    from tasks.benchmarks.worlds import bench_worlds
    from tasks.eval.stats import parse_seeds

    assert parse_seeds("0-2,7") == [0, 1, 2, 7] and parse_seeds("4") == [4]
    with pytest.raises(SystemExit, match="--seeds"):
        parse_seeds("3-1")
    prepare_world("quick", 0, tmp_path, 1.0, TINY_BUILD, WorldBounds(min_queries=1, min_oracle=0.0), tiny=True, log=lambda m: None)
    import tasks.experiments.registration as reg

    get = reg.Profile.get
    # the tiny world has far fewer than 100 queries: loosen the quick profile's bounds for this test
    monkeypatch.setattr(reg.Profile, "get", staticmethod(lambda name: dataclasses.replace(get(name), world_bounds=WorldBounds(min_queries=1, min_oracle=0.0))))
    rows = bench_worlds(argparse.Namespace(seeds="0", profile="quick", work=str(tmp_path)))
    (row,) = rows
    assert row["attempt"] == 0 and row["normal queries"] > 0 and 0 <= row["normal GT-label %"] <= 100 and 0 <= row["chall. random %"] <= 100
    out = capsys.readouterr().out
    assert "every world within the bounds: True" in out and (tmp_path / "worlds.json").exists()


def test_event_rate_sets_one_contrast_per_world_from_the_pilot():
    from tasks.synthetic.world import EventRate

    r = EventRate(reference_variation=2.0, reference_contrast=0.2, exponent=1.5, contrast_range=(0.1, 0.4))
    assert r.contrast(2.0) == pytest.approx(0.2) and r.contrast(2.0 * 1.5 ** 1.5) == pytest.approx(0.3)  # C ~ v ** (1 / exponent)
    assert r.contrast(0.1) == 0.1 and r.contrast(100.0) == 0.4  # held in its range


def test_log_variation_predicts_the_simulator_and_normalises_the_event_count():
    """The pilot is the mean |d log I/dt| over the pixels; the simulator's event count grows with
    the variation and falls at least as fast as 1 / threshold."""
    from tasks.synthetic.cli import tiny_camera
    from tasks.synthetic.esim import EventSimulator, SimulatorConfig, simulate
    from tasks.synthetic.render import Renderer
    from tasks.synthetic.scene import Scene
    from tasks.synthetic.world import Conditions, EventRate, flight_trajectory, log_variation

    cam, dur = tiny_camera(), 0.4
    scene = Scene.room(0)
    traj = flight_trajectory(scene, Conditions.preset("normal", dur), 0, base_seed=7, base_only=True)
    rate = EventRate(samples=8)
    v = log_variation(scene, cam, traj, dur, rate)
    # brute force: the same render pairs, the variation summed pixel by pixel
    ren = Renderer(scene, cam)
    ts = (np.arange(8) + 0.5) / 8 * (dur - rate.dt)
    brute = np.mean([np.abs(np.log(ren.render(traj.pose(t + rate.dt))["irradiance"].astype(np.float64) + 1e-3)
                            - np.log(ren.render(traj.pose(t))["irradiance"].astype(np.float64) + 1e-3)).sum() / cam.width / cam.height / rate.dt
                     for t in ts])
    assert v == pytest.approx(brute, rel=1e-9) and v > 0

    def events(contrast, speed):
        cfg = SimulatorConfig(contrast=contrast, sigma=0.0, min_dt=2e-3)
        fast = flight_trajectory(scene, Conditions.preset("normal", dur), 0, base_seed=7, base_only=True)
        fast.duration /= speed  # the same path flown `speed` times faster: `speed` times the variation per second
        ev, _ = simulate(lambda t: ren.render(fast.pose(t))["irradiance"], 0.0, dur / speed, EventSimulator(cam.height, cam.width, cfg, 0))
        return len(ev) * speed / dur / (cam.width * cam.height)  # events per pixel per second of the slow flight
    n1, n2 = events(0.1, 1.0), events(0.2, 1.0)
    assert 1.8 < n1 / n2 < 4.0  # count ~ threshold ** -exponent, exponent >= 1
    assert 0.15 < n2 * 0.2 / v < 1.5  # and ~ variation / threshold at the reference threshold


def test_e2p_world_records_and_uses_its_normalised_contrast(tmp_path):
    from tasks.synthetic.cli import run_preset

    info = run_preset("e2p", tmp_path, seed=0, tiny=True, duration=0.3)
    er = info["event_rate"]
    assert er["contrast_range"][0] <= er["contrast"] <= er["contrast_range"][1] and er["pilot_log_variation_per_pixel_s"] > 0
    assert all(abs(s["contrast"] - er["contrast"]) < 1e-6 for s in info["sequences"].values())  # one sensor for all flights


def test_tune_registration_scores_rows_on_the_validation_flight(tmp_path, capsys, monkeypatch):
    """``python -m tasks tune registration``: per value and seed, the rows train with the
    override and are scored by their validation selection; no test split is evaluated."""
    from tasks.__main__ import main as tasks_main
    import tasks.experiments.registration as reg

    prepare_world("quick", 0, tmp_path, 1.0, TINY_BUILD, WorldBounds(min_queries=1, min_oracle=0.0), tiny=True, log=lambda m: None)
    get = reg.Profile.get
    monkeypatch.setattr(reg.Profile, "get", staticmethod(lambda name: dataclasses.replace(
        get(name), world_bounds=WorldBounds(min_queries=1, min_oracle=0.0), deepi2p_epochs=1, solver_calib=4)))

    def no_test(self, variant, models):
        raise AssertionError("tune evaluated a test split")

    monkeypatch.setattr(reg.RegistrationExperiment, "evaluate", no_test)
    out = tmp_path / "t"
    tasks_main(["tune", "registration", "--frameworks", "lcd", "--reps", "gray", "--set", "epochs=1,2", "--work", str(tmp_path), "--out", str(out)])
    res = json.loads((out / "tune.json").read_text())
    assert res["metric"] == "success" and res["higher"] and set(res["scores"]) == {"1", "2"}
    assert res["scores"]["2"]["0"]["lcd:gray"]["split"] == "val" and res["scores"]["2"]["0"]["lcd:gray"]["epoch"] in (0, 1)
    assert res["scores"]["1"]["0"]["lcd:gray"]["epoch"] == 0
    assert "no test split was read" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="name one"):
        tasks_main(["tune", "registration", "--frameworks", "lcd,deepi2p", "--set", "epochs=1,2", "--work", str(tmp_path), "--out", str(out)])
    with pytest.raises(SystemExit, match="--frameworks deepi2p"):
        tasks_main(["tune", "registration", "--frameworks", "lcd", "--score", "auc", "--set", "epochs=1,2", "--work", str(tmp_path), "--out", str(out)])
    # DeepI2P's focal weight changes its loss, so the runs are compared by the validation frustum AUC
    out = tmp_path / "a"
    tasks_main(["tune", "registration", "--frameworks", "deepi2p", "--reps", "gray", "--score", "auc", "--set", 'deepi2p_alpha=0.5,"balanced"',
                "--work", str(tmp_path), "--out", str(out)])
    res = json.loads((out / "tune.json").read_text())
    assert res["metric"] == "frustum_auc" and res["higher"] and set(res["scores"]) == {"0.5", '"balanced"'}
    for per in res["scores"].values():
        r = per["0"]["deepi2p:gray"]
        assert r["metric"] == "frustum_auc" and r["selected_by"] == "loss" and 0.0 <= r["value"] <= 1.0
    # or by the poses its pose stage solves on the validation windows (lower is better)
    out = tmp_path / "p"
    tasks_main(["tune", "registration", "--frameworks", "deepi2p", "--reps", "gray", "--score", "pose", "--set", 'deepi2p_fusion="film","concat"',
                "--work", str(tmp_path), "--out", str(out)])
    res = json.loads((out / "tune.json").read_text())
    assert res["metric"] == "pose_error" and not res["higher"] and set(res["scores"]) == {'"film"', '"concat"'}
    for per in res["scores"].values():
        r = per["0"]["deepi2p:gray"]
        assert r["metric"] == "pose_error" and r["selected_by"] == "loss" and 0.0 <= r["value"] <= 20.0 and 0.0 <= r["success"] <= 1.0
    assert res["best"] == min(res["means"], key=res["means"].get)
    with pytest.raises(SystemExit, match="--frameworks deepi2p"):
        tasks_main(["tune", "registration", "--frameworks", "lcd", "--score", "pose", "--set", "epochs=1,2", "--work", str(tmp_path), "--out", str(out)])
    with pytest.raises(SystemExit, match="unknown keys"):
        tasks_main(["tune", "registration", "--set", "epoch=1,2", "--work", str(tmp_path), "--out", str(tmp_path / "u")])


def test_scene_radius_coverage_matches_the_cache_and_is_chosen_on_validation(tmp_path):
    """The coverage measured for a radius reproduces, at the cache's radius, the scene points
    the validation cache holds (same windows, priors, labels); a radius too small to reach the
    faced walls leaves windows without points in view and is not chosen."""
    from tasks.data.e2p import E2PDataset, map_from_scans
    from tasks.data.filters import RefractoryFiltered
    from tasks.data.mvsec import MVSECSequence
    from tasks.experiments.registration.deepi2p import scene_labels_of
    from tasks.experiments.registration.scene_radius import choose_radius, scene_coverage

    kw = dict(TINY_BUILD, refractory=1e-3, scene_radius=6.0)
    w = prepare_world("quick", 0, tmp_path, 1.0, kw, WorldBounds(min_queries=1, min_oracle=0.0), tiny=True, log=lambda m: None)
    seq = RefractoryFiltered(MVSECSequence(w.raw / "indoor_flying5_data.hdf5"), 1e-3)
    cov = scene_coverage(seq, map_from_scans(seq), [0.3, 6.0], kw["fen"], seed=0, crop=kw["crop"], scene_points=kw["scene_points"])
    ds = E2PDataset(w.cache / "val.h5")
    inside = np.array([scene_labels_of(ds[i])[0].sum() for i in range(len(ds))])
    assert cov[6.0]["windows"] == len(ds)
    assert cov[6.0]["inside_share"] == pytest.approx(float((inside / kw["scene_points"]).mean()))
    assert cov[0.3]["empty"] > cov[6.0]["empty"]
    assert choose_radius(cov) == 6.0 or cov[6.0]["empty"] > 0
    assert choose_radius({4.0: {"empty": 2, "inside_share": 0.3}, 6.0: {"empty": 0, "inside_share": 0.1},
                          8.0: {"empty": 0, "inside_share": 0.1}}) == 6.0


def test_speed_matched_paths_move_the_image_equally_fast():
    """Independent random paths differ several-fold in image motion; timed by
    ``speed_matched_trajectory`` they keep their shape and all give the target mean flow
    (measured on every frame interval, as the written GT flow is), and a path that cannot
    reach the target is flown whole and reported clipped."""
    from tasks.synthetic.cli import tiny_camera
    from tasks.synthetic.render import Renderer, flow_from_depth
    from tasks.synthetic.scene import Scene
    from tasks.synthetic.world import Conditions, ImageSpeed, flight_trajectory, image_speed, speed_matched_trajectory

    cam, dur = tiny_camera(), 0.6
    cond = Conditions.preset("normal", dur)
    rate = cond.frames.rate
    spec = ImageSpeed(coarse=24, fine=32, samples=8)
    target = spec.target_px(cam, cond)

    def every_frame(scene, traj):  # the written data's mean flow: every frame interval of the recording
        ren = Renderer(scene, cam)
        ts = np.arange(0.5 / rate, dur, 1 / rate)
        return np.mean([np.hypot(*flow_from_depth(cam, ren.render(traj.pose(t))["depth"], traj.pose(t), traj.pose(min(t + 1 / rate, dur)))).mean()
                        for t in ts])

    raw, timed = [], []
    for world, seed in ((0, 1), (11, 111), (11, 112), (1, 12)):
        scene = Scene.room(world)
        plain = flight_trajectory(scene, cond, seed)
        raw.append(image_speed(scene, cam, plain, dur, rate, 8))
        traj, info = speed_matched_trajectory(scene, cam, cond, seed, spec)
        np.testing.assert_array_equal(traj.waypoints, plain.waypoints)  # the same path, timed anew
        np.testing.assert_array_equal(traj.targets, plain.targets)
        assert not info["clipped"] and info["target_px_per_frame"] == pytest.approx(target, abs=1e-4)
        timed.append(every_frame(scene, traj))
        assert info["recording_px_per_frame"] == pytest.approx(timed[-1], abs=1e-4)  # the manifest's check is the written flow's mean
    assert max(raw) / min(raw) > 2  # the unfairness being removed
    assert all(abs(v / target - 1) < 0.15 for v in timed), (timed, target)
    # the challenging conditions' speed factor doubles the target
    fast = Conditions.preset("challenging", dur)
    assert spec.target_px(cam, fast) == pytest.approx(2 * target)
    # a crude first estimate (2 samples of the image distance) misses; the every-frame check refines it
    scene = Scene.room(11)
    traj, info = speed_matched_trajectory(scene, cam, cond, 111, ImageSpeed(coarse=2, fine=2, samples=4))
    assert info["refine_steps"] > 0 and abs(every_frame(scene, traj) / target - 1) <= 0.15 and not info["clipped"]
    # an unreachable target: the whole path in the recording's time, reported clipped
    scene = Scene.room(0)
    traj, info = speed_matched_trajectory(scene, cam, cond, 1, ImageSpeed(target=1.0, coarse=12, fine=12, samples=4))
    assert info["clipped"] and traj.duration == pytest.approx(dur) and info["pilot_px_per_frame"] < info["target_px_per_frame"]


def test_flow_and_recon_presets_record_their_image_speed(tmp_path):
    """Every flow sequence's manifest entry holds the pilot and the written GT flow's mean
    speed, and train, validation and test agree within 15 % of the target."""
    from tasks.synthetic.cli import run_preset

    info = run_preset("flow", tmp_path, seed=11, tiny=True, duration=0.5)
    speeds = {n: (q["image_speed"]["target_px_per_frame"], q["gt_flow_px_per_frame"]) for n, q in info["sequences"].items()}
    from tasks.synthetic.cli import FLOW_SPLITS

    assert set(speeds) == {n for names in FLOW_SPLITS.values() for n in names} and len(FLOW_SPLITS["test"]) >= 3
    assert all(abs(gt / t - 1) < 0.15 for t, gt in speeds.values()), speeds
    assert "gt_flow_px_per_frame" in (tmp_path / "MANIFEST.md").read_text()


def test_flow_and_recon_splits_name_every_sequence_once_with_three_test_sequences():
    """The splits the flow and reconstruction experiments read cover their preset's sequences
    exactly, share none, keep the validation sequence apart and test on at least three."""
    from tasks.synthetic.cli import FLOW_SPLITS, RECON_SPLITS, sequence_plan

    for preset, splits in (("flow", FLOW_SPLITS), ("recon", RECON_SPLITS)):
        named = [n for names in splits.values() for n in names]
        plan = sequence_plan(preset, 12)
        assert sorted(named) == sorted(n for n, _, _ in plan) and len(set(named)) == len(named), preset
        assert len(splits["test"]) >= 3 and len(splits["val"]) == 1 and len(splits["train"]) >= 3, preset
        seeds = [s for _, _, s in plan]
        assert len(set(seeds)) == len(seeds) or preset == "e2p", preset  # every path drawn from its own seed
    # the sequences of earlier versions keep their path seeds (and so their bits)
    assert sequence_plan("flow", 12)[:3] == [("flow_train", "normal", 121), ("flow_test", "normal", 122), ("flow_val", "normal", 123)]
    assert [s for _, _, s in sequence_plan("recon", 12)[:6]] == [121, 122, 123, 124, 125, 126]
