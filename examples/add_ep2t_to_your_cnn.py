"""Add EP2T to your own CNN in ten lines: its grid becomes the network's input channels."""
import numpy as np
import torch
from torch import nn

import ep2t

ep2t_module = ep2t.EP2T(ep2t.EP2TConfig(centres=(10, 10, 3), k=16))        # small config for CPU
cnn = nn.Sequential(nn.Conv2d(ep2t_module.out_channels, 32, 3, 2, 1), nn.ReLU(),
                    nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(32, 10))
# one optimiser for both: EP2T trains jointly with the CNN
opt = torch.optim.Adam(list(ep2t_module.parameters()) + list(cnn.parameters()), lr=1e-3)

rng = np.random.default_rng(0)
events = [np.stack([rng.integers(0, 64, 3000), rng.integers(0, 48, 3000), np.sort(rng.random(3000)) * 0.05,
                    rng.integers(0, 2, 3000)], 1) for _ in range(2)]
batch = ep2t.EventBatch.from_samples(events, height=48, width=64)        # [B, N, 4] + mask
logits = cnn(ep2t_module(batch))                                        # [2, 77, 48, 64] -> [2, 10]
loss = nn.functional.cross_entropy(logits, torch.tensor([3, 7]))
opt.zero_grad()
loss.backward()
opt.step()
print("logits", tuple(logits.shape), "loss", round(loss.item(), 4))
