"""Add EP2T to a torchvision ResNet-18 and train both for a few steps: a third party's view.

Runs from any folder with only ``ep2t``, torch, numpy and torchvision installed. The data
are tonic-style structured arrays (fields x, y, t [us], p in {0, 1}); ``ep2t.EventCollate``
batches them in a DataLoader, the ResNet's native input is a 2-channel count image and
``ep2t.inject`` widens its ``conv1`` for EP2T's channels (zero weights: the injected model
starts as the plain ResNet, and EP2T's gradients are exactly zero on step 1, not after).
"""
import numpy as np
import torch
import torchvision
from torch import nn
from torch.utils.data import DataLoader

import ep2t

H, W, CLASSES = 32, 32, 4
DTYPE = np.dtype([("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", np.int8)])  # tonic's layout


class Toy(torch.utils.data.Dataset):
    """Random event streams with a label; sample ``i`` is the same on every call."""

    def __len__(self):
        return 16

    def __getitem__(self, i):
        rng = np.random.default_rng(i)
        n = int(rng.integers(200, 400))
        ev = np.zeros(n, DTYPE)
        ev["x"], ev["y"] = rng.integers(0, W, n), rng.integers(0, H, n)
        ev["t"] = np.sort(rng.integers(0, 50_000, n))
        ev["p"] = rng.integers(0, 2, n)
        return ev, i % CLASSES


def main():
    torch.manual_seed(0)
    loader = DataLoader(Toy(), batch_size=4, shuffle=False, num_workers=0,
                        collate_fn=ep2t.EventCollate(height=H, width=W, time_unit="us"))
    net = torchvision.models.resnet18(num_classes=CLASSES)
    net.conv1 = nn.Conv2d(2, 64, 7, 2, 3, bias=False)                        # native input: count image
    layer = ep2t.EP2T(ep2t.EP2TConfig(centres=(4, 4, 2), k=8))              # a small EP2T for CPU
    model = ep2t.inject(net, layer)                                          # conv1: 2 -> 2 + 77 channels
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for step, (batch, labels) in zip((1, 2), loader):
        logits = model(ep2t.count_image(batch), batch)                       # [4, CLASSES]
        loss = nn.functional.cross_entropy(logits, labels)
        opt.zero_grad()
        loss.backward()
        g = max(float(p.grad.abs().max()) for p in layer.parameters() if p.grad is not None)
        print(f"step {step}: loss {loss.item():.4f}, largest EP2T gradient {g:.3g}")
        opt.step()
    assert g > 0, "EP2T must receive gradients from step 2 on"


if __name__ == "__main__":
    main()
