"""Readers round-trip what the writers write; E2P construction; clear errors."""
from __future__ import annotations

import h5py
import numpy as np
import pytest

from ep2t import EventBatch
from tasks.data.common import PoseTrack, parse_simple_yaml
from tasks.data.e2p import (E2PDataset, build_samples, collate_e2p, frustum_mask, frustum_mask_naive,
                            frustum_mask_projection, map_from_scans, voxel_downsample,
                            voxel_downsample_reference, write_cache)
from tasks.data.ecd import ECDSequence
from tasks.data.mvsec import MVSECSequence
from tasks.data.recognition import ncaltech101, ncars, read_ncaltech_bin, read_ncars_dat
from tasks.data.vector import VECtorSequence
from tasks.synthetic.geometry import Pinhole, look_at
from tasks.synthetic.sensors import T_CAM_LIDAR
from tasks.synthetic.writers import MVSEC_T0, write_ecd, write_mvsec, write_ncaltech_bin, write_ncars_dat, write_vector

CAM = Pinhole(40, 30, 30.0, 30.0, 20.0, 15.0)


def _events(n=3000, seed=0, dur=1.0):
    rng = np.random.default_rng(seed)
    ev = np.zeros(n, dtype=[("x", np.int16), ("y", np.int16), ("t", np.float64), ("p", np.int8)])
    ev["x"], ev["y"] = rng.integers(0, CAM.width, n), rng.integers(0, CAM.height, n)
    ev["t"] = np.sort(rng.uniform(0, dur, n))
    ev["p"] = rng.choice(np.array([-1, 1], np.int8), n)
    return ev


def _poses(ts):
    return np.stack([look_at(np.array([0.1 * t, 0.0, 1.5]), np.array([3.0, 0.5 * t, 1.0]), roll=0.1 * t) for t in ts])


@pytest.fixture()
def mvsec_dir(tmp_path):
    ev = _events()
    ft = np.arange(0.02, 1.0, 0.04)
    frames = np.random.default_rng(1).integers(0, 255, (len(ft), CAM.height, CAM.width), dtype=np.uint8)
    pt = np.arange(0, 1.0001, 0.01)
    depth = np.full((len(ft), CAM.height, CAM.width), 2.0, np.float32)
    flow = np.zeros((len(ft), 2, CAM.height, CAM.width), np.float32)
    flow[:, 0] = 1.0  # 1 px per GT interval to the right
    flow[:, 1] = np.linspace(0, 1, CAM.width)[None, None, :] * 2  # varies along x
    scans = [(np.random.default_rng(i).normal(size=(50 + i, 4)) + [3, 0, 0, 0]).astype(np.float32) for i in range(5)]
    st = np.array([0.1, 0.3, 0.5, 0.7, 0.9])
    write_mvsec(tmp_path, "seqA", ev, frames, ft, _poses(pt), pt, depth, ft, flow, ft, scans, st, CAM, T_CAM_LIDAR)
    return tmp_path, ev, frames, ft, pt, flow, scans


def test_mvsec_round_trip(mvsec_dir):
    d, ev, frames, ft, pt, flow, scans = mvsec_dir
    s = MVSECSequence(d / "seqA_data.hdf5")
    assert len(s) == len(ev)
    e = s.events()
    np.testing.assert_array_equal(e[:, 0], ev["x"])
    np.testing.assert_array_equal(e[:, 2], ev["t"] + MVSEC_T0)
    np.testing.assert_array_equal(e[:, 3], ev["p"])
    t0, t1 = MVSEC_T0 + 0.25, MVSEC_T0 + 0.5
    got = s.events_between(t0, t1)
    ref = e[(e[:, 2] >= t0) & (e[:, 2] < t1)]
    np.testing.assert_array_equal(got, ref)
    fr, fts = s.frames()
    np.testing.assert_array_equal(fr[:], frames)
    np.testing.assert_array_equal(fts, ft + MVSEC_T0)
    P = _poses(pt)
    for i in (0, 17, 100):
        np.testing.assert_allclose(s.pose(pt[i] + MVSEC_T0), P[i], atol=1e-6)
    mid = s.pose(MVSEC_T0 + 0.505)
    ref_mid = _poses([0.505])[0]
    np.testing.assert_allclose(mid, ref_mid, atol=1e-4)  # slerp between 100 Hz samples
    for i, sc in enumerate(scans):
        np.testing.assert_array_equal(s.scan(i), sc)
    cal = s.calib
    np.testing.assert_allclose(cal["K"], CAM.K)
    np.testing.assert_allclose(cal["T_cam_lidar"], T_CAM_LIDAR)
    assert cal["resolution"] == (CAM.width, CAM.height)


def test_mvsec_gt_flow_scaling_and_chaining(mvsec_dir):
    d, *_ , flow, _ = mvsec_dir
    s = MVSECSequence(d / "seqA_data.hdf5")
    _, ts = s.flow()
    half = s.gt_flow(ts[3], ts[3] + (ts[4] - ts[3]) / 2)
    np.testing.assert_allclose(half[0], 0.5, atol=1e-6)  # dt shorter than the GT interval: scaled
    four = s.gt_flow(ts[3], ts[7])
    np.testing.assert_allclose(four[0], 4.0, atol=1e-5)  # chained through four intervals
    # the y flow depends on x; chaining samples it where the pixel has moved to
    x = np.arange(CAM.width, dtype=np.float64)
    fy = lambda xx: np.interp(np.clip(xx, 0, CAM.width - 1), x, flow[0, 1, 0])
    expect = fy(x) + fy(x + 1) + fy(x + 2) + fy(x + 3)
    np.testing.assert_allclose(four[1, 5], expect, atol=1e-4)
    with pytest.raises(ValueError, match="no GT flow"):
        s.gt_flow(MVSEC_T0 - 5, MVSEC_T0 - 4)


def test_mvsec_errors(mvsec_dir, tmp_path):
    d = mvsec_dir[0]
    with pytest.raises(FileNotFoundError, match="MVSEC data file"):
        MVSECSequence(d / "nope_data.hdf5")
    with h5py.File(tmp_path / "bad_data.hdf5", "w") as f:
        f.create_dataset("davis/left/image_raw", data=np.zeros((1, 2, 2), np.uint8))
    with pytest.raises(KeyError, match="davis/left/events"):
        MVSECSequence(tmp_path / "bad_data.hdf5")
    s = MVSECSequence(d / "seqA_data.hdf5")
    with pytest.raises(ValueError, match="no pose at t="):
        s.pose(MVSEC_T0 + 7.0)


def test_pose_track_slerp_quarter_turn():
    Ra = np.eye(4)
    Rb = np.eye(4)
    Rb[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 deg about z
    Rb[:3, 3] = [2, 0, 0]
    T = PoseTrack(np.array([0.0, 1.0]), np.stack([Ra, Rb])).at(0.5)
    c = np.cos(np.pi / 4)
    np.testing.assert_allclose(T[:3, :3], [[c, -c, 0], [c, c, 0], [0, 0, 1]], atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], [1, 0, 0])


def test_vector_round_trip(tmp_path):
    ev = _events(2000, seed=3)
    pt = np.arange(0, 1.0001, 0.01)
    P_wl = _poses(pt) @ T_CAM_LIDAR
    dense = np.random.default_rng(0).random((100, 3)).astype(np.float32)
    files = write_vector(tmp_path, "units", ev, P_wl, pt, dense, CAM, T_CAM_LIDAR, t_offset_us=1_000_000)
    s = VECtorSequence(files["events"], files["gt"], tmp_path, files["map"])
    e = s.events()
    np.testing.assert_array_equal(e[:, 0], ev["x"])
    np.testing.assert_allclose(e[:, 2], 1.0 + np.round(ev["t"] * 1e6) * 1e-6, atol=1e-9)
    np.testing.assert_array_equal(e[:, 3], ev["p"])
    got = s.events_between(1.2, 1.45)
    np.testing.assert_array_equal(got, e[(e[:, 2] >= 1.2) & (e[:, 2] < 1.45)])
    np.testing.assert_allclose(s.poses.at(1.0 + pt[10]), P_wl[10], atol=1e-6)
    np.testing.assert_allclose(s.camera_pose(1.0 + pt[10]), _poses(pt)[10], atol=1e-6)
    np.testing.assert_allclose(s.dense_map(), dense, atol=1e-5)
    np.testing.assert_allclose(s.calibration()["K"], CAM.K)


def test_ecd_round_trip(tmp_path):
    ev = _events(500, seed=4)
    ft = np.array([0.1, 0.5])
    frames = np.random.default_rng(0).integers(0, 255, (2, CAM.height, CAM.width), dtype=np.uint8)
    pt = np.arange(0, 1.0001, 0.1)
    write_ecd(tmp_path / "seq", ev, frames, ft, _poses(pt), pt, CAM)
    s = ECDSequence(tmp_path / "seq")
    e = s.events()
    np.testing.assert_array_equal(e[:, :2], np.stack([ev["x"], ev["y"]], 1))
    np.testing.assert_allclose(e[:, 2], ev["t"], atol=1e-9)
    np.testing.assert_array_equal(e[:, 3], ev["p"])
    paths, ts = s.frames()
    np.testing.assert_array_equal(s.load_frame(paths[1]), frames[1])
    np.testing.assert_allclose(ts, ft)
    np.testing.assert_allclose(s.poses.at(0.3), _poses([0.3])[0], atol=1e-6)
    np.testing.assert_allclose(s.calibration()["K"], CAM.K)


def test_ncaltech_and_ncars_readers_and_errors(tmp_path):
    rng = np.random.default_rng(0)
    x, y, t, p = rng.integers(0, 200, 100), rng.integers(0, 180, 100), np.sort(rng.integers(0, 300_000, 100)), rng.choice([-1, 1], 100)
    write_ncaltech_bin(tmp_path / "a.bin", x, y, t, p)
    ev = read_ncaltech_bin(tmp_path / "a.bin")
    np.testing.assert_array_equal(ev["t"], t)
    np.testing.assert_array_equal(ev["p"], p > 0)
    raw = (tmp_path / "a.bin").read_bytes()
    (tmp_path / "cut.bin").write_bytes(raw[:-2])
    with pytest.raises(ValueError, match="truncated"):
        read_ncaltech_bin(tmp_path / "cut.bin")
    # an overflow record (y == 240) adds 2**13 us to what follows and is dropped
    over = bytes([0, 240, 0, 0, 0])
    (tmp_path / "ov.bin").write_bytes(raw[:50] + over + raw[50:])
    ov = read_ncaltech_bin(tmp_path / "ov.bin")
    np.testing.assert_array_equal(ov["t"], np.concatenate([t[:10], t[10:] + 2**13]))
    write_ncars_dat(tmp_path / "c.dat", x % 120, y % 100, t, p)
    ev = read_ncars_dat(tmp_path / "c.dat")
    np.testing.assert_array_equal(ev["x"], x % 120)
    np.testing.assert_array_equal(ev["y"], y % 100)
    np.testing.assert_array_equal(ev["t"], t)
    raw = (tmp_path / "c.dat").read_bytes()
    (tmp_path / "cut.dat").write_bytes(raw[:-3])
    with pytest.raises(ValueError, match="truncated"):
        read_ncars_dat(tmp_path / "cut.dat")
    with pytest.raises(FileNotFoundError, match="N-Cars file"):
        read_ncars_dat(tmp_path / "none.dat")


def test_recognition_splits(tmp_path):
    for c in ("circle", "square"):
        for i in range(10):
            write_ncaltech_bin(tmp_path / "Caltech101" / c / f"image_{i:04d}.bin", np.array([1]), np.array([1]), np.array([5]), np.array([1]))
    parts = {s: ncaltech101(tmp_path, s) for s in ("train", "val", "test")}
    files = [set(str(f) for f, _ in parts[s].items) for s in parts]
    assert sum(len(f) for f in files) == 20 and not (files[0] & files[1]) and not (files[0] & files[2])
    assert [len(parts[s]) for s in parts] == [16, 2, 2]
    again = ncaltech101(tmp_path, "train")
    assert [str(f) for f, _ in again.items] == [str(f) for f, _ in parts["train"].items]  # deterministic
    ev, label = parts["test"][0]
    assert label in (0, 1) and len(ev) == 1
    # other (train, val) shares: the synthetic set's 30 / 10 / 60 %
    shares = {s: ncaltech101(tmp_path, s, fractions=(0.3, 0.1)) for s in ("train", "val", "test")}
    assert [len(shares[s]) for s in shares] == [6, 2, 12]
    assert {str(f) for s in shares for f, _ in shares[s].items} == set().union(*files)
    for bad in ((0.7, 0.3), (0.0, 0.1), (0.5,)):
        with pytest.raises(ValueError, match="fractions"):
            ncaltech101(tmp_path, "train", fractions=bad)
    with pytest.raises(FileNotFoundError, match="N-Caltech101"):
        ncaltech101(tmp_path / "missing")
    for split in ("n-cars_train", "n-cars_test"):
        for c in ("cars", "background"):
            for i in range(10):
                write_ncars_dat(tmp_path / "nc" / split / c / f"obj_{i:05d}_td.dat", np.array([1]), np.array([2]), np.array([3]), np.array([1]))
    tr, va, te = (ncars(tmp_path / "nc", s) for s in ("train", "val", "test"))
    assert (len(tr), len(va), len(te)) == (18, 2, 20)
    assert not ({str(f) for f, _ in tr.items} & {str(f) for f, _ in va.items})


def test_simple_yaml():
    y = parse_simple_yaml("cam0:\n  T_cam_lidar:\n  - [1, 0]\n  - [0, 1]\n  intrinsics: [1.5, 2, 3, 4]\n  name: 'x'\n")
    assert y["cam0"]["T_cam_lidar"] == [[1, 0], [0, 1]] and y["cam0"]["intrinsics"] == [1.5, 2, 3, 4] and y["cam0"]["name"] == "x"


# ---------------------------------------------------------------- E2P
def test_frustum_vectorised_equals_naive_projection():
    rng = np.random.default_rng(0)
    K = np.array([[226.4, 0, 128.0 - 7], [0, 226.4, 128.0 + 3], [0, 0, 1]])
    pts = rng.uniform([-6, -6, -2], [6, 6, 12], size=(20000, 3))
    a = frustum_mask(pts, K, 256, 256, 0.1, 10.0)
    b = frustum_mask_naive(pts, K, 256, 256, 0.1, 10.0)
    c = frustum_mask_projection(pts, K, 256, 256, 0.1, 10.0)
    assert a.sum() > 1000 and np.array_equal(a, b) and np.array_equal(a, c)


def test_e2p_build_cache_dataset_collate(tmp_path):
    from tasks.synthetic.cli import run_preset

    run_preset("e2p", tmp_path / "syn", seed=0, tiny=True)
    seq = MVSECSequence(tmp_path / "syn" / "indoor_flying1_data.hdf5")
    world = map_from_scans(seq, voxel=0.05)
    samples = build_samples(seq, world, fen=400, crop=32, n_points=128, mode="eval")
    assert len(samples) >= 2
    s = samples[0]
    assert s["events"].shape[1] == 4 and s["frame"].shape == (32, 32) and s["points"].shape == (128, 3)
    assert (s["events"][:, :2] >= 0).all() and (s["events"][:, :2] < 32).all()
    assert tuple(s["crop"]) == ((64 - 32) // 2, (48 - 32) // 2)  # centre crop for evaluation
    # every selected point projects inside the crop with the GT pose
    pc = s["points"] @ s["T_cw"][:3, :3].T + s["T_cw"][:3, 3]
    uv = pc[:, :2] / pc[:, 2:] * [s["K"][0, 0], s["K"][1, 1]] + s["K"][:2, 2]
    assert (pc[:, 2] > 0).all() and (uv >= -0.5 - 1e-3).all() and (uv <= 31.5 + 1e-3).all()
    train = build_samples(seq, world, fen=400, crop=32, n_points=128, mode="train", seed=1)
    assert len({tuple(x["crop"]) for x in train}) > 1  # random crops
    # DeepI2P's scene settings draw from their own random stream: crops and map points stay
    train2 = build_samples(seq, world, fen=400, crop=32, n_points=128, mode="train", seed=1, scene_points=64, scene_radius=2.0)
    for a, b in zip(train, train2):
        np.testing.assert_array_equal(a["crop"], b["crop"])
        np.testing.assert_array_equal(a["points"], b["points"])
        assert b["scene_points"].shape == (64, 3)
    assert not np.array_equal(train[0]["scene_points"][:64], train2[0]["scene_points"])
    path = write_cache(tmp_path / "cache" / "test.h5", samples)
    ds = E2PDataset(path, standalone=True)
    assert len(ds) == len(samples)
    np.testing.assert_array_equal(ds[1]["events"], samples[1]["events"])
    # the bulk read gives every item as indexing does: same keys, dtypes, shapes, values
    for one, bulk in zip([ds[i] for i in range(len(ds))], ds.all_items(), strict=True):
        assert one.keys() == bulk.keys()
        for k in one:
            if isinstance(one[k], np.ndarray):
                assert one[k].dtype == bulk[k].dtype and one[k].tobytes() == bulk[k].tobytes() and one[k].shape == bulk[k].shape, k
            else:
                assert type(one[k]) is type(bulk[k]) and one[k] == bulk[k], k
    path2 = write_cache(tmp_path / "cache" / "train.h5", train2)  # with DeepI2P's scene points
    ds2 = E2PDataset(path2, standalone=True)
    for one, bulk in zip([ds2[i] for i in range(len(ds2))], ds2.all_items(), strict=True):
        assert one.keys() == bulk.keys() and all(np.array_equal(one[k], bulk[k]) for k in one)
    batch = collate_e2p([ds[0], ds[1]])
    assert isinstance(batch["events"], EventBatch) and batch["events"].batch_size == 2
    assert batch["frame"].shape == (2, 1, 32, 32) and batch["points"].shape == (2, 128, 3)
    assert not (tmp_path / "cache" / "test.h5.partial").exists()
    # an interrupted build is never read as complete
    with h5py.File(tmp_path / "cache" / "half.h5", "w") as f:
        f.create_dataset("t", data=np.zeros(1))
    with pytest.raises(ValueError, match="incomplete cache"):
        E2PDataset(tmp_path / "cache" / "half.h5", standalone=True)
    # an empty frustum names the time
    with pytest.raises(ValueError, match="empty frustum at t="):
        build_samples(seq, world + 1000.0, fen=500, crop=32, n_points=16)
    # the CLI end to end
    from tasks.data.cli import build

    rep = build(tmp_path / "syn", tmp_path / "cli", {"train": ["indoor_flying1"], "test": ["indoor_flying4"]}, fen=500, n_points=64, crop=32)
    assert rep["splits"]["train"]["samples"] > 0 and (tmp_path / "cli" / "samples_test.png").exists()
    # a per-split stride: half-overlapping test windows give (about) twice the queries
    rep2 = build(tmp_path / "syn", tmp_path / "cli2", {"test": ["indoor_flying4"]}, fen=500, n_points=64, crop=32, strides={"test": 250})
    n1, n2 = rep["splits"]["test"]["samples"], rep2["splits"]["test"]["samples"]
    assert 2 * n1 - 2 <= n2 <= 2 * n1
    # a refractory filter before windowing: fewer events, so no more windows than before
    rep3 = build(tmp_path / "syn", tmp_path / "cli3", {"test": ["indoor_flying4"]}, fen=500, n_points=64, crop=32, refractory=0.02)
    assert 0 < rep3["refractory_kept"]["indoor_flying4"] < 1 and rep3["refractory_s"] == 0.02
    assert 0 < rep3["splits"]["test"]["samples"] <= n1


def test_refractory_filter_matches_the_reference_and_wraps_a_sequence(mvsec_dir):
    from tasks.data.filters import RefractoryFiltered, refractory_mask, refractory_mask_reference

    rng = np.random.default_rng(3)
    n = 4000
    x, y = rng.integers(0, 6, n), rng.integers(0, 5, n)  # few pixels: long per-pixel runs
    t = np.sort(rng.uniform(0, 0.05, n))
    t[100:110] = t[100]  # equal times (a simulator burst) on one pixel
    x[100:110], y[100:110] = 7, 3  # a pixel no other event uses
    for period in (0.0, 1e-4, 1e-3, 1e-2):
        np.testing.assert_array_equal(refractory_mask(x, y, t, period), refractory_mask_reference(x, y, t, period))
    keep = refractory_mask(x, y, t, 1e-3)
    assert 0 < keep.sum() < n and keep[100] and not keep[101:110].any()  # one event per burst
    for px in {(a, b) for a, b in zip(x, y)}:  # kept events of a pixel are >= period apart
        sel = keep & (x == px[0]) & (y == px[1])
        assert (np.diff(t[sel]) >= 1e-3).all()
    assert refractory_mask(x[:0], y[:0], t[:0], 1e-3).shape == (0,)
    with pytest.raises(ValueError, match="period"):
        refractory_mask(x, y, t, -1.0)
    with pytest.raises(ValueError, match="NaN"):
        refractory_mask(x, y, np.where(np.arange(n) == 5, np.nan, t), 1e-3)
    # the wrapper: filtered events, everything else from the sequence
    root = mvsec_dir[0]
    seq = MVSECSequence(root / "seqA_data.hdf5")
    f = RefractoryFiltered(seq, 0.05)
    ev = seq.events()
    np.testing.assert_array_equal(f.events(), ev[refractory_mask(ev[:, 0], ev[:, 1], ev[:, 2], 0.05)])
    assert 0 < len(f) < len(seq) and f.kept_fraction == len(f) / len(seq)
    assert f.name == seq.name and f.calib is seq.calib and len(f.times()) == len(f)
    np.testing.assert_array_equal(f.events_between(0.2, 0.4), f.events()[(f.times() >= 0.2) & (f.times() < 0.4)])


def test_crop_window_matches_a_per_event_loop():
    """The one event-window helper (flow, reconstruction and E2P windows): events inside the
    crop, in crop pixels, time from the window start; order kept; empty crops give [0, 4]."""
    from tasks.data.windows import crop_window

    rng = np.random.default_rng(0)
    ev = np.stack([rng.integers(0, 346, 500), rng.integers(0, 260, 500), np.sort(rng.uniform(10.0, 10.05, 500)),
                   rng.choice([-1.0, 1.0], 500)], 1)
    x0, y0, w, h, t0 = 40, 30, 64, 48, 10.01
    rows = [[x - x0, y - y0, np.float32(t - t0), p] for x, y, t, p in ev if x0 <= x < x0 + w and y0 <= y < y0 + h]
    got = crop_window(ev, t0, x0, y0, w, h)
    assert got.dtype == np.float32 and got.shape == (len(rows), 4) and 0 < len(rows) < 500
    np.testing.assert_array_equal(got, np.array(rows, np.float32))
    assert crop_window(ev, t0, 400, 0, 10, 10).shape == (0, 4)


def test_voxel_downsample_keeps_the_reference_points_in_order():
    """The packed-key fast path keeps the first point of every cell, in input order, as the
    row-wise reference does: negative coordinates, repeated cells, one cell, float32, a span
    too wide to pack (the reference itself) and the empty case."""
    rng = np.random.default_rng(0)
    clouds = [rng.normal(0, 3, (20000, 3)),                              # negative and positive cells
              np.repeat(rng.uniform(-1, 1, (300, 3)), 7, axis=0)[rng.permutation(2100)],  # many repeats, shuffled
              np.full((50, 3), 0.01),                                    # one cell
              rng.uniform(-2, 2, (5000, 3)).astype(np.float32),
              np.array([[0.0, 0.0, 0.0], [1e17, -1e17, 1e17], [0.01, 0.0, 0.0]]),  # span over 2**62 cells
              np.zeros((0, 3))]
    for pts in clouds:
        fast, ref = voxel_downsample(pts, 0.05), voxel_downsample_reference(pts, 0.05)
        assert fast.dtype == pts.dtype and np.array_equal(fast, ref)
    assert len(voxel_downsample(clouds[2], 0.05)) == 1
    assert len(voxel_downsample(clouds[1], 0.05)) <= 300
