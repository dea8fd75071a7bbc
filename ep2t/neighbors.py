"""Aggregation-centre grids and exact spatio-temporal k-nearest-neighbour search.

Two searches, each with an obviously correct dense reference and a fast path behind one
signature (``impl="dense"`` / ``impl="fast"``); both return bit-identical results.

* :func:`centre_knn` (Local Aggregation): for every centre the ``k`` nearest *events* under
  the weighted metric ``w_space * d_space + w_time * d_time`` with
  ``d_space = (dx^2 + dy^2) / 2`` and ``d_time = dt^2`` (mean squared distance per domain,
  paper Sec. 3.1.1), in normalised coordinates (x/W, y/H, t in [0, 1]).
* :func:`event_centre_knn` (Feature Propagation, in :mod:`ep2t.event_knn`): for every event
  the ``k`` nearest *centres* under the plain squared Euclidean distance.

Ordering is total: by distance, ties by index (lowest first), so results never depend on
the order of a sort or on the device. Internally the pair (distance, index) is packed in
one int64 key (the float32 bits of a non-negative distance order like the float).

Fast centre search: events are bucketed into the cells of a ``gx x gy x gt`` grid and
sorted by cell, so one row of cells along x is one contiguous range of events. For each
centre a box of cells sized from the expected k-NN distance is searched; the result is
accepted only when the k-th distance is below the distance to the box's unsearched
outside (so it is provably the exact answer); the others retry with a box twice as large,
and the last few fall back to an exact chunked scan. No ``[centres x events]`` matrix is
built; work and memory grow with the number of candidate pairs, i.e. linearly in events.
"""
from __future__ import annotations

import math
from typing import List, Optional, Tuple

import torch
from torch import Tensor

from .centres import CentreGrid
from .event_knn import event_centre_knn
from .knn_keys import KNN_IMPLS, SENTINEL, check_impl, finish_knn, pack_keys, unpack_keys, weighted_sq_dist, weighted_sq_dist_

__all__ = ["CentreGrid", "weighted_sq_dist", "centre_knn", "event_centre_knn", "KNN_IMPLS"]

HEADROOM, GROWTH, LEVELS = 1.5, 2.0, 6  # first-ball size, its growth per retry, retries
QUERY_GROUP = 256  # queries whose candidate keys share one padded block


# ---- centre -> events (Local Aggregation) --------------------------------------------
def centre_knn(
    points: Tensor,
    mask: Tensor,
    centres: Tensor,
    k: int,
    w_space: float,
    w_time: float,
    impl: str = "fast",
    cells: Optional[Tuple[int, int, int]] = None,
    chunk: int = 2048,
) -> Tuple[Tensor, Tensor, Tensor]:
    """The ``k`` nearest valid events of every centre under the weighted metric.

    Args:
        points: float32 ``[B, N, 3]`` normalised (x, y, t) in ``[0, 1]``.
        mask: bool ``[B, N]`` valid events.
        centres: float32 ``[M, 3]`` (shared by all samples).
        k: neighbours per centre.
        w_space, w_time: metric weights (both ``> 0``).
        impl: ``"fast"`` (bucketed grid search) or ``"dense"`` (full distance matrix and a
            stable full sort: the reference).
        cells: bucket grid ``(gx, gy, gt)`` of the fast path (default: ~1-2 events a cell).
        chunk: centres processed together (bounds the fast path's memory).
    Returns:
        ``idx`` int64 ``[B, M, k]`` event indices into ``N``, ordered nearest first;
        ``dist`` float32 ``[B, M, k]``; ``found`` bool ``[B, M, k]``, False for slots
        beyond a sample's event count (their ``idx`` repeats the nearest; 0 and ``inf``
        for an empty sample).
    """
    check_impl(impl)
    if not (w_space > 0 and w_time > 0):
        raise ValueError(f"metric weights must be positive, got w_space={w_space}, w_time={w_time}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    points, centres = points.float(), centres.float()
    if impl == "dense":
        return _centre_knn_dense(points, mask, centres, k, w_space, w_time)
    return _centre_knn_grid(points, mask, centres, k, w_space, w_time, cells, chunk)


def _centre_knn_dense(points, mask, centres, k, ws, wt):
    b, n, _ = points.shape
    m = centres.shape[0]
    if n == 0:
        z = torch.zeros(b, m, k, dtype=torch.int64, device=points.device)
        return z, torch.full((b, m, k), math.inf, device=points.device), torch.zeros(b, m, k, dtype=torch.bool, device=points.device)
    d = weighted_sq_dist(centres[None, :, None, :], points[:, None, :, :], ws, wt)  # [B, M, N]
    d = d.masked_fill(~mask[:, None, :], math.inf)
    # a stable full sort: ties resolve to the lower event index, as in the fast path
    dist, order = torch.sort(d, dim=-1, stable=True)
    kk = min(k, n)
    idx, dist = order[..., :kk], dist[..., :kk]
    if kk < k:
        pad = k - kk
        idx = torch.cat([idx, idx.new_zeros(b, m, pad)], -1)
        dist = torch.cat([dist, dist.new_full((b, m, pad), math.inf)], -1)
    found = torch.isfinite(dist)
    return finish_knn(idx, dist, found)


def _default_cells(rho: float, ws: float, wt: float, per_extent: float = 2.0) -> Tuple[int, int, int]:
    """Bucket grid whose cells are ~1/per_extent of the first ball's half-extents per axis
    (anisotropic like the metric, so boxes hug the ball without many rows)."""
    ex, et = math.sqrt(2 * rho / ws), math.sqrt(rho / wt)
    gxy = int(min(256, max(1, math.ceil(per_extent / ex))))
    gt = int(min(256, max(1, math.ceil(per_extent / et))))
    return (gxy, gxy, gt)


def _bucket(points: Tensor, mask: Tensor, cells: Tuple[int, int, int]):
    """Sort events by (sample, t-cell, y-cell, x-cell); CSR starts/counts per cell.

    The cell index is computed in float64, like the search boxes of :func:`_grid_pass`:
    a float32 coordinate times a grid size below 2**29 is exact in float64, so
    ``floor(p * g)`` is the true cell of ``p``. In float32 the product rounds, and a point
    within an ulp below a cell boundary (``p = float32(0.7)``, ``g = 10``: ``p * g`` rounds
    to 7.0) would land in the next cell, outside a box whose edge falls in that band: a
    neighbour missed, while the ball test still declared the search exact.
    """
    b, n, _ = points.shape
    gx, gy, gt = cells
    g = torch.tensor([gx, gy, gt], device=points.device)
    ci = (points.to(torch.float64) * g.to(torch.float64)).floor().to(torch.int64)
    ci = torch.minimum(ci.clamp_min(0), g - 1)
    per_sample = gx * gy * gt
    bidx = torch.arange(b, device=points.device).unsqueeze(1)
    cell = ((bidx * gt + ci[..., 2]) * gy + ci[..., 1]) * gx + ci[..., 0]
    cell = torch.where(mask, cell, torch.full_like(cell, b * per_sample))  # padding sorts last
    flat = cell.reshape(-1)
    order = torch.sort(flat, stable=True).indices
    counts = torch.bincount(flat, minlength=b * per_sample + 1)[: b * per_sample]
    starts = torch.cumsum(counts, 0) - counts
    return order, starts, counts


def _centre_knn_grid(points, mask, centres, k, ws, wt, cells, chunk):
    b, n, _ = points.shape
    m = centres.shape[0]
    dev = points.device
    out_key = torch.full((b * m, k), SENTINEL, dtype=torch.int64, device=dev)
    n_valid = mask.sum(1)
    if n == 0 or int(n_valid.max()) == 0:
        idx, dist, found = unpack_keys(out_key.view(b, m, k))
        return finish_knn(idx, dist, found)
    # first ball: the k-NN distance expected for uniformly spread events, with 1.5x headroom
    # (volume of {ws*(dx^2+dy^2)/2 + wt*dt^2 <= rho} is (4pi/3) * (2/ws) * rho^1.5 / sqrt(wt))
    nv = n_valid.to(torch.float64).clamp_min(1)
    rho0 = (HEADROOM * k * math.sqrt(wt) / (nv * (4 * math.pi / 3) * (2 / ws))) ** (2.0 / 3.0)
    if cells is None:
        cells = _default_cells(float(rho0.mean()), ws, wt)
    order, starts, counts = _bucket(points, mask, cells)
    pts_sorted = points.reshape(-1, 3)[order].t().contiguous()  # [3, B N]: x, y, t rows
    idx_sorted = order % n  # index within its sample

    q_b = torch.arange(b, device=dev).repeat_interleave(m)
    q_m = torch.arange(m, device=dev).repeat(b)
    rho = _local_rho(counts, cells, centres[q_m], q_b, rho0[q_b], k, ws, wt)
    todo = torch.nonzero(n_valid[q_b] > 0).squeeze(1)
    for level in range(LEVELS):
        if todo.numel() == 0:
            break
        keep: List[Tensor] = []
        for s in range(0, todo.numel(), chunk):
            qi = todo[s : s + chunk]
            keys, resolved = _grid_pass(
                pts_sorted, idx_sorted, starts, counts, centres[q_m[qi]], q_b[qi],
                rho[qi] * (GROWTH**level), k, ws, wt, cells,
            )
            out_key[qi[resolved]] = keys[resolved]
            keep.append(qi[~resolved])
        todo = torch.cat(keep)
    if todo.numel():
        # the few centres still open (isolated, or crowded by a far cluster): exact scan
        for s in range(0, todo.numel(), max(1, chunk // 4)):
            qi = todo[s : s + max(1, chunk // 4)]
            out_key[qi] = _scan_keys(points, mask, centres[q_m[qi]], q_b[qi], k, ws, wt)
    idx, dist, found = unpack_keys(out_key.view(b, m, k))
    return finish_knn(idx, dist, found)


def _local_rho(counts, cells, q, qb, rho, k, ws, wt, rounds: int = 2) -> Tensor:
    """Per-centre first-ball size from the local event density (float64 ``[Q]``).

    The density is read off a summed-area table of the bucket counts over the ball's
    bounding box; the ball is then resized to hold ``HEADROOM * k`` events at that
    density. Only the speed depends on this guess, never the result (the cell index of
    :func:`_bucket` is exact, see there; a test forces tiny balls against the boundary).
    """
    gx, gy, gt = cells
    b = int(qb.max()) + 1 if qb.numel() else 1
    c = counts.view(-1, gt, gy, gx)[:b].to(torch.float64)
    sat = torch.zeros(c.shape[0], gt + 1, gy + 1, gx + 1, dtype=torch.float64, device=c.device)
    sat[:, 1:, 1:, 1:] = c.cumsum(1).cumsum(2).cumsum(3)
    qd = q.to(torch.float64)
    unit = (4 * math.pi / 3) * (2 / ws) / math.sqrt(wt)  # ball volume / rho^1.5
    for _ in range(rounds):
        ex, et = torch.sqrt(2 * rho / ws), torch.sqrt(rho / wt)
        lo, hi = [], []
        for a, (e, g) in enumerate(((ex, gx), (ex, gy), (et, gt))):
            lo.append(torch.floor((qd[:, a] - e) * g).clamp(0, g - 1).to(torch.int64))
            hi.append(torch.floor((qd[:, a] + e) * g).clamp(0, g - 1).to(torch.int64) + 1)
        x0, y0, t0 = lo
        x1, y1, t1 = hi
        cnt = (sat[qb, t1, y1, x1] - sat[qb, t0, y1, x1] - sat[qb, t1, y0, x1] - sat[qb, t1, y1, x0]
               + sat[qb, t0, y0, x1] + sat[qb, t0, y1, x0] + sat[qb, t1, y0, x0] - sat[qb, t0, y0, x0])
        vol = (x1 - x0).to(torch.float64) / gx * (y1 - y0).to(torch.float64) / gy * (t1 - t0).to(torch.float64) / gt
        density = (cnt / vol).clamp_min(1.0)  # at least one event per unit volume
        rho = (HEADROOM * k / (density * unit)) ** (2.0 / 3.0)
    return rho


def _scan_keys(points, mask, q, qb, k, ws, wt) -> Tensor:
    """Exact k smallest keys of queries ``q`` [Q, 3] against all events of their samples."""
    n = points.shape[1]
    d = weighted_sq_dist(q[:, None, :], points[qb], ws, wt)  # [Q, N]
    key = pack_keys(d, torch.arange(n, device=points.device).expand_as(d))
    key = key.masked_fill(~mask[qb], SENTINEL)
    kk = min(k, n)
    top = torch.topk(key, kk, dim=1, largest=False, sorted=True).values
    if kk < k:
        top = torch.cat([top, top.new_full((top.shape[0], k - kk), SENTINEL)], 1)
    return top


def _grid_pass(pts_sorted, idx_sorted, starts, counts, q, qb, rho, k, ws, wt, cells):
    """One box search for queries ``q`` [Q, 3] among the cell-sorted events ``pts_sorted``
    ``[3, B N]`` (coordinate rows); returns their k smallest keys and which are exact."""
    dev = q.device
    gx, gy, gt = cells
    qd = q.to(torch.float64)
    ex = torch.sqrt(2.0 * rho / ws)  # half-extent of the metric ball along x, y
    et = torch.sqrt(rho / wt)        # ... along t

    def cell_range(c, e, g):
        lo = torch.floor((c - e) * g).clamp(0, g - 1).to(torch.int64)
        hi = torch.floor((c + e) * g).clamp(0, g - 1).to(torch.int64)
        return lo, hi

    y0, y1 = cell_range(qd[:, 1], ex, gy)
    t0, t1 = cell_range(qd[:, 2], et, gt)
    ny_q = y1 - y0 + 1
    rows_q = ny_q * (t1 - t0 + 1)
    nq = q.shape[0]
    # one (query, y-cell, t-cell) row of cells is one contiguous run of sorted events;
    # each row's x-range is trimmed to the ball's chord through that row
    row_q = torch.arange(nq, device=dev).repeat_interleave(rows_q)
    local = torch.arange(row_q.numel(), device=dev) - (torch.cumsum(rows_q, 0) - rows_q)[row_q]
    iy = y0[row_q] + local % ny_q[row_q]
    it = t0[row_q] + torch.div(local, ny_q[row_q], rounding_mode="floor")

    def gap_to_cell(c, i, g):
        lo, hi = i.to(torch.float64) / g, (i + 1).to(torch.float64) / g
        return (lo - c).clamp_min(0) + (c - hi).clamp_min(0)

    dy = gap_to_cell(qd[row_q, 1], iy, gy)
    dt = gap_to_cell(qd[row_q, 2], it, gt)
    budget = rho[row_q] - ws * 0.5 * dy * dy - wt * dt * dt
    xe = torch.sqrt(2.0 * budget.clamp_min(0) / ws)
    xa = torch.floor((qd[row_q, 0] - xe) * gx).clamp(0, gx - 1).to(torch.int64)
    xb = torch.floor((qd[row_q, 0] + xe) * gx).clamp(0, gx - 1).to(torch.int64)
    row_cell = (qb[row_q] * gt + it) * gy + iy
    first = row_cell * gx + xa
    last = row_cell * gx + xb
    r_start = starts[first]
    r_len = torch.where(budget >= 0, starts[last] + counts[last] - r_start, torch.zeros_like(r_start))
    q_len = torch.zeros(nq, dtype=torch.int64, device=dev).index_add_(0, row_q, r_len)
    total = int(q_len.sum())
    # queries ranked by candidate count and padded group by group (QUERY_GROUP a group) to
    # their group's longest, so the key blocks hold little padding whatever the spread
    rank_order = torch.argsort(q_len, descending=True, stable=True)
    rank = torch.empty_like(rank_order)
    rank[rank_order] = torch.arange(nq, device=dev)
    group_start = torch.arange(0, nq, QUERY_GROUP, device=dev)
    widths = q_len[rank_order[group_start]].clamp_min(1)  # [groups]
    sizes = (nq - group_start).clamp_max(QUERY_GROUP)
    offsets = torch.cumsum(sizes * widths, 0) - sizes * widths
    layout = torch.stack([widths, sizes, offsets]).tolist()  # one host sync for the block shapes
    keys = torch.full((int((sizes * widths).sum()) if nq else 1,), SENTINEL, dtype=torch.int64, device=dev)
    if total:
        # candidates come query by query and row by row, so each one's position among the
        # sorted events and its slot in the key blocks follow from per-row and per-query
        # offsets, repeated (no per-candidate gathers of row or query indices)
        r_off = torch.cumsum(r_len, 0) - r_len
        pos = torch.arange(total, device=dev) + (r_start - r_off).repeat_interleave(r_len, output_size=total)
        q_off = torch.cumsum(q_len, 0) - q_len
        grp = torch.div(rank, QUERY_GROUP, rounding_mode="floor")
        base = offsets[grp] + (rank - group_start[grp]) * widths[grp] - q_off
        flat = torch.arange(total, device=dev) + base.repeat_interleave(q_len, output_size=total)
        diffs = [q[:, a].repeat_interleave(q_len, output_size=total).sub_(pts_sorted[a].index_select(0, pos)) for a in range(3)]
        d = weighted_sq_dist_(*diffs, ws, wt)
        keys.scatter_(0, flat, pack_keys(d, idx_sorted.index_select(0, pos)))
    tops = []
    for w, n_g, off in zip(*layout):
        block = keys[off : off + n_g * w].view(n_g, w)
        t = torch.topk(block, min(k, w), dim=1, largest=False, sorted=True).values
        tops.append(t if w >= k else torch.cat([t, t.new_full((n_g, k - w), SENTINEL)], 1))
    top = torch.cat(tops)[rank] if tops else torch.full((0, k), SENTINEL, dtype=torch.int64, device=dev)
    # every event with d <= rho lies in a searched cell, so the result is exact when the
    # k-th candidate is below rho (a small safety factor covers float32 rounding of d);
    # a ball reaching every corner of the domain searched everything
    _, dk, found_k = unpack_keys(top[:, k - 1])
    resolved = (found_k & (dk.to(torch.float64) < rho * (1 - 1e-5))) | (rho > ws + wt)
    return top, resolved
