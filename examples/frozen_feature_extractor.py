"""EP2T as a frozen feature extractor: save/load with its config, no gradients, eval mode."""
import tempfile
from pathlib import Path

import numpy as np
import torch

import ep2t

model = ep2t.EP2T(ep2t.EP2TConfig(centres=(8, 8, 2), k=16))
path = Path(tempfile.mkdtemp()) / "ep2t.pt"
model.save(path)                                    # config + weights, no pickled code
frozen = ep2t.EP2T.load(path).eval().requires_grad_(False)

rng = np.random.default_rng(1)
ev = np.stack([rng.integers(0, 32, 800), rng.integers(0, 32, 800), np.sort(rng.random(800)) * 0.02, rng.choice([-1, 1], 800)], 1)
batch = ep2t.EventBatch.from_array(ev, height=32, width=32)
with torch.inference_mode():
    grid = frozen(batch)                            # [1, 77, 32, 32]
    feats = frozen.point_features(batch)            # [1, 800, 64], the "w/o TR" output
print("grid", tuple(grid.shape), "point features", tuple(feats.shape))
