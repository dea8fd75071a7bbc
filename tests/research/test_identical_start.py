"""Every A/B pair starts from bit-identical shared parameters, built by the experiments' own
builders (not deep copies), and each variant records their digest (backbone_init_sha256)."""
from __future__ import annotations

import json

import pytest
import torch

from tasks.core.seeding import independent, init_digest, part_seed, seeded
from tasks.experiments.generalisation import common, flow, recognition, reconstruction
from tasks.experiments.registration import DeepI2PModel, LCDModel, Profile


def _shared(models):
    """name -> tensor of the parameters a pair shares."""
    return {n: p.detach().clone() for n, p in common.shared_parameters(models)}


BUILDERS = {
    "flow evflownet": lambda e, s: flow.build_model("evflownet", flow.FlowConfig.preset("tiny"), e, s),
    "flow cgan": lambda e, s: flow.build_model("cgan", flow.FlowConfig.preset("tiny"), e, s),
    "reconstruction cgan": lambda e, s: reconstruction.build_model("cgan", reconstruction.ReconConfig.preset("tiny"), e, s),
    "reconstruction bteb": lambda e, s: reconstruction.build_model("bteb", reconstruction.ReconConfig.preset("tiny"), e, s),
    "recognition est": lambda e, s: recognition.build_model(recognition.RecogConfig.preset("tiny"), 5, 32, 32, e, s),
}


@pytest.mark.parametrize("name", list(BUILDERS))
def test_baseline_and_ep2t_start_identical(name):
    build = BUILDERS[name]
    torch.manual_seed(123)  # whatever the global stream holds
    base = build(False, 7)
    torch.manual_seed(456)
    plus = build(True, 7)
    a, b = _shared(base), _shared(plus)
    assert a.keys() == b.keys() and len(a) > 5
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert common.shared_init_digest(base) == common.shared_init_digest(plus)
    # the EP2T variant really has more: EP2T and a wider input convolution whose extra weights are zero
    n_base = sum(p.numel() for m in base.values() for p in m.parameters())
    assert sum(p.numel() for m in plus.values() for p in m.parameters()) > n_base
    # and the digest sees the seed: another seed, another start
    assert common.shared_init_digest(build(False, 8)) != common.shared_init_digest(base)


def test_registration_rows_share_their_initial_networks():
    prof = Profile.get("quick")
    lcd = {r: LCDModel(r, prof, 5).init_sha256 for r in ("gray", "estat", "ep2t", "ep2t_wo_tr")}
    assert len({d["backbone"] for d in lcd.values()}) == 1  # the 3D branch: every row
    assert len({d["image_branch"] for r, d in lcd.items() if "image_branch" in d}) == 1  # PatchNet rows
    assert "image_branch" not in lcd["ep2t_wo_tr"]  # point features: no PatchNet
    assert LCDModel("gray", prof, 6).init_sha256["backbone"] != lcd["gray"]["backbone"]
    dee = {r: DeepI2PModel(r, prof, None, 5).init_sha256["backbone"] for r in ("gray", "estat", "ep2t")}
    assert len(set(dee.values())) == 1
    # the digest is of the values: the same tensors, compared directly
    g, e = DeepI2PModel("gray", prof, None, 5), DeepI2PModel("estat", prof, None, 5)
    same = [(n, p) for n, p in g.net.named_parameters() if n != "image.stem.0.weight"]
    assert all(torch.equal(p, dict(e.net.named_parameters())[n]) for n, p in same)


def test_seeding_helpers():
    torch.manual_seed(0)
    before = torch.random.get_rng_state()
    with seeded(3, "backbone"):
        x = torch.rand(4)
    assert torch.equal(torch.random.get_rng_state(), before)  # the global stream is untouched
    with seeded(3, "backbone"):
        assert torch.equal(torch.rand(4), x)
    with seeded(3, "disc"):
        assert not torch.equal(torch.rand(4), x)
    assert part_seed(3, "a") != part_seed(4, "a") and 0 <= part_seed(3, "a") < 2**63
    torch.manual_seed(1)
    with independent():
        torch.rand(100)
    y = torch.rand(3)
    torch.manual_seed(1)
    assert torch.equal(torch.rand(3), y)  # the enclosing stream continues as if nothing ran
    t = torch.arange(6.0).reshape(2, 3)
    assert init_digest([("a", t)]) == init_digest([("a", t.clone())]) != init_digest([("b", t)])
    assert init_digest([("a", t)]) != init_digest([("a", t + 1e-6)])


def test_runner_records_the_digest_per_variant(work, tmp_path):
    from tasks.__main__ import main as tasks_main

    tasks_main(["flow", "train", "--model", "evflownet", "--preset", "tiny", "--epochs", "1", "--work", str(work),
                "--out", str(tmp_path / "f")])
    sha = {v: json.loads((tmp_path / "f" / v / "metrics.json").read_text())["backbone_init_sha256"] for v in ("baseline", "ep2t")}
    assert sha["baseline"] == sha["ep2t"] and len(sha["baseline"]) == 64
