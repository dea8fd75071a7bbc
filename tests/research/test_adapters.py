"""Baselines, the EP2T injection and EST's quantisation layer."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from adapters.bteb import RecurrentReconstruction, contrast_loss, normalise_image
from adapters.cgan import PatchDiscriminator, UNetGenerator
from adapters.est import KernelMLP, QuantizationLayer, est_classifier, quantize_reference
from adapters.evflownet import EVFlowNet, epe_loss, photometric_loss, warp
from adapters.inject import Injected
from ep2t.inject import widen_input_conv
from adapters.representations import CountTimestamp, EventStack, VoxelGrid
from ep2t import EP2T, EP2TConfig, EventBatch

from tests.conftest import random_sample


def _batch(rng, b=2, n=300, h=32, w=32):
    return EventBatch.from_samples([random_sample(rng, n - 37 * i, h, w) for i in range(b)], h, w)


def _small_ep2t(h=32, w=32):
    return EP2T(EP2TConfig(centres=(3, 3, 2), k=4))


CASES = [
    ("evflownet", lambda: CountTimestamp(), lambda: EVFlowNet(4, 4), ()),
    ("cgan", lambda: EventStack(3), lambda: UNetGenerator(3, 1, 4, 5), ()),
    ("bteb", lambda: VoxelGrid(5), lambda: RecurrentReconstruction(5, 4), (None,)),
    ("est", lambda: QuantizationLayer(3), lambda: est_classifier(6, 5, 32, width=8), ()),
]


@pytest.mark.parametrize("name,native,backbone,extra", CASES, ids=[c[0] for c in CASES])
def test_injected_equals_baseline_at_init(rng, name, native, backbone, extra):
    torch.manual_seed(0)
    nat, bb = native(), backbone()
    base = Injected(nat, bb)
    inj = Injected(copy.deepcopy(nat), copy.deepcopy(bb), _small_ep2t())
    base.eval(), inj.eval()
    batch = _batch(rng)
    with torch.no_grad():
        a, b = base(batch, *extra), inj(batch, *extra)
    a, b = (a[0], b[0]) if isinstance(a, tuple) else (a, b)
    a, b = (a[-1], b[-1]) if isinstance(a, list) else (a, b)
    assert inj.representation(batch).shape[1] == nat.out_channels + 77
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_ep2t_trains_jointly(rng):
    """After one step the new input weights are non-zero, so EP2T's parameters get gradients."""
    torch.manual_seed(0)
    inj = Injected(CountTimestamp(), EVFlowNet(4, 4), _small_ep2t())
    opt = torch.optim.Adam(inj.parameters(), lr=1e-2)
    batch, gt = _batch(rng), torch.randn(2, 2, 32, 32)
    for it in range(2):
        opt.zero_grad()
        epe_loss(inj(batch), gt).backward()
        grads = [p.grad for p in inj.ep2t.parameters() if p.grad is not None]
        if it == 1:
            assert grads and max(float(g.abs().max()) for g in grads) > 0
        opt.step()
    assert float(inj.backbone.enc[0][0].weight.detach()[:, 4:].abs().max()) > 0


def test_widen_input_conv_checks():
    with pytest.raises(TypeError):
        widen_input_conv(torch.nn.Linear(3, 3), 2)
    conv = torch.nn.Conv2d(3, 8, 3, padding=1)
    wide = widen_input_conv(conv, 5)
    x = torch.randn(1, 3, 9, 9)
    torch.testing.assert_close(wide(torch.cat([x, torch.randn(1, 5, 9, 9)], 1)), conv(x))
    with pytest.raises(AttributeError, match="input_conv"):
        Injected(CountTimestamp(), torch.nn.Conv2d(4, 2, 1), _small_ep2t())


def test_paper_sizes():
    assert abs(sum(p.numel() for p in EVFlowNet(4, 64).parameters()) / 1e6 - 14.1) < 0.1  # notes: ~14.1 M
    assert PatchDiscriminator(4)(torch.zeros(1, 1, 256, 256), torch.zeros(1, 3, 256, 256)).shape == (1, 1, 30, 30)
    assert UNetGenerator(3, 1, 8, 8)(torch.zeros(1, 3, 256, 256)).shape == (1, 1, 256, 256)
    flows = EVFlowNet(4, 4)(torch.zeros(1, 4, 64, 48))
    assert [tuple(f.shape[-2:]) for f in flows] == [(8, 6), (16, 12), (32, 24), (64, 48)]
    with pytest.raises(ValueError, match="divisible by 16"):
        EVFlowNet(4, 4)(torch.zeros(1, 4, 30, 32))
    with pytest.raises(ValueError, match="divisible by 32"):
        UNetGenerator(3, 1, 4, 5)(torch.zeros(1, 3, 48, 48))


@pytest.mark.parametrize("bins", [2, 5, 9])
def test_est_kernel_is_trilinear_at_init(bins):
    t = torch.linspace(-1, 1, 401)
    torch.testing.assert_close(KernelMLP(bins)(t), (1 - (bins - 1) * t.abs()).clamp_min(0), atol=1e-5, rtol=0)


def test_est_quantisation_matches_loop(rng):
    batch = _batch(rng, b=2, n=40, h=7, w=9)
    q = QuantizationLayer(4)
    with torch.no_grad():
        q.kernel.l3.weight.add_(0.1)  # a non-trilinear kernel, so the test is not only about the init
        fast = q(batch)
        ref = quantize_reference(batch, q.kernel, 4)
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-4)
    assert fast.shape == (2, 8, 7, 9)


def test_est_weights_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        est_classifier(18, 10, weights=str(tmp_path / "missing.pth"))
    torch.save({"foo": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="not a ResNet-34"):
        est_classifier(18, 10, weights=str(tmp_path / "bad.pth"))


def _moving_bar(h=32, w=32, vx=6.0, n=1500, seed=0):
    """Events of a vertical edge moving right by ``vx`` px over the window (t in [0, 0.05])."""
    r = np.random.default_rng(seed)
    t = np.sort(r.uniform(0, 0.05, n))
    x = np.clip(np.round(8 + vx * t / 0.05 + r.normal(0, 0.3, n)), 0, w - 1)
    y = r.integers(0, h, n).astype(float)
    ev = np.stack([x, y, t, np.ones(n)], 1)
    return EventBatch.from_samples([ev], h, w)


def test_contrast_loss_prefers_true_flow():
    """Over a sweep of horizontal flows the loss is lowest at the bar's true motion (+6 px)."""
    batch = _moving_bar()
    losses = {}
    for vx in (-9, -6, -3, 0, 3, 6, 9):
        f = torch.zeros(1, 2, 32, 32)
        f[:, 0] = vx
        losses[vx] = float(contrast_loss(f, batch, smooth_weight=0))
    assert min(losses, key=losses.get) == 6
    assert losses[6] < 0.9 * min(v for k, v in losses.items() if k != 6)


def test_photometric_loss_is_lower_at_true_flow():
    img = torch.rand(1, 1, 32, 32)
    shift = torch.full((1, 2, 32, 32), 0.0)
    shift[:, 0] = 2.0
    nxt = warp(img, -shift)  # next frame: content moved by +2 px in x
    loss_true = photometric_loss([shift], img, nxt)
    loss_zero = photometric_loss([torch.zeros_like(shift)], img, nxt)
    assert float(loss_true) < float(loss_zero)


def test_reconstruction_loss_norms_of_the_photometric_residual():
    """One window, no TV: the loss is the mean |r| (``"l1"``) or mean r^2 (``"l2"``) of
    ``r = C (ON - OFF) + grad L . u``, computed here by hand; another name is refused."""
    from ep2t import EventBatch
    from adapters.bteb import reconstruction_loss

    ev = torch.tensor([[1, 1, 0.1, 1], [2, 1, 0.2, -1], [2, 2, 0.3, 1]], dtype=torch.float32)
    batch = EventBatch.from_samples([ev.numpy()], 4, 4)
    rec = torch.arange(16.0).view(1, 1, 4, 4) / 16  # grad x = 1/16 inside, grad y = 4/16 inside
    flow = torch.zeros(1, 2, 4, 4)
    flow[:, 0] = 2.0
    e = torch.zeros(1, 1, 4, 4)
    e[0, 0, 1, 1], e[0, 0, 1, 2], e[0, 0, 2, 2] = 0.2, -0.2, 0.2
    gx = torch.zeros(1, 1, 4, 4)
    gx[..., 1:3] = 1 / 16  # central differences, zero-padded at the border columns
    r = e + gx * 2.0
    kw = dict(tv_weight=0.0, tc_weight=0.0)
    assert float(reconstruction_loss([rec], [flow], [batch], 0.2, photometric="l1", **kw)) == pytest.approx(float(r.abs().mean()))
    assert float(reconstruction_loss([rec], [flow], [batch], 0.2, photometric="l2", **kw)) == pytest.approx(float(r.square().mean()))
    with pytest.raises(ValueError, match="one of l1, l2"):
        reconstruction_loss([rec], [flow], [batch], 0.2, photometric="huber")


def test_normalise_image_range():
    x = torch.randn(3, 1, 16, 16) * 5 + 2
    y = normalise_image(x)
    assert float(y.min()) == 0.0 and float(y.max()) == 1.0


def test_contrast_loss_dequantisation_removes_the_pixel_lattice_bias():
    """Integer event coordinates favour zero flow over sub-pixel flows under bilinear voting
    (spurious minima; on the synthetic flow data training drifted to the reversed flow); with
    the default per-event jitter the sweep has one minimum, at the true motion (+2 px)."""
    batch = _moving_bar(vx=2.0, n=4000)
    sweep = (-2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0, 3.0)

    def losses(dequantise):
        out = {}
        for vx in sweep:
            torch.manual_seed(0)
            f = torch.zeros(1, 2, 32, 32)
            f[:, 0] = vx
            out[vx] = float(contrast_loss(f, batch, smooth_weight=0, dequantise=dequantise))
        return out

    raw, jit = losses(False), losses(True)

    def decreasing_to_truth(d):  # monotone from -0.5 px up to the true +2 px
        v = [d[k] for k in (-0.5, 0.0, 0.5, 1.0, 1.5, 2.0)]
        return all(a > b for a, b in zip(v, v[1:]))

    assert not decreasing_to_truth(raw)  # jagged: the lattice favours some wrong flows
    assert decreasing_to_truth(jit) and min(jit, key=jit.get) == 2.0


class _SamePadConv(torch.nn.Conv2d):
    """A Conv2d subclass with its own forward: TensorFlow-style "same" padding."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.note = "kept"

    def forward(self, x):
        kh, kw = self.kernel_size
        x = torch.nn.functional.pad(x, [(kw - 1) // 2, kw // 2, (kh - 1) // 2, kh // 2])
        return torch.nn.functional.conv2d(x, self.weight, self.bias, self.stride, 0, self.dilation, self.groups)


class _StdConv(torch.nn.Conv2d):
    """Weight standardisation over each filter's inputs: zero input channels change it."""

    def forward(self, x):
        w = self.weight
        w = (w - w.mean((1, 2, 3), keepdim=True)) / (w.std((1, 2, 3), keepdim=True) + 1e-5)
        return torch.nn.functional.conv2d(x, w, self.bias, self.stride, self.padding, self.dilation, self.groups)


def test_inject_keeps_a_conv_subclass_and_its_output():
    import ep2t

    net = torch.nn.Sequential(_SamePadConv(2, 4, 4, stride=2), torch.nn.ReLU())
    x = torch.randn(2, 2, 16, 16)
    before = net(x)
    layer = _small_ep2t()
    state = torch.random.get_rng_state()
    model = ep2t.inject(net, layer)
    assert torch.equal(torch.random.get_rng_state(), state)  # no global random number drawn
    conv = model.backbone[0]
    assert type(conv) is _SamePadConv and conv.note == "kept" and conv.in_channels == 2 + model.ep2t.out_channels
    e = torch.randn(2, model.ep2t.out_channels, 16, 16)
    torch.testing.assert_close(model.backbone(torch.cat([x, e], 1)), before, rtol=0, atol=0)


def test_inject_refuses_a_subclass_it_cannot_widen_and_a_second_injection():
    import ep2t

    with pytest.raises(TypeError, match="_StdConv changes its output"):
        ep2t.inject(torch.nn.Sequential(_StdConv(2, 4, 3)), _small_ep2t())
    net = torch.nn.Sequential(torch.nn.Conv2d(2, 4, 3))
    model = ep2t.inject(net, _small_ep2t())
    with pytest.raises(ValueError, match="already an InjectedNetwork"):
        ep2t.inject(model, _small_ep2t())
    with pytest.raises(ValueError, match="already widened"):
        ep2t.inject(net, _small_ep2t())  # the same backbone again: its conv would grow twice
    assert net[0].in_channels == 2 + model.ep2t.out_channels
    normed = torch.nn.Sequential(torch.nn.utils.parametrizations.weight_norm(torch.nn.Conv2d(2, 4, 3)))
    with pytest.raises(TypeError, match="weight is parametrised"):
        ep2t.inject(normed, _small_ep2t())
