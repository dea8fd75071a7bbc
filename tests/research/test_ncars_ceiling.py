"""The N-Cars-like ceiling oracle: its velocity estimate, its threshold and its accuracy."""
from __future__ import annotations

import numpy as np

from tasks.data.recognition import ncars
from tasks.experiments.generalisation import ncars_ceiling as nc
from tasks.synthetic.esim import SimulatorConfig
from tasks.synthetic.recognition import NCARS_NOISE_HZ, NCARS_SIZE, moving_sample, street_scene, write_ncars_like


def test_velocity_is_recovered_by_contrast_maximisation():
    """A scene moved at a known velocity: the estimate is within 10 px/s of it in x and y, so
    an event moved back over the 100 ms window lands within a pixel of where the true velocity
    puts it (the templates are blurred by about that much). The vertical component is the
    looser one: horizontal motion makes few events on horizontal edges."""
    rng = np.random.default_rng(3)
    f = street_scene(rng, *NCARS_SIZE, with_car=True)
    cfg = SimulatorConfig(min_dt=5e-4, max_dt=2e-3, shot_noise_hz=NCARS_NOISE_HZ)
    for v in ((-137.0, 8.0), (64.0, -15.0)):
        ev = moving_sample(f, *NCARS_SIZE, v, cfg, seed=1)
        est = nc.estimate_velocity(ev["x"].astype(float), ev["y"].astype(float), ev["t"] - ev["t"].min())
        assert abs(est[0] - v[0]) <= 10 and abs(est[1] - v[1]) <= 10, (est, v)


def test_threshold_is_the_best_on_the_given_samples_and_the_middle_of_ties():
    assert nc.fit_threshold([0.1, 0.2, 0.6, 0.7], [0, 0, 1, 1]) == 0.4
    # not separable: no cut on a fine grid classifies better than the chosen one, and of the
    # two equally good cuts (0.25 and 0.55: one error each) the middle by index is taken
    s, y = np.array([0.1, 0.2, 0.3, 0.5, 0.6, 0.7]), np.array([0, 0, 1, 0, 1, 1])
    thr = nc.fit_threshold(s, y)
    grid = max(((s >= c) == (y == 1)).mean() for c in np.linspace(0, 1, 1001))
    assert ((s >= thr) == (y == 1)).mean() == grid == 5 / 6 and thr == 0.55
    assert nc.fit_threshold([0.5, 0.5], [1, 1]) < 0.5  # all cars: everything above the cut


def test_oracle_tells_cars_from_background_on_held_out_samples(tmp_path):
    """Threshold fitted on the training split, accuracy on the unseen test split well above
    chance; the scores are cached beside the data and read back."""
    write_ncars_like(tmp_path, 8, 6, seed=2)
    train, test = ncars(tmp_path, "train", seed=0), ncars(tmp_path, "test", seed=0)
    acc = nc.oracle_accuracy(train, {"test": test}, tmp_path, 0)["test"]
    assert acc["samples"] == 12 and acc["accuracy"] >= 0.75
    cached = tmp_path / "ceiling_ncars_test_split0.json"
    assert cached.exists() and nc.split_scores(test, cached)["labels"] == [0] * 6 + [1] * 6
