"""The registration benchmark's synthetic worlds: generated (``tasks.synthetic``), built into
E2P caches (``tasks.data.cli.build``) and checked to be well-posed benchmarks.

A world is refused when a test split has fewer than ``min_queries`` windows, or when under
``min_oracle`` of its windows have any training window within the success thresholds (then
no retrieval can succeed and the table measures the world, not the methods). A refused world
is redrawn deterministically: attempt ``k`` of seed ``s`` draws its flights' paths from
``s + 100000 k`` in the same room (``run_preset(attempt=k)``), and says so. The checks are
written to the cache's ``manifest.json`` by the builder (``queries``, ``oracle_success`` per
split), so they cost nothing once a world exists.

Folders: ``<work>/data_<profile>_seed<s>_v9[_redraw<k>]/{raw, cache_v13}``.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Callable, Dict, List, Optional

# bump when the generator changes (v4: BLAS-free rendering; v5: repeated flights revisit
# orientations (angle jitter, bounded look distance) at a normalised speed; v6: the contrast
# threshold set per world by an event-rate pilot; v7: a fifth, validation flight; flights 1-4 unchanged;
# v8: a second test flight per condition, indoor_flying6[_challenging]; flights 1-5 unchanged;
# v9: the validation flight under the challenging conditions, indoor_flying5_challenging; the others unchanged)
WORLD_VERSION = "v9"
# bump when the E2P samples change (v4: scene points for DeepI2P; v5: overlapping test windows;
# v6: 1 ms refractory filter, overlapping challenging windows; v8: 6 m scene radius, scene points from their own random stream;
# v9: the build id that readers check; v10: queries and retrieval oracle per split in the manifest; v11: the val split;
# v12: two test flights per condition; v13: the val_challenging split)
CACHE_NAME = "cache_v13"
# "val" (a fifth flight along the same base path, disjoint windows) chooses epochs and calibrates
# the pose stage; the test splits are read once, at the end. Each test split holds two flights
# (one flight's half-overlapping windows are strongly correlated: a second flight adds more
# independent evidence than longer windows of the first would). "val_challenging" (the fifth
# flight under the challenging conditions) chooses nothing: it measures the rows' gates on the
# condition of test_challenging
SPLITS = {"train": ["indoor_flying1", "indoor_flying2", "indoor_flying3"], "val": ["indoor_flying5"],
          "val_challenging": ["indoor_flying5_challenging"],
          "test": ["indoor_flying4", "indoor_flying6"], "test_challenging": ["indoor_flying4_challenging", "indoor_flying6_challenging"]}
TEST_SPLITS = ("test", "test_challenging")


@dataclasses.dataclass(frozen=True)
class WorldBounds:
    """What every test split of an accepted world has: queries and the retrieval oracle (a share)."""

    min_queries: int = 100
    min_oracle: float = 0.5


@dataclasses.dataclass
class World:
    root: Path  # the attempt's folder
    raw: Path  # simulator output (MVSEC layout)
    cache: Path  # E2P cache
    attempt: int
    checks: Dict[str, Dict[str, float]]  # split -> {"queries", "oracle_success"}


def world_problems(checks: Dict[str, Dict[str, float]], bounds: WorldBounds) -> List[str]:
    """Why a world's test splits miss ``bounds`` (empty: accepted). The validation split is
    not checked: a world is accepted or refused on the splits its table reports."""
    out = []
    for split, c in checks.items():
        if not split.startswith("test"):
            continue
        if c["queries"] < bounds.min_queries:
            out.append(f"{split}: {c['queries']} queries < {bounds.min_queries}")
        if c["oracle_success"] < bounds.min_oracle:
            out.append(f"{split}: retrieval oracle {100 * c['oracle_success']:.1f} % < {100 * bounds.min_oracle:.0f} %")
    return out


def split_checks(cache: Path) -> Dict[str, Dict[str, float]]:
    """``{split: {"queries", "oracle_success"}}`` of the non-train splits (validation included), from the cache manifest."""
    splits = json.loads((Path(cache) / "manifest.json").read_text())["splits"]
    return {s: {"queries": r["queries"], "oracle_success": r["oracle_success"]} for s, r in splits.items() if "oracle_success" in r}


def build_kwargs(prof) -> Dict:
    """The E2P build settings of a registration profile (``tasks.experiments.registration.Profile``)."""
    return dict(fen=prof.fen, n_points=prof.points, train_stride=prof.fen // 4,  # overlapping windows: a denser gallery
                # 2x the test queries (60 disjoint windows are too few to rank methods)
                strides={"test": prof.fen // 2, "test_challenging": prof.fen // 2},
                refractory=prof.refractory, scene_radius=prof.scene_radius)


def prepare_world(name: str, seed: int, work: Path, seconds: float, build_kw: Dict, bounds: Optional[WorldBounds] = WorldBounds(),
                  max_attempts: int = 5, tiny: bool = False, generate: bool = True, log: Callable[[str], None] = print) -> World:
    """The first accepted attempt of world ``seed`` (generated and built when missing, unless
    ``generate=False``: then only existing attempts are read, e.g. by the other ranks of a
    distributed run). ``bounds=None`` accepts attempt 0 as it is. Raises ``SystemExit`` when
    ``max_attempts`` attempts are all refused, naming each one's problems."""
    from tasks.data.cli import build
    from tasks.runtime.pool import job_pool
    from tasks.synthetic.cli import run_preset, sequence_workers

    # one pool for the flights and the E2P build (its workers start once, on first use; none
    # when the world exists). A tiny world (tests) is made in process: a worker's start-up
    # costs more than its sequences
    workers = 1 if tiny or not generate else sequence_workers(sum(len(v) for v in SPLITS.values()))
    with job_pool(workers) as pool:
        refused = []
        for attempt in range(max_attempts):
            root = Path(work) / (f"data_{name}_seed{seed}_{WORLD_VERSION}" + (f"_redraw{attempt}" if attempt else ""))
            raw, cache = root / "raw", root / CACHE_NAME
            if not (raw / "manifest.json").exists():
                if not generate:
                    raise SystemExit(f"{raw}: world not generated (run on the main process first)")
                log(f"generating synthetic E2P data, world seed {seed}" + (f" (redraw {attempt})" if attempt else "")
                    + f" ({seconds:g} s per trajectory) in {raw} ...")
                run_preset("e2p", raw, seed=seed, duration=seconds, tiny=tiny, attempt=attempt, pool=pool)
            if not (cache / "manifest.json").exists():
                if not generate:
                    raise SystemExit(f"{cache}: cache not built (run on the main process first)")
                build(raw, cache, SPLITS, seed=seed, pool=pool, **build_kw)
            checks = split_checks(cache)
            problems = world_problems(checks, bounds) if bounds is not None else []
            if not problems:
                return World(root, raw, cache, attempt, checks)
            refused.append(f"attempt {attempt}: " + "; ".join(problems))
            if attempt + 1 < max_attempts:
                log(f"world seed {seed}, attempt {attempt} refused ({'; '.join(problems)}): redrawing its paths as attempt {attempt + 1}")
        raise SystemExit(f"world seed {seed}: every one of {max_attempts} attempts misses the bounds {bounds}:\n  " + "\n  ".join(refused)
                         + "\nuse another --seed")


def describe_checks(checks: Dict[str, Dict[str, float]]) -> str:
    """``"test: 119 queries, oracle 52.1 %; ..."`` for a summary line: the test splits, then the
    validation split (not part of a world's acceptance)."""
    order = sorted(checks, key=lambda s: not s.startswith("test"))
    return "; ".join(f"{s}{'' if s.startswith('test') else ' (validation)'}: {checks[s]['queries']} "
                     f"{'queries' if s.startswith('test') else 'windows'}, oracle {100 * checks[s]['oracle_success']:.1f} %" for s in order)
