"""DeepI2P network: shapes, the focal loss, and that it can fit frustum labels."""
from __future__ import annotations

import pytest
import torch

from adapters.deepi2p import DeepI2PNet, deepi2p_loss, focal_loss


def test_shapes_and_errors():
    net = DeepI2PNet(13, (4, 4), width=8, point_c=16)
    fr, cells = net(torch.randn(2, 13, 64, 64), torch.randn(2, 50, 3))
    assert fr.shape == (2, 50, 2) and cells.shape == (2, 50, 16)
    with pytest.raises(ValueError, match="divisible by 32"):
        net(torch.randn(1, 13, 40, 64), torch.randn(1, 5, 3))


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
