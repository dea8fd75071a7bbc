"""The registration profiles (quick: the README's main job on a 2-core CPU; large: quick with
EP2T at a real size; paper: the paper's sizes) and the representations the tables compare."""
from __future__ import annotations

import dataclasses

from adapters.deepi2p.network import FUSIONS, POINT_FEATURES

from tasks.core.argtypes import check_override
from tasks.experiments.worlds import WorldBounds

REPRESENTATIONS = ("gray", "estat", "ep2t", "ep2t_wo_tr")
# Table 2: EP2T with parts switched off (LCD); "w/o all" is E-Statistic by construction
ABLATIONS = ("ep2t", "ep2t_nosep", "ep2t_nosta", "ep2t_nolafp", "ep2t_none")
ABLATION_FLAGS = {"ep2t": {}, "ep2t_nosep": {"sta_separation": False}, "ep2t_nosta": {"use_sta": False},
                  "ep2t_nolafp": {"use_la_fp": False}, "ep2t_none": {"use_sta": False, "use_la_fp": False}}
PROFILES = ("quick", "large", "paper")
DEEPI2P_REPS = ("gray", "estat", "ep2t")  # grid representations (DeepI2P needs an image-like input)
FRAMEWORKS = ("lcd", "deepi2p")
# What `python -m tasks registration` trains unless --frameworks says otherwise: LCD's rows only.
# DeepI2P's three rows roughly double the training (over the main job's budget on 2 cores), and
# at the quick profile they do not solve the camera position (their TE is the position prior's noise); `--frameworks
# lcd,deepi2p` gives the whole of Table 1.
DEFAULT_FRAMEWORKS = "lcd"
# LCD's rows unless --reps says otherwise: Table 1's grid rows. "EP2T w/o TR" (EP2T's point
# features without the tensorisation, the point-based row) is added with --reps all: it costs
# as much as an EP2T row, which takes the main job over its budget on slow 2-core machines;
# without it every other row's figures are the same to the bit (rows are independent).
DEFAULT_REPS = ("gray", "estat", "ep2t")
LABELS = {"gray": "Grayscale image", "estat": "E-Statistic", "ep2t": "EP2T (E2PNet)", "ep2t_wo_tr": "EP2T w/o TR",
          "ep2t_nosep": "EP2T w/o S-T separation in STA", "ep2t_nosta": "EP2T w/o STA", "ep2t_nolafp": "EP2T w/o LA+FP",
          "ep2t_none": "EP2T w/o LA+STA+FP", "random": "(reference) random retrieval",
          "prior": "(reference) position prior, random heading",
          "nearest_camera": "(reference) position prior, orientation of the nearest training camera", "gt_labels": "(reference) GT frustum + cell labels, same pose stage"}


@dataclasses.dataclass
class Profile:
    name: str
    seconds: float  # per synthetic trajectory
    fen: int
    points: int  # map points per sample
    ep2t_points: int  # events EP2T sees per window
    centres: tuple
    k: int
    epochs: int
    batch: int
    lr: float
    patch: int  # PatchNet input size
    max_train: int = 0  # training samples per epoch, evenly spread over the train split (0 = all); the gallery keeps all
    deepi2p_epochs: int = 5
    # DeepI2P's learning rate over its epochs: "constant" or "cosine" (decayed to 0, as LCD's);
    # chosen on the validation flight (results/tune/registration-deepi2p-schedule.json)
    deepi2p_schedule: str = "constant"
    # DeepI2P's network and loss (adapters.deepi2p.network): how the image reaches the point branch
    # ("film" or "concat", the paper's), the point features ("direction": xyz with range and
    # azimuth, or "xyz"), and the focal weight of the "inside" class (a float, or "balanced":
    # the batch's outside share, clamped to [0.5, 0.95]); chosen on the validation flight
    # (results/tune/registration-deepi2p-network.json)
    deepi2p_fusion: str = "film"
    deepi2p_point_features: str = "direction"
    deepi2p_alpha: object = 0.5
    # DeepI2P scene points: the map within this radius of the position prior (also their scale
    # for the network); chosen on the validation flight (results/tune/registration-scene-radius.json)
    scene_radius: float = 6.0
    # DeepI2P pose (adapters.deepi2p.solver.solve_pose): an orientation search at the position prior
    # (solver_yaw headings x solver_pitches pitches spread over the training cameras' pitches: pitch_grid),
    # then robust LM in rotation and translation from its solver_starts best orientations, solver_iterations steps
    solver_yaw: int = 72
    solver_pitches: int = 4
    solver_starts: int = 4
    solver_iterations: int = 15
    # calibration of the pose stage per labeller, on solver_calib validation windows (without a validation
    # split: training windows the network did not train on, or the training windows): the cell error scale, and the
    # label weight among solver_weights with the lowest mean normalised pose error
    solver_calib: int = 48
    solver_weights: tuple = (1.0, 0.3, 0.1, 0.03, 0.01)
    # model selection on the validation split (tasks.experiments.registration.selection): LCD's retrieval
    # success is measured every val_every epochs and after the last, DeepI2P's loss every deepi2p_val_every
    val_every: int = 3
    deepi2p_val_every: int = 5
    grid: int = 0  # event grids (EP2T, E-Statistic) are built at this width (0: the crop's); see collate_lcd
    # DeepI2P's EP2T: "joint" trains its own with DeepI2P (the paper); "lcd" reuses the EP2T
    # trained with LCD in the same run, frozen (a fixed learned tensoriser: the CPU budget)
    deepi2p_ep2t: str = "joint"
    # LCD's triplet: other views of the same place in a batch (within the success thresholds)
    # are not negatives (adapters.lcd.same_place_mask); False = every other sample is one
    same_place: bool = True
    mining: str = "all"  # LCD triplet negatives: "all" violating pairs, or the "hardest" per anchor (adapters.lcd.triplet_loss)
    # per-pixel refractory filter (s) on every stream before the FEN windows (tasks.data.filters):
    # bursts at HDR emitter edges would otherwise fill the challenging flight's windows
    refractory: float = 1e-3
    # a synthetic world is accepted only when every test split has this many queries and retrieval oracle (tasks.experiments.worlds)
    world_bounds: WorldBounds = dataclasses.field(default_factory=WorldBounds)
    # the profile whose synthetic world (flights and E2P build) this one reads, when its data
    # settings are that profile's ("" = its own): "large" trains on the quick profile's data
    world: str = ""

    def __post_init__(self) -> None:
        if self.mining not in ("all", "hardest"):
            raise ValueError(f"mining={self.mining!r} must be 'all' or 'hardest'")
        if self.deepi2p_schedule not in ("constant", "cosine"):
            raise ValueError(f"deepi2p_schedule={self.deepi2p_schedule!r} must be 'constant' or 'cosine'")
        if self.deepi2p_fusion not in FUSIONS:
            raise ValueError(f"deepi2p_fusion={self.deepi2p_fusion!r} must be one of {FUSIONS}")
        if self.deepi2p_point_features not in POINT_FEATURES:
            raise ValueError(f"deepi2p_point_features={self.deepi2p_point_features!r} must be one of {POINT_FEATURES}")
        a = self.deepi2p_alpha
        if a != "balanced" and not (isinstance(a, (int, float)) and not isinstance(a, bool) and 0 < a < 1):
            raise ValueError(f"deepi2p_alpha={a!r} must be a number in (0, 1) or 'balanced'")
        if self.deepi2p_ep2t not in ("joint", "lcd"):
            raise ValueError(f"deepi2p_ep2t={self.deepi2p_ep2t!r} must be 'joint' or 'lcd'")
        if self.grid < 0 or (self.grid and self.grid % 16):
            raise ValueError(f"grid={self.grid} must be 0 (the crop's size) or a positive multiple of 16 (PatchNet's strides)")

    @property
    def world_name(self) -> str:
        """The name of the synthetic world's folder (``data_<world_name>_seed<s>_...``)."""
        return self.world or self.name

    @property
    def focal_alpha(self):
        """``deepi2p_alpha`` as :func:`adapters.deepi2p.network.deepi2p_loss` takes it (``None``: balanced)."""
        return None if self.deepi2p_alpha == "balanced" else float(self.deepi2p_alpha)

    @staticmethod
    def get(name: str) -> "Profile":
        if name == "quick":
            # grid 64: EP2T/E-Statistic tensorise at PatchNet's input size; 8x8x3 centres and 1024
            # events per window: an EP2T step costs ~0.6 s on 2 cores, so 12 epochs (240 steps) fit the budget
            # DeepI2P: 15 epochs (300 steps); at 100 the classifier had not learnt the heading yet
            return Profile("quick", 3.0, 20000, 512, 1024, (8, 8, 3), 16, 12, 8, 1e-3, 64, max_train=160, grid=64, deepi2p_ep2t="lcd",
                           deepi2p_epochs=15)
        if name == "large":
            # EP2T at a real size (16x16x4 centres, K = 32, 4096 of a window's 20000 events; the
            # paper's 30x30x5 / 64 / 8192) on the quick profile's data and schedule: the same
            # world, every other row as in quick. An EP2T step costs about 8x quick's on 2 cores
            return dataclasses.replace(Profile.get("quick"), name="large", ep2t_points=4096, centres=(16, 16, 4), k=32, world="quick")
        if name == "paper":
            return Profile("paper", 10.0, 20000, 4096, 8192, (30, 30, 5), 64, 50, 8, 1e-3, 64, deepi2p_epochs=50, solver_yaw=144,
                           solver_starts=8, solver_iterations=30, val_every=5)
        raise ValueError(f"profile {name!r} must be one of {PROFILES}")


def with_overrides(prof: Profile, over: dict, source: str = "--config") -> Profile:
    """``prof`` with the fields of ``over`` replaced (JSON lists become tuples); an unknown or
    nested field is refused, naming the known ones."""
    known = {f.name for f in dataclasses.fields(prof)} - {"name", "world_bounds", "world"}
    bad = sorted(set(over) - known)
    if bad:
        raise SystemExit(f"{source}: unknown keys {bad}; known: {sorted(known)} (world bounds: --min-queries, --min-oracle)")
    types = {f.name: f.type for f in dataclasses.fields(prof)}
    for k, v in over.items():
        check_override(f"{source}: {k!r}", getattr(prof, k), v, types[k])
    try:
        return dataclasses.replace(prof, **{k: tuple(v) if isinstance(v, list) else v for k, v in over.items()})
    except ValueError as e:
        raise SystemExit(f"{source}: {e}") from None
