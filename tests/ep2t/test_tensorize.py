"""Hand-crafted tensorisers: properties, invariances, gradients, agreement with tonic."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import ep2t.tensorize as T
from ep2t import (
    EStatistic,
    EventBatch,
    count_image,
    feature_image,
    stack_by_count,
    stack_by_time,
    timestamp_image,
    voxel_grid,
)
from tests.conftest import random_sample, tonic_sample

TENSORISERS = {
    "count": lambda b, v=None: count_image(b, v),
    "time": lambda b, v=None: timestamp_image(b, v),
    "voxel": lambda b, v=None: voxel_grid(b, 3, v),
    "voxel_tonic": lambda b, v=None: voxel_grid(b, 4, v, scaling="tonic"),
    "voxel_centered": lambda b, v=None: voxel_grid(b, 2, v, scaling="centered"),
    "sbt": lambda b, v=None: stack_by_time(b, 3, v),
    "sbn": lambda b, v=None: stack_by_count(b, 3, v),
    "estat": lambda b, v=None: EStatistic()(b, v),
}


def test_stack_by_count_equal_groups(rng):
    s = random_sample(rng, 10, 4, 4)
    s[:, 3] = 1.0
    b = EventBatch.from_array(s, 4, 4)
    per_frame = stack_by_count(b, 3).sum(dim=(2, 3))[0].tolist()
    assert per_frame == [4.0, 3.0, 3.0]  # floor(r * 3 / 10) for r = 0..9


def test_stack_by_time_slices(rng):
    s = np.array([[0, 0, 0.0, 1], [0, 0, 0.34, 1], [1, 0, 0.7, -1], [1, 1, 1.0, 1]])
    b = EventBatch.from_array(s, 2, 2)
    sbt = stack_by_time(b, 3)[0]
    assert sbt[0, 0, 0] == 1 and sbt[1, 0, 0] == 1 and sbt[2, 0, 1] == -1 and sbt[2, 1, 1] == 1


def test_timestamp_image_latest_and_ties():
    # same pixel, same polarity, the second and third share a stamp: the last row wins
    s = np.array([[1, 1, 0.0, 1], [1, 1, 0.5, 1], [1, 1, 0.5, 1], [0, 0, 1.0, -1]])
    b = EventBatch.from_array(s, 2, 2)
    ti = timestamp_image(b)[0]
    assert ti[1, 1, 1] == 0.5 and ti[0, 0, 0] == 1.0 and ti[0, 1, 1] == 0 and ti.sum() == 1.5
    vals = torch.tensor([[10.0, 20.0, 30.0, 40.0]])
    tv = timestamp_image(b, vals)[0]
    assert tv[1, 1, 1] == 0.5 * 30.0 and tv[0, 0, 0] == 40.0
    # run twice: identical (no last-write-wins race)
    assert torch.equal(timestamp_image(b, vals), tv.unsqueeze(0))


def test_constant_time_windows():
    s = np.array([[0, 0, 3.0, 1], [1, 1, 3.0, -1]])
    b = EventBatch.from_array(s, 2, 2)
    v = voxel_grid(b, 3)
    # tn = 0: both events in the first bin of their polarity (neg bin 0 = ch 0, pos bin 0 = ch 3)
    assert v.sum() == 2 and v[0, 0].sum() == 1 and v[0, 3].sum() == 1
    assert timestamp_image(b).sum() == 0
    assert torch.isfinite(EStatistic()(b)).all()


def test_feature_image_mean():
    s = np.array([[1, 0, 0.0, 1], [1, 0, 0.5, -1], [0, 1, 1.0, 1]])
    b = EventBatch.from_array(s, 2, 2)
    f = torch.tensor([[[1.0, 2.0], [3.0, 6.0], [5.0, 5.0]]])
    img = feature_image(b, f)
    assert img.shape == (1, 2, 2, 2)
    assert img[0, :, 0, 1].tolist() == [2.0, 4.0] and img[0, :, 1, 0].tolist() == [5.0, 5.0]
    assert img[0, :, 0, 0].tolist() == [0.0, 0.0] and img[0, :, 1, 1].tolist() == [0.0, 0.0]


def test_estatistic_channels_and_scale_invariance(rng):
    b = EventBatch.from_samples([random_sample(rng, 200, 8, 8), random_sample(rng, 50, 8, 8)], 8, 8)
    es = EStatistic()
    out = es(b)
    assert out.shape == (2, 13, 8, 8) and es.out_channels == 13 and len(es.channel_names) == 13
    assert out.abs().amax() <= 1.0 + 1e-6
    vals = torch.rand(b.mask.shape) + 0.1
    # the normalisation divides each block by its max: a global scale of the weights cancels
    torch.testing.assert_close(es(b, vals * 5.0)[:, :11], es(b, vals)[:, :11], atol=1e-5, rtol=1e-5)
    assert EStatistic(stacking="count").channel_names[0] == "sbn0"
    with pytest.raises(ValueError, match="stacking"):
        EStatistic(stacking="both")


def test_deterministic_and_int64_path(rng, monkeypatch):
    b = EventBatch.from_samples([random_sample(rng, 500, 16, 16) for _ in range(3)], 16, 16)
    vals = torch.rand(b.mask.shape)
    ref = {k: fn(b, vals) for k, fn in TENSORISERS.items()}
    for k, fn in TENSORISERS.items():
        assert torch.equal(fn(b, vals), ref[k]), k
    monkeypatch.setattr(T, "_INT32_CELLS", 0)  # force int64 flat indices
    for k, fn in TENSORISERS.items():
        torch.testing.assert_close(fn(b, vals), ref[k], msg=k)


# ---------------------------------------------------------------- gradients
@pytest.mark.parametrize("name", sorted(TENSORISERS))
def test_gradients_reach_values(name, rng):
    b = EventBatch.from_samples([random_sample(rng, 12, 3, 3), random_sample(rng, 5, 3, 3)], 3, 3)
    vals = (torch.rand(b.mask.shape, dtype=torch.float64) + 0.5).requires_grad_(True)
    fn = TENSORISERS[name]
    assert torch.autograd.gradcheck(lambda v: fn(b, v), (vals,), atol=1e-5)
    fn(b, vals).sum().backward()
    assert vals.grad[b.mask].abs().sum() > 0
    assert (vals.grad[~b.mask] == 0).all()  # padding gets no gradient


def test_feature_image_gradcheck(rng):
    b = EventBatch.from_samples([random_sample(rng, 10, 3, 3), random_sample(rng, 4, 3, 3)], 3, 3)
    f = torch.rand(*b.mask.shape, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: feature_image(b, x), (f,))


def test_values_validation(rng):
    b = EventBatch.from_array(random_sample(rng, 5, 3, 3), 3, 3)
    with pytest.raises(ValueError, match=r"values must be \[B, N\]"):
        count_image(b, torch.ones(1, 4))
    with pytest.raises(ValueError, match="features must be"):
        feature_image(b, torch.ones(1, 5))
    with pytest.raises(ValueError, match="scaling"):
        voxel_grid(b, 3, scaling="linear")
    with pytest.raises(ValueError, match="bins"):
        voxel_grid(b, 0)


def test_nan_in_padding_does_not_leak(rng):
    b = EventBatch.from_samples([random_sample(rng, 5, 3, 3), random_sample(rng, 2, 3, 3)], 3, 3)
    vals = torch.ones(b.mask.shape)
    vals[~b.mask] = float("nan")
    for name, fn in TENSORISERS.items():
        assert torch.isfinite(fn(b, vals)).all(), name


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(rng):
    b = EventBatch.from_samples([random_sample(rng, 300, 16, 16) for _ in range(2)], 16, 16)
    vals = torch.rand(b.mask.shape)
    for name, fn in TENSORISERS.items():
        torch.testing.assert_close(fn(b.to("cuda"), vals.cuda()).cpu(), fn(b, vals), msg=name)


# ---------------------------------------------------------------- tonic
tonic_t = pytest.importorskip("tonic.transforms")


def test_count_image_equals_tonic_toframe(rng):
    ev = tonic_sample(rng, 3000, 20, 30)
    ours = count_image(EventBatch.from_tonic(ev, (30, 20, 2)))[0].numpy()
    theirs = tonic_t.ToFrame(sensor_size=(30, 20, 2), event_count=len(ev))(ev.copy())[0]
    np.testing.assert_array_equal(ours, theirs)


def test_voxel_grid_tonic_scaling_equals_tonic(rng):
    ev = tonic_sample(rng, 3000, 20, 30)
    v = voxel_grid(EventBatch.from_tonic(ev, (30, 20, 2)), 5, scaling="tonic")[0]
    ours = (v[5:] - v[:5]).numpy()  # tonic sums signed polarity into one channel per bin
    theirs = tonic_t.ToVoxelGrid(sensor_size=(30, 20, 2), n_time_bins=5)(ev.copy())[:, 0]
    np.testing.assert_allclose(ours, theirs, atol=2e-4)


def test_pinned_differences_from_tonic(rng):
    ev = tonic_sample(rng, 500, 10, 10)
    b = EventBatch.from_tonic(ev, (10, 10, 2))
    # 1. tonic's ToVoxelGrid (and our "tonic" scaling) scales time by B, not B - 1: the last
    #    event and the upper share of every event in the last bin fall off the grid
    tv = tonic_t.ToVoxelGrid(sensor_size=(10, 10, 2), n_time_bins=3)(ev.copy())
    tn = np.float64(ev["t"] - ev["t"][0]) / (ev["t"][-1] - ev["t"][0]) * 3
    lost = 1 + (tn - 2)[(tn >= 2) & (tn < 3)].sum()
    assert abs(float(voxel_grid(b, 3, scaling="tonic").sum()) - (500 - lost)) < 1e-2
    assert abs(float(voxel_grid(b, 3).sum()) - 500) < 1e-3
    assert tv.shape == (3, 1, 10, 10)
    # 2. bool polarity: tonic turns every event positive, we keep the sign
    evb = ev.astype([("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", bool)])
    tvb = tonic_t.ToVoxelGrid(sensor_size=(10, 10, 2), n_time_bins=3)(evb.copy())
    assert (tvb >= 0).all()
    vb = voxel_grid(EventBatch.from_tonic(evb, (10, 10, 2)), 3, scaling="tonic")[0]
    np.testing.assert_allclose((vb[3:] - vb[:3]).numpy(), tv[:, 0], atol=2e-4)
    # 3. ToFrame with n_time_bins drops the last event; count_image keeps all
    tf = tonic_t.ToFrame(sensor_size=(10, 10, 2), n_time_bins=1)(ev.copy())
    assert tf.sum() == 499 and count_image(b).sum() == 500
    # 4. ToFrame accumulates in int16 and wraps past 32767
    n = 40_000
    hot = np.zeros(n, dtype=ev.dtype)
    hot["t"] = np.arange(n)
    hot["p"] = 1
    tf = tonic_t.ToFrame(sensor_size=(10, 10, 2), event_count=n)(hot.copy())
    assert tf[0, 1, 0, 0] < 0
    assert count_image(EventBatch.from_tonic(hot, (10, 10, 2)))[0, 1, 0, 0] == n
