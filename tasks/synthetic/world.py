"""Recording synthetic sequences and the presets of ``python -m tasks synth``."""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from tasks.synthetic.esim import EventSimulator, SimulatorConfig, simulate
from tasks.synthetic.geometry import Pinhole, Trajectory
from tasks.synthetic.render import Renderer, flow_from_depth
from tasks.synthetic.scene import Scene
from tasks.synthetic.sensors import T_CAM_LIDAR, FrameCamera, FrameCameraConfig, Lidar, LidarConfig


@dataclasses.dataclass
class Conditions:
    """Recording conditions: 'normal' or 'challenging' (fast motion, HDR, low light)."""

    name: str = "normal"
    duration: float = 10.0
    n_waypoints: int = 4  # per trajectory of max(duration, 10) s: sets the speed
    speed: float = 1.0  # the path is flown this many times faster
    look_spread: float = 0.6
    hdr: bool = False
    light_scale: float = 1.0
    sim: SimulatorConfig = dataclasses.field(default_factory=lambda: SimulatorConfig(min_dt=5e-3, refractory=1e-4))
    frames: FrameCameraConfig = dataclasses.field(default_factory=FrameCameraConfig)

    @staticmethod
    def preset(name: str, duration: float = 10.0) -> "Conditions":
        if name == "normal":
            return Conditions("normal", duration)
        if name == "challenging":
            return Conditions("challenging", duration, speed=2.0, hdr=True, light_scale=0.15,
                              frames=FrameCameraConfig(exposure=0.03, gain=1.6, read_noise=0.02))
        raise ValueError(f"conditions {name!r} must be 'normal' or 'challenging'")


@dataclasses.dataclass(frozen=True)
class RepeatedFlights:
    """How the repeated flights of one room (MVSEC's indoor_flying1-4) share a base path.

    Every flight revisits the base path's places *and* orientations: its waypoints move by
    ``jitter`` m (std), its viewing directions turn by ``angle_jitter`` deg (std, in heading
    and in pitch, clipped at 2 std), and it looks at a point ``look_distance`` m ahead, so no
    near target can turn a camera far. Base directions are held between ``pitch_range`` deg
    (negative looks down). The base path is timed so that a normal-speed flight covers
    ``speed`` m/s on average, whatever the spacing of its random waypoints."""

    jitter: float = 0.1
    angle_jitter: float = 1.0
    look_distance: float = 3.0
    pitch_range: tuple = (-35.0, 10.0)
    speed: float = 0.6


def _directions(yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], -1)


def repeated_flight(base: Trajectory, rng: Optional[np.random.Generator], lo: np.ndarray, hi: np.ndarray,
                    flights: RepeatedFlights) -> Trajectory:
    """One flight along ``base`` (see :class:`RepeatedFlights`); ``rng=None`` gives the base path
    itself with its normalised look-at targets."""
    d = base.targets - base.waypoints
    yaw = np.arctan2(d[:, 1], d[:, 0])
    lo_p, hi_p = np.radians(flights.pitch_range)
    pitch = np.clip(np.arctan2(d[:, 2], np.linalg.norm(d[:, :2], axis=1)), lo_p, hi_p)
    way = base.waypoints.copy()
    if rng is not None:
        way = np.clip(way + rng.normal(0, flights.jitter, way.shape), lo, hi)
        a = np.radians(flights.angle_jitter)
        yaw = yaw + np.clip(rng.normal(0, a, yaw.shape), -2 * a, 2 * a)
        pitch = pitch + np.clip(rng.normal(0, a, pitch.shape), -2 * a, 2 * a)
    return Trajectory(way, way + flights.look_distance * _directions(yaw, pitch), base.rolls.copy(), base.duration)


def flight_trajectory(scene: Scene, conditions: Conditions, seed: int, base_seed: Optional[int] = None,
                      flights: RepeatedFlights = RepeatedFlights(), base_only: bool = False) -> Trajectory:
    """The camera path of :func:`record_sequence` (same arguments); ``base_only`` (with
    ``base_seed``) returns the shared base path without this flight's jitter."""
    lo, hi = scene.free_space()
    c, half = (lo + hi) / 2, (hi - lo) / 2 * 0.5
    # the path is laid out over at least 10 s, so a short recording keeps the preset's speed
    traj = Trajectory.random(np.random.default_rng(seed if base_seed is None else base_seed), c - half, c + half,
                             max(conditions.duration, 10.0) / conditions.speed, conditions.n_waypoints,
                             look_spread=conditions.look_spread)
    if base_seed is not None:
        traj.retime(flights.speed * conditions.duration, conditions.duration)
        traj.duration /= conditions.speed
        traj = repeated_flight(traj, None if base_only else np.random.default_rng(seed), lo, hi, flights)
    return traj


@dataclasses.dataclass(frozen=True)
class EventRate:
    """How one world's sensor is set so that every world gives a comparable number of events.

    A flight's event count grows with its log-intensity variation over the pixels and falls
    with the contrast threshold, and the variation differs several-fold between rooms and paths
    (texture, distance to the walls). A pilot (:func:`log_variation`) measures the variation
    ``v`` of the base path and the threshold is set to ``reference_contrast * (v /
    reference_variation) ** (1 / exponent)``, held in ``contrast_range``: the count goes as
    ``v * C ** -exponent`` (faster than ``1 / C``: a lower threshold also fires on fainter
    texture; 1.6 measured on the quick profile's worlds), so every world gives about the count
    of a world with ``v = reference_variation`` at ``reference_contrast`` (about 140 normal test
    windows at the quick profile). The same threshold records all flights of the world."""

    reference_variation: float = 2.6  # mean |d log I/dt| per pixel (1/s)
    reference_contrast: float = 0.2
    exponent: float = 1.6
    contrast_range: tuple = (0.1, 0.4)
    sigma_ratio: float = 0.15  # per-pixel threshold spread as a share of the threshold (0.03 at 0.2)
    samples: int = 32
    dt: float = 5e-3

    def unclipped(self, variation: float) -> float:
        return self.reference_contrast * (variation / self.reference_variation) ** (1.0 / self.exponent)

    def contrast(self, variation: float) -> float:
        """The threshold for a world whose pilot variation is ``variation`` (per pixel per second)."""
        lo, hi = self.contrast_range
        return float(np.clip(self.unclipped(variation), lo, hi))


def log_variation(scene: Scene, camera: Pinhole, traj: Trajectory, duration: float, rate: EventRate = EventRate(),
                  eps: float = 1e-3) -> float:
    """Mean ``|d log I / dt|`` per pixel (1/s) along ``traj``: ``rate.samples`` pairs of renders
    ``rate.dt`` apart, evenly spread over ``[0, duration]``. Divided by a contrast threshold it
    estimates a flight's events per pixel per second (no refractory period)."""
    renderer = Renderer(scene, camera)
    total = 0.0
    for t in (np.arange(rate.samples) + 0.5) / rate.samples * (duration - rate.dt):
        a, b = (np.log(renderer.render(traj.pose(float(u)))["irradiance"].astype(np.float64) + eps) for u in (t, t + rate.dt))
        total += float(np.abs(b - a).mean()) / rate.dt
    return total / rate.samples


@dataclasses.dataclass(frozen=True)
class ImageSpeed:
    """How the flow and reconstruction presets time their independent paths so that every
    sequence of every world moves the image equally fast.

    Random paths through a room differ several-fold in image motion: one that faces the far
    wall moves the image slowly, one that skims a near wall fast (mean GT flow 1.1-10 px per
    frame over the paths of worlds 0-2 and 11 before this timing). A network trained on a fast
    path and tested on a slow one over-predicts, so the comparison would measure the paths,
    not the networks. Each path is therefore timed so that its recording has a mean flow of
    ``target * fx * conditions.speed`` pixels per frame interval: 1.5 px for the DAVIS
    346x260 lens at normal speed, the regime of world 0's paths (1.2-1.7 px) on which the
    flow and reconstruction settings were developed; the challenging conditions' speed
    factor doubles it. The target is an angle (rad per frame interval), so a ``--tiny``
    camera keeps the same motion relative to its field of view. The timing is checked on every
    frame of the recording (:func:`recording_speed`) and refined until its mean flow is within
    ``tolerance`` of the target; the manifest records both."""

    target: float = 1.5 / 226.4  # mean |flow| / fx per frame interval
    coarse: int = 48  # image-speed samples along the whole path (to bracket the end point)
    fine: int = 64  # samples over the bracketed part (to place the end point)
    step: float = 0.01  # spline-parameter step of one sample's flow
    samples: int = 32  # frame pairs of the quick check on the timed path (:func:`image_speed`)
    tolerance: float = 0.15  # accepted relative error of the recording's mean flow (every frame)
    refine_steps: int = 10  # at most this many bisection steps when the first end point misses

    def target_px(self, camera: Pinhole, conditions: "Conditions") -> float:
        return self.target * camera.fx * conditions.speed


def image_speed(scene: Scene, camera: Pinhole, traj: Trajectory, duration: float, rate: float, samples: int) -> float:
    """Mean GT flow magnitude (px per frame interval ``1 / rate``) over all pixels of
    ``samples`` frames evenly spread over ``[0, duration]``, as :func:`record_sequence`
    computes its flow."""
    t0 = (np.arange(samples) + 0.5) / samples * (duration - 1.0 / rate)
    return sum(float(m) for m in _mean_flows(Renderer(scene, camera), camera, traj, t0, t0 + 1.0 / rate)) / samples


def _mean_flows(renderer: Renderer, camera: Pinhole, traj: Trajectory, t0: np.ndarray, t1: np.ndarray) -> List[np.floating]:
    """Mean GT flow magnitude over all pixels from ``traj``'s pose at each ``t0`` to the one at
    the matching ``t1`` (:func:`flow_from_depth` on the depth rendered at ``t0``)."""
    out = []
    for a, b in zip(t0, t1):
        a, b = float(a), float(b)
        flow = flow_from_depth(camera, renderer.render(traj.pose(a))["depth"], traj.pose(a), traj.pose(b))
        out.append(np.hypot(flow[0], flow[1]).mean())
    return out


def recording_speed(scene: Scene, camera: Pinhole, traj: Trajectory, conditions: Conditions, stride: int = 1) -> float:
    """Mean GT flow magnitude (px per frame interval) over all pixels of every ``stride``-th
    frame of a recording along ``traj``: the frames and flows :func:`record_sequence` writes
    (``stride=1`` gives the written GT flow's mean exactly)."""
    dur, rate = conditions.duration, conditions.frames.rate
    ts = np.arange(0.5 / rate, dur, 1 / rate)[::stride]
    return float(np.mean(_mean_flows(Renderer(scene, camera), camera, traj, ts, np.minimum(ts + 1 / rate, dur)))) if len(ts) else 0.0


def _image_distance(renderer: Renderer, camera: Pinhole, traj: Trajectory, u: np.ndarray, step: float) -> np.ndarray:
    """Cumulative image motion ``D(u)`` (px; ``D(u[0]) = 0``) along ``traj``'s spline
    parameter ``u`` [N] (increasing): the trapezoidal integral of the mean flow magnitude per
    unit ``u``, each sample a flow over ``step``. ``traj.duration`` must be ``P - 1`` (time = ``u``)."""
    rate = np.array([m / step for m in _mean_flows(renderer, camera, traj, u, u + step)], dtype=np.float64)
    return np.concatenate([[0.0], np.cumsum(np.diff(u) * (rate[1:] + rate[:-1]) / 2)])


def speed_matched_trajectory(scene: Scene, camera: Pinhole, conditions: Conditions, seed: int,
                             spec: ImageSpeed = ImageSpeed()) -> Tuple[Trajectory, Dict]:
    """A random path through ``scene`` (drawn from ``seed``), timed so that its recording of
    ``conditions.duration`` s has a mean GT flow of ``spec.target_px`` per frame interval
    (see :class:`ImageSpeed`).

    The path is flown at a constant rate of its spline parameter ``u`` (as every
    :class:`Trajectory`), from ``u = 0`` to an end point ``U``. The recording's mean flow per
    frame is then the image motion accumulated over ``[0, U]``, divided by its frame count,
    and that accumulated motion ``D(U)`` grows with ``U``: the end point is the one solution
    of ``D(U) = target * frames``, placed by a coarse then a fine sampling of ``D``, and the
    path's duration is set so that ``U`` is reached at the recording's end; every frame of the
    recording then checks it, and a miss is refined by bisection (:func:`_refine_end`). A path
    whose whole length moves the image less is flown whole and reported ``clipped``. The
    returned dict (for the manifest) holds the target, the recording's mean flow, the refinement
    steps and a quick check (:func:`image_speed`)."""
    dur, rate = conditions.duration, conditions.frames.rate
    u_max = float(conditions.n_waypoints - 1)
    # the path :func:`flight_trajectory` draws from ``seed`` (the same waypoints and targets), timed
    # anew; while the end point is sought, time equals the spline parameter
    traj = flight_trajectory(scene, conditions, seed)
    traj.duration = u_max
    need = spec.target_px(camera, conditions) * dur * rate  # px of image motion over the recording
    renderer = Renderer(scene, camera)
    hi_u = u_max
    for n in (spec.coarse, spec.fine):
        u = np.linspace(0.0, hi_u, n)
        dist = _image_distance(renderer, camera, traj, u, spec.step)
        if dist[-1] < need:  # the bracket's end moves the image too little (whole path: clipped)
            end = hi_u
            if hi_u >= u_max:
                break
            continue
        k = int(np.searchsorted(dist, need))  # dist[k-1] < need <= dist[k]
        end = float(np.interp(need, dist[k - 1:k + 1], u[k - 1:k + 1])) if k > 0 else float(u[0])
        hi_u = min(u_max, u[min(k + 1, n - 1)] * 1.05)  # the fine pass covers the coarse bracket
    target = need / (dur * rate)
    end, recorded, steps = _refine_end(scene, camera, traj, conditions, end, target, spec)
    clipped = bool(end >= u_max and recorded < target * (1 - spec.tolerance))
    traj.duration = dur * u_max / max(end, 1e-9)
    check = image_speed(scene, camera, traj, dur, rate, spec.samples)
    info = {"target_px_per_frame": round(target, 4), "pilot_px_per_frame": round(check, 4),
            "recording_px_per_frame": round(recorded, 4), "refine_steps": steps,
            "path_end_u": round(end, 4), "path_duration_s": round(traj.duration, 4), "clipped": clipped}
    return traj, info


def _refine_end(scene: Scene, camera: Pinhole, traj: Trajectory, conditions: Conditions, end: float, target: float,
                spec: ImageSpeed) -> Tuple[float, float, int]:
    """The end point ``U`` checked on every frame of the recording (:func:`recording_speed`):
    kept when its mean flow is within ``spec.tolerance`` of ``target``, otherwise bracketed and
    bisected (in ``log U``; the recording's flow grows with ``U``) until it is. The sampled
    image distance misses when the flow is dominated by a few close surfaces passing by.
    Returns ``(U, recording's mean flow, bisection steps)``."""
    dur = conditions.duration
    u_max = float(len(traj.waypoints) - 1)

    def speed(u: float) -> float:
        traj.duration = dur * u_max / max(u, 1e-9)
        return recording_speed(scene, camera, traj, conditions)

    m = speed(end)
    if abs(m / target - 1) <= spec.tolerance:
        return end, m, 0
    # a bracket [lo, hi] with speed(lo) < target < speed(hi), widened by factors of 2
    lo, hi, m_lo, m_hi = (end, None, m, None) if m < target else (None, end, None, m)
    steps = 0
    while steps < spec.refine_steps and (lo is None or hi is None):
        steps += 1
        if hi is None:
            u = min(2 * lo, u_max)
            mu = speed(u)
            if mu >= target:
                hi, m_hi = u, mu
            elif u >= u_max:  # the whole path is too slow: flown whole (clipped)
                return u, mu, steps
            else:
                lo, m_lo = u, mu
        else:
            u = hi / 2
            mu = speed(u)
            if mu <= target:
                lo, m_lo = u, mu
            else:
                hi, m_hi = u, mu
    best = min(((u, mu) for u, mu in ((lo, m_lo), (hi, m_hi)) if u is not None), key=lambda x: abs(x[1] / target - 1))
    while steps < spec.refine_steps and abs(best[1] / target - 1) > spec.tolerance and lo is not None and hi is not None:
        steps += 1
        u = float(np.sqrt(lo * hi))
        mu = speed(u)
        if mu < target:
            lo, m_lo = u, mu
        else:
            hi, m_hi = u, mu
        if abs(mu / target - 1) < abs(best[1] / target - 1):
            best = (u, mu)
    return best[0], best[1], steps


def record_sequence(scene: Scene, camera: Pinhole, conditions: Conditions, seed: int,
                    progress: Optional[Callable[[float], None]] = None, lidar: bool = True,
                    base_seed: Optional[int] = None, flights: RepeatedFlights = RepeatedFlights(),
                    trajectory: Optional[Trajectory] = None) -> Dict[str, np.ndarray]:
    """Simulate one sequence: events, frames, depth, flow, poses, LiDAR scans.

    With ``base_seed`` the path is a shared base path (drawn from ``base_seed``), flown as
    one of several repeated flights (:func:`repeated_flight`, jitter drawn from ``seed``):
    like MVSEC's indoor_flying1-4, repeated flights through the same room, at
    ``flights.speed`` m/s (times ``conditions.speed``). A given ``trajectory`` (e.g. from
    :func:`speed_matched_trajectory`) replaces the path; ``seed`` still seeds the sensors.
    Returns numpy arrays; times in seconds from the sequence start.
    """
    traj = trajectory if trajectory is not None else flight_trajectory(scene, conditions, seed, base_seed, flights)
    renderer = Renderer(scene, camera)
    scale = conditions.light_scale
    cache: Dict[float, Dict[str, np.ndarray]] = {}
    keep = conditions.frames.n_sub // 2 + 1  # the centre sub-exposure and those after it

    def view(t: float) -> Dict[str, np.ndarray]:
        # the frame camera's centre sub-exposure and the depth map share one render: the
        # cache keeps the last `keep` renders, as the depth is asked for after the exposure's
        # later sub-samples; it also serves a rejected simulator sample's time when the
        # sampler's halved steps land on it again (a render is a pure function of the pose:
        # a kept one is the same bits as a new one)
        t = float(np.clip(t, 0, conditions.duration))
        if t not in cache:
            if len(cache) >= keep:
                del cache[next(iter(cache))]  # the oldest
            cache[t] = renderer.render(traj.pose(t))
        return cache[t]

    def irradiance(t: float) -> np.ndarray:
        return view(t)["irradiance"] * scale

    sim = EventSimulator(camera.height, camera.width, conditions.sim, seed)
    t0 = time.perf_counter()
    events, stats = simulate(irradiance, 0.0, conditions.duration, sim, progress=progress)
    stats["sim_wall_s"] = time.perf_counter() - t0
    fc = FrameCamera(conditions.frames, seed + 1)
    rate = conditions.frames.rate
    frame_ts = np.arange(0.5 / rate, conditions.duration, 1 / rate)
    frames, depth = [], []
    for t in frame_ts:
        frames.append(fc.capture(irradiance, t))
        depth.append(view(t)["depth"])
    frames = np.stack(frames) if frames else np.zeros((0, camera.height, camera.width), np.uint8)
    depth = np.stack(depth) if depth else np.zeros((0, camera.height, camera.width), np.float32)
    flow = np.stack([flow_from_depth(camera, d, traj.pose(t), traj.pose(min(t + 1 / rate, conditions.duration)))
                     for d, t in zip(depth, frame_ts)]) if len(frame_ts) else np.zeros((0, 2, camera.height, camera.width))
    pose_ts = np.arange(0.0, conditions.duration + 1e-9, 0.01)
    poses = traj.poses(pose_ts)
    scan_ts = np.arange(0.05, conditions.duration, 0.1)
    scans: List[np.ndarray] = []
    if lidar:
        lid = Lidar(scene, LidarConfig(), T_CAM_LIDAR, seed + 2)
        scans = [lid.scan(traj.pose(t)) for t in scan_ts]
    return {"events": events, "frames": frames, "frame_ts": frame_ts, "depth": depth, "flow": flow,
            "flow_ts": frame_ts, "poses": poses, "pose_ts": pose_ts, "scans": scans, "scan_ts": scan_ts,
            "stats": stats, "trajectory": traj}


def write_manifest(out: Path, info: Dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "manifest.json").write_text(json.dumps(info, indent=2, default=str))
    lines = [f"# Synthetic data: preset {info.get('preset')}", ""]
    for k, v in info.items():
        if k != "sequences":
            lines.append(f"- {k}: {v}")
    for name, s in info.get("sequences", {}).items():
        lines.append(f"\n## {name}")
        lines.extend(f"- {k}: {v}" for k, v in s.items())
    (out / "MANIFEST.md").write_text("\n".join(lines) + "\n")
