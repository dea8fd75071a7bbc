"""EP2T: Event-Points-to-Tensor (E2PNet, NeurIPS 2023, Sec. 3.1).

Data flow for ``B`` windows of ``N`` (padded) events, ``M`` aggregation centres::

    events --normalise--> points [B, N, 3] (x/W, y/H, t in [0, 1]) + polarity
      LA   (x3 metrics)   -> F_s, F_t, F_st          [B, 64, M]   (Local Aggregation)
      STA                 -> F                        [B, 64, M]   (Separated Attention)
      FP                  -> per-event features       [B, N, 64]   (Feature Propagation)
      head                -> point features (L2-norm) [B, N, 64]   (``point_features``)
                             + per-event weight in (0, 1) [B, N]
      tensorisers         -> grid [B, 64 + 13, H, W]               (``forward``)

Choices where the paper and the published code differ or are silent:

* x, y and t are all normalised, and centres live in the same space (the code normalised
  x only, collapsing every neighbourhood).
* The K neighbours are chosen by the weighted metric ``w_space d_space + w_time d_time``
  (the code used a hard ball). A neighbour is then replaced by the centre's nearest event
  when ``d_space >= radius_space`` or ``d_time >= radius_time``: by default the radii
  equal the branch weights, as the paper writes; they are separate parameters.
* FP uses the ``fp_k`` nearest centres (default 4, the published code's choice) with
  ``w = 1 / max(d^2, 1e-5)``; ``fp_k=None`` uses all centres, the paper's formula.
* Where the published code differs and the paper is silent, the defaults are ours and the
  published choice is a switch: ``qk_ratio`` (ours 4, published 1), ``shared_la_mlp``
  (ours False, published True), ``head_last_bn`` (ours True, published False).
* The feature image is the per-pixel *mean* of point features: deterministic, no noise.
* The learned per-event weight reaches every hand-crafted channel; those blocks are
  max-normalised per sample (differentiable) as in :class:`ep2t.EStatistic`.
* BatchNorm statistics are taken over valid events / centres of non-empty samples only
  (padding never takes part).
"""
from __future__ import annotations

import os
import zipfile
from typing import List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .attention import STA
from .blocks import MaskedBatchNorm, SharedMLP
from .config import DROPPED_FIELDS, TENSORIZERS, EP2TConfig
from .events import EventBatch, require_batch
from .neighbors import CentreGrid, centre_knn, event_centre_knn
from .traceable import traced_centre_knn, traced_event_centre_knn, tracing
from .lean_mlp import mlp_max
from .estatistic import EStatistic
from .tensorize import feature_image, normalized_time

__all__ = ["EP2TConfig", "EP2T", "LocalAggregation", "FeaturePropagation", "MaskedBatchNorm", "TENSORIZERS"]


def _check_crc(path) -> None:
    """Refuse a saved file whose zip members fail their CRC-32 (``torch.load`` does not check
    them: a flipped byte inside a weight would load as a changed tensor)."""
    if not isinstance(path, (str, os.PathLike)) or not os.path.isfile(path) or not zipfile.is_zipfile(path):
        return  # a missing or non-zip file gets torch.load's own error below
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise ValueError(f"{path}: the EP2T file is truncated or corrupt ({e}); save it again with EP2T.save") from None
    if bad is not None:
        raise ValueError(f"{path}: the EP2T file is corrupt (CRC mismatch in {bad!r}); save it again with EP2T.save")



INFERENCE_ROWS = 8192  # (centre, neighbour) rows per chunk of inference: [rows, 64] float32 is 2 MB


def _gather_points(values: Tensor, idx: Tensor) -> Tensor:
    """``values`` ``[B, N, C]`` at ``idx`` ``[B, ...]`` -> ``[B, ..., C]``."""
    b, n, c = values.shape
    flat = idx.reshape(b, -1) + (torch.arange(b, device=idx.device) * n).unsqueeze(1)
    return values.reshape(b * n, c)[flat.reshape(-1)].reshape(*idx.shape, c)


class LocalAggregation(nn.Module):
    """One LA branch: K neighbours of each centre under one metric, shared MLP, max over K.

    ``forward(points [B, N, 3], polarity [B, N], mask [B, N], centres [M, 3]) -> [B, C, M]``.
    """

    def __init__(self, w_space: float, w_time: float, radius_space: float, radius_time: float, k: int,
                 channels: Sequence[int] = (16, 32, 64), knn_chunk: int = 2048, mlp: Optional["SharedMLP"] = None) -> None:
        super().__init__()
        self.w_space, self.w_time = w_space, w_time
        self.radius_space, self.radius_time = radius_space, radius_time
        self.k, self.knn_chunk = k, knn_chunk
        # ``mlp`` given: a module shared with other branches (the published code's choice)
        self.mlp = mlp if mlp is not None else SharedMLP(7, channels)
        self.lean = False  # training backward through ep2t.lean_mlp (set by EP2T from config.recompute)

    def neighbours(self, points: Tensor, mask: Tensor, centres: Tensor, impl: str) -> Tensor:
        """int64 ``[B, M, K]`` neighbour indices after the radius replacement."""
        # neighbour selection runs in float32 whatever the model dtype, so that both
        # implementations order candidates by the same rounded distances
        p32, c32 = points.float(), centres.float()
        if impl == "fast" and tracing():  # static shapes for the compiler; the same neighbours
            idx, _, found = traced_centre_knn(p32, mask, c32, self.k, self.w_space, self.w_time, self.knn_chunk)
        else:
            idx, _, found = centre_knn(p32, mask, c32, self.k, self.w_space, self.w_time, impl=impl, chunk=self.knn_chunk)
        d = _gather_points(p32, idx) - c32[None, :, None, :]
        d_space = (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) * 0.5
        d_time = d[..., 2] * d[..., 2]
        far = (~found) | (d_space >= self.radius_space) | (d_time >= self.radius_time)
        return torch.where(far, idx[..., :1].expand_as(idx), idx)

    def forward(self, points: Tensor, polarity: Tensor, mask: Tensor, centres: Tensor, impl: str = "fast") -> Tensor:
        return self.aggregate(points, polarity, mask, centres, self.neighbours(points, mask, centres, impl), impl)

    def aggregate(self, points: Tensor, polarity: Tensor, mask: Tensor, centres: Tensor, idx: Tensor, impl: str = "fast") -> Tensor:
        """The shared MLP and max over the neighbours ``idx`` ``[B, M, K]``: ``[B, C, M]``."""
        nonempty = mask.any(1)  # [B]
        lean = self.lean and self.training and torch.is_grad_enabled() and impl == "fast" and not tracing()
        if lean and self._lean_ok(idx, nonempty):
            y = self._aggregate_lean(points, polarity, centres, idx, nonempty)
        else:
            y = self._aggregate(points, polarity, centres, idx, nonempty)
        return y.transpose(1, 2).contiguous()

    def _lean_ok(self, idx: Tensor, nonempty: Tensor) -> bool:
        """The lean path covers BatchNorm with batch statistics (two rows or more) and a
        momentum; anything else takes the plain path."""
        mlp = self.mlp
        rows = int(nonempty.sum()) * idx.shape[1] * idx.shape[2]
        return (rows >= 2 and mlp.last_act and mlp.last_norm and len({bn.eps for bn in mlp.norms}) == 1
                and all(bn.momentum is not None and bn.track_running_stats for bn in mlp.norms))

    def _aggregate_lean(self, points: Tensor, polarity: Tensor, centres: Tensor, idx: Tensor, nonempty: Tensor) -> Tensor:
        """:meth:`_aggregate` through :func:`ep2t.lean_mlp.mlp_max`: the same values and
        gradients; only the indices and one layer's pre-activations are kept for backward."""
        b, m = idx.shape[:2]
        keep = nonempty.nonzero().squeeze(1)
        every = keep.numel() == b
        feats = torch.cat([points, polarity.unsqueeze(-1)], -1)
        if not every:
            feats, idx = feats[keep], idx[keep]
        mlp = self.mlp
        out, stats = mlp_max(feats, centres, idx, [lin.weight for lin in mlp.linears], [bn.weight for bn in mlp.norms],
                             [bn.bias for bn in mlp.norms], mlp.norms[0].eps)
        rows = keep.numel() * m * self.k
        for bn, (mean, var) in zip(mlp.norms, stats):
            bn.update_running(mean, var, rows, count_batch=every)
        if every:
            return out
        return out.new_zeros(b, m, out.shape[-1]).index_copy(0, keep, out)

    def _aggregate(self, points: Tensor, polarity: Tensor, centres: Tensor, idx: Tensor, nonempty: Tensor) -> Tensor:
        """Gather, shared MLP and max over K: ``[B, M, C]``."""
        b, m = idx.shape[:2]
        feats = torch.cat([points, polarity.unsqueeze(-1)], -1)  # [B, N, 4]
        if not (self.training or torch.is_grad_enabled() or tracing()):
            # inference: rows are independent (BatchNorm uses its running statistics), so the
            # centres go through in chunks whose [rows, C] activations stay in cache
            step = max(1, INFERENCE_ROWS // self.k)
            y = torch.cat([self._rows(feats, centres[s : s + step], idx[:, s : s + step], nonempty) for s in range(0, m, step)], 1)
        else:
            y = self._rows(feats, centres, idx, nonempty)
        return y * nonempty[:, None, None].to(y.dtype)

    def _rows(self, feats: Tensor, centres: Tensor, idx: Tensor, nonempty: Tensor) -> Tensor:
        """Centres ``[M', 3]`` with neighbours ``idx`` ``[B, M', K]`` of events ``feats``
        ``[B, N, 4]`` through the shared MLP, max over K: ``[B, M', C]``."""
        b, m = idx.shape[:2]
        nb = _gather_points(feats, idx)  # [B, M', K, 4]
        rel = nb[..., :3] - centres[None, :, None, :]
        x = torch.cat([rel, nb], -1)  # dx, dy, dt, x, y, t, p
        row_mask = nonempty[:, None].expand(b, m * self.k).reshape(-1)
        return self.mlp(x.reshape(-1, 7), row_mask, pool=self.k).reshape(b, m, -1)


class FeaturePropagation(nn.Module):
    """Centre features to events: inverse-squared-distance weights over the ``k`` nearest
    centres (``k=None``: all), then a shared MLP on ``cat(interpolated, x, y, t, p)``.

    ``forward(points [B, N, 3], polarity [B, N], mask [B, N], f [B, C, M]) -> [B, N, C_out]``.
    """

    def __init__(self, grid: CentreGrid, in_channels: int, channels: Sequence[int], k: Optional[int] = 4) -> None:
        super().__init__()
        self.grid, self.k = grid, k
        self.mlp = SharedMLP(in_channels + 4, channels)

    def interpolate(self, points: Tensor, f: Tensor, impl: str = "fast", chunk: int = 4096) -> Tensor:
        """``[B, N, C]`` weighted average of centre features ``f`` ``[B, C, M]``."""
        b, n, _ = points.shape
        fm = f.transpose(1, 2)  # [B, M, C]
        if self.k is None:  # the paper's formula: every centre contributes
            centres = self.grid.coords(points.device, points.dtype)
            step = n if impl == "dense" else chunk
            out = []
            for s in range(0, max(n, 1), step):
                d = points[:, s : s + step, None, :] - centres[None, None]
                w = 1.0 / (d * d).sum(-1).clamp_min(1e-5)
                w = w / w.sum(-1, keepdim=True)
                out.append(torch.bmm(w, fm))
            return torch.cat(out, 1)[:, :n]
        centres = self.grid.coords(points.device, points.dtype)
        if impl == "fast" and tracing():
            idx, _ = traced_event_centre_knn(points.float(), self.grid, self.k)
        else:
            idx, _ = event_centre_knn(points.float(), self.grid, self.k, impl=impl)
        d = points.unsqueeze(2) - centres[idx]  # [B, N, k, 3]
        w = 1.0 / (d * d).sum(-1).clamp_min(1e-5)
        w = w / w.sum(-1, keepdim=True)
        nb = _gather_points(fm, idx)  # [B, N, k, C]
        return (w.unsqueeze(-1) * nb).sum(2)

    def forward(self, points: Tensor, polarity: Tensor, mask: Tensor, f: Tensor, impl: str = "fast") -> Tensor:
        b, n, _ = points.shape
        x = torch.cat([self.interpolate(points, f, impl), points, polarity.unsqueeze(-1)], -1)
        return self.mlp(x.reshape(b * n, -1), mask.reshape(-1)).reshape(b, n, -1)


# --------------------------------------------------------------------------------------
# EP2T
# --------------------------------------------------------------------------------------
class EP2T(nn.Module):
    """Event-Points-to-Tensor: learned grid representation of event windows.

    ``forward(batch) -> [B, out_channels, H, W]``; ``point_features(batch) -> [B, N, C]``.
    With the default config ``out_channels = 77`` (64 feature + 3 SBT + 6 voxel + 2 count
    + 2 timestamp), the channel count of the authors' models. See the module docstring.
    """

    def __init__(self, config: Optional[EP2TConfig] = None) -> None:
        super().__init__()
        cfg = config or EP2TConfig()
        self.config = cfg
        self.grid = CentreGrid(cfg.centres, cfg.centre_margin)
        width = cfg.la_channels[-1]
        if cfg.use_la_fp:
            shared = SharedMLP(7, cfg.la_channels) if cfg.shared_la_mlp else None
            self.la = nn.ModuleList(
                LocalAggregation(ws, wt, rs, rt, cfg.k, cfg.la_channels, cfg.knn_chunk, mlp=shared)
                for (ws, wt), (rs, rt) in zip(cfg.branch_weights, cfg.radii())
            )
            for la in self.la:
                la.lean = cfg.recompute
            self.fp = FeaturePropagation(self.grid, width, cfg.fp_channels, cfg.fp_k)
            head_in = cfg.fp_channels[-1]
        elif cfg.use_sta:
            # ablation w/o LA+FP: each event embedded alone, one MLP per branch
            self.embed = nn.ModuleList(SharedMLP(4, cfg.la_channels) for _ in range(3))
            head_in = width
        if cfg.use_sta:
            self.sta = STA(width, cfg.sta_separation, cfg.attention_chunk, qk_ratio=cfg.qk_ratio)
            self.sta.lean = cfg.recompute
        if cfg.learned:
            self.head = SharedMLP(head_in, (cfg.head_hidden, cfg.feature_dim), last_act=False, last_norm=cfg.head_last_bn)
            self.weight_head = nn.Linear(cfg.feature_dim, 1)
        # the hand-crafted channels (weighted by the learned per-event scalar when learned)
        self.estat = EStatistic(cfg.frames, cfg.bins, cfg.stacking, cfg.voxel_scaling,
                                blocks=tuple(t for t in cfg.tensorizers if t != "feature"))

    # ------------------------------------------------------------------ shapes
    @property
    def out_channels(self) -> int:
        c = self.config
        return sum(c.feature_dim if t == "feature" else self.estat.block_channels(t) for t in c.tensorizers)

    @property
    def channel_names(self) -> List[str]:
        c = self.config
        return [n for t in c.tensorizers
                for n in ([f"feat{i}" for i in range(c.feature_dim)] if t == "feature" else self.estat.block_names(t))]

    # ------------------------------------------------------------------ the network
    def _points(self, batch: EventBatch) -> Tuple[Tensor, Tensor]:
        """Normalised points ``[B, N, 3]`` and polarity ``[B, N]`` in the parameters' dtype."""
        dtype = next(self.parameters()).dtype if self.config.learned else torch.float32
        xy = batch.events[..., :2] / torch.tensor([batch.width, batch.height], dtype=torch.float32, device=batch.device)
        pts = torch.cat([xy, normalized_time(batch).unsqueeze(-1)], -1)
        return (pts * batch.mask.unsqueeze(-1)).to(dtype), batch.p.to(dtype)

    def _features_and_weights(self, batch: EventBatch, impl: Optional[str]) -> Tuple[Tensor, Tensor]:
        cfg = self.config
        if not cfg.learned:
            raise ValueError("this EP2T has LA, STA and FP switched off: it has no point features (it is E-Statistic)")
        impl = impl or cfg.impl
        pts, pol = self._points(batch)
        mask = batch.mask
        b, n, _ = pts.shape
        if n == 0:  # no event rows at all: nothing to aggregate (empty samples give zero grids)
            # tied to the parameters with weight zero, so that a batch of empty samples trains:
            # backward() gives zero gradients instead of "does not require grad"
            tie = sum((q.reshape(-1)[:1].sum() for q in self.parameters() if q.requires_grad), pts.new_zeros(())) * 0
            return pts.new_zeros(b, 0, cfg.feature_dim) + tie.to(pts.dtype), pts.new_zeros(b, 0) + tie.to(pts.dtype)
        if cfg.use_la_fp:
            centres = self.grid.coords(pts.device, pts.dtype)
            f_s, f_t, f_st = (la(pts, pol, mask, centres, impl) for la in self.la)
            if cfg.use_sta:
                f = self.sta(f_s, f_t, f_st, impl=impl)
            else:
                f = f_s + f_t + f_st
            per_event = self.fp(pts, pol, mask, f, impl)  # [B, N, C]
        else:
            x = torch.cat([pts, pol.unsqueeze(-1)], -1).reshape(b * n, 4)
            f_s, f_t, f_st = (e(x, mask.reshape(-1)).reshape(b, n, -1).transpose(1, 2) for e in self.embed)
            per_event = self.sta(f_s, f_t, f_st, mask=mask, impl=impl).transpose(1, 2)
        h = self.head(per_event.reshape(b * n, -1), mask.reshape(-1)).reshape(b, n, -1)
        feats = F.normalize(h, dim=-1) * mask.unsqueeze(-1)
        weights = torch.sigmoid(self.weight_head(feats).squeeze(-1)) * mask
        return feats, weights

    def point_features(self, batch: EventBatch, impl: Optional[str] = None) -> Tensor:
        """Per-event features ``[B, N, feature_dim]`` (unit norm; zero on padding): "w/o TR"."""
        return self._features_and_weights(batch, impl)[0]

    # ------------------------------------------------------------------ persistence
    def save(self, path) -> None:
        """Config (as plain data) and weights in one file, written atomically.

        No code is pickled: the file loads with ``torch.load(weights_only=True)``.
        """
        import os

        tmp = f"{path}.partial"
        torch.save({"format": "ep2t-v1", "config": self.config.to_dict(), "state_dict": self.state_dict()}, tmp)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path, map_location="cpu") -> "EP2T":
        """The model saved by :meth:`save` (config and weights together).

        Every config field must be in the file: a field missing there (a file from an older
        version) is an error naming it, never filled with today's default. The one migration:
        ``height`` and ``width``, stored by version 0.1 and never read, are dropped.
        Raises ``FileNotFoundError`` or ``ValueError`` (unreadable file, no config, weights
        that do not fit the config).
        """
        _check_crc(path)
        try:
            blob = torch.load(path, map_location=map_location, weights_only=True)
        except FileNotFoundError:
            raise FileNotFoundError(f"EP2T checkpoint not found: {path}") from None
        except Exception as e:  # truncated or foreign files
            raise ValueError(f"{path}: not a readable EP2T file ({type(e).__name__}: {e}); save it with EP2T.save") from None
        if not isinstance(blob, dict) or blob.get("format") != "ep2t-v1":
            raise ValueError(f"{path}: not an EP2T file (missing format tag); save it with EP2T.save")
        for key in ("config", "state_dict"):
            if not isinstance(blob.get(key), dict):
                raise ValueError(f"{path}: the EP2T file has no '{key}' entry; save it with EP2T.save")
        cfg = {k: v for k, v in blob["config"].items() if k not in DROPPED_FIELDS}
        try:
            config = EP2TConfig.from_dict(cfg, require_all=True)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: {e}") from None
        model = cls(config)
        try:
            model.load_state_dict(blob["state_dict"])
        except RuntimeError as e:
            raise ValueError(f"{path}: the weights do not fit the stored config ({str(e).splitlines()[0]} ...)") from None
        return model

    def forward(self, batch: EventBatch, impl: Optional[str] = None) -> Tensor:
        """``[B, out_channels, H, W]``; ``impl`` overrides ``config.impl`` for this call."""
        require_batch(batch, "EP2T")
        cfg = self.config
        feats, weights = self._features_and_weights(batch, impl) if cfg.learned else (None, None)
        blocks = [feature_image(batch, feats) if t == "feature" else self.estat.block(t, batch, weights) for t in cfg.tensorizers]
        return torch.cat(blocks, 1)
