"""tasks.experiments.generalisation.common.adam_optimisers: the learning-rate schedules."""
import math

import pytest
import torch

from tasks.experiments.generalisation import common


def _rates(schedule: str, epochs: int):
    """The rate each epoch trains with, as the engine steps the schedulers (once per epoch)."""
    opts, scheds = common.adam_optimisers({"net": torch.nn.Linear(2, 2)}, 1e-3, epochs, schedule)
    rates = []
    for _ in range(epochs):
        rates.append(opts["net"].param_groups[0]["lr"])
        opts["net"].step()
        scheds["net"].step()
    return rates


def test_step_halves_every_third_and_cosine_decays_to_near_zero():
    assert _rates("step", 12) == pytest.approx([1e-3] * 4 + [5e-4] * 4 + [2.5e-4] * 4)
    cos = _rates("cosine", 12)
    assert cos == pytest.approx([1e-3 * (1 + math.cos(math.pi * e / 12)) / 2 for e in range(12)])
    assert cos[0] == pytest.approx(1e-3) and cos[-1] < 2e-5 and all(a > b for a, b in zip(cos, cos[1:]))


def test_an_unknown_schedule_is_refused_by_name():
    with pytest.raises(SystemExit, match="schedule='linear' must be one of step, cosine"):
        common.adam_optimisers({"net": torch.nn.Linear(2, 2)}, 1e-3, 4, "linear")
