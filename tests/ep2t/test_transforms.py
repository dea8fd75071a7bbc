"""tonic-style transforms compose with tonic.transforms.Compose."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from ep2t import EStatistic, EventBatch, count_image, voxel_grid
from ep2t.transforms import SampleEvents, ToCountImage, ToEStatistic, ToEventBatch, ToSplitVoxelGrid, ToVoxelGrid
from tests.conftest import tonic_sample

tonic_t = pytest.importorskip("tonic.transforms")


def test_transforms_compose_with_tonic(rng):
    ev = tonic_sample(rng, 400, 12, 16)
    sensor = (16, 12, 2)
    pipe = tonic_t.Compose([tonic_t.Downsample(time_factor=1.0), ToEStatistic(sensor_size=sensor)])
    out = pipe(ev.copy())
    ref = EStatistic()(EventBatch.from_tonic(ev, sensor))[0]
    torch.testing.assert_close(out, ref)
    assert ToCountImage(sensor)(ev).shape == (2, 12, 16)
    torch.testing.assert_close(ToCountImage(sensor)(ev), count_image(EventBatch.from_tonic(ev, sensor))[0])
    torch.testing.assert_close(ToSplitVoxelGrid(sensor, bins=4)(ev), voxel_grid(EventBatch.from_tonic(ev, sensor), 4)[0])
    # the transform named after tonic's returns tonic's shape and values
    ours = ToVoxelGrid(sensor, n_time_bins=4)(ev)
    theirs = tonic_t.ToVoxelGrid(sensor_size=sensor, n_time_bins=4)(ev.copy())
    assert tuple(ours.shape) == theirs.shape == (4, 1, 12, 16)
    np.testing.assert_allclose(ours.numpy(), theirs, atol=2e-4)
    b = ToEventBatch(sensor, max_events=512)(ev)
    assert b.max_events == 512 and int(b.lengths) == 400


def test_sample_events_transform(rng):
    ev = tonic_sample(rng, 100, 4, 4)
    out = SampleEvents(30, seed=0)(ev)
    assert len(out) == 30 and (out["t"][1:] >= out["t"][:-1]).all()
    assert len(SampleEvents(300)(ev)) == 100


def test_transforms_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        ToEStatistic((4, 4, 2)).frames = 5
