"""Hand-crafted tensorisers: randomised properties (hypothesis; skipped where it is not installed)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from ep2t import EventBatch, count_image, stack_by_count, stack_by_time, voxel_grid  # noqa: E402
from tests.conftest import random_sample  # noqa: E402
from tests.ep2t.test_tensorize import TENSORISERS  # noqa: E402


@st.composite
def batches(draw, max_b=3, max_n=40, subpixel=None):
    seed = draw(st.integers(0, 2**31 - 1))
    b = draw(st.integers(1, max_b))
    h, w = draw(st.integers(1, 9)), draw(st.integers(1, 9))
    lens = [draw(st.integers(0, max_n)) for _ in range(b)]
    rng = np.random.default_rng(seed)
    samples = []
    for n in lens:
        s = random_sample(rng, n, h, w)
        if subpixel if subpixel is not None else draw(st.booleans()):
            s[:, 0] = rng.uniform(0, w - 1e-3, n)
            s[:, 1] = rng.uniform(0, h - 1e-3, n)
        if draw(st.booleans()) and n:  # ties in time
            s[:, 2] = np.round(s[:, 2], 2)
        samples.append(s)
    return EventBatch.from_samples(samples, h, w)


# ---------------------------------------------------------------- properties
@given(batches())
def test_count_image_sums_to_event_count(batch):
    c = count_image(batch)
    assert c.shape == (batch.batch_size, 2, batch.height, batch.width)
    torch.testing.assert_close(c.sum(dim=(1, 2, 3)), batch.lengths.float())
    pos = (batch.p > 0) & batch.mask
    torch.testing.assert_close(c[:, 1].sum(dim=(1, 2)), pos.sum(1).float())


@given(batches(), st.sampled_from(["bilinear", "centered"]), st.integers(1, 5))
def test_voxel_weights_of_each_event_sum_to_one(batch, scaling, bins):
    v = voxel_grid(batch, bins, scaling=scaling)
    assert v.shape == (batch.batch_size, 2 * bins, batch.height, batch.width)
    assert (v >= 0).all()
    torch.testing.assert_close(v.sum(dim=(1, 2, 3)), batch.lengths.float(), atol=1e-4, rtol=1e-5)
    # per event: a batch of one event at a time
    for s in batch.unbind()[0][:5]:
        one = EventBatch.from_tensors([s.unsqueeze(0)], batch.height, batch.width)
        assert abs(float(voxel_grid(one, bins, scaling=scaling).sum()) - 1.0) < 1e-6
    # weighted: total equals the sum of the weights
    vals = torch.rand(batch.mask.shape)
    tot = voxel_grid(batch, bins, vals, scaling=scaling).sum(dim=(1, 2, 3))
    torch.testing.assert_close(tot, (vals * batch.mask).sum(1), atol=1e-4, rtol=1e-4)


@given(batches(max_b=3))
def test_padding_and_batching_never_change_a_sample(batch):
    samples = batch.unbind()
    padded = EventBatch.from_tensors(samples, batch.height, batch.width, max_events=batch.max_events + 7)
    for name, fn in TENSORISERS.items():
        full = fn(batch)
        torch.testing.assert_close(fn(padded), full, msg=name)
        for i, s in enumerate(samples):
            alone = fn(EventBatch.from_tensors([s], batch.height, batch.width))
            torch.testing.assert_close(alone[0], full[i], msg=name)


@given(batches())
def test_packed_and_padded_forms_agree(batch):
    ev, bi = batch.to_packed()
    again = EventBatch.from_packed(ev, bi, batch.batch_size, batch.height, batch.width)
    for name, fn in TENSORISERS.items():
        torch.testing.assert_close(fn(again), fn(batch), msg=name)


@given(batches())
def test_stacks_partition_the_signed_count(batch):
    c = count_image(batch)
    signed = c[:, 1] - c[:, 0]
    for fn in (stack_by_time, stack_by_count):
        torch.testing.assert_close(fn(batch, 3).sum(1), signed, atol=1e-5, rtol=0)
