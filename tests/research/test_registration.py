"""LCD pieces, registration metrics and a tiny end-to-end registration run."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch

from adapters.lcd import PatchNet, PointFeatureEncoder, PointNetAE, chamfer, lcd_loss, normalise_points, same_place_mask, triplet_loss
from tasks.core.geometry import pose_errors
from tasks.experiments.registration import retrieval_metrics


def _pose(deg_z: float, t):
    c, s = np.cos(np.radians(deg_z)), np.sin(np.radians(deg_z))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def test_pose_errors():
    re, te = pose_errors(_pose(0, [0, 0, 0]), _pose(10, [0, 0, 0]))
    assert abs(re - 10) < 1e-6 and te < 1e-9
    # T_cw translation t = -R C: same rotation, camera centre moved by 1 m
    re, te = pose_errors(_pose(30, [0, 0, 0]), _pose(30, -_pose(30, [0, 0, 0])[:3, :3] @ np.array([1.0, 0, 0])))
    assert re < 1e-5 and abs(te - 1) < 1e-9


def test_pose_error_score_is_in_threshold_units_and_clipped():
    """``TE / 0.5 m + RE / 5 deg`` per query, each clipped at 10, averaged: ranks poses that
    all miss the success thresholds; a lost query adds at most 20."""
    from tasks.experiments.registration.pose import pose_error_score

    assert abs(pose_error_score([2.5], [0.25]) - 1.0) < 1e-12  # half of each threshold
    assert abs(pose_error_score([5.0, 10.0], [0.5, 1.0]) - 3.0) < 1e-12  # (2 + 4) / 2
    assert pose_error_score([180.0], [1e3]) == 20.0  # clipped: a lost query cannot dominate the mean
    assert pose_error_score([6.0], [0.6]) < pose_error_score([9.0], [0.9])  # both fail, and are still ranked


def test_retrieval_metrics_perfect_and_shuffled():
    rng = np.random.default_rng(0)
    g_pose = np.stack([_pose(10 * i, [i, 0, 0]) for i in range(20)])
    g = rng.normal(size=(20, 8))
    m = retrieval_metrics(g.copy(), g, g_pose.copy(), g_pose, official=True)
    assert m["success"] == 1.0 and m["R@1"] == 1.0 and m["RE_mean"] < 1e-6 and m["oracle_success"] == 1.0
    assert m["official_top10_min_TE"] < 1e-9
    perm = rng.permutation(20)
    m2 = retrieval_metrics(g[perm], g, g_pose.copy(), g_pose)
    assert m2["success"] == np.mean(perm == np.arange(20))
    assert m2["R@10"] >= m2["R@5"] >= m2["R@1"]
    assert m["distinct_top1"] == 20
    hub = retrieval_metrics(np.repeat(g[:1], 20, 0), g, g_pose.copy(), g_pose)  # every query retrieves gallery item 0
    assert hub["distinct_top1"] == 1 and hub["success"] == 1 / 20


def test_cross_condition_match():
    from tasks.experiments.registration import cross_condition_match

    rng = np.random.default_rng(1)
    ref_pose = np.stack([_pose(10 * i, [i, 0, 0]) for i in range(12)])
    ref = rng.normal(size=(12, 8))
    q_pose = ref_pose[[3, 7, 7, 0]]
    # queries whose descriptors equal the references' at the same place: all match
    m = cross_condition_match(ref[[3, 7, 7, 0]] + 1e-3, q_pose, ref, ref_pose)
    assert m["xcond_success"] == 1.0 == m["xcond_oracle"] and m["xcond_random"] == 1 / 12
    # descriptors pointing at the wrong places: none match
    m = cross_condition_match(ref[[4, 8, 9, 1]], q_pose, ref, ref_pose)
    assert m["xcond_success"] == 0.0 and m["xcond_oracle"] == 1.0


def test_batch_all_triplet_equals_a_loop_over_pairs():
    torch.manual_seed(0)
    a, b = torch.randn(5, 4), torch.randn(5, 4)
    same = torch.zeros(5, 5, dtype=torch.bool)
    same[0, 2] = same[2, 0] = True
    d = torch.cdist(a, b) ** 2
    hinges = []
    for i in range(5):
        for j in range(5):
            if i != j and not same[i, j]:
                hinges.append(max(0.0, d[i, i].item() - d[i, j].item() + 0.5))  # 2D anchor i, 3D negative j
                hinges.append(max(0.0, d[j, j].item() - d[i, j].item() + 0.5))  # 3D anchor j, 2D negative i
    active = [h for h in hinges if h > 0]
    got = triplet_loss(a, b, margin=0.5, same_place=same, mining="all").item()
    assert abs(got - sum(active) / len(active)) < 1e-5
    e = torch.eye(4)
    assert triplet_loss(e, e, mining="all").item() == 0.0  # nothing violates the margin
    with pytest.raises(ValueError, match="mining"):
        triplet_loss(e, e, mining="semi")


def test_patchnet_skips_the_pool_only_where_it_would_change_no_bit():
    """A contiguous grid at PatchNet's size goes in as it is: the descriptor, reconstruction,
    target and the gradient reaching the grid equal those through the adaptive pool to the bit.
    Other sizes and non-contiguous grids are pooled."""
    import torch.nn.functional as F

    torch.manual_seed(0)
    net = PatchNet(5, 16, size=32, width=8)
    grid = torch.randn(2, 5, 32, 32)
    assert net.resize(grid) is grid
    assert net.resize(grid[..., :16]).shape == (2, 5, 32, 32)
    cl = grid.contiguous(memory_format=torch.channels_last)
    assert net.resize(cl) is not cl and net.resize(cl).stride() == F.adaptive_avg_pool2d(cl, 32).stride()
    outs, grads = [], []
    for pooled in (False, True):
        g = grid.clone().requires_grad_()
        if pooled:  # the reference: the pool PatchNet skips
            net.resize = lambda x: F.adaptive_avg_pool2d(x, 32)
        d, rec, tgt = net(g)
        (d.sum() + rec.square().mean() + tgt.mean()).backward()
        outs.append((d, rec, tgt))
        grads.append(g.grad)
    del net.resize
    for a, b in zip(*outs):
        assert torch.equal(a, b)
    assert torch.equal(grads[0], grads[1])


def test_lcd_modules_and_losses():
    torch.manual_seed(0)
    grid = torch.randn(3, 13, 48, 40)
    d, rec, tgt = PatchNet(13, 32, size=32, width=8)(grid)
    assert d.shape == (3, 32) and rec.shape == tgt.shape == (3, 13, 32, 32)
    torch.testing.assert_close(d.norm(dim=1), torch.ones(3))
    pts = normalise_points(torch.randn(3, 100, 3) * 5 + 2)
    assert pts.norm(dim=2).amax(1).allclose(torch.ones(3))
    ae = PointNetAE(32, n_out=64)
    d3, rec3 = ae(pts)
    assert d3.shape == (3, 32) and rec3.shape == (3, 64, 3)
    ae.eval()  # the descriptor alone (describing a gallery) is forward's first output, bit for bit
    assert torch.equal(ae.encode(pts), ae(pts)[0])
    assert chamfer(pts, pts).item() < 1e-6
    # perfectly matched, well separated descriptors: zero triplet loss
    e = torch.eye(4)
    for mining in ("all", "hardest"):
        assert triplet_loss(e, e, mining=mining).item() == 0.0
        assert triplet_loss(e, e.roll(1, 0), mining=mining).item() > 0
    loss = lcd_loss(d, d3, rec, tgt, rec3, pts)
    loss["loss"].backward()
    # the 2D target (the input grid itself) is detached: a learned grid gets no gradient from
    # the reconstruction term through the target, so it cannot lower it by shrinking
    grid = torch.randn(2, 3, 8, 8, requires_grad=True)
    rec2d = torch.zeros(2, 3, 8, 8, requires_grad=True)
    lcd_loss(torch.randn(2, 4), torch.randn(2, 4), rec2d, grid, torch.zeros(2, 5, 3), torch.zeros(2, 5, 3))["recon2d"].backward()
    assert grid.grad is None and rec2d.grad.abs().sum() > 0
    enc = PointFeatureEncoder(8, 16)
    feats = torch.randn(2, 5, 8)
    mask = torch.tensor([[True] * 5, [False] * 5])
    out = enc(feats, mask)
    assert torch.isfinite(out).all() and out.shape == (2, 16)


def test_same_place_views_are_not_negatives():
    # samples 0 and 1: one place (0.3 m, 2 deg apart); 2: 1 m away; 3: at 0's spot, turned 10 deg
    # _pose(yaw, t) is T_cw with translation t: camera centres 0, 0.3, 1.0 and 0 m from the origin
    T = torch.from_numpy(np.stack([_pose(0, [0, 0, 0]), _pose(2, [0.3, 0, 0]), _pose(0, [1.0, 0, 0]), _pose(10, [0, 0, 0])]))
    same = same_place_mask(T)
    expect = torch.eye(4, dtype=torch.bool)
    expect[0, 1] = expect[1, 0] = True
    assert torch.equal(same, expect)
    re, te = pose_errors(T[:, None].numpy(), T[None].numpy())  # agrees with the evaluation's thresholds
    assert torch.equal(same, torch.from_numpy((re < 5) & (te < 0.5)))
    # 2D and 3D descriptors of samples 0 and 1 are identical (they see the same place):
    # every other pair is well separated, so only the 0<->1 "negative" violates the margin
    e = torch.eye(4)
    e[1] = e[0]
    assert triplet_loss(e, e).item() > 0
    assert triplet_loss(e, e, same_place=same).item() == 0.0
    # an anchor whose every other sample is the same place has no negative: no term, no NaN
    all_same = torch.ones(4, 4, dtype=torch.bool)
    d = torch.randn(4, 8, requires_grad=True)
    loss = triplet_loss(d, d.detach(), same_place=all_same)
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(d.grad).all()
    with pytest.raises(ValueError, match="same_place"):
        triplet_loss(e, e, same_place=torch.ones(3, 3, dtype=torch.bool))


def test_tiny_registration_end_to_end(tmp_path, capsys):
    from tasks.data.cli import build
    from tasks.experiments.registration import run
    from tasks.synthetic.cli import run_preset

    run_preset("e2p", tmp_path / "raw", seed=0, tiny=True)
    build(tmp_path / "raw", tmp_path / "cache", {"train": ["indoor_flying1", "indoor_flying2", "indoor_flying3"],
                                                 "test": ["indoor_flying4"]}, fen=400, n_points=64, crop=32, scene_points=128)
    args = argparse.Namespace(profile="quick", data=str(tmp_path / "cache"), out=str(tmp_path / "run"), work=str(tmp_path),
                              reps="gray,estat,ep2t,ep2t_wo_tr,ep2t_nosta", epochs=1, protocol="official-top10-min", seed=0, ablation=False, amp="off", train_seed=3,
                              frameworks="lcd,deepi2p")
    run(args)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["train_seed"] == 3  # the data seed stays 0
    out = capsys.readouterr().out
    # a gallery's 3D descriptors (points only, no event batch) are those of the training batch's path
    from tasks.data.e2p import E2PDataset
    from tasks.experiments.registration import LCDModel, Profile
    from tasks.data.e2p import Split
    from tasks.experiments.registration.lcd import collate_lcd, describe

    prof = Profile.get("quick")
    items = [E2PDataset(tmp_path / "cache" / "train.h5")[i] for i in range(10)]
    model = LCDModel("ep2t", prof).eval()
    split = Split(items, prof, 0, False)
    with torch.no_grad():
        # batch by batch as describe() runs (prof.batch = 8: 8 + 2): a sample's last bits may
        # depend on how many share its batch (the GEMM's blocking), not on the path
        ref = torch.cat([model.pointnet(collate_lcd([split[i] for i in range(s, min(s + prof.batch, 10))], prof.grid)["points_n"])[0]
                         for s in range(0, 10, prof.batch)])
    assert np.array_equal(describe(model, items, prof, "3d")[0], ref.numpy())
    # this cache has no validation split: the last epochs are evaluated, and the output says so
    stored = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert "has no val.h5" in out and "model selection: none" in out
    assert stored["selection_split"] == "none (last epoch)" and not any(stored["selected"].values())
    assert "Grayscale image" in out and "EP2T w/o TR" in out and "official top10-min" in out
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())["results"]["test"]
    assert set(metrics) == {"gray", "estat", "ep2t", "ep2t_wo_tr", "ep2t_nosta", "random"}
    for m in metrics.values():
        assert 0 <= m["success"] <= m["R@1"] + 1e-9 <= 1 and m["queries"] > 0
    sha = json.loads((tmp_path / "run" / "metrics.json").read_text())["backbone_init_sha256"]
    assert len({v["backbone"] for v in sha["lcd"].values()}) == 1 and set(sha["lcd"]) == set(metrics) - {"random"}
    assert len({v["backbone"] for v in sha["deepi2p"].values()}) == 1 and set(sha["deepi2p"]) == {"gray", "estat", "ep2t"}
    d = json.loads((tmp_path / "run" / "metrics.json").read_text())["results_deepi2p"]["test"]
    assert set(d) == {"gray", "estat", "ep2t", "prior", "nearest_camera", "gt_labels"}  # DeepI2P takes the grid representations
    assert "EP2T (E2PNet), frozen from LCD" in out  # the quick profile's DeepI2P reads LCD's EP2T: the label says so
    assert "grayscale 7.922 deg" in out and "was not run" not in out  # the paper's DeepI2P figures beside its table
    for m in d.values():
        assert m["RE_mean"] >= 0 and m["TE_mean"] >= 0 and 0 <= m["success"] <= 1
    for rep in ("gray", "estat", "ep2t"):
        assert 0 <= d[rep]["frustum_auc"] <= 1 or np.isnan(d[rep]["frustum_auc"])
    for rep in ("gray", "estat", "ep2t"):  # each labeller's calibration is recorded
        assert d[rep]["label_weight"] in (1.0, 0.3, 0.1, 0.03, 0.01) and len(d[rep]["cell_scale_px"]) == 2
    # the pose stage end to end on ground-truth labels, calibrated on training windows
    from tasks.data.e2p import E2PDataset
    from tasks.experiments.registration import PoseCalibration, Profile, calibrate_pose_stage, eval_pose_stage, gt_labeller, pitch_grid

    prof = Profile.get("quick")
    # the tiny world's 128 scene points near the prior all lie outside the 32-px view: add the
    # sample's 64 frustum points so that a third of the scene is inside
    def with_view(ds):
        return [dict(it, scene_points=np.concatenate([it["points"], it["scene_points"]])) for it in (ds[i] for i in range(len(ds)))]

    train, test = with_view(E2PDataset(tmp_path / "cache" / "train.h5")), with_view(E2PDataset(tmp_path / "cache" / "test.h5"))[:4]
    pitches = pitch_grid(np.stack([it["T_cw"] for it in train]).astype(np.float64), 3)
    cal = calibrate_pose_stage(gt_labeller, train[::4][:8], train, prof, inside_fraction=1 / 3, pitches=pitches)
    assert isinstance(cal, PoseCalibration) and np.all(cal.cell_scale < 32 / 8)  # exact labels: under a cell (4 px)
    m, T_pred = eval_pose_stage(gt_labeller, test, prof, cal)
    assert m["frustum_auc"] == 1.0 and T_pred.shape == (len(test), 4, 4)
    assert m["RE_median"] < 5.0 and m["TE_median"] < 0.5, m
    assert "DeepI2P" in out
    # checkpoints were written atomically and a rerun resumes (no further epochs to train)
    assert (tmp_path / "run" / "ep2t.ckpt").exists() and not list((tmp_path / "run").glob("*.partial"))
    from tasks.core.engine import load_checkpoint

    state = load_checkpoint(tmp_path / "run" / "gray.ckpt")
    assert state["epoch"] == 1 and state["step"] == 0  # the next epoch to run
    # the checkpoint names its data: a --data cache by the bytes of the split files read
    from tasks.data.fingerprint import files_fingerprint

    cache = tmp_path / "cache"
    read = [cache / f"{s}.h5" for s in ("train", "val", "test", "test_challenging") if (cache / f"{s}.h5").exists()]
    assert state["task_config"]["data_fingerprint"] == files_fingerprint(cache, read) is not None
    assert "data" not in state["task_config"]


def test_deepi2p_references_and_the_prior_mark():
    """The no-learning references: the nearest training camera's orientation at the prior is
    exact when a query repeats a training view; TE is marked "= prior" when a row does not
    beat the prior's position."""
    from adapters.deepi2p.solver import oriented_pose
    from tasks.experiments.registration import reference_metrics
    from tasks.experiments.registration.report import format_deepi2p_table

    rng = np.random.default_rng(0)
    gallery = np.stack([oriented_pose(rng.uniform(-2, 2, 3), rng.uniform(0, 6.3), rng.uniform(-0.3, 0.3)) for _ in range(30)])
    centres = -np.einsum("nji,nj->ni", gallery[:, :3, :3], gallery[:, :3, 3])
    queries = [{"T_cw": gallery[i], "scene_prior": centres[i]} for i in range(0, 30, 3)]  # revisits, exact priors
    refs = reference_metrics(queries, gallery, seed=0)
    assert refs["nearest_camera"]["success"] == 1.0 and refs["nearest_camera"]["RE_mean"] < 1e-6
    assert refs["prior"]["RE_mean"] > 20  # a random heading
    noisy = [dict(q, scene_prior=q["scene_prior"] + rng.normal(0, 0.5, 3)) for q in queries]
    prior = reference_metrics(noisy, gallery, seed=0)["prior"]
    solved = dict(prior, TE_mean=0.05, TE_median=0.04)
    table = format_deepi2p_table({"test": {"gray": dict(prior, RE_mean=3.0), "estat": solved, "prior": prior}})
    gray_row = next(line for line in table.splitlines() if line.startswith("| Grayscale"))
    estat_row = next(line for line in table.splitlines() if line.startswith("| E-Statistic"))
    prior_row = next(line for line in table.splitlines() if line.startswith("| (reference) position prior, random"))
    assert gray_row.count("(= prior)") == 2 and "(= prior)" not in estat_row and "(= prior)" not in prior_row


def test_paper_profile_builds_paper_sized_models():
    """``--profile paper`` (GPU-sized): EP2T with 30x30x5 centres and k = 64, 4096-point map
    patches, 8192 events per window, 50 epochs; both frameworks' models construct."""
    from tasks.experiments.registration import DeepI2PModel, LCDModel, Profile

    prof = Profile.get("paper")
    assert (prof.centres, prof.k, prof.points, prof.ep2t_points, prof.epochs, prof.deepi2p_epochs) == ((30, 30, 5), 64, 4096, 8192, 50, 50)
    lcd = LCDModel("ep2t", prof)
    assert lcd.ep2t.config.centres == (30, 30, 5) and lcd.ep2t.config.k == 64 and lcd.ep2t.out_channels == 77
    assert lcd.pointnet.n_out == 4096
    d = DeepI2PModel("ep2t", prof)
    assert d.ep2t.config.k == 64
    with pytest.raises(ValueError, match="quick"):
        Profile.get("huge")


def test_large_profile_is_quick_with_a_real_size_ep2t_on_quicks_world():
    """``--profile large``: EP2T at >= 16x16x4 centres, K >= 32, >= 4096 events per window;
    every other field, the world (its folder) and the E2P build are the quick profile's, and
    ``--config`` cannot point it at another world."""
    import dataclasses

    from tasks.experiments.registration import LCDModel, Profile
    from tasks.experiments.registration.profile import PROFILES, with_overrides
    from tasks.experiments.worlds import build_kwargs

    quick, large = Profile.get("quick"), Profile.get("large")
    assert "large" in PROFILES and large.centres == (16, 16, 4) and large.k == 32 and large.ep2t_points == 4096
    assert large.world_name == quick.world_name == "quick" and build_kwargs(large) == build_kwargs(quick)
    same = dataclasses.replace(large, name="quick", world="", centres=quick.centres, k=quick.k, ep2t_points=quick.ep2t_points)
    assert same == quick
    ep2t = LCDModel("ep2t", large).ep2t
    assert ep2t.config.centres == (16, 16, 4) and ep2t.config.k == 32
    with pytest.raises(SystemExit, match="unknown keys"):
        with_overrides(large, {"world": "paper"})


def test_deepi2p_profile_fields_reach_the_network_and_are_checked():
    """``deepi2p_fusion``, ``deepi2p_point_features`` and ``deepi2p_alpha`` (``--config``)
    build the network and loss they name; a bad value is refused with the field's name."""
    from tasks.experiments.registration import DeepI2PModel, Profile
    from tasks.experiments.registration.profile import with_overrides

    prof = with_overrides(Profile.get("quick"), {"deepi2p_fusion": "concat", "deepi2p_point_features": "xyz", "deepi2p_alpha": "balanced"})
    net = DeepI2PModel("gray", prof).net
    assert net.film is None and net.points.features == "xyz" and prof.focal_alpha is None
    assert Profile.get("quick").focal_alpha == 0.5 and DeepI2PModel("gray", Profile.get("quick")).net.film is not None
    for bad in ({"deepi2p_fusion": "sum"}, {"deepi2p_point_features": "polar"}, {"deepi2p_alpha": 1.5}, {"deepi2p_alpha": "auto"}):
        with pytest.raises(SystemExit, match=next(iter(bad))):
            with_overrides(Profile.get("quick"), bad)


def test_pitch_grid_spans_the_training_pitches():
    from adapters.deepi2p.solver import camera_pitch, oriented_pose
    from tasks.experiments.registration import pitch_grid

    pitches = np.linspace(0.0, 0.4, 41)
    T = np.stack([oriented_pose(np.zeros(3), 0.7 * i, p) for i, p in enumerate(pitches)])
    assert np.allclose([camera_pitch(t) for t in T], pitches)
    grid = pitch_grid(T, 4)
    assert len(grid) == 4 and np.allclose(grid, np.linspace(0.02, 0.38, 4))
    assert pitch_grid(T, 1) == (0.2,)


def test_roc_auc():
    from tasks.experiments.registration import roc_auc

    y = np.array([0, 0, 1, 1], bool)
    assert roc_auc(np.array([0.1, 0.2, 0.8, 0.9]), y) == 1.0
    assert roc_auc(np.array([0.9, 0.8, 0.2, 0.1]), y) == 0.0
    assert roc_auc(np.full(4, 0.3), y) == 0.5  # ties count half: a constant score ranks nothing
    assert np.isnan(roc_auc(np.ones(3), np.zeros(3, bool)))
    assert np.isnan(roc_auc(np.array([0.1, np.nan, 0.8, 0.9]), y))  # a NaN score ranks nothing


def test_average_ranks_equal_scipys_rankdata_to_the_bit():
    """The numpy ranks behind roc_auc (the registration job needs no scipy) against the
    reference, scipy.stats.rankdata: ties, many ties, no tie, one element, none."""
    from scipy.stats import rankdata

    from tasks.eval.metrics import average_ranks

    rng = np.random.default_rng(0)
    cases = [rng.integers(0, 5, 200).astype(np.float32), rng.random(300), rng.integers(0, 2, 50), np.array([0.3]),
             np.zeros(0), np.full(7, 2.5), np.array([3.0, -1.0, 3.0, 0.0, -1.0, 3.0])]
    for x in cases:
        assert np.array_equal(average_ranks(x), rankdata(x)), x
        assert average_ranks(x).dtype == np.float64


def test_deepi2p_reuses_a_frozen_lcd_ep2t():
    """The quick profile's DeepI2P + EP2T reads the LCD-trained EP2T as a fixed tensoriser:
    a copy, no gradients, kept in eval mode by ``train()``; only DeepI2P's own layers train."""
    from tasks.experiments.registration import DeepI2PModel, LCDModel, Profile

    prof = Profile.get("quick")
    assert prof.deepi2p_ep2t == "lcd" and prof.grid == 64
    lcd = LCDModel("ep2t", prof)
    d = DeepI2PModel("ep2t", prof, frozen_ep2t=lcd.ep2t).train()
    assert d.ep2t is not lcd.ep2t and not d.ep2t.training
    assert not any(q.requires_grad for q in d.ep2t.parameters()) and any(q.requires_grad for q in d.net.parameters())
    for a, b in zip(d.ep2t.state_dict().values(), lcd.ep2t.state_dict().values()):
        assert torch.equal(a, b)
    joint = DeepI2PModel("ep2t", prof)  # the paper: a new EP2T trained with DeepI2P
    assert all(q.requires_grad for q in joint.ep2t.parameters())
    import dataclasses

    with pytest.raises(ValueError, match="deepi2p_ep2t"):
        dataclasses.replace(prof, deepi2p_ep2t="shared")
    with pytest.raises(ValueError, match="multiple of 16"):
        dataclasses.replace(prof, grid=50)


def test_registration_over_training_seeds_reports_spread_and_paired_intervals(tmp_path, capsys):
    """``--seeds 0,1``: a run per training seed on one world, then mean +- sd per row and, per
    pair of representations, the paired difference on the same queries with its CI and verdict."""
    from tasks.data.cli import build
    from tasks.experiments.registration import run
    from tasks.experiments.registration.seeds import run_seeds, summary_rows
    from tasks.synthetic.cli import run_preset

    run_preset("e2p", tmp_path / "raw", seed=0, tiny=True, duration=0.6)
    build(tmp_path / "raw", tmp_path / "cache", {"train": ["indoor_flying1", "indoor_flying2", "indoor_flying3"],
                                                 "test": ["indoor_flying4"]}, fen=400, n_points=64, crop=32, scene_points=128)
    args = argparse.Namespace(profile="quick", data=str(tmp_path / "cache"), out=str(tmp_path / "s"), work=str(tmp_path),
                              reps="gray,estat,ep2t", epochs=1, protocol="strict", seed=0, ablation=False, amp="off", train_seed=None,
                              frameworks="lcd", seeds="0,1")
    res = run_seeds(run, args)
    assert set(res["per_seed"]) == {0, 1}
    for s in (0, 1):
        assert json.loads((tmp_path / "s" / f"seed{s}" / "config.json").read_text())["train_seed"] == s
    pairs = res["summary"]["pairs"]
    assert {(p["B"], p["A"]) for p in pairs} == {("EP2T (E2PNet)", "E-Statistic"), ("EP2T (E2PNet)", "Grayscale image")}
    from tasks.eval.stats import VERDICTS

    assert all(p["verdict"] in VERDICTS for p in pairs)
    re_estat = next(p for p in pairs if p["A"] == "E-Statistic" and p["metric"] == "RE (deg)")
    assert re_estat["paper"] == "-27.4 %" and re_estat["role"] == "primary (Holm)"  # Table 1, LCD: 4.968 -> 3.606
    assert next(p for p in pairs if p["metric"] == "success %")["role"] == "exploratory (unadjusted)"
    assert all(" +- " in v["success %"] for v in res["summary"]["variants"])
    out = capsys.readouterr().out
    assert "paired differences" in out and "95 % CI" in out
    assert "DeepI2P (Table 1's second framework) was not run (--frameworks lcd" in out  # left out, and said so
    assert "EP2T w/o TR (Table 1's point-based row: EP2T's point features, no tensorisation) was not run (--reps gray,estat,ep2t; " \
           "the default is gray,estat,ep2t): add --reps all for it" in out
    assert "EP2T 3.606 / 0.821" in out and "7.922" not in out  # the paper's LCD figures, not its DeepI2P ones
    stored = json.loads((tmp_path / "s" / "metrics.json").read_text())
    q = len(stored["per_seed"]["0"]["results"]["test"]["ep2t"]["per_sample"]["success"])
    assert q == stored["per_seed"]["0"]["results"]["test"]["ep2t"]["queries"] > 0
    # the table is recomputed from the stored per-query values
    again = summary_rows({int(s): r for s, r in stored["per_seed"].items()})
    assert [p["B - A"] for p in again["pairs"]] == [p["B - A"] for p in pairs]


def test_epoch_selection_keeps_the_best_validation_epoch_and_forgets_a_finished_run(tmp_path):
    """Scored only when due (every 3rd epoch and the last); the best score's weights are kept,
    a tie goes to the later epoch, lower-is-better works, a fresh run forgets the old choice."""
    from tasks.experiments.registration.selection import EpochSelection

    model = torch.nn.Linear(2, 1)
    scores = iter([0.2, 0.5, 0.5, 0.1])
    sel = EpochSelection(tmp_path / "row", model, lambda: next(scores), "success", True, 3, 10, tmp_path / "row.ckpt")
    assert [e for e in range(10) if sel.due(e)] == [2, 5, 8, 9]
    kept = {}
    for epoch in range(10):
        with torch.no_grad():
            model.weight.fill_(float(epoch))  # the weights "after" this epoch
        logged = sel(epoch)
        assert ("val_success" in logged) == sel.due(epoch)
        kept[epoch] = model.weight.clone()
    assert sel.chosen() == {"metric": "success", "value": 0.5, "epoch": 8, "split": "val"}  # epochs 5 and 8 tie: the later
    sel.load()
    assert torch.equal(model.weight, kept[8])
    # lower is better (DeepI2P's loss)
    losses = iter([3.0, 2.0, 2.5])
    low = EpochSelection(tmp_path / "d", model, lambda: next(losses), "loss", False, 1, 3, tmp_path / "d.ckpt")
    for e in range(3):
        low(e)
    assert low.chosen()["epoch"] == 1
    # a resumed run (its checkpoint exists) keeps the choice; a fresh one (no checkpoint) forgets it
    (tmp_path / "row.ckpt").write_bytes(b"x")
    assert EpochSelection(tmp_path / "row", model, lambda: 0.0, "success", True, 3, 10, tmp_path / "row.ckpt").chosen()["epoch"] == 8
    (tmp_path / "row.ckpt").unlink()
    assert EpochSelection(tmp_path / "row", model, lambda: 0.0, "success", True, 3, 10, tmp_path / "row.ckpt").chosen() is None


def test_the_kept_epochs_gallery_descriptors_equal_a_recomputation(tmp_path):
    """The test evaluation reuses the gallery descriptors that scoring the chosen epoch
    computed (:meth:`EpochSelection.kept`): after loading the chosen weights, describing the
    gallery again (the reference) gives the same bits. Only the chosen epoch's are held, and
    a selection that did not score it (a resumed run) holds none."""
    import functools

    from tasks.data.cli import build
    from tasks.data.e2p import E2PDataset
    from tasks.experiments.registration import LCDModel, Profile
    from tasks.experiments.registration.lcd import collate_lcd, Split, describe
    from tasks.experiments.registration.selection import EpochSelection, lcd_val_success
    from tasks.synthetic.cli import run_preset

    run_preset("e2p", tmp_path / "raw", seed=0, tiny=True)
    build(tmp_path / "raw", tmp_path / "cache", {"train": ["indoor_flying1", "indoor_flying2"], "val": ["indoor_flying5"]},
          fen=400, n_points=64, crop=32, scene_points=128)
    gallery = E2PDataset(tmp_path / "cache" / "train.h5").all_items()[:24]
    val = E2PDataset(tmp_path / "cache" / "val.h5").all_items()[:8]
    prof = Profile.get("quick")
    torch.manual_seed(0)
    model = LCDModel("ep2t", prof, 0)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    memo = {}
    score = functools.partial(lcd_val_success, model, val, gallery, prof, memo=memo)
    sel = EpochSelection(tmp_path / "row", model, score, "success", True, 1, 4, tmp_path / "row.ckpt", memo=memo)
    split, descs = Split(gallery, prof, 0, True), {}
    for epoch in range(4):
        model.train()
        b = collate_lcd([split[i] for i in range(8 * (epoch % 3), 8 * (epoch % 3) + 8)], prof.grid)
        d2, rec2, tgt2, d3, rec3 = model(b)
        loss = lcd_loss(d2, d3, rec2, tgt2, rec3, b["points_n"])["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        sel(epoch)
        descs[epoch] = memo["gallery_3d"]
    chosen = sel.chosen()["epoch"]
    kept = sel.kept("gallery_3d")
    assert kept is descs[chosen] and sel.kept("other") is None
    assert not np.array_equal(descs[0], descs[3])  # the epochs' descriptors differ: the test can tell them apart
    sel.load()  # the chosen weights, as the test evaluation loads them
    ref, _ = describe(model, gallery, prof, "3d")
    assert np.array_equal(kept, ref)
    # a selection that did not score the chosen epoch (a resumed run: its checkpoint exists) holds nothing
    (tmp_path / "row.ckpt").write_bytes(b"x")
    again = EpochSelection(tmp_path / "row", model, score, "success", True, 1, 4, tmp_path / "row.ckpt", memo={})
    assert again.chosen()["epoch"] == chosen and again.kept("gallery_3d") is None


def test_validation_scoring_changes_no_training_draw(tmp_path):
    """The engine reseeds every step, so an ``on_epoch_end`` that draws random numbers (as
    scoring a model may) leaves the trained weights bit-identical."""
    from tasks.core.engine import EngineConfig, TaskSpec, fit

    def train(with_scoring: bool):
        torch.manual_seed(0)
        model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Dropout(0.5), torch.nn.Linear(8, 1))
        opt = torch.optim.SGD(model.parameters(), lr=0.1)
        data = [torch.randn(4) for _ in range(16)]

        def step(ctx, b):
            loss = ctx.models["m"](b).pow(2).mean()
            ctx.backward_step(loss, "m")
            return {"loss": loss.item()}

        def score(epoch):
            torch.rand(1000)  # a draw from the global stream
            return {"val_x": 0.0}

        spec = TaskSpec({"m": model}, {"m": opt}, step, data, torch.stack, on_epoch_end=score if with_scoring else None)
        fit(spec, EngineConfig(epochs=3, batch=4, device="cpu"), None)
        return [p.detach().clone() for p in model.parameters()]

    assert all(torch.equal(a, b) for a, b in zip(train(True), train(False)))


def test_seed_table_keeps_the_deepi2p_marks_and_recomputes_from_metrics(tmp_path):
    """Over seeds, a DeepI2P TE whose position was not solved is marked "= prior" (with the
    number of seeds), an EP2T row read frozen from LCD says so, and ``table_from_metrics``
    gives back the table from ``metrics.json``."""
    from tasks.experiments.registration.seeds import summary_rows, summary_text, table_from_metrics

    rng = np.random.default_rng(0)

    def row(te, frozen=None):
        per = {"success": (rng.random(40) < 0.3).astype(float).tolist(), "RE": rng.uniform(1, 20, 40).tolist(),
               "TE": rng.normal(te, 0.05, 40).tolist()}
        return {"per_sample": per, "TE_median": float(np.median(per["TE"])), **({} if frozen is None else {"ep2t_frozen": frozen})}

    per_seed = {s: {"results": {}, "results_deepi2p": {"test": {"gray": row(0.2, False), "ep2t": row(0.7 if s else 0.2, True),
                                                               "prior": {"TE_median": 0.65}}}} for s in (0, 1)}
    summary = summary_rows(per_seed)
    v = {r["representation"]: r for r in summary["variants"]}
    assert "EP2T (E2PNet), frozen from LCD" in v and v["EP2T (E2PNet), frozen from LCD"]["TE (m)"].endswith("(= prior in 1 of 2 seeds)")
    assert "prior" not in v["Grayscale image"]["TE (m)"]
    te = next(p for p in summary["pairs"] if p["metric"].startswith("TE"))
    assert te["B"] == "EP2T (E2PNet), frozen from LCD" and "= prior in 1 / 0 of 2 seeds" in te["metric"]
    (tmp_path / "metrics.json").write_text(json.dumps({"seeds": [0, 1], "world_seed": 3, "wall_s": 5.0, **summary,
                                                       "per_seed": {str(s): r for s, r in per_seed.items()}}))
    assert table_from_metrics(tmp_path / "metrics.json") == summary_text(summary, [0, 1], 3, 5.0)


def _without_timings(x):
    """``x`` (metrics) without its wall-clock fields."""
    if isinstance(x, dict):
        return {k: _without_timings(v) for k, v in x.items() if k != "ms_per_query"}
    if isinstance(x, list):
        return [_without_timings(v) for v in x]
    return x


def test_rows_in_worker_processes_give_the_numbers_of_rows_in_process(tmp_path, capsys):
    """``--workers 2``: rows in two spawned one-thread processes, DeepI2P + EP2T waiting for
    LCD's EP2T (read from that row's kept weights), and the GT-labels reference as a side job,
    gives exactly the per-query numbers of ``--workers 1`` (every row in process, one thread),
    and the run records both settings."""
    from tasks.data.cli import build
    from tasks.experiments.registration import run
    from tasks.synthetic.cli import run_preset

    run_preset("e2p", tmp_path / "raw", seed=0, tiny=True, duration=0.6)
    build(tmp_path / "raw", tmp_path / "cache", {"train": ["indoor_flying1", "indoor_flying2", "indoor_flying3"], "val": ["indoor_flying5"],
                                                 "test": ["indoor_flying4"]}, fen=400, n_points=64, crop=32, scene_points=128)
    (tmp_path / "cfg.json").write_text(json.dumps({"deepi2p_epochs": 2, "solver_calib": 4, "solver_weights": [1.0, 0.1]}))
    stored = {}
    for workers in (1, 2):
        args = argparse.Namespace(profile="quick", data=str(tmp_path / "cache"), out=str(tmp_path / f"w{workers}"), work=str(tmp_path),
                                  reps="gray,ep2t", epochs=2, protocol="strict", seed=0, ablation=False, amp="off", train_seed=None,
                                  frameworks="lcd,deepi2p", config=str(tmp_path / "cfg.json"), workers=workers)
        run(args)
        stored[workers] = json.loads((tmp_path / f"w{workers}" / "metrics.json").read_text())
    assert stored[2]["workers"] == 2 and stored[1]["workers"] == 1 and stored[1]["torch_threads"] == stored[2]["torch_threads"] == 1
    assert (tmp_path / "w2" / "ep2t.best.pt").exists()  # the LCD EP2T row kept a validation choice, which DeepI2P read
    for key in ("results", "results_deepi2p", "selected", "backbone_init_sha256"):
        assert _without_timings(stored[2][key]) == _without_timings(stored[1][key]), key
    # the GT-labels row: a side job on a free worker with --workers 2, the report's own work with 1
    assert "gt_labels" in stored[2]["results_deepi2p"]["test"]
    assert "EP2T (E2PNet), frozen from LCD" in capsys.readouterr().out


def test_worker_scheduling_starts_the_critical_chain_first():
    from tasks.runtime.parallel import chain_priority

    req = {"a": [], "b": [], "c": ["a"], "d": ["c"]}
    prio = chain_priority(list(req), req.__getitem__, lambda v: {"a": 1.0, "b": 2.5, "c": 1.0, "d": 1.0}[v])
    assert prio == {"a": 3.0, "b": 2.5, "c": 2.0, "d": 1.0}  # a heads the chain a -> c -> d, so it starts before b
    with pytest.raises(ValueError, match="cycle"):
        chain_priority(["x", "y"], {"x": ["y"], "y": ["x"]}.__getitem__, lambda v: 1.0)


def test_a_worker_writes_into_the_parents_default_output_folder(tmp_path, monkeypatch):
    """Without ``--out`` the folder is named by the time; a worker re-created later must use
    the parent's folder, not name a new one (DeepI2P + EP2T reads LCD's files from it)."""
    from tasks.data.cli import build
    from tasks.experiments.registration import RegistrationExperiment
    from tasks.synthetic.cli import run_preset

    run_preset("e2p", tmp_path / "raw", seed=0, tiny=True, duration=0.6)
    build(tmp_path / "raw", tmp_path / "cache", {"train": ["indoor_flying1", "indoor_flying2", "indoor_flying3"],
                                                 "test": ["indoor_flying4"]}, fen=400, n_points=64, crop=32, scene_points=128)
    monkeypatch.chdir(tmp_path)
    args = argparse.Namespace(profile="quick", data=str(tmp_path / "cache"), out=None, work=str(tmp_path), reps="gray", epochs=1,
                              protocol="strict", seed=0, ablation=False, amp="off", train_seed=None, fn=lambda a: None)
    parent = RegistrationExperiment(args)
    assert parent.variants() == ["lcd:gray"]  # no --frameworks: LCD alone, the default
    import time as _time

    monkeypatch.setattr(_time, "strftime", lambda fmt, *a: "a-later-second")
    worker = parent.factory()()
    assert worker.out == parent.out and (parent.out / "config.json").exists()
    assert not (tmp_path / "runs" / "registration" / "a-later-second").exists()


def test_frameworks_default_and_bad_names():
    """``--frameworks``: LCD alone by default (the main job's budget), both when asked, and a
    misspelt name stops the command before any data is generated, naming the known ones."""
    from tasks.experiments.registration.options import parse_frameworks

    assert parse_frameworks(None) == ["lcd"] and parse_frameworks("") == ["lcd"]
    assert parse_frameworks("lcd,deepi2p") == ["lcd", "deepi2p"] and parse_frameworks("deepi2p") == ["deepi2p"]
    for bad in ("deepi2", "lcd,", "LCD"):
        with pytest.raises(SystemExit, match="choose from lcd, deepi2p"):
            parse_frameworks(bad)


def test_reps_default_all_and_bad_names():
    """``--reps``: Table 1's grid rows by default (the main job's budget), all four with
    ``all``, every ablation with ``--ablation``; a misspelt, empty or repeated name stops the
    command before any data is generated, naming the known rows."""
    from tasks.experiments.registration.options import parse_reps
    from tasks.experiments.registration.profile import ABLATIONS, REPRESENTATIONS

    assert parse_reps(None) == ["gray", "estat", "ep2t"] == parse_reps("")
    assert parse_reps("all") == list(REPRESENTATIONS) and "ep2t_wo_tr" in REPRESENTATIONS
    assert parse_reps(None, ablation=True) == list(ABLATIONS) == parse_reps("all", ablation=True)
    assert parse_reps("ep2t_wo_tr,gray") == ["ep2t_wo_tr", "gray"] and parse_reps("ep2t,ep2t_nosta") == ["ep2t", "ep2t_nosta"]
    for bad in ("ep2t_wo_TR", "gray,", "random", "all,gray"):
        with pytest.raises(SystemExit, match="choose from gray, estat, ep2t, ep2t_wo_tr, ep2t_nosep"):
            parse_reps(bad)
    with pytest.raises(SystemExit, match="named twice"):
        parse_reps("gray,gray")


def test_selection_line_names_the_criteria_of_the_frameworks_that_ran():
    from tasks.experiments.registration.options import describe_selection

    lcd = {"lcd:gray": {"epoch": 11, "metric": "success", "value": 0.586}}
    line = describe_selection(lcd, ["indoor_flying5"], 70)
    assert "(70 windows of indoor_flying5; LCD: retrieval success; epochs from 1): lcd:gray epoch 12 (success 0.586)" in line
    both = dict(lcd, **{"deepi2p:gray": {"epoch": 14, "metric": "loss", "value": 3.36}})
    assert "LCD: retrieval success; DeepI2P: loss;" in describe_selection(both, ["indoor_flying5"], 70)
    assert describe_selection({"lcd:gray": None}, None, 0).startswith("model selection: none")
