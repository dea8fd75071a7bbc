"""Each known way to hand the library or a reader bad data: a named error (type and message),
or the documented result, never silent garbage or a crash deep inside numpy, torch or h5py."""
from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import ep2t
from ep2t import EP2T, EP2TConfig, EventBatch
from ep2t.transforms import ToEventBatch


# --------------------------------------------------------------------------------------
# EventBatch: time
# --------------------------------------------------------------------------------------
def _xyp(n):
    rng = np.random.default_rng(0)
    return rng.integers(0, 8, n), rng.integers(0, 8, n), rng.integers(0, 2, n)


def test_absolute_float_seconds_with_t0_zero_are_refused():
    x, y, p = _xyp(500)
    t = 1.5e9 + np.sort(np.random.default_rng(1).uniform(0, 0.05, 500))
    with pytest.raises(ValueError, match=r"float32 cannot resolve these timestamps.*pass the window start as t0"):
        EventBatch.from_array(np.stack([x, y, t, p], 1), 8, 8, t0=0.0)
    b = EventBatch.from_array(np.stack([x, y, t, p], 1), 8, 8)   # the default t0 (first stamp) is fine
    assert float(b.t.max()) > 0.04


def test_nanoseconds_since_the_epoch_with_t0_zero_are_refused():
    x, y, p = _xyp(300)
    t = np.int64(1_700_000_000) * 10**9 + np.sort(np.random.default_rng(2).integers(0, 50_000_000, 300))
    cols = np.stack([x.astype(np.int64), y.astype(np.int64), t, p.astype(np.int64)], 1)
    with pytest.raises(ValueError, match="float32 cannot resolve"):
        EventBatch.from_array(cols, 8, 8, time_unit="ns", t0=0)


def test_int64_overflow_and_uint64_are_named():
    cols = np.array([[1, 1, 2**62, 1], [2, 2, 2**62 + 10, 0]], dtype=np.int64)
    with pytest.raises(ValueError, match="overflow int64"):
        EventBatch.from_array(cols, 8, 8, time_unit="us", t0=-(2**62))
    ev = np.zeros(2, dtype=[("x", np.int16), ("y", np.int16), ("t", np.uint64), ("p", np.int8)])
    ev["t"] = [2**63 + 5, 2**63 + 9]
    with pytest.raises(ValueError, match="do not fit int64"):
        EventBatch.from_tonic(ev, (8, 8, 2))


def test_float16_stamps_and_fractional_t0_on_integers():
    x, y, p = _xyp(10)
    with pytest.raises(ValueError, match="float16, which resolves only"):
        EventBatch.from_samples([torch.stack([torch.tensor(x), torch.tensor(y), torch.arange(10.0), torch.tensor(p)], 1).half()], 8, 8)
    cols = np.stack([x, y, np.arange(10, dtype=np.int64) + 1, p], 1)
    b = EventBatch.from_array(cols, 8, 8, t0=0.5)   # integer stamps, fractional window start: not truncated
    np.testing.assert_allclose(b.t[0].numpy(), np.arange(10) + 0.5)


def test_one_event_packed_structured_arrays():
    for dtype in ([("x", "<u2"), ("y", "<u2"), ("t", "<i8"), ("p", "i1")],            # packed, 13 bytes
                  [("t", "<i8"), ("x", "<i2"), ("y", "<i2"), ("p", "<i2")],            # another order
                  [("x", "<i8"), ("y", "<i8"), ("p", "<i8"), ("t", "<i8")]):           # wide fields
        ev = np.zeros(1, dtype=dtype)
        ev["x"], ev["y"], ev["t"], ev["p"] = 3, 2, 7, 1
        b = EventBatch.from_tonic(ev, (8, 8, 2))
        assert b.events[0, 0].tolist() == [3.0, 2.0, 0.0, 1.0]
        assert ToEventBatch((8, 8, 2))(ev).lengths.tolist() == [1]


def test_string_complex_arrays_and_non_integer_bins():
    with pytest.raises(ValueError, match="string arrays"):
        EventBatch.from_array(np.array([["1", "2", "3", "1"]]), 8, 8)
    with pytest.raises(ValueError, match="complex arrays"):
        EventBatch.from_array(np.ones((2, 4), np.complex64), 8, 8)
    b = EventBatch.from_array(np.array([[1, 1, 0.0, 1], [2, 2, 0.1, -1]]), 8, 8)
    with pytest.raises(ValueError, match=r"bins must be an int >= 1, got 2.5"):
        ep2t.voxel_grid(b, bins=2.5)
    with pytest.raises(ValueError, match=r"frames must be an int >= 1"):
        ep2t.EStatistic(frames=0)


# --------------------------------------------------------------------------------------
# readers
# --------------------------------------------------------------------------------------
def _mvsec(tmp_path, t_dtype=np.float64, shuffle=False, n=50):
    from tasks.synthetic.geometry import Pinhole, look_at
    from tasks.synthetic.sensors import T_CAM_LIDAR
    from tasks.synthetic.writers import write_mvsec

    cam = Pinhole(8, 6, 5.0, 5.0, 4.0, 3.0)
    ev = np.zeros(n, dtype=[("x", np.int16), ("y", np.int16), ("t", np.float64), ("p", np.int8)])
    ev["t"], ev["p"] = np.linspace(0, 1, n), 1
    P = np.stack([look_at(np.array([0.0, 0, 1]), np.array([1.0, 0, 1]))] * 3)
    files = write_mvsec(tmp_path, "s", ev, np.zeros((2, 6, 8), np.uint8), np.array([0.2, 0.6]), P, np.array([0.0, 0.5, 1.0]),
                        np.ones((2, 6, 8)), np.array([0.2, 0.6]), np.zeros((2, 2, 6, 8)), np.array([0.2, 0.6]),
                        [np.ones((3, 4), np.float32)], np.array([0.5]), cam, T_CAM_LIDAR)
    if t_dtype is not np.float64 or shuffle:
        with h5py.File(files["data"], "r+") as f:
            a = f["davis/left/events"][:]
            if shuffle:
                a = a[::-1]
            del f["davis/left/events"]
            f.create_dataset("davis/left/events", data=a.astype(t_dtype))
    return files


@pytest.mark.parametrize("dtype", [np.float32, np.int64])
def test_mvsec_events_of_the_wrong_dtype(tmp_path, dtype):
    from tasks.data.mvsec import MVSECSequence

    files = _mvsec(tmp_path, dtype)
    with pytest.raises(ValueError, match=rf"'davis/left/events' is {np.dtype(dtype)}, expected float64"):
        MVSECSequence(files["data"])


def test_mvsec_unsorted_events_and_e2p_build_refuses(tmp_path):
    from tasks.data.cli import build
    from tasks.data.mvsec import MVSECSequence

    files = _mvsec(tmp_path / "bad", shuffle=True)
    with pytest.raises(ValueError, match=r"column t: times are not sorted \(row 1 goes back in time\)"):
        MVSECSequence(files["data"])
    # a sequence with fewer events than one window: the builder stops, no manifest is written
    good = _mvsec(tmp_path / "short")
    good["data"].rename(tmp_path / "short" / "indoor_flying1_data.hdf5")
    good["gt"].rename(tmp_path / "short" / "indoor_flying1_gt.hdf5")
    with pytest.raises(ValueError, match="fewer than one 400-event window"):
        build(tmp_path / "short", tmp_path / "cache", {"train": ["indoor_flying1"]}, fen=400)
    assert not (tmp_path / "cache" / "manifest.json").exists()


@pytest.mark.parametrize("content", [b"", b"\x89HDF\r\n\x1a\n" + b"\0" * 40, b"x y t p\n1 2 3 4\n"], ids=["empty", "truncated", "text"])
def test_unreadable_hdf5_names_the_file(tmp_path, content):
    from tasks.data.mvsec import MVSECSequence
    from tasks.data.vector import VECtorSequence

    p = tmp_path / "s_data.hdf5"
    p.write_bytes(content)
    with pytest.raises(ValueError, match=rf"{p}: the MVSEC data file is not a readable HDF5 file"):
        MVSECSequence(p)
    with pytest.raises(ValueError, match=rf"{p}: the VECtor events file is not a readable HDF5 file"):
        VECtorSequence(p)


def _vector(tmp_path):
    from tasks.synthetic.geometry import Pinhole, look_at
    from tasks.synthetic.sensors import T_CAM_LIDAR
    from tasks.synthetic.writers import write_vector

    cam = Pinhole(8, 6, 5.0, 5.0, 4.0, 3.0)
    ev = np.zeros(60, dtype=[("x", np.int16), ("y", np.int16), ("t", np.float64), ("p", np.int8)])
    ev["t"], ev["p"], ev["x"] = np.linspace(0, 0.2, 60), 1, 3
    P = np.stack([look_at(np.array([0.0, 0, 1]), np.array([1.0, 0, 1]))] * 3)
    return write_vector(tmp_path, "s", ev, P, np.array([0.0, 0.1, 0.2]), np.ones((5, 3)), cam, T_CAM_LIDAR)


@pytest.mark.parametrize("damage,message", [
    ("zero_ms", r"ms_to_idx: entry \d+ is 0, which is not the first event"),
    ("float_t", r"'events/t' is float32, expected integer microseconds"),
    ("short_x", r"'events/x' has shape \(30,\), but 'events/t' has 60 entries"),
])
def test_vector_tables_are_checked(tmp_path, damage, message):
    from tasks.data.vector import VECtorSequence

    files = _vector(tmp_path)
    with h5py.File(files["events"], "r+") as f:
        if damage == "zero_ms":
            f["ms_to_idx"][...] = 0
        elif damage == "float_t":
            t = f["events/t"][:]
            del f["events/t"]
            f.create_dataset("events/t", data=t.astype(np.float32))
        else:
            x = f["events/x"][:30]
            del f["events/x"]
            f.create_dataset("events/x", data=x)
    with pytest.raises(ValueError, match=message):
        VECtorSequence(files["events"])


def test_pcd_without_data_or_points(tmp_path):
    from tasks.data.vector import read_pcd

    p = tmp_path / "m.pcd"
    p.write_bytes(b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\n")
    with pytest.raises(ValueError, match="no DATA line"):
        read_pcd(p)
    p.write_bytes(b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nDATA ascii\n1 2 3\n")
    with pytest.raises(ValueError, match="lacks POINTS"):
        read_pcd(p)


def _ecd(tmp_path):
    d = tmp_path / "ecd"
    d.mkdir()
    (d / "events.txt").write_text("0.1 1 2 1\n0.2 3 4 0\n")
    (d / "images.txt").write_text("0.1 images/frame_00000000.png\n")
    (d / "groundtruth.txt").write_text("0.0 0 0 0 0 0 0 1\n1.0 1 0 0 0 0 0 1\n")
    (d / "calib.txt").write_text("200 200 120 90 0 0 0 0 0\n")
    return d


def test_ecd_text_files_are_checked(tmp_path):
    from tasks.data.ecd import ECDSequence

    d = _ecd(tmp_path)
    s = ECDSequence(d)
    assert len(s.frames()[0]) == 1 and s.poses.at(0.5).shape == (4, 4) and s.calibration()["K"][0, 0] == 200
    (d / "images.txt").write_text("0.1\n")
    with pytest.raises(ValueError, match=r"images.txt: line 1 '0.1' \(1 columns\); expected 'timestamp images/"):
        s.frames()
    (d / "groundtruth.txt").write_text("0.0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="7 columns, expected 8"):
        ECDSequence(d).poses
    (d / "groundtruth.txt").write_text("0.0 0 0 0 0 0 0 0\n1.0 0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"quaternion 0 is \[0.0, 0.0, 0.0, 0.0\] \(zero or not finite\)"):
        ECDSequence(d).poses
    for bad in ("200 200\n", "0 200 120 90\n", "a b c d\n"):
        (d / "calib.txt").write_text(bad)
        with pytest.raises(ValueError, match="calib.txt: .*(not a calibration|not numbers)"):
            ECDSequence(d).calibration()
    for pol in ("2", "0.5"):
        (d / "events.txt").write_text(f"0.1 1 2 {pol}\n0.2 3 4 0\n")
        with pytest.raises(ValueError, match=r"polarity values .* are not 0/1"):
            ECDSequence(d)
    (d / "events.txt").write_text("0.2 1 2 1\n0.1 3 4 0\n")
    with pytest.raises(ValueError, match=r"timestamps decrease at line 2; ECD events must be in time order"):
        ECDSequence(d)


def test_damaged_pose_matrices(tmp_path):
    from tasks.data.common import PoseTrack
    from tasks.data.mvsec import MVSECSequence

    with pytest.raises(ValueError, match=r"pose 1 has a rotation block that is not a rotation"):
        PoseTrack(np.array([0.0, 1.0]), np.stack([np.eye(4), np.zeros((4, 4))]), "gt")
    files = _mvsec(tmp_path)
    with h5py.File(files["gt"], "r+") as f:
        f["davis/left/pose"][1] = np.nan
    with pytest.raises(ValueError, match=r"davis/left/pose: pose 1 is not finite"):
        MVSECSequence(files["data"]).poses


# --------------------------------------------------------------------------------------
# caches and saved models
# --------------------------------------------------------------------------------------
def test_half_rebuilt_e2p_cache_is_refused(tmp_path):
    from tasks.data.e2p import E2PDataset, write_cache

    d = tmp_path / "cache"
    s = {"events": np.zeros((3, 4), np.float32), "frame": np.zeros((4, 4), np.uint8), "points": np.zeros((2, 3), np.float32),
         "T_cw": np.eye(4), "K": np.eye(3), "crop": np.zeros(2, np.int64), "t": 0.0, "frame_dt": 0.0, "n_in_frustum": 2, "seq": "a"}
    write_cache(d / "train.h5", [s], {"build_id": "new"})
    write_cache(d / "test.h5", [s], {"build_id": "old"})
    with pytest.raises(ValueError, match="no manifest.json beside it"):
        E2PDataset(d / "train.h5")
    (d / "manifest.json").write_text(json.dumps({"build_id": "new"}))
    assert len(E2PDataset(d / "train.h5")) == 1
    with pytest.raises(ValueError, match=r"written by build 'old', but .* is build 'new'"):
        E2PDataset(d / "test.h5")


def _tiny():
    return EP2T(EP2TConfig(centres=(3, 3, 2), k=4, la_channels=(4, 8), fp_channels=(8,), head_hidden=8, feature_dim=8))


def test_ep2t_load_requires_the_whole_config(tmp_path):
    m = _tiny()
    m.save(tmp_path / "m.pt")
    blob = torch.load(tmp_path / "m.pt", weights_only=True)
    old = dict(blob, config={k: v for k, v in blob["config"].items() if k != "k"})
    torch.save(old, tmp_path / "old.pt")
    with pytest.raises(ValueError, match=r"lacks fields \['k'\]"):
        EP2T.load(tmp_path / "old.pt")
    torch.save({k: v for k, v in blob.items() if k != "config"}, tmp_path / "noconf.pt")
    with pytest.raises(ValueError, match="has no 'config' entry"):
        EP2T.load(tmp_path / "noconf.pt")
    torch.save(dict(blob, config=dict(blob["config"], feature_dim=16)), tmp_path / "misfit.pt")
    with pytest.raises(ValueError, match="the weights do not fit the stored config"):
        EP2T.load(tmp_path / "misfit.pt")
    # version 0.1 stored height/width (never read): dropped, the model loads
    torch.save(dict(blob, config=dict(blob["config"], height=256, width=256)), tmp_path / "v01.pt")
    assert EP2T.load(tmp_path / "v01.pt").config == m.config


def test_frame_stamps_that_cannot_pair_frames_with_events_are_refused(tmp_path):
    """ECD images.txt in microseconds, reversed or outside the events; MVSEC reversed stamps,
    fewer stamps than frames, or frames of another size than the calibration's."""
    from tasks.data.ecd import ECDSequence
    from tasks.data.mvsec import MVSECSequence

    d = _ecd(tmp_path)
    (d / "images.txt").write_text("100000 images/frame_00000000.png\n150000 images/frame_00000001.png\n")
    with pytest.raises(ValueError, match="the frame stamps look like microseconds"):
        ECDSequence(d).frames()
    (d / "images.txt").write_text("0.2 images/frame_00000000.png\n0.1 images/frame_00000001.png\n")
    with pytest.raises(ValueError, match="frame stamps are not increasing at frame 1"):
        ECDSequence(d).frames()
    (d / "images.txt").write_text("50 images/frame_00000000.png\n")
    with pytest.raises(ValueError, match="belong to another recording"):
        ECDSequence(d).frames()
    files = _mvsec(tmp_path / "m")

    def frames():
        seq = MVSECSequence(files["data"])
        try:
            return len(seq.frames()[1])
        finally:
            seq._f.close()  # the file must be closed before the next damage is written

    assert frames() == 2
    with h5py.File(files["data"], "r+") as f:
        ts = f["davis/left/image_raw_ts"][:]
        f["davis/left/image_raw_ts"][...] = ts[::-1]
    with pytest.raises(ValueError, match="image_raw_ts: frame stamps are not increasing"):
        frames()
    with h5py.File(files["data"], "r+") as f:
        del f["davis/left/image_raw_ts"]
        f.create_dataset("davis/left/image_raw_ts", data=ts[:1])
    with pytest.raises(ValueError, match="2 frames but 1 frame stamps"):
        frames()
    with h5py.File(files["data"], "r+") as f:
        del f["davis/left/image_raw_ts"], f["davis/left/image_raw"]
        f.create_dataset("davis/left/image_raw_ts", data=ts)
        f.create_dataset("davis/left/image_raw", data=np.zeros((2, 5, 8), np.uint8))
    with pytest.raises(ValueError, match="frames are 8x5 but the calibration says 8x6"):
        frames()


def test_polarity_and_calibration_values_are_checked(tmp_path):
    from tasks.data.mvsec import MVSECSequence, read_kalibr
    from tasks.data.vector import VECtorSequence

    files = _mvsec(tmp_path / "m")
    with h5py.File(files["data"], "r+") as f:
        ev = f["davis/left/events"][:]
        ev[3, 3] = 2.0
        f["davis/left/events"][...] = ev
    seq = MVSECSequence(files["data"])
    with pytest.raises(ValueError, match=r"polarity values \[2.0\] are not the format's \[-1.0, 1.0\]"):
        seq.events()
    seq._f.close()
    calib = next(Path(files["data"]).parent.glob("camchain*.yaml"))
    text = calib.read_text()
    for bad, match in ((re.sub(r"intrinsics: \[[^\]]*\]", "intrinsics: [0.0, 5.0, 4.0, 3.0]", text), "fx, fy > 0"),
                       (re.sub(r"intrinsics: \[[^\]]*\]", "intrinsics: [5.0, 5.0, 4.0]", text), "expected \\[fx, fy, cx, cy\\]")):
        calib.write_text(bad)
        with pytest.raises(ValueError, match=match):
            read_kalibr(calib)
    vec = _vector(tmp_path / "v")
    with h5py.File(vec["events"], "r+") as f:
        p = f["events/p"][:]
        p[5] = 7
        f["events/p"][...] = p
    with pytest.raises(ValueError, match=r"polarity values \[7.0\] are not the format's \[0, 1\]"):
        VECtorSequence(vec["events"]).events()


def test_ncaltech_files_that_are_no_recording_and_empty_class_folders(tmp_path):
    from tasks.data.recognition import ncaltech101, read_ncaltech_bin

    rng = np.random.default_rng(0)
    noise = tmp_path / "noise.bin"
    noise.write_bytes(rng.integers(0, 256, 5 * 400, dtype=np.uint8).tobytes())
    with pytest.raises(ValueError, match="outside N-Caltech101's 240x180 pixels"):
        read_ncaltech_bin(noise)
    text = tmp_path / "text.bin"
    text.write_bytes(("0.125 17 42 1\n" * 100).encode()[: 5 * 250])
    with pytest.raises(ValueError, match="timestamps step back|outside N-Caltech101"):
        read_ncaltech_bin(text)
    from tasks.synthetic.writers import write_ncaltech_bin  # the project's writer of real .bin files

    root = tmp_path / "Caltech101"
    for c in ("airplanes", "faces"):
        (root / c).mkdir(parents=True)
        for i in range(3):
            write_ncaltech_bin(root / c / f"image_{i:04d}.bin", rng.integers(0, 240, 50), rng.integers(0, 180, 50),
                               np.sort(rng.integers(0, 300_000, 50)), rng.integers(0, 2, 50))
    assert len(read_ncaltech_bin(root / "faces" / "image_0000.bin")) == 50  # a real recording passes
    assert len(ncaltech101(root, "train").classes) == 2
    (root / "empty_class").mkdir()
    with pytest.raises(ValueError, match=r"class folders without .bin files: \['empty_class'\]"):
        ncaltech101(root, "train")


def test_reconstruction_windows_that_miss_the_events_stop_before_training(tmp_path):
    """Frames that mostly lie after the events (stamps from another clock or a cut event file):
    most windows would be empty; the dataset refuses instead of training on nothing."""
    from PIL import Image

    from tasks.data.windows import check_window_counts
    from tasks.experiments.generalisation.reconstruction import ReconConfig, ReconWindows

    d = _ecd(tmp_path)
    (d / "images").mkdir()
    stamps = [0.12, 0.15, 0.5, 0.9, 1.3, 1.7]
    for i in range(len(stamps)):
        Image.fromarray(np.zeros((8, 8), np.uint8)).save(d / "images" / f"frame_{i:08d}.png")
    ev = "\n".join(f"{t:.4f} 1 1 {i % 2}" for i, t in enumerate(np.linspace(0.1, 0.2, 40)))
    (d / "events.txt").write_text(ev + "\n")
    (d / "images.txt").write_text("".join(f"{t} images/frame_{i:08d}.png\n" for i, t in enumerate(stamps)))
    with pytest.raises(ValueError, match=r"of \d event windows are empty; the frame stamps do not meet the events"):
        ReconWindows([d], ReconConfig(crop=8), train=True, seed=0, align="end")
    check_window_counts([3, 0, 5, 0], "x")  # half empty is tolerated
    with pytest.raises(ValueError, match="3 of 4 event windows are empty"):
        check_window_counts([3, 0, 0, 0], "x")
