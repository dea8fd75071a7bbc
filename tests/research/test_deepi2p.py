"""DeepI2P network: shapes, the focal loss, and that it can fit frustum labels."""
from __future__ import annotations

import pytest
import torch

from adapters.deepi2p.network import DeepI2PNet, deepi2p_loss, focal_loss, point_features, select_inside


def test_shapes_and_errors():
    net = DeepI2PNet(13, (4, 4), width=8, point_c=16)
    fr, cells = net(torch.randn(2, 13, 64, 64), torch.randn(2, 50, 3))
    assert fr.shape == (2, 50, 2) and cells.shape == (2, 50, 16)
    with pytest.raises(ValueError, match="divisible by 32"):
        net(torch.randn(1, 13, 40, 64), torch.randn(1, 5, 3))


def test_point_features_add_range_and_azimuth():
    pts = torch.tensor([[3.0, 4.0, 12.0], [0.0, -2.0, 0.0], [0.0, 0.0, 1.0]])
    f = point_features(pts)
    assert f.shape == (3, 7)
    torch.testing.assert_close(f[0], torch.tensor([3.0, 4.0, 12.0, 5.0, 0.6, 0.8, 13.0]))
    torch.testing.assert_close(f[1, 3:6], torch.tensor([2.0, 0.0, -1.0]))
    assert torch.isfinite(f[2]).all()  # straight above the prior: no azimuth, no NaN
    assert point_features(torch.randn(2, 5, 3)).shape == (2, 5, 7)


def test_focal_loss_values():
    logits = torch.tensor([[4.0, -4.0], [-4.0, 4.0]])
    good = focal_loss(logits, torch.tensor([0, 1]))
    bad = focal_loss(logits, torch.tensor([1, 0]))
    assert float(good) < 1e-4 < float(bad)
    # gamma = 0, alpha = 0.5 is half the cross-entropy
    ce = torch.nn.functional.cross_entropy(logits, torch.tensor([1, 0]))
    torch.testing.assert_close(focal_loss(logits, torch.tensor([1, 0]), 0.5, 0.0), 0.5 * ce)


def test_network_fits_frustum_labels():
    """Points with x > 0 are 'inside': a few steps of Adam must learn it (frustum accuracy > 90 %)."""
    torch.manual_seed(0)
    net = DeepI2PNet(1, (2, 2), width=8, point_c=32)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    pts = torch.rand(4, 128, 3) * 2 - 1
    inside = pts[..., 0] > 0
    cell = (pts[..., 1] > 0).long()
    img = torch.rand(4, 1, 32, 32)
    for _ in range(150):
        opt.zero_grad()
        fr, cl = net(img, pts)
        deepi2p_loss(fr, cl, inside, cell).backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        fr, _ = net(img, pts)
    assert (fr.argmax(-1).bool() == inside).float().mean() > 0.9


def test_balanced_alpha_weights_the_rare_inside_class():
    """alpha=None: the batch's outside fraction: with 10 % inside points, a miss on an
    inside point costs 9x a false alarm on an outside point (alpha 0.5 would cost the same)."""
    inside = torch.zeros(1, 10, dtype=torch.bool)
    inside[0, 0] = True
    cells = torch.zeros(1, 10, 4)
    logits = torch.zeros(1, 10, 2)
    logits[0, :, 0] = 2.0  # every point predicted outside
    miss = deepi2p_loss(logits, cells, inside, torch.zeros(1, 10, dtype=torch.long), alpha=None) - torch.log(torch.tensor(4.0))
    torch.testing.assert_close(miss, focal_loss(logits, inside, 0.9))
    ref = focal_loss(logits, inside, 0.5)
    assert float(miss) > 1.5 * float(ref)


def test_select_inside_threshold_then_ranking():
    p = torch.tensor([[0.9, 0.8, 0.1, 0.2] + [0.0] * 16,   # 2 of 20 pass 0.5: at least 5 % -> threshold
                      [0.4, 0.3, 0.45] + [0.0] * 17])      # none pass: the top ceil(0.05 * 20) = 1 point
    sel = select_inside(p)
    assert sel[0].tolist() == [True, True] + [False] * 18
    assert sel[1].tolist() == [False, False, True] + [False] * 17


def test_fusion_and_point_feature_options():
    """``fusion="concat"`` has no FiLM layer (the image reaches the points only by
    concatenation); ``point_features="xyz"`` reads 3 inputs per point. The outputs keep their
    shapes, and unknown values are refused."""
    torch.manual_seed(0)
    img, pts = torch.randn(2, 1, 64, 64), torch.randn(2, 30, 3)
    film = DeepI2PNet(1, (2, 2), width=8, point_c=16)
    concat = DeepI2PNet(1, (2, 2), width=8, point_c=16, fusion="concat", point_features="xyz")
    assert film.film is not None and concat.film is None
    assert concat.points.mlp1[0].in_features == 3 and film.points.mlp1[0].in_features == 7
    for net in (film, concat):
        fr, cells = net(img, pts)
        assert fr.shape == (2, 30, 2) and cells.shape == (2, 30, 4)
    # under "concat" the image changes the point logits only through the concatenated features:
    # zeroing the FiLM layer of the film network gives that same function
    torch.nn.init.zeros_(film.film.weight)
    torch.nn.init.zeros_(film.film.bias)
    film.eval()
    fp, _ = film.points(pts)
    f16, _, g = film.image(img)
    keys = f16.flatten(2).transpose(1, 2)
    attn = torch.softmax(film.q(fp) @ keys.transpose(1, 2) / keys.shape[-1] ** 0.5, -1)
    h = film.head(torch.cat([fp, attn @ keys, g[:, None].expand(-1, 30, -1), fp.amax(1)[:, None].expand_as(fp)], -1))
    torch.testing.assert_close(film(img, pts)[0], film.frustum(h))
    with pytest.raises(ValueError, match="fusion"):
        DeepI2PNet(1, fusion="add")
    with pytest.raises(ValueError, match="features"):
        DeepI2PNet(1, point_features="polar")
