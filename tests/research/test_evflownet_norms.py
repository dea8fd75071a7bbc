"""adapters.evflownet: the normalisation layers EV-FlowNet can be built with."""
import pytest
import torch

from adapters.evflownet import EVFlowNet
from tasks.experiments.generalisation.flow import FlowConfig, build_model


def _layers(net: torch.nn.Module, kind: type) -> int:
    return sum(isinstance(m, kind) for m in net.modules())


@pytest.mark.parametrize("norm, bn, gn", [(True, 10, 0), ("batch", 10, 0), ("group", 0, 10), (False, 0, 0), ("none", 0, 0)])
def test_each_norm_builds_its_layers(norm, bn, gn):
    # one per _conv: 4 encoder convs, the 2 residual blocks' first convs, 4 decoder convs
    net = EVFlowNet(4, 8, norm=norm)
    assert (_layers(net, torch.nn.BatchNorm2d), _layers(net, torch.nn.GroupNorm)) == (bn, gn)
    # a conv followed by a normalisation has no bias of its own (the norm's shift replaces it)
    first = net.enc[0][0]
    assert (first.bias is None) == (norm not in (False, "none"))


def test_group_norm_evaluates_as_it_trains_and_batch_norm_does_not():
    """GroupNorm's statistics are the sample's own: a sample's output does not depend on the batch
    or on train/eval mode. BatchNorm's do (the instability the option is for)."""
    torch.manual_seed(0)
    x = torch.rand(4, 4, 32, 32) * torch.tensor([1.0, 4.0, 1.0, 4.0])[:, None, None, None]
    for norm, same in (("group", True), ("batch", False)):
        torch.manual_seed(1)
        net = EVFlowNet(4, 8, max_flow=8.0, norm=norm)
        with torch.no_grad():
            for m in net.heads:
                m.weight.normal_(std=0.1)  # move the heads off their near-zero start
            net.train()
            in_batch = net(x)[-1][:1]
            alone = net(x[:1])[-1]
            net.eval()
            evaluated = net(x[:1])[-1]
        assert torch.allclose(in_batch, alone, atol=1e-5) is same
        assert torch.allclose(in_batch, evaluated, atol=1e-5) is same


def test_an_unknown_norm_is_refused_by_name():
    with pytest.raises(ValueError, match="norm='layer' must be True, False or one of batch, group, none"):
        EVFlowNet(4, 8, norm="layer")


def test_the_flow_preset_passes_its_norm_layer_to_evflownet():
    cfg = FlowConfig.preset("tiny")
    assert cfg.norm_layer == "batch"  # EV-FlowNet's own, the default
    net = build_model("evflownet", FlowConfig(**{**cfg.__dict__, "norm_layer": "group"}), False)["net"]
    assert _layers(net, torch.nn.GroupNorm) == 10 and _layers(net, torch.nn.BatchNorm2d) == 0
    off = build_model("evflownet", FlowConfig(**{**cfg.__dict__, "norm": False, "norm_layer": "group"}), False)["net"]
    assert _layers(off, torch.nn.GroupNorm) == 0


def test_the_flow_config_refuses_an_unknown_norm_layer():
    with pytest.raises(SystemExit, match="norm_layer='instance': one of batch, group"):
        FlowConfig(norm_layer="instance")
