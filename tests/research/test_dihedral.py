"""The square crop's symmetries (tasks.data.dihedral) and the reconstruction windows' use of them."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from tasks.data.dihedral import apply_to_events, apply_to_frames, draw_symmetry

SYMS = list(itertools.product((False, True), repeat=3))


def _count(ev: np.ndarray, size: int) -> np.ndarray:
    img = np.zeros((size, size))
    np.add.at(img, (ev[:, 1].astype(int), ev[:, 0].astype(int)), 1)
    return img


@pytest.mark.parametrize("sym", SYMS)
def test_events_and_frames_move_alike(sym):
    """The count image of the moved events is the moved count image, for each of the eight symmetries."""
    rng = np.random.default_rng(0)
    size = 7
    ev = np.stack([rng.integers(0, size, 50), rng.integers(0, size, 50), np.sort(rng.random(50)), rng.integers(0, 2, 50)], 1).astype(np.float32)
    moved = apply_to_events(ev, size, sym)
    np.testing.assert_array_equal(_count(moved, size), apply_to_frames(_count(ev, size), sym))
    np.testing.assert_array_equal(moved[:, 2:], ev[:, 2:])  # time and polarity untouched
    assert moved.min() >= 0 and moved[:, :2].max() <= size - 1


def test_flips_reverse_and_transpose_swaps_a_motion():
    """A point moving +x over time: flipping x reverses it, a transpose turns it into +y motion."""
    size = 16
    t = np.linspace(0, 1, 9, dtype=np.float32)
    ev = np.stack([2 + 8 * t, np.full_like(t, 5), t, np.ones_like(t)], 1)

    def velocity(e):
        return np.polyfit(e[:, 2], e[:, 0], 1)[0], np.polyfit(e[:, 2], e[:, 1], 1)[0]

    vx, vy = velocity(apply_to_events(ev, size, (False, True, False)))
    assert vx == pytest.approx(-8) and vy == pytest.approx(0, abs=1e-5)
    vx, vy = velocity(apply_to_events(ev, size, (True, False, False)))
    assert vx == pytest.approx(0, abs=1e-5) and vy == pytest.approx(8)


def test_draws_cover_every_symmetry():
    rng = np.random.default_rng(1)
    assert {draw_symmetry(rng) for _ in range(200)} == set(SYMS)


def test_reconstruction_windows_augment(work):
    """augment="dihedral" moves an item's events and frames by one symmetry; "none" is the identity,
    the same item is drawn the same way again, and a test split refuses it."""
    from tasks.data.recon_windows import ReconWindows
    from tasks.experiments.generalisation.common import synthetic_root
    from tasks.experiments.generalisation.reconstruction import ReconConfig
    from tasks.synthetic.cli import RECON_SPLITS

    root = synthetic_root("recon", work, 0, tiny=True)
    folders = [root / n for n in RECON_SPLITS["train"]]
    cfg = ReconConfig.preset("tiny")
    plain = ReconWindows(folders, cfg, True, 0, "end", 1, span=2)
    aug = ReconWindows(folders, cfg, True, 0, "end", 1, span=2, augment="dihedral")
    moved = 0
    for i in range(min(len(plain), 12)):
        a, b = plain[i], aug[i]
        matches = [s for s in SYMS if np.array_equal(apply_to_frames(a["frames"], s), b["frames"])
                   and np.array_equal(apply_to_events(a["events"][0], cfg.crop, s), b["events"][0])]
        assert matches, f"item {i}: no symmetry maps the plain item onto the augmented one"
        moved += (False, False, False) not in matches
        np.testing.assert_array_equal(aug[i]["frames"], b["frames"])  # drawn from (seed, epoch, item)
    assert moved > 0
    with pytest.raises(ValueError, match="training windows only"):
        ReconWindows(folders, cfg, False, 0, "end", 1, augment="dihedral")
    with pytest.raises(ValueError, match="one of none, dihedral"):
        ReconWindows(folders, cfg, True, 0, "end", 1, augment="rotate")
    with pytest.raises(SystemExit, match="flow_augment='flip'"):
        ReconConfig(flow_augment="flip")


def test_reconstruction_experiment_hands_each_dataset_its_augment(work, tmp_path):
    """augment reaches the reconstruction network's training windows, flow_augment BTEB's stage 1;
    validation and test windows are never moved."""
    import argparse

    from tasks.experiments.generalisation.reconstruction import ReconConfig, ReconstructionExperiment

    with pytest.raises(SystemExit, match="augment='flip'"):
        ReconConfig(augment="flip")
    cfg = tmp_path / "aug.json"
    cfg.write_text('{"augment": "dihedral", "flow_augment": "none"}')
    from tasks.__main__ import build_parser

    args = build_parser().parse_args(["reconstruction", "train", "--model", "bteb", "--preset", "tiny", "--work", str(work),
                                      "--config", str(cfg), "--out", str(tmp_path / "r")])
    exp = ReconstructionExperiment(args)
    assert exp.train_ds.augment == exp.seq_ds.augment == "dihedral" and exp.flow_ds.augment == "none"
    assert exp.val_ds.augment == "none" and all(d.augment == "none" for d in exp.tests.values())


@pytest.mark.parametrize("sym", SYMS)
def test_a_flow_field_turns_with_its_events(sym):
    """Events of a point moving by v, and the constant flow v: after a symmetry, the events' motion is
    the moved flow's vector, and a pixel-varying field's pixels move as the frames do."""
    from tasks.data.dihedral import apply_to_flow

    size, v = 16, np.array([5.0, -2.0])
    t = np.linspace(0, 1, 9)
    ev = np.stack([3 + v[0] * t, 9 + v[1] * t, t, np.ones_like(t)], 1).astype(np.float32)
    moved = apply_to_events(ev, size, sym)
    vel = [np.polyfit(moved[:, 2], moved[:, j], 1)[0] for j in (0, 1)]
    flow = np.broadcast_to(v.astype(np.float32)[:, None, None], (2, size, size)).copy()
    np.testing.assert_allclose(apply_to_flow(flow, sym)[:, 4, 7], vel, atol=1e-4)
    field = np.random.default_rng(2).random((2, size, size)).astype(np.float32)
    np.testing.assert_array_equal(np.abs(apply_to_flow(field, sym)), np.abs(apply_to_frames(field, sym)[::-1] if sym[0] else apply_to_frames(field, sym)))


def test_flow_windows_dihedral_keeps_flow_consistent(work):
    """A dihedral training item is the default item (the same crop, maybe flipped horizontally)
    moved by one symmetry: events, both frames and the GT flow's vectors alike."""
    import dataclasses

    from tasks.data.dihedral import apply_to_flow
    from tasks.data.flow_windows import FlowWindows
    from tasks.experiments.generalisation.common import synthetic_root
    from tasks.experiments.generalisation.flow import FlowConfig
    from tasks.synthetic.cli import FLOW_SPLITS

    with pytest.raises(SystemExit, match="augment='vflip'"):
        FlowConfig(augment="vflip")
    root = synthetic_root("flow", work, 0, tiny=True)
    cfg = FlowConfig.preset("tiny")
    paths = [root / f"{n}_data.hdf5" for n in FLOW_SPLITS["train"]]
    plain = FlowWindows(paths, cfg, True)
    aug = FlowWindows(paths, dataclasses.replace(cfg, augment="dihedral"), True)
    c, turned = cfg.crop, 0
    for k in range(min(8, len(aug))):
        a, b = aug[k], plain[k]
        # the default item is the crop or its horizontal flip: undo the flip where it applies
        hf = (False, True, False)
        bases = [b, {"events": apply_to_events(b["events"], c, hf), "prev": apply_to_frames(b["prev"], hf),
                     "next": apply_to_frames(b["next"], hf), "flow": apply_to_flow(b["flow"], hf)}]
        ev_key = lambda e: e[np.lexsort(e.T[::-1])]  # the same events, in any order
        hits = [s for base in bases for s in SYMS
                if np.array_equal(apply_to_frames(base["prev"], s), a["prev"]) and np.array_equal(apply_to_frames(base["next"], s), a["next"])
                and np.allclose(apply_to_flow(base["flow"], s), a["flow"])
                and np.array_equal(ev_key(apply_to_events(base["events"], c, s)), ev_key(a["events"]))]
        assert hits, f"item {k}: the dihedral item is no symmetry of the default one"
        turned += all(s[0] for s in hits)
    assert turned > 0  # some item was transposed: the draw reaches every symmetry
