"""Bad input, fuzzed: every case ends in a result or a documented error, never a crash.

A documented error is a specific exception type whose message matches one of the messages
the code documents for that input (``_documented``); any other exception, a ``ValueError``
with an unexpected text included (numpy's or torch's own), fails the test.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import ep2t
from ep2t import EP2T, EP2TConfig, EStatistic, EventBatch
from tasks.data.recognition import read_ncaltech_bin, read_ncars_dat

import re

DOCUMENTED = (ValueError, FileNotFoundError, KeyError, TypeError)

# the messages each entry point documents
EVENTS = [r"outside \[0, ", r"NaN or inf", r"polarity", r"not sorted", r"expected an \[N, 4\] array", r"float32 cannot resolve",
          r"before the window start", r"timestamps are bool", r"column [xy] is bool", r"overflow int64", r"do not fit int64",
          r"columns=.* must be a permutation", r"must be a positive int"]
READERS = [r"not a readable HDF5 file", r"missing key", r"malformed", r"columns?, expected", r"truncated", r"not sorted",
           r"non-finite", r"cannot be read", r"header", r"event size", r"PCD", r"expected float64", r"expected integer",
           r"shape", r"ms_to_idx", r"quaternion", r"pose \d+", r"polarity values", r"not a \.dat file", r"no poses",
           r"not found", r"timestamps decrease", r"not an N-Caltech101 .bin recording", r"frame stamps", r"intrinsics",
           r"calibration says"]


def _documented(err: Exception, patterns) -> None:
    """Re-raise ``err`` unless it is a documented type with a documented message."""
    if not isinstance(err, DOCUMENTED) or not any(re.search(p, str(err)) for p in patterns):
        raise err

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=150, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(0, 30), st.integers(0, 6)), elements=floats),
       st.integers(1, 40), st.integers(1, 40), st.sampled_from(["xytp", "txyp", "ptyx"]), st.booleans())
def test_from_array_fuzz(arr, h, w, cols, sort):
    try:
        b = EventBatch.from_array(arr, h, w, columns=cols, sort=sort)
    except Exception as e:
        _documented(e, EVENTS)
        return
    # accepted input is valid: finite, inside the sensor, +-1 polarity, non-negative time
    v = b.events[b.mask]
    assert torch.isfinite(v).all()
    assert ((v[:, 0] >= 0) & (v[:, 0] < w) & (v[:, 1] >= 0) & (v[:, 1] < h)).all()
    assert (v[:, 3].abs() == 1).all() and (v[:, 2] >= 0).all()
    out = EStatistic()(b)
    assert out.shape == (1, 13, h, w) and torch.isfinite(out).all()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(-5, 70), st.integers(-5, 50), st.integers(0, 10**7), st.sampled_from([0, 1, True, 2, -1])),
                max_size=40),
       st.sampled_from([np.int16, np.int32, np.uint16, np.float32]))
def test_from_tonic_fuzz(rows, xy_dtype):
    ev = np.zeros(len(rows), dtype=[("x", xy_dtype), ("y", xy_dtype), ("t", np.int64), ("p", np.int8)])
    for i, (x, y, t, p) in enumerate(rows):
        ev[i] = (max(x, 0) if xy_dtype == np.uint16 else x, max(y, 0) if xy_dtype == np.uint16 else y, t, int(p))
    try:
        b = EventBatch.from_tonic(ev, (64, 48, 2), sort=True)
    except Exception as e:
        _documented(e, EVENTS)
        return
    assert ep2t.count_image(b).sum() == int(b.lengths.sum())


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 60), st.integers(0, 2**31 - 1), st.booleans(), st.booleans())
def test_ep2t_fuzz_zero_one_constant(n, seed, constant_time, duplicate):
    rng = np.random.default_rng(seed)
    a = np.stack([rng.integers(0, 16, n), rng.integers(0, 12, n), np.sort(rng.random(n)), rng.choice([-1.0, 1.0], n)], 1)
    if constant_time:
        a[:, 2] = 5.0
    if duplicate and n:
        a[:] = a[0]
    b = EventBatch.from_samples([a, a[: n // 2]], 12, 16)
    torch.manual_seed(0)
    m = EP2T(EP2TConfig(centres=(3, 3, 2), k=4, la_channels=(4, 8), fp_channels=(8,), head_hidden=8, feature_dim=8)).eval()
    out = m(b)
    assert out.shape == (2, m.out_channels, 12, 16) and torch.isfinite(out).all()
    torch.testing.assert_close(out, m(b, impl="dense"), atol=1e-5, rtol=1e-5)


@settings(max_examples=120, deadline=None)
@given(st.binary(max_size=400))
def test_readers_fuzz_random_bytes(tmp_path_factory, data):
    d = tmp_path_factory.mktemp("fz")
    for name, reader in (("a.bin", read_ncaltech_bin), ("a.dat", read_ncars_dat)):
        p = d / name
        p.write_bytes(data)
        try:
            ev = reader(p)
        except Exception as e:
            _documented(e, READERS)
            continue
        assert ev.dtype.names == ("x", "y", "t", "p") and len(ev) >= 0
    p = d / "x.pcd"
    p.write_bytes(data)
    from tasks.data.vector import read_pcd

    try:
        read_pcd(p)
    except Exception as e:
        _documented(e, READERS)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_mvsec_reader_fuzz_truncated_files(tmp_path_factory, cut):
    from tasks.data.mvsec import MVSECSequence
    from tasks.synthetic.geometry import Pinhole, look_at
    from tasks.synthetic.sensors import T_CAM_LIDAR
    from tasks.synthetic.writers import write_mvsec

    d = tmp_path_factory.mktemp("mv")
    cam = Pinhole(8, 6, 5.0, 5.0, 4.0, 3.0)
    ev = np.zeros(50, dtype=[("x", np.int16), ("y", np.int16), ("t", np.float64), ("p", np.int8)])
    ev["t"], ev["p"] = np.linspace(0, 1, 50), 1
    P = np.stack([look_at(np.array([0.0, 0, 1]), np.array([1.0, 0, 1]))] * 3)
    files = write_mvsec(d, "s", ev, np.zeros((2, 6, 8), np.uint8), np.array([0.2, 0.6]), P, np.array([0.0, 0.5, 1.0]),
                        np.ones((2, 6, 8)), np.array([0.2, 0.6]), np.zeros((2, 2, 6, 8)), np.array([0.2, 0.6]),
                        [np.ones((3, 4), np.float32)], np.array([0.5]), cam, T_CAM_LIDAR)
    raw = files["data"].read_bytes()
    files["data"].write_bytes(raw[: min(cut, len(raw))])
    try:
        s = MVSECSequence(files["data"])
        s.events_between(s.t_start, s.t_end)
    except Exception as e:
        _documented(e, READERS)


_cell = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32).map(repr), st.integers(-5, 400).map(str),
                  st.sampled_from(["", "x", "1e400", "-", "nan"]))


@settings(max_examples=80, deadline=None)
@given(st.lists(st.lists(_cell, min_size=0, max_size=6), max_size=12))
@example(rows=[["0.0", "0.0", "0.0", "0.0"], ["-1.0", "0.0", "0.0", "0.0"]])  # time going back: found by a CI run
def test_ecd_reader_fuzz_text(tmp_path_factory, rows):
    """events.txt with random numbers/garbage per cell: a sequence or a documented error."""
    from tasks.data.ecd import ECDSequence

    d = tmp_path_factory.mktemp("ecd")
    (d / "events.txt").write_text("\n".join(" ".join(r) for r in rows))
    try:
        s = ECDSequence(d)
    except Exception as e:
        _documented(e, READERS)
        return
    ev = s.events()
    assert ev.shape[1] == 4 and np.isfinite(ev).all()
    assert (np.diff(ev[:, 2]) >= 0).all()
    assert set(np.unique(ev[:, 3])) <= {-1.0, 1.0}
    with pytest.raises(FileNotFoundError):
        s.frames()  # no images.txt: named, not a crash


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 20_000), st.binary(max_size=200))
def test_vector_reader_fuzz_truncated_and_garbage(tmp_path_factory, cut, gt_bytes):
    """VECtor events h5 truncated at random lengths, gt.txt of random bytes."""
    from tasks.data.vector import VECtorSequence
    from tasks.synthetic.geometry import Pinhole, look_at
    from tasks.synthetic.sensors import T_CAM_LIDAR
    from tasks.synthetic.writers import write_vector

    d = tmp_path_factory.mktemp("vec")
    cam = Pinhole(8, 6, 5.0, 5.0, 4.0, 3.0)
    ev = np.zeros(60, dtype=[("x", np.int16), ("y", np.int16), ("t", np.float64), ("p", np.int8)])
    ev["t"], ev["p"], ev["x"] = np.linspace(0, 0.2, 60), 1, 3
    P = np.stack([look_at(np.array([0.0, 0, 1]), np.array([1.0, 0, 1]))] * 3)
    files = write_vector(d, "s", ev, P, np.array([0.0, 0.1, 0.2]), np.ones((5, 3)), cam, T_CAM_LIDAR)
    raw = files["events"].read_bytes()
    files["events"].write_bytes(raw[: min(cut, len(raw))])
    files["gt"].write_bytes(gt_bytes)
    try:
        s = VECtorSequence(files["events"], files["gt"])
        e = s.events_between(s.events(0, 1)[0, 2], s.events(len(s) - 1)[-1, 2] + 1e-3) if len(s) else np.zeros((0, 4))
        assert e.shape[1] == 4
    except Exception as err:
        _documented(err, READERS)
        return
    try:
        s.poses
    except Exception as err:
        _documented(err, READERS)
