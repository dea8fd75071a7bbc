"""EventBatch constructors, conversions, validation and window helpers."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import ep2t
from ep2t import EventBatch, fen_windows, fit_windows, sample_events, select_windows
from tests.conftest import random_sample, tonic_sample


def test_exported_at_top_level():
    assert ep2t.EventBatch is ep2t.events.EventBatch


def test_from_samples_pads_and_masks(rng):
    a, b = random_sample(rng, 5, 10, 12), random_sample(rng, 2, 10, 12)
    batch = EventBatch.from_samples([a, b, np.zeros((0, 4))], height=10, width=12)
    assert batch.events.shape == (3, 5, 4) and batch.events.dtype == torch.float32
    assert batch.lengths.tolist() == [5, 2, 0]
    assert not batch.mask[1, 2:].any() and (batch.events[1, 2:] == 0).all()
    np.testing.assert_allclose(batch.events[0, :, 2].numpy(), a[:, 2] - a[0, 2], atol=1e-7)
    assert batch.max_events == 5 and len(batch) == 3


def test_column_order(rng):
    a = random_sample(rng, 20, 8, 9)
    txyp = a[:, [2, 0, 1, 3]]
    b1 = EventBatch.from_array(a, 8, 9)
    b2 = EventBatch.from_array(txyp, 8, 9, columns="txyp")
    torch.testing.assert_close(b1.events, b2.events)
    b3 = EventBatch.from_array(torch.from_numpy(txyp), 8, 9, columns="TXYP")
    torch.testing.assert_close(b1.events, b3.events)


def test_from_tonic_us_and_polarity(rng):
    ev = tonic_sample(rng, 50, 6, 7)
    b = EventBatch.from_tonic(ev, sensor_size=(7, 6, 2))
    assert (b.height, b.width) == (6, 7)
    np.testing.assert_array_equal(b.p[0].numpy(), np.where(ev["p"] == 1, 1.0, -1.0))
    np.testing.assert_allclose(b.t[0].numpy(), (ev["t"] - ev["t"][0]) * 1e-6, rtol=1e-6, atol=1e-9)
    # bool polarity keeps its sign (tonic's ToVoxelGrid loses it)
    evb = ev.astype([("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", bool)])
    bb = EventBatch.from_tonic([evb], sensor_size=(7, 6, 2))
    torch.testing.assert_close(bb.p, b.p)
    # a dict of columns works too
    bd = EventBatch.from_tonic({k: ev[k] for k in "xytp"}, sensor_size=(7, 6, 2))
    torch.testing.assert_close(bd.events, b.events)


def test_absolute_time_keeps_microseconds():
    # MVSEC: float64 seconds around 1.5e9; VECtor/tonic: int64 microseconds around 1.6e15
    base_s = 1_506_117_000.123456
    steps = np.arange(10) * 1e-6
    a = np.stack([np.zeros(10), np.zeros(10), base_s + steps, np.ones(10)], 1)
    b = EventBatch.from_array(a, 4, 4)
    # float64 spacing at 1.5e9 s is 2.4e-7 s: sub-microsecond error is all the input holds
    np.testing.assert_allclose(b.t[0].numpy(), steps, atol=2.5e-7)
    assert (np.diff(b.t[0].numpy()) > 0).all()
    us = np.int64(1_600_000_000_000_000) + np.arange(10, dtype=np.int64)
    ev = np.zeros(10, dtype=[("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", np.int8)])
    ev["t"] = us
    b2 = EventBatch.from_tonic(ev, (4, 4, 2))
    np.testing.assert_allclose(b2.t[0].numpy(), np.arange(10) * 1e-6, rtol=1e-6, atol=1e-12)
    # the naive float32 cast would collapse all of them
    assert len(np.unique(np.float32(base_s + steps))) < 3


def test_explicit_t0(rng):
    a = random_sample(rng, 5, 4, 4) + np.array([0, 0, 10.0, 0])
    b = EventBatch.from_array(a, 4, 4, t0=9.5)
    np.testing.assert_allclose(b.t[0].numpy(), a[:, 2] - 9.5, rtol=1e-6)
    with pytest.raises(ValueError, match="before the window start"):
        EventBatch.from_array(a, 4, 4, t0=11.0)


def test_packed_roundtrip(rng):
    samples = [random_sample(rng, n, 9, 11) for n in (3, 0, 7)]
    b = EventBatch.from_samples(samples, 9, 11)
    ev, bi = b.to_packed()
    assert ev.shape == (10, 4) and bi.tolist() == [0] * 3 + [2] * 7
    b2 = EventBatch.from_packed(ev, bi, batch_size=3, height=9, width=11)
    torch.testing.assert_close(b2.events, b.events)
    assert torch.equal(b2.mask, b.mask)
    # unsorted batch index: rows regroup by sample, order inside a sample kept
    perm = torch.tensor([3, 0, 4, 1, 5, 2, 6, 7, 8, 9])
    b3 = EventBatch.from_packed(ev[perm], bi[perm], 3, 9, 11)
    torch.testing.assert_close(b3.events, b.events)
    # trailing empty samples need the explicit batch size
    b4 = EventBatch.from_packed(ev[:3], bi[:3], batch_size=4, height=9, width=11)
    assert b4.lengths.tolist() == [3, 0, 0, 0]
    assert [u.shape[0] for u in b.unbind()] == [3, 0, 7]


def test_collate_and_to(rng):
    b1 = EventBatch.from_samples([random_sample(rng, 4, 5, 5)], 5, 5)
    b2 = EventBatch.from_samples([random_sample(rng, 6, 5, 5), random_sample(rng, 1, 5, 5)], 5, 5)
    c = EventBatch.collate([b1, b2])
    assert c.lengths.tolist() == [4, 6, 1]
    assert c.to("cpu").events.device.type == "cpu"
    with pytest.raises(ValueError, match="different sensor sizes"):
        EventBatch.collate([b1, EventBatch.from_samples([random_sample(rng, 4, 6, 5)], 6, 5)])


def test_max_events_pads_without_duplicating(rng):
    a = random_sample(rng, 30, 5, 5)
    b = EventBatch.from_array(a, 5, 5, max_events=64)
    assert b.max_events == 64 and b.lengths.item() == 30
    with pytest.raises(ValueError, match="max_events"):
        EventBatch.from_array(a, 5, 5, max_events=10)


# ---------------------------------------------------------------- validation errors
@pytest.mark.parametrize(
    "arr, match",
    [
        (np.zeros((5, 3)), r"\[N, 4\]"),
        (np.zeros((2, 5, 4)), r"\[N, 4\]"),
        (np.array([[0, 0, np.nan, 1.0]]), "NaN"),
        (np.array([[np.inf, 0, 0, 1.0]]), "NaN or inf"),
        (np.array([[4, 0, 0, 1.0]]), "x outside"),
        (np.array([[0, -1, 0, 1.0]]), "y outside"),
        (np.array([[0, 0, 0, 2.0], [0, 0, 1, 1.0]]), "unknown polarity encoding"),
        (np.array([[0, 0, 0, 0.0], [0, 0, 1, -1.0]]), "unknown polarity encoding"),
        (np.array([[0, 0, 1.0, 1], [0, 0, 0.5, 1]]), "not sorted.*sort=True"),
    ],
)
def test_bad_input_errors(arr, match):
    with pytest.raises(ValueError, match=match):
        EventBatch.from_array(arr, height=4, width=4)


def test_sort_option():
    arr = np.array([[0, 0, 1.0, 1], [1, 1, 0.5, -1]])
    b = EventBatch.from_array(arr, 4, 4, sort=True)
    assert b.t[0].tolist() == [0.0, 0.5] and b.x[0].tolist() == [1.0, 0.0]


def test_polarity_modes():
    arr = np.array([[0, 0, 0.0, 1], [0, 0, 1.0, 1]])
    assert EventBatch.from_array(arr, 2, 2, polarity="01").p.tolist() == [[1.0, 1.0]]
    with pytest.raises(ValueError, match="not in"):
        EventBatch.from_array(arr * [1, 1, 1, -1], 2, 2, polarity="01")
    with pytest.raises(ValueError, match="polarity="):
        EventBatch.from_array(arr, 2, 2, polarity="signed")


def test_direct_constructor_validation():
    ev = torch.zeros(2, 3, 4)
    ev[..., 3] = 1
    m = torch.ones(2, 3, dtype=torch.bool)
    EventBatch(ev, m, 4, 4)
    with pytest.raises(ValueError, match="mask shape"):
        EventBatch(ev, torch.ones(2, 2, dtype=torch.bool), 4, 4)
    with pytest.raises(ValueError, match="mask must be bool"):
        EventBatch(ev, m.float(), 4, 4)
    with pytest.raises(ValueError, match="float32"):
        EventBatch(ev.double(), m, 4, 4)
    with pytest.raises(ValueError, match=r"\[B, N, 4\]"):
        EventBatch(ev[..., :3], m, 4, 4)
    with pytest.raises(ValueError, match="positive int"):
        EventBatch(ev, m, 0, 4)
    bad = ev.clone()
    bad[0, 0, 3] = 0.0
    with pytest.raises(ValueError, match="polarity"):
        EventBatch(bad, m, 4, 4)
    bad = ev.clone()
    bad[1, 2, 0] = 7
    with pytest.raises(ValueError, match="outside"):
        EventBatch(bad, m, 4, 4)
    # garbage in masked-out rows is ignored
    bad[1, 2] = float("nan")
    m2 = m.clone()
    m2[1, 2] = False
    EventBatch(bad, m2, 4, 4)


def test_from_packed_errors():
    with pytest.raises(ValueError, match="outside"):
        EventBatch.from_packed(torch.zeros(2, 4), torch.tensor([0, 3]), 2, 4, 4)
    with pytest.raises(ValueError, match="integer"):
        EventBatch.from_packed(torch.zeros(2, 4), torch.tensor([0.0, 1.0]), 2, 4, 4)


def test_empty_samples_are_legal():
    b = EventBatch.from_samples([np.zeros((0, 4)), np.zeros((0, 4))], 3, 3)
    assert b.events.shape == (2, 0, 4)
    assert ep2t.count_image(b).shape == (2, 2, 3, 3) and ep2t.count_image(b).abs().sum() == 0
    assert ep2t.EStatistic()(b).abs().sum() == 0


# ---------------------------------------------------------------- windows
def test_fen_windows():
    t = np.arange(100)
    w = fen_windows(t, 30)
    assert w.start.tolist() == [0, 30, 60] and w.stop.tolist() == [30, 60, 90]
    w = fen_windows(t, 30, stride=50, drop_last=False)
    assert w.start.tolist() == [0, 50] and w.stop.tolist() == [30, 80]
    assert len(fen_windows(t, 200)) == 0
    assert fen_windows(t, 200, drop_last=False).stop.tolist() == [100]


def test_fit_windows():
    t = np.array([0.0, 0.1, 0.25, 0.3, 0.9])
    w = fit_windows(t, 0.3)
    assert w.start.tolist() == [0, 3, 4][:3][: len(w)]
    assert len(w) == 3
    np.testing.assert_allclose(w.t_start, [0.0, 0.3, 0.6])
    assert (w.stop - w.start).tolist() == [3, 1, 0]  # the third window is empty, legally
    with pytest.raises(ValueError, match="not sorted"):
        fit_windows(t[::-1], 0.3)


def test_sample_events_and_select_windows():
    idx = sample_events(100, 10, "random", seed=3)
    assert len(set(idx.tolist())) == 10 and (np.diff(idx) > 0).all()
    assert np.array_equal(idx, sample_events(100, 10, "random", seed=3))
    assert sample_events(100, 10, "uniform").tolist() == list(range(0, 100, 10))
    assert sample_events(5, 10).tolist() == [0, 1, 2, 3, 4]  # fewer than n: all, no duplicates
    w = fen_windows(np.arange(1000), 10)
    assert len(select_windows(w, 7, "uniform")) == 7
    assert len(select_windows(w, 7, "random", seed=1)) == 7


def test_downsample_sum_pools_the_count_image(rng):
    from ep2t import count_image

    samples = [random_sample(rng, 300, 30, 20), random_sample(rng, 120, 30, 20)]
    b = EventBatch.from_samples(samples, 30, 20, columns="xytp")
    small = b.downsample(4)
    assert (small.height, small.width) == (8, 5)  # ceil(30 / 4), ceil(20 / 4)
    full = count_image(b)  # [B, 2, 30, 20]
    padded = torch.nn.functional.pad(full, (0, 0, 0, 2))  # 30 rows -> 32, so 4x4 blocks tile it
    pooled = torch.nn.functional.avg_pool2d(padded, 4) * 16
    assert torch.allclose(count_image(small), pooled)
    assert torch.equal(small.events[..., 2:], b.events[..., 2:]) and torch.equal(small.mask, b.mask)
    assert b.downsample(1) is b
    with pytest.raises(ValueError, match="positive int"):
        b.downsample(0)


def test_float32_absolute_stamps_and_a_non_finite_t0_are_refused():
    """float32 stamps of 1.7e9 s arrive as one repeated value (float32's step there is 128 s):
    refused before they collapse to t = 0; a NaN or infinite window start is refused too."""
    n = 50
    t = 1.7e9 + np.sort(np.random.default_rng(0).random(n)) * 0.05
    ev = np.stack([np.zeros(n), np.zeros(n), t, np.ones(n)], 1)
    with pytest.raises(ValueError, match="float32 timestamps near 1.7e\\+09 s resolve only 128 s steps"):
        EventBatch.from_array(ev.astype(np.float32), 4, 4)
    assert float(EventBatch.from_array(ev, 4, 4).t.max()) == pytest.approx(t[-1] - t[0], abs=1e-6)  # float64 is fine
    rel = ev.copy()
    rel[:, 2] -= t[0]
    assert float(EventBatch.from_array(rel.astype(np.float32), 4, 4).t.max()) > 0  # relative float32 seconds are fine
    for bad in (float("nan"), float("-inf")):
        with pytest.raises(ValueError, match="not a finite window start"):
            EventBatch.from_array(ev, 4, 4, t0=bad)


def test_sizes_and_window_lengths_are_whole_positive_numbers():
    with pytest.raises(ValueError, match="height must be a positive int"):
        EventBatch.from_samples([np.zeros((2, 4))], height=True, width=4)  # True is not a height of 1
    with pytest.raises(ValueError, match="width must be a positive int"):
        EventBatch.from_array(np.zeros((2, 4)), 4, 4.0)
    with pytest.raises(ValueError, match="num_events must be a positive int"):
        fen_windows(np.arange(10.0), 2.5)
    with pytest.raises(ValueError, match="stride must be a positive int"):
        fen_windows(np.arange(10.0), 2, stride=0)
    with pytest.raises(ValueError, match="k=1000000000 exceeds 4096"):
        ep2t.EP2TConfig(k=10 ** 9)
