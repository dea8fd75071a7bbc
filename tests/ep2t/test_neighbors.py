"""Exact kNN: the bucketed fast paths agree bit for bit with the dense references."""
from __future__ import annotations

import pytest
import torch

from ep2t.neighbors import CentreGrid, centre_knn, event_centre_knn

WEIGHTS = [(0.8, 0.1), (0.1, 0.8), (0.5, 0.5)]


def _inputs(kind: str, b: int = 2, n: int = 400, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(b, n, 3, generator=g)
    mask = torch.ones(b, n, dtype=torch.bool)
    if kind == "clustered":
        centres = torch.rand(b, 5, 3, generator=g)
        pick = torch.randint(0, 5, (n,), generator=g)
        p = (centres[:, pick] + 0.03 * torch.randn(b, n, 3, generator=g)).clamp(0, 1)
    elif kind == "tied":  # coordinates on a coarse lattice: many equal distances and duplicates
        p = torch.randint(0, 4, (b, n, 3), generator=g).float() / 3
    elif kind == "sparse":
        mask[:, 5:] = False
    elif kind == "single":
        mask[:, 1:] = False
    elif kind == "empty":
        mask[0] = False
        mask[1, 3:] = False
    elif kind == "constant_time":
        p[..., 2] = 0.0
    elif kind == "ragged":
        mask[0, n // 3 :] = False
    p = p * mask.unsqueeze(-1)
    return p, mask


KINDS = ["random", "clustered", "tied", "sparse", "single", "empty", "constant_time", "ragged"]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("weights", WEIGHTS)
def test_centre_knn_fast_equals_dense(kind, weights):
    p, mask = _inputs(kind)
    centres = CentreGrid((6, 6, 3)).coords()
    fast = centre_knn(p, mask, centres, 8, *weights, impl="fast", chunk=50)
    dense = centre_knn(p, mask, centres, 8, *weights, impl="dense")
    for a, b_ in zip(fast, dense):
        assert torch.equal(a, b_)
    idx, dist, found = fast
    # every found neighbour is a valid event, ordered nearest first
    gathered_valid = torch.gather(mask, 1, idx.reshape(2, -1)).reshape(idx.shape)
    assert bool(gathered_valid[found].all())
    d = torch.where(found, dist, torch.full_like(dist, float("inf")))
    assert bool((d[..., 1:] >= d[..., :-1]).all())
    assert torch.equal(found.sum(-1), mask.sum(1, keepdim=True).clamp_max(8).expand(-1, centres.shape[0]))


def test_centre_knn_paper_grid_moderate_size():
    p, mask = _inputs("clustered", b=1, n=3000, seed=3)
    centres = CentreGrid((30, 30, 5)).coords()
    for w in WEIGHTS:
        fast = centre_knn(p, mask, centres, 64, *w, impl="fast")
        dense = centre_knn(p, mask, centres, 64, *w, impl="dense")
        assert all(torch.equal(a, b_) for a, b_ in zip(fast, dense))


def test_centre_knn_brute_force_semantics():
    p, mask = _inputs("random", b=1, n=50)
    centres = torch.tensor([[0.5, 0.5, 0.5]])
    idx, dist, _ = centre_knn(p, mask, centres, 5, 0.8, 0.1, impl="fast")
    d = 0.8 * ((p[0, :, 0] - 0.5) ** 2 + (p[0, :, 1] - 0.5) ** 2) / 2 + 0.1 * (p[0, :, 2] - 0.5) ** 2
    assert idx[0, 0].tolist() == torch.argsort(d)[:5].tolist()
    torch.testing.assert_close(dist[0, 0], d.sort().values[:5])


def test_centre_knn_arguments():
    p, mask = _inputs("random")
    c = CentreGrid((2, 2, 2)).coords()
    with pytest.raises(ValueError, match="impl"):
        centre_knn(p, mask, c, 4, 0.5, 0.5, impl="kd")
    with pytest.raises(ValueError, match="positive"):
        centre_knn(p, mask, c, 4, 0.0, 0.5)
    with pytest.raises(ValueError, match="k must"):
        centre_knn(p, mask, c, 0, 0.5, 0.5)


@pytest.mark.parametrize("shape", [(30, 30, 5), (3, 4, 2), (1, 1, 1), (7, 2, 3)])
@pytest.mark.parametrize("k", [1, 4, 6])
@pytest.mark.parametrize("kind", ["random", "tied", "constant_time"])
def test_event_centre_knn_fast_equals_dense(shape, k, kind):
    grid = CentreGrid(shape)
    if k > grid.num_centres:
        pytest.skip("k larger than the grid")
    p, _ = _inputs(kind, n=600)
    p[0, :20] = 0.5  # exact ties between neighbouring centres
    fast = event_centre_knn(p, grid, k, impl="fast", chunk=256)
    dense = event_centre_knn(p, grid, k, impl="dense")
    assert torch.equal(fast[0], dense[0]) and torch.equal(fast[1], dense[1])


def test_centre_grid():
    g = CentreGrid((3, 2, 2))
    c = g.coords()
    assert c.shape == (12, 3)
    # index (ix, iy, it) -> (it * ny + iy) * nx + ix
    torch.testing.assert_close(c[(1 * 2 + 1) * 3 + 2], torch.tensor([5 / 6, 3 / 4, 3 / 4]))
    gm = CentreGrid((3, 2, 5), margin=(0.1, 0.2, 0.0))
    xs, ys, ts = gm.axes()
    torch.testing.assert_close(xs, torch.tensor([0.1, 0.5, 0.9]))
    torch.testing.assert_close(ts[[0, -1]], torch.tensor([0.0, 1.0]))
    with pytest.raises(ValueError, match="shape"):
        CentreGrid((0, 2, 2))
    with pytest.raises(ValueError, match="margin"):
        CentreGrid((2, 2, 2), margin=(0.6, 0, 0))


def test_fast_knn_exact_at_a_cell_boundary_with_a_tiny_ball(monkeypatch):
    """A point one ulp below a cell boundary (float32(0.7) < 0.7, with 10 cells along x) and a
    first ball whose edge falls between it and the boundary: the fast path must still find it.

    With the cell index computed in float32, ``0.69999999 * 10`` rounds to 7.0 and the point
    sits in cell 7, which the box (cells up to 6) never reads; the second neighbour is then a
    farther point still inside the ball, so the wrong answer passes the exactness test.
    """
    from ep2t import neighbors

    c = torch.tensor([[0.699, 0.5, 0.001]])
    p = torch.tensor([0.7, 0.5, 0.001])            # float32(0.7) = 0.69999999
    a = torch.tensor([0.6985, 0.5, 0.001])         # the nearest
    c64 = c.double()[0]
    e = 0.7 - float(c64[0]) - 1e-12                # the ball's x half-extent: its edge just below 0.7
    rho = e * e / 2                                 # w_space = 1: d = (dx^2 + dy^2) / 2
    d_p = float(((p.double() - c64)[0]) ** 2 / 2)
    assert d_p < rho * (1 - 1e-5)                   # p is well inside the ball
    dq = (d_p + rho * (1 - 1e-5)) / 2               # q: farther than p, inside the acceptance band
    q = torch.tensor([0.699, 0.5, 0.001 + dq ** 0.5])
    points = torch.stack([q, p, a])[None]           # [1, 3, 3]
    mask = torch.ones(1, 3, dtype=torch.bool)
    monkeypatch.setattr(neighbors, "_local_rho", lambda counts, cells, qq, qb, r, *args: torch.full_like(r, rho))
    fast = centre_knn(points, mask, c, 2, 1.0, 1.0, impl="fast", cells=(10, 1, 1))
    dense = centre_knn(points, mask, c, 2, 1.0, 1.0, impl="dense")
    assert dense[0].tolist() == [[[2, 1]]]          # a, then p
    assert torch.equal(fast[0], dense[0]) and torch.equal(fast[1], dense[1])
