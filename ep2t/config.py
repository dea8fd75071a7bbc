"""The configuration of :class:`ep2t.EP2T`: a frozen dataclass whose defaults are the paper's
sizes, with named presets and the checks that name a malformed field."""
from __future__ import annotations

import dataclasses
import functools
import numbers
from typing import Dict, List, Optional, Tuple

__all__ = ["EP2TConfig", "TENSORIZERS", "DROPPED_FIELDS"]

TENSORIZERS = ("feature", "stack", "voxel", "count", "time")
def _check_ints(name: str, value, length: Optional[int], form: str) -> None:
    """Refuse a config field that is not a tuple of positive ints (of ``length``, if given)."""
    ok = isinstance(value, (tuple, list)) and len(value) > 0 and (length is None or len(value) == length)
    ok = ok and all(isinstance(v, numbers.Integral) and not isinstance(v, bool) and v > 0 for v in value)
    if not ok:
        raise ValueError(f"EP2TConfig.{name} must be {'' if length is None else f'{length} '}positive ints {form}, got {value!r}")


# the largest neighbourhood accepted: far beyond any published setting, small enough that a typo
# (k=10**9) is an error rather than an allocation of many gigabytes
_MAX_K = 4096

# config fields stored by earlier versions and never read: dropped on load
DROPPED_FIELDS = ("height", "width")


@dataclasses.dataclass(frozen=True)
class EP2TConfig:
    """Configuration of :class:`EP2T`; the defaults are the paper's sizes (see each field
    for where a default is the published code's choice or ours).

    Attributes:
        centres: aggregation-centre grid ``(nx, ny, nt)``; ``centre_margin`` its margin
            (``None``: centres at cell centres).
        k: neighbours per centre in LA.
        branch_weights: ``(w_space, w_time)`` of the spatial, temporal and
            spatio-temporal branches.
        radius_space, radius_time: per-branch replacement thresholds on the mean squared
            spatial / temporal distance; ``None`` = the branch weights (the paper).
        la_channels: LA shared MLP widths (input is 7: dx, dy, dt, x, y, t, p).
        fp_k: centres per event in FP: ``None`` = all centres (the paper's formula); 4 (the
            default) is the published code's choice, much cheaper; fp_channels: FP MLP.
        head_hidden, feature_dim: head ``fp_channels[-1] -> head_hidden -> feature_dim``.
        tensorizers: which grids to emit, from ``"feature"`` (``feature_dim`` channels),
            ``"stack"`` (``frames``), ``"voxel"`` (``2 * bins``), ``"count"`` (2), ``"time"`` (2).
        stacking: ``"time"`` (SBT) or ``"count"`` (SBN); voxel_scaling: see ``voxel_grid``.
        qk_ratio: ``C / d`` of STA's shared query/key projection. Ours: 4 (PCT's C -> C/4);
            the published EP2T code: 1 (C -> C); the paper does not say.
        shared_la_mlp: one LA MLP shared by the three branches (the published code) instead
            of one per branch (ours: the branches see differently shaped neighbourhoods;
            the paper does not say).
        head_last_bn: BatchNorm on the head's last layer (ours) or a plain biased Linear
            there (the published code); the paper does not say.
        use_la_fp, use_sta, sta_separation: ablation switches (paper Table 2). Without LA+FP,
            a per-event MLP embeds each event and STA runs over events; with neither,
            EP2T reduces to E-Statistic (13 channels, nothing learned).
        impl: ``"fast"`` or ``"dense"`` (reference); attention_chunk, knn_chunk: the fast
            path's memory bounds.
        recompute: the memory-lean training backward of the fast path (default): LA's
            MLP + max keeps only its neighbour indices, one layer's pre-activations and the
            winners of the max, and rebuilds the rest in chunks (``ep2t.lean_mlp``);
            attention keeps q, k, v, its output and two log-sum-exp vectors and rebuilds each
            chunk's weights (flash-attention style, ``ep2t.attention``). The same values and
            gradients as plain autograd (tested against the dense reference); ``False`` is
            plain autograd through the fast path.
    """

    centres: Tuple[int, int, int] = (30, 30, 5)
    centre_margin: Optional[Tuple[float, float, float]] = None
    k: int = 64
    branch_weights: Tuple[Tuple[float, float], ...] = ((0.8, 0.1), (0.1, 0.8), (0.5, 0.5))
    radius_space: Optional[Tuple[float, float, float]] = None
    radius_time: Optional[Tuple[float, float, float]] = None
    la_channels: Tuple[int, ...] = (16, 32, 64)
    fp_k: Optional[int] = 4
    fp_channels: Tuple[int, ...] = (64, 64, 64)
    head_hidden: int = 256
    feature_dim: int = 64
    tensorizers: Tuple[str, ...] = TENSORIZERS
    frames: int = 3
    bins: int = 3
    stacking: str = "time"
    voxel_scaling: str = "bilinear"
    qk_ratio: int = 4
    shared_la_mlp: bool = False
    head_last_bn: bool = True
    use_la_fp: bool = True
    use_sta: bool = True
    sta_separation: bool = True
    impl: str = "fast"
    recompute: bool = True
    attention_chunk: int = 256
    knn_chunk: int = 2048

    def __post_init__(self) -> None:
        # frozen: a field changed after construction would not change the built model, but
        # save() would store it; the normalised values are set once, here
        put = functools.partial(object.__setattr__, self)
        _check_ints("centres", self.centres, 3, "(nx, ny, nt), e.g. (30, 30, 5),")
        _check_ints("la_channels", self.la_channels, None, "(the LA MLP's widths, e.g. (16, 32, 64))")
        _check_ints("fp_channels", self.fp_channels, None, "(the FP MLP's widths, e.g. (64, 64, 64))")
        for name in ("k", "head_hidden", "feature_dim", "frames", "bins", "qk_ratio", "attention_chunk", "knn_chunk"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise ValueError(f"EP2TConfig.{name} must be a positive int, got {v!r}")
        if self.centre_margin is not None and (not isinstance(self.centre_margin, (tuple, list)) or len(self.centre_margin) != 3):
            raise ValueError(f"EP2TConfig.centre_margin must be None or three floats (x, y, t), got {self.centre_margin!r}")
        put("centres", tuple(int(c) for c in self.centres))
        put("branch_weights", tuple(tuple(float(w) for w in p) for p in self.branch_weights))
        put("tensorizers", tuple(self.tensorizers))
        put("la_channels", tuple(int(c) for c in self.la_channels))
        put("fp_channels", tuple(int(c) for c in self.fp_channels))
        if self.centre_margin is not None:
            put("centre_margin", tuple(float(m) for m in self.centre_margin))
        if len(self.branch_weights) != 3 or any(len(p) != 2 or min(p) <= 0 for p in self.branch_weights):
            raise ValueError(f"branch_weights must be three positive (w_space, w_time) pairs, got {self.branch_weights}")
        for name in ("radius_space", "radius_time"):
            v = getattr(self, name)
            if v is not None:
                if len(v) != 3:
                    raise ValueError(f"{name} must have one value per branch (3), got {v}")
                put(name, tuple(float(x) for x in v))
        bad = [t for t in self.tensorizers if t not in TENSORIZERS]
        if bad or not self.tensorizers:
            raise ValueError(f"tensorizers {bad or '()'} not in {TENSORIZERS}")
        if self.impl not in ("fast", "dense"):
            raise ValueError(f"impl={self.impl!r} must be 'fast' or 'dense'")
        if self.k > _MAX_K:
            raise ValueError(f"k={self.k} exceeds {_MAX_K}: LA would hold B x centres x k neighbour indices "
                             f"({self.num_centres} centres); the paper uses 64")
        if self.k < 1 or (self.fp_k is not None and not 1 <= self.fp_k <= self.num_centres):
            raise ValueError(f"k={self.k} must be >= 1 and fp_k={self.fp_k} in [1, {self.num_centres}] or None")
        if self.stacking not in ("time", "count"):
            raise ValueError(f"stacking={self.stacking!r} must be 'time' or 'count'")
        if not self.learned and "feature" in self.tensorizers:
            # nothing is learned: the ablation "w/o LA+STA+FP" is plain E-Statistic
            put("tensorizers", tuple(t for t in self.tensorizers if t != "feature"))

    @classmethod
    def paper(cls, **overrides) -> "EP2TConfig":
        """The paper's sizes (the default): 30x30x5 centres, K = 64; trained on 8192 events per
        window. ``overrides`` replace fields (``EP2TConfig.paper(fp_k=None)``)."""
        return cls(**overrides)

    @classmethod
    def fast(cls, **overrides) -> "EP2TConfig":
        """A CPU-friendly size: 10x10x3 centres, K = 16; meant for about 2048 events per window
        (sample them: ``ep2t.transforms.SampleEvents(2048)``). ``overrides`` replace fields.

        Cost against :meth:`paper` on 2 CPU threads, B = 1, 256x256, eager (``python -m
        tasks.benchmark ep2t --compile`` in the repository measures both presets, eager and
        compiled, one process per configuration; ``--parts`` splits the cost by part; the
        figures vary about 1.5x between runs on a shared machine):

        ===========================  =================  =================  ====================
        preset                       inference          train step         peak memory, train
        ===========================  =================  =================  ====================
        ``paper()``, 8192 events     about 0.8-1.2 s    about 2.3-3.6 s    about +0.4 GB
        ``fast()``, 2048 events      about 0.1-0.2 s    about 0.15-0.3 s   about +0.15 GB
        ===========================  =================  =================  ====================
        """
        return cls(**{"centres": (10, 10, 3), "k": 16, **overrides})

    @property
    def num_centres(self) -> int:
        nx, ny, nt = self.centres
        return nx * ny * nt

    @property
    def learned(self) -> bool:
        """False when every learned module is switched off (E-Statistic only)."""
        return self.use_la_fp or self.use_sta

    def radii(self) -> List[Tuple[float, float]]:
        rs = self.radius_space or tuple(w[0] for w in self.branch_weights)
        rt = self.radius_time or tuple(w[1] for w in self.branch_weights)
        return list(zip(rs, rt))

    def to_dict(self) -> Dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Dict, require_all: bool = False) -> "EP2TConfig":
        """Config from plain data; ``require_all`` refuses a dict that lacks a field (a
        saved model must not silently take today's defaults for what it was trained with)."""
        if not isinstance(d, dict):
            raise ValueError(f"EP2TConfig.from_dict needs a dict, got {type(d).__name__}")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - fields
        if unknown:
            raise ValueError(f"unknown EP2TConfig fields {sorted(unknown)}")
        missing = fields - set(d)
        if require_all and missing:
            raise ValueError(f"EP2TConfig lacks fields {sorted(missing)}; a saved config must hold every field")
        d = dict(d)
        for k in ("centres", "la_channels", "fp_channels", "tensorizers", "centre_margin", "radius_space", "radius_time"):
            if isinstance(d.get(k), list):
                d[k] = tuple(d[k])
        if isinstance(d.get("branch_weights"), (list, tuple)):
            d["branch_weights"] = tuple(tuple(p) for p in d["branch_weights"])
        return cls(**d)
