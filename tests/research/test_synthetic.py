"""The synthetic world: geometry, renderer, flow, ESIM physics, sensors, writers, presets."""
from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch

from tasks.synthetic.esim import EventSimulator, SimulatorConfig, simulate
from tasks.core.geometry import invert, rotation_to_quaternion
from tasks.synthetic.geometry import Pinhole, Trajectory, look_at
from tasks.synthetic.render import Renderer, flow_from_depth
from tasks.synthetic.scene import Scene
from tasks.synthetic.sensors import T_CAM_LIDAR, FrameCamera, FrameCameraConfig, Lidar, LidarConfig
from tasks.synthetic.writers import write_ncaltech_bin, write_ncars_dat, write_pcd

CAM = Pinhole(80, 60, 55.0, 55.0, 40.0, 30.0)


@pytest.fixture(scope="module")
def scene():
    return Scene.room(3)


def test_trajectory_is_smooth_and_inside(scene):
    lo, hi = scene.free_space()
    tr = Trajectory.random(np.random.default_rng(0), lo, hi, 5.0, 5)
    ts = np.linspace(0, 5, 501)
    pos = tr.position(ts)
    assert (pos >= lo - 0.5).all() and (pos <= hi + 0.5).all()
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert step.max() < 5 * np.median(step) + 1e-3  # no jumps
    T = tr.pose(1.234)
    torch.testing.assert_close(torch.from_numpy(T[:3, :3] @ T[:3, :3].T), torch.eye(3, dtype=torch.float64))
    torch.testing.assert_close(torch.from_numpy(invert(T) @ T), torch.eye(4, dtype=torch.float64))


def test_texture_is_a_function_of_world_position(scene):
    """The same surface point looks the same from two different viewpoints."""
    r = Renderer(scene, CAM)
    T0 = look_at(np.array([0.0, 0.0, 1.8]), np.array([3.0, 1.0, 1.0]))
    T1 = look_at(np.array([0.4, -0.3, 1.9]), np.array([3.0, 1.0, 1.2]))
    v0 = r.render(T0)
    X = torch.from_numpy(v0["points"].reshape(-1, 3)).float()
    o = torch.from_numpy(T1[:3, 3]).float().expand_as(X)
    d = X - o
    hit = scene.intersect(o, d / d.norm(dim=1, keepdim=True))
    visible = (hit["point"] - X).norm(dim=1) < 1e-3
    assert visible.float().mean() > 0.5
    torch.testing.assert_close(scene.shade(hit)[visible], torch.from_numpy(v0["irradiance"].reshape(-1))[visible], atol=1e-4, rtol=1e-4)
    assert (v0["depth"] > 0).all()


def test_flow_warps_second_view_onto_first(scene):
    r = Renderer(scene, CAM)
    T0 = look_at(np.array([0.0, 0.0, 1.8]), np.array([3.0, 1.0, 1.0]))
    T1 = look_at(np.array([0.05, 0.03, 1.8]), np.array([3.0, 1.1, 1.0]))
    v0, v1 = r.render(T0), r.render(T1)
    flow = flow_from_depth(CAM, v0["depth"], T0, T1)
    h, w = v0["depth"].shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    x1, y1 = u + flow[0], v + flow[1]
    inside = (x1 >= 0) & (x1 <= w - 1) & (y1 >= 0) & (y1 <= h - 1)
    # no occlusion: the warped pixel sees the same depth in view 1 as predicted
    X1 = (CAM.rays() * v0["depth"][..., None]) @ (invert(T1) @ T0)[:3, :3].T + (invert(T1) @ T0)[:3, 3]
    xi, yi = np.clip(np.round(x1).astype(int), 0, w - 1), np.clip(np.round(y1).astype(int), 0, h - 1)
    ok = inside & (np.abs(v1["depth"][yi, xi] - X1[..., 2]) < 0.02)
    grid = torch.from_numpy(np.stack([x1 / (w - 1) * 2 - 1, y1 / (h - 1) * 2 - 1], -1)).float()[None]
    warped = torch.nn.functional.grid_sample(torch.from_numpy(v1["irradiance"])[None, None], grid, align_corners=True)[0, 0].numpy()
    err = np.abs(warped - v0["irradiance"])[ok]
    base = np.abs(v1["irradiance"] - v0["irradiance"])[ok]
    assert ok.mean() > 0.5
    assert np.median(err) < 0.2 * np.median(base)
    assert np.abs(flow).max() > 0.5  # the views really differ


def _ramp_sim(curves, ts, cfg, seed=0):
    """Feed per-pixel log-intensity curves [T, P] to a 1 x P sensor."""
    sim = EventSimulator(1, curves.shape[1], cfg, seed)
    sim.reset(np.exp(curves[0]) - cfg.eps, ts[0])
    out = [sim.step(np.exp(c) - cfg.eps, t) for c, t in zip(curves[1:], ts[1:])]
    return np.concatenate(out), sim


def test_esim_polarity_sum_and_timing():
    rng = np.random.default_rng(0)
    ts = np.linspace(0, 1, 201)
    P = 50
    # smooth random log-intensity curves per pixel
    L = np.cumsum(rng.normal(0, 0.05, (len(ts), P)), 0) + np.log(0.5)
    cfg = SimulatorConfig(contrast=0.2, sigma=0.0)
    ev, sim = _ramp_sim(L, ts, cfg)
    assert (np.diff(ev["t"]) >= 0).all() and ev["t"].min() > 0 and ev["t"].max() <= 1.0
    for x in range(P):
        s = ev["p"][ev["x"] == x].sum() * 0.2
        assert abs(s - (L[-1, x] - L[0, x])) < 0.2 + 1e-9
    # monotone increase: only ON events, at the exact crossing times of a log-linear ramp
    ts2 = np.linspace(0, 1.1, 221)
    lin = np.log(0.1) + np.outer(ts2, [1.0])  # +1 per second in log
    ev2, _ = _ramp_sim(lin, ts2, cfg)
    assert (ev2["p"] == 1).all() and len(ev2) == 5
    np.testing.assert_allclose(ev2["t"], [0.2, 0.4, 0.6, 0.8, 1.0], atol=1e-9)
    ev3, _ = _ramp_sim(lin[::-1].copy(), ts2, cfg)
    assert (ev3["p"] == -1).all()


def test_esim_mismatch_still_tracks_with_per_pixel_thresholds():
    rng = np.random.default_rng(1)
    ts = np.linspace(0, 1, 101)
    L = np.cumsum(rng.normal(0, 0.08, (len(ts), 30)), 0)
    ev, sim = _ramp_sim(L, ts, SimulatorConfig(contrast=0.2, sigma=0.03))
    for x in range(30):
        on = (ev["x"] == x) & (ev["p"] > 0)
        off = (ev["x"] == x) & (ev["p"] < 0)
        tracked = on.sum() * sim.c_on[x] - off.sum() * sim.c_off[x]
        assert abs(tracked - (L[-1, x] - L[0, x])) < max(sim.c_on[x], sim.c_off[x]) + 1e-9


def test_static_scene_gives_no_events(scene):
    r = Renderer(scene, CAM)
    T = look_at(np.array([0.0, 0.0, 1.8]), np.array([3.0, 1.0, 1.0]))
    sim = EventSimulator(CAM.height, CAM.width, SimulatorConfig(), 0)
    ev, stats = simulate(lambda t: r.render(T)["irradiance"], 0.0, 0.05, sim)
    assert len(ev) == 0 and stats["accepted"] > 0


def test_refractory_period_respected():
    ts = np.linspace(0, 0.1, 11)
    L = np.outer(ts, [30.0, 60.0])  # fast ramps: many crossings per step
    ev, _ = _ramp_sim(L, ts, SimulatorConfig(contrast=0.2, sigma=0.0, refractory=5e-3))
    for x in (0, 1):
        t = ev["t"][ev["x"] == x]
        assert len(t) > 3 and (np.diff(t) >= 5e-3 - 1e-12).all()


def test_noise_sources():
    ts = np.linspace(0, 1, 11)
    flat = np.zeros((len(ts), 200))
    ev, _ = _ramp_sim(flat, ts, SimulatorConfig(shot_noise_hz=5.0, sigma=0.0))
    assert 500 < len(ev) < 1500 and set(np.unique(ev["p"])) == {-1, 1}
    ev, _ = _ramp_sim(flat, ts, SimulatorConfig(leak_hz=2.0, sigma=0.0))
    assert 200 < len(ev) < 600 and (ev["p"] == 1).all()  # leak events are ON events


def test_moving_camera_events_and_adaptive_sampling(scene):
    r = Renderer(scene, CAM)
    lo, hi = scene.free_space()
    tr = Trajectory.random(np.random.default_rng(2), lo, hi, 2.0, 3)
    sim = EventSimulator(CAM.height, CAM.width, SimulatorConfig(min_dt=1e-4), 0)
    samples, times = [], []
    ev, stats = simulate(lambda t: r.render(tr.pose(t))["irradiance"], 0.0, 0.05, sim,
                         on_sample=lambda t, img: (samples.append(np.log(img.astype(np.float64) + 1e-3)), times.append(t)))
    assert len(ev) > 100 and (np.diff(ev["t"]) >= 0).all()
    steps = np.abs(np.diff(np.stack(samples), axis=0)).max(axis=(1, 2))
    dts = np.diff(times)
    # no pixel changes by more than C between samples, except where an occlusion edge
    # jumps across a pixel (a step in time no sampling rate resolves): those stop at min_dt
    assert (steps[dts > 1e-4 * 1.001] <= 0.2 + 1e-9).all()
    assert (steps <= 0.2 + 1e-9).mean() > 0.5
    assert ev["x"].max() < CAM.width and ev["y"].max() < CAM.height


def test_frame_camera_hdr_clips_and_blurs():
    scene = Scene.room(5, hdr=True)
    r = Renderer(scene, CAM)
    e = scene.emitters[0]
    centre = (e.lo + e.hi) / 2
    centre[e.axis] = scene.room_lo[e.axis] if e.side == 0 else scene.room_hi[e.axis]
    T = look_at(np.array([0.0, 0.0, 1.6]), centre)
    fc = FrameCamera(FrameCameraConfig(read_noise=0.0))
    frame = fc.capture(lambda t: r.render(T)["irradiance"], 0.0)
    assert frame[CAM.height // 2, CAM.width // 2] == 255  # the window saturates the frame
    dark = FrameCamera(FrameCameraConfig(read_noise=0.0, gain=1e-4)).capture(lambda t: r.render(T)["irradiance"], 0.0)
    assert (dark[frame < 255] == 0).mean() > 0.9  # low light sinks below the floor
    tr = Trajectory.random(np.random.default_rng(0), *Scene.room(5).free_space(), 1.0, 4)
    sharp = FrameCamera(FrameCameraConfig(exposure=1e-4, read_noise=0)).capture(lambda t: r.render(tr.pose(t))["irradiance"], 0.5)
    blur = FrameCamera(FrameCameraConfig(exposure=0.2, n_sub=8, read_noise=0)).capture(lambda t: r.render(tr.pose(t))["irradiance"], 0.5)
    g = lambda f: np.abs(np.diff(f.astype(float), axis=1)).mean()
    assert g(blur) < g(sharp)


def test_lidar_points_lie_on_surfaces(scene):
    lid = Lidar(scene, LidarConfig(azimuth_step=2.0, range_noise=0.0))
    T = look_at(np.array([0.0, 0.0, 1.8]), np.array([3.0, 1.0, 1.0]))
    pts = lid.scan(T)
    assert pts.shape[1] == 4 and len(pts) == 16 * 180
    world = pts[:, :3] @ (T @ T_CAM_LIDAR)[:3, :3].T + (T @ T_CAM_LIDAR)[:3, 3]
    lo, hi = scene.room_lo, scene.room_hi
    on_room = np.min(np.abs(np.concatenate([world - lo, hi - world], 1)), 1) < 1e-3
    on_box = np.zeros(len(world), bool)
    for b in scene.boxes:
        inside = np.all((world >= b.lo - 1e-3) & (world <= b.hi + 1e-3), 1)
        on_box |= inside & (np.min(np.abs(np.concatenate([world - b.lo, b.hi - world], 1)), 1) < 1e-3)
    assert (on_room | on_box).mean() > 0.99
    el = np.degrees(np.arcsin(pts[:, 2] / np.linalg.norm(pts[:, :3], axis=1)))
    assert len(np.unique(np.round(el))) == 16 and el.min() > -15.5 and el.max() < 15.5


def test_dense_map_on_surfaces(scene):
    m = scene.sample_surface(np.random.default_rng(0), density=20)
    assert m.dtype == np.float32 and len(m) > 500
    assert (m >= scene.room_lo - 1e-5).all() and (m <= scene.room_hi + 1e-5).all()


def test_quaternions():
    T = look_at(np.array([0.0, 0.0, 1.0]), np.array([1.0, 2.0, 0.5]), roll=0.3)
    q = rotation_to_quaternion(T[:3, :3])
    x, y, z, w = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-9)


def test_ncaltech_bin_round_trip_with_tonic(tmp_path):
    tio = pytest.importorskip("tonic.io")
    rng = np.random.default_rng(0)
    n = 500
    x, y = rng.integers(0, 240, n), rng.integers(0, 180, n)
    t = np.sort(rng.integers(0, 300_000, n))
    p = rng.choice([-1, 1], n)
    write_ncaltech_bin(tmp_path / "a.bin", x, y, t, p)
    ev = tio.read_mnist_file(str(tmp_path / "a.bin"), dtype=np.dtype([("x", int), ("y", int), ("t", int), ("p", int)]))
    np.testing.assert_array_equal(ev["x"], x)
    np.testing.assert_array_equal(ev["y"], y)
    np.testing.assert_array_equal(ev["t"], t)
    np.testing.assert_array_equal(ev["p"], (p > 0).astype(int))
    with pytest.raises(ValueError, match="2\\*\\*23"):
        write_ncaltech_bin(tmp_path / "b.bin", x, y, t + 2**23, p)


def test_ncars_dat_layout(tmp_path):
    x, y, t, p = np.array([1, 119, 5]), np.array([0, 99, 50]), np.array([10, 20, 99_999]), np.array([1, -1, 1])
    write_ncars_dat(tmp_path / "s.dat", x, y, t, p)
    raw = (tmp_path / "s.dat").read_bytes()
    pos = 0
    while raw[pos:pos + 1] == b"%":  # ASCII header lines
        pos = raw.index(b"\n", pos) + 1
    body = raw[pos:]
    assert body[:2] == bytes([0, 8])
    rec = np.frombuffer(body[2:], dtype=[("t", "<u4"), ("a", "<u4")])
    np.testing.assert_array_equal(rec["t"], t)
    np.testing.assert_array_equal(rec["a"] & 0x3FFF, x)
    np.testing.assert_array_equal((rec["a"] & 0x0FFFC000) >> 14, y)
    np.testing.assert_array_equal((rec["a"] & 0x10000000) >> 28, (p > 0).astype(int))


def test_render_is_bit_identical_across_threads_and_memory_layout(scene, monkeypatch):
    """The event simulator turns last-bit intensity differences into different events, so a
    render must not depend on the caller's thread count or on where the inputs sit in memory.

    torch's vectorised sin/tanh give the scalar tail of each thread's chunk a result one bit
    off, so an unpinned render moves with the thread count: at the full-size pose below
    (world 0's validation flight) 1 and 2 threads once differed in a pixel. Renders and LiDAR
    scans therefore run with RENDER_THREADS threads whatever the caller set."""
    from tasks.synthetic.geometry import apply_linear
    from tasks.synthetic.render import RENDER_THREADS
    from tasks.synthetic.world import Conditions, flight_trajectory

    seen = []
    intersect = Scene.intersect
    monkeypatch.setattr(Scene, "intersect", lambda self, o, d, **kw: (seen.append(torch.get_num_threads()), intersect(self, o, d, **kw))[1])
    room = Scene.room(0)
    pose = flight_trajectory(room, Conditions.preset("normal", 3.0), 5, base_seed=7).pose(float(np.linspace(0, 3, 40)[36]))
    r = Renderer(room, Pinhole())
    lidar = Lidar(room, LidarConfig(), T_CAM_LIDAR, 0)
    n = torch.get_num_threads()
    try:
        out, scans = [], []
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            out.append(r.render(pose)["irradiance"])
            lidar.rng = np.random.default_rng(0)
            scans.append(lidar.scan(pose))
            assert torch.get_num_threads() == threads  # the caller's count is restored
    finally:
        torch.set_num_threads(n)
    assert seen == [RENDER_THREADS] * 6
    for o, sc in zip(out[1:], scans[1:]):
        np.testing.assert_array_equal(out[0], o)
        np.testing.assert_array_equal(scans[0], sc)
    x = torch.randn(1001, 3)
    M = torch.randn(5, 3)
    buf = torch.empty(1001 * 3 + 1)
    shifted = buf[1:].view(1001, 3)  # the same values at another alignment
    shifted.copy_(x)
    assert torch.equal(apply_linear(x, M), apply_linear(shifted, M))
    torch.testing.assert_close(apply_linear(x, M), x @ M.T)
    np.testing.assert_allclose(apply_linear(x.numpy().astype(np.float64), M.numpy().astype(np.float64)), x.numpy() @ M.numpy().T, rtol=1e-5, atol=1e-5)


def _mixed(shape, seed):
    """float32 values of both signs over 12 decades, with zeros of both signs: any other order
    of additions, or a product rounded otherwise, differs somewhere."""
    g = np.random.default_rng(seed)
    v = g.normal(size=shape) * 10.0 ** g.uniform(-6, 6, shape)
    v[g.random(shape) < 0.05] = 0.0
    v[g.random(shape) < 0.05] = -0.0
    return torch.from_numpy(v.astype(np.float32))


def test_column_sum_equals_torch_sum_to_the_bit():
    """The renderer's short row sums (column additions) against ``x.sum(1)``, compared as
    bytes (signs of zero included), and the switch that the renderer's reference uses."""
    from tasks.synthetic import geometry
    from tasks.synthetic.geometry import column_sum, reference_arithmetic

    for k in (2, 3, 4):
        x = _mixed((300_000, k), k)
        x[:7] = -0.0  # rows of negative zeros: 0 + (-0) = +0 in the reduction
        for xs in (x, _mixed((300_000, 12), k)[:, 4:4 + k], x[:0]):  # contiguous, a slice of a wider tensor, empty
            assert column_sum(xs).numpy().tobytes() == xs.sum(1).numpy().tobytes(), k
    wide = _mixed((100, 12), 0)
    assert column_sum(wide).numpy().tobytes() == wide.sum(1).numpy().tobytes()
    assert column_sum(x.double()).numpy().tobytes() == x.double().sum(1).numpy().tobytes()
    sums = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(torch.Tensor, "sum", lambda self, *a, **kw: sums.append(1) or torch.sum(self, *a, **kw))
        column_sum(x)
        assert sums == [] and not geometry._REFERENCE[0]
        with reference_arithmetic():
            column_sum(x)
        assert sums == [1] and not geometry._REFERENCE[0]


def test_record_sequence_renders_each_view_once():
    """The frame camera's centre sub-exposure and the depth map share one render (kept in a
    small cache): the depth equals a fresh render's, and no pose is rendered twice (a cache of
    one render, before, rendered 33 times here: 28 now)."""
    from tasks.synthetic.world import Conditions, record_sequence

    calls = []
    render = Renderer.render

    def counting(self, T_wc):
        calls.append(np.asarray(T_wc).tobytes())
        return render(self, T_wc)

    room = Scene.room(3)
    cond = Conditions.preset("normal", 0.12)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Renderer, "render", counting)
        rec = record_sequence(room, CAM, cond, seed=1, lidar=False)
    assert len(rec["frame_ts"]) >= 2 and rec["stats"]["rejected"] > 0
    # the depth maps need no render of their own, nor does a rejected simulator sample's time
    # when the sampler steps onto it again
    assert len(set(calls)) == len(calls) < rec["stats"]["accepted"] + rec["stats"]["rejected"] + 1 + 4 * len(rec["frame_ts"])
    fresh = Renderer(room, CAM)
    for t, d in zip(rec["frame_ts"], rec["depth"]):
        assert fresh.render(rec["trajectory"].pose(float(t)))["depth"].tobytes() == d.tobytes()


def _culling_poses(room):
    """World poses that put boxes in every relation to the view: the flights' own (boxes in
    view, beside, behind), and cameras beside each box looking past it (a box straddling the
    image plane, one corner behind the camera)."""
    from tasks.synthetic.world import Conditions, flight_trajectory

    poses = []
    for cond in ("normal", "challenging"):
        traj = flight_trajectory(room, Conditions.preset(cond, 3.0), 4, base_seed=7)
        poses += [traj.pose(float(t)) for t in np.linspace(0, 3, 6)]
    for box in room.boxes:
        c = (box.lo + box.hi) / 2
        side = np.array([box.hi[0] + 0.15, c[1], box.hi[2] * 0.5 + 0.2])
        poses.append(look_at(side, side + np.array([0.2, 1.0, -0.1])))  # the box's corner grazes the view
        poses.append(look_at(side, c))  # the box fills the view from up close
        poses.append(look_at(side, side + np.array([1.0, 0.0, 0.0])))  # the box behind the camera
    return poses


@pytest.mark.parametrize("camera", [Pinhole(), CAM], ids=["davis", "small"])
def test_culled_render_equals_the_full_render_bit_for_bit(camera):
    """Testing each box against the rays of its projected rectangle only, and the fast exact
    arithmetic, are speed-ups: every output (irradiance, depth, points) equals the reference
    render's, which tests every ray against every box with the plain arithmetic, to the bit,
    each speed-up alone and both; with emitters (the challenging room) too, and the LiDAR's
    scans with either arithmetic."""
    from tasks.synthetic.geometry import reference_arithmetic

    for hdr in (False, True):
        room = Scene.room(0, hdr=hdr)
        full, culled = Renderer(room, camera, cull=False), Renderer(room, camera)
        lidar = Lidar(room, LidarConfig(), T_CAM_LIDAR, 0)
        for T in _culling_poses(room):
            with reference_arithmetic():  # the reference: every ray, plain arithmetic
                a = full.render(T)
                lidar.rng = np.random.default_rng(0)
                scan = lidar.scan(T)
                c = culled.render(T)
            b = culled.render(T)  # the default: culled, fast arithmetic
            for k in a:
                assert a[k].tobytes() == b[k].tobytes() == c[k].tobytes(), k
            lidar.rng = np.random.default_rng(0)
            assert lidar.scan(T).tobytes() == scan.tobytes()


def test_culling_keeps_every_ray_that_hits_a_box():
    """The culling's premise, checked box by box: every ray that hits a box (its first hit in a
    room holding that box alone) is among the box's candidate pixels, and the candidates are
    a small part of the image on the flights (so the culling does save work)."""
    import dataclasses

    room = Scene.room(0)
    shares = []
    for k, box in enumerate(room.boxes):
        alone = dataclasses.replace(room, boxes=[box])
        r = Renderer(alone, CAM, cull=False)
        empty = Renderer(dataclasses.replace(room, boxes=[]), CAM)
        for T in _culling_poses(room):
            hits = np.flatnonzero(r.render(T)["depth"].reshape(-1) != empty.render(T)["depth"].reshape(-1))
            cand = r._box_pixels(T)[0]
            listed = np.ones(CAM.width * CAM.height, bool) if cand is None else np.isin(np.arange(CAM.width * CAM.height), cand.numpy())
            assert listed[hits].all(), (k, len(hits), int((~listed[hits]).sum()))
            shares.append(listed.mean())
    assert np.median(shares) < 0.25


def test_simulator_step_with_the_log_given_equals_the_step_without():
    rng = np.random.default_rng(0)
    a, b = EventSimulator(6, 8, SimulatorConfig(refractory=1e-3), seed=1), EventSimulator(6, 8, SimulatorConfig(refractory=1e-3), seed=1)
    img = rng.uniform(0.1, 1, (6, 8))
    a.reset(img, 0.0)
    b.reset(img, 0.0)
    for i in range(1, 5):
        img = img * rng.uniform(0.5, 2.0, img.shape)
        ea, eb = a.step(img, i * 0.01), b.step(img, i * 0.01, log_irradiance=b.log_intensity(img))
        assert len(ea) and ea.tobytes() == eb.tobytes()


def test_tiny_presets_run_deterministically(tmp_path):
    """Two runs of a preset write the same bits, one in process (a tiny preset's default) and one
    recording two sequences at a time in worker processes (the full presets' default). The E2P
    caches built from them, in process and on the same two workers (one pool for both stages, as
    ``tasks.experiments.worlds.prepare_world`` shares it), are the same bits too."""
    from tasks.data.cli import build
    from tasks.runtime.pool import job_pool
    from tasks.synthetic.cli import run_preset, sequence_plan
    from tasks.experiments.worlds import SPLITS

    info = run_preset("e2p", tmp_path / "a", seed=1, tiny=True)
    assert info == json.loads((tmp_path / "a" / "manifest.json").read_text())
    kw = dict(fen=300, n_points=64, crop=32, train_stride=150, strides={"test": 150}, refractory=2e-3, scene_points=16, seed=1)
    rep_a = build(tmp_path / "a", tmp_path / "a_cache", SPLITS, **kw)
    with job_pool(2) as pool:
        run_preset("e2p", tmp_path / "b", seed=1, tiny=True, pool=pool)
        rep_b = build(tmp_path / "b", tmp_path / "b_cache", SPLITS, pool=pool, **kw)
    assert [r["samples"] for r in rep_a["splits"].values()] == [r["samples"] for r in rep_b["splits"].values()]
    assert rep_a["refractory_kept"] == rep_b["refractory_kept"] and len(rep_a["refractory_kept"]) == len(sequence_plan("e2p", 0))
    assert all(0 < v <= 1 for v in rep_a["refractory_kept"].values())
    for split in SPLITS:
        with h5py.File(tmp_path / "a_cache" / f"{split}.h5") as fa, h5py.File(tmp_path / "b_cache" / f"{split}.h5") as fb:
            assert sorted(fa) == sorted(fb) and len(fa) > 3
            for k in fa:
                assert fa[k].dtype == fb[k].dtype and fa[k][()].tobytes() == fb[k][()].tobytes(), (split, k)
            assert {k: v for k, v in fa.attrs.items() if k != "build_id"} == {k: v for k, v in fb.attrs.items() if k != "build_id"}
    assert set(info["sequences"]) == {"indoor_flying1", "indoor_flying2", "indoor_flying3", "indoor_flying4", "indoor_flying4_challenging",
                                      "indoor_flying5", "indoor_flying5_challenging", "indoor_flying6",
                                      "indoor_flying6_challenging"}  # 5: validation; 6: test
    with h5py.File(tmp_path / "a" / "indoor_flying1_data.hdf5") as fa, h5py.File(tmp_path / "b" / "indoor_flying1_data.hdf5") as fb:
        ea, eb = fa["davis/left/events"][:], fb["davis/left/events"][:]
        np.testing.assert_array_equal(ea, eb)
        assert ea.shape[1] == 4 and ea[:, 2].min() > 1.5e9 and set(np.unique(ea[:, 3])) <= {-1.0, 1.0}
        assert (np.diff(ea[:, 2]) >= 0).all()
        inds = fa["davis/left/image_raw_event_inds"][:]
        ts = fa["davis/left/image_raw_ts"][:]
        np.testing.assert_array_equal(inds, np.searchsorted(ea[:, 2], ts) - 1)
        assert fa["velodyne/scans"].shape[2] == 4
    with h5py.File(tmp_path / "a" / "indoor_flying1_gt.hdf5") as g:
        assert g["davis/left/pose"].shape[1:] == (4, 4) and g["davis/left/flow_dist"].shape[1] == 2
    manifest = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert manifest["sequences"]["indoor_flying1"]["events"] == len(ea) > 0
    again = json.loads((tmp_path / "b" / "manifest.json").read_text())
    fps = {n: q["events_sha1"] for n, q in manifest["sequences"].items()}
    assert fps == {n: q["events_sha1"] for n, q in again["sequences"].items()} and len(set(fps.values())) == len(fps)
    # the manifests agree in everything but wall times, sequence order included
    def timeless(m):
        return {k: ({n: {f: v for f, v in q.items() if f != "sim_wall_s"} for n, q in v.items()} if k == "sequences" else v)
                for k, v in m.items() if k != "wall_s"}

    assert timeless(manifest) == timeless(again) and list(manifest["sequences"]) == list(again["sequences"])
    for name in ("indoor_flying4_challenging", "indoor_flying5"):  # frames, depth, flow and scans too
        for part, keys in (("data", ("davis/left/image_raw", "velodyne/scans")), ("gt", ("davis/left/depth_image_raw", "davis/left/flow_dist"))):
            with h5py.File(tmp_path / "a" / f"{name}_{part}.hdf5") as fa, h5py.File(tmp_path / "b" / f"{name}_{part}.hdf5") as fb:
                for k in keys:
                    np.testing.assert_array_equal(fa[k][:], fb[k][:])
    assert (tmp_path / "a" / "vector" / "synthetic_room1.synced.gt.txt").read_bytes() == \
        (tmp_path / "b" / "vector" / "synthetic_room1.synced.gt.txt").read_bytes()
    assert (tmp_path / "a" / "indoor_flying1.png").stat().st_size > 1000
    with h5py.File(tmp_path / "a" / "vector" / "synthetic_room1.synced.left_event.hdf5") as v:
        assert v["events/t"].dtype == np.int64 and set(np.unique(v["events/p"][:])) <= {0, 1}
        assert int(v["t_offset"][()]) > 0 and len(v["events/x"]) == len(ea)
    gt = np.loadtxt(tmp_path / "a" / "vector" / "synthetic_room1.synced.gt.txt", skiprows=2)
    assert gt.shape[1] == 8
    for preset in ("recon", "recognition"):
        run_preset(preset, tmp_path / preset, seed=0, tiny=True)
    assert (tmp_path / "recon" / "recon_seq1" / "events.txt").exists()
    # the ECD layout (independent, speed-matched paths) from two workers: the same files
    recon = json.loads((tmp_path / "recon" / "manifest.json").read_text())
    assert timeless(run_preset("recon", tmp_path / "recon2", seed=0, tiny=True, workers=2)) == timeless(recon)
    for name in recon["sequences"]:
        for f in ("events.txt", "images.txt", "groundtruth.txt"):
            assert (tmp_path / "recon" / name / f).read_bytes() == (tmp_path / "recon2" / name / f).read_bytes(), (name, f)
    assert len(list((tmp_path / "recognition" / "ncaltech101" / "Caltech101").glob("*/*.bin"))) == 12
    assert len(list((tmp_path / "recognition" / "ncars").glob("n-cars_*/*/*.dat"))) == 10
    assert (tmp_path / "recognition" / "recognition.png").stat().st_size > 1000


def test_sequence_workers_by_core_count(monkeypatch):
    """Two sequences at a time from 2 cores on (a sequence's renders leave gaps), one per two
    cores beyond, never more than there are sequences; one on a single core."""
    from tasks.runtime import parallel
    from tasks.synthetic.cli import sequence_workers

    for cores, n, expected in ((1, 6, 1), (2, 6, 2), (3, 6, 2), (8, 6, 4), (64, 6, 6), (2, 1, 1), (16, 3, 3)):
        monkeypatch.setattr(parallel, "available_cores", lambda: cores)
        assert sequence_workers(n) == expected, (cores, n)


def test_pcd(tmp_path):
    pts = np.random.default_rng(0).random((10, 3)).astype(np.float32)
    write_pcd(tmp_path / "m.pcd", pts)
    lines = (tmp_path / "m.pcd").read_text().splitlines()
    assert lines[-11] == "DATA ascii" and len(lines[-10:]) == 10
    np.testing.assert_allclose(np.loadtxt(lines[-10:]), pts, atol=1e-5)


def _best_overlap(sdf_a, sdf_b, n: int = 48) -> float:
    """Highest IoU of shape B's mask against shape A's over rotations and the instance scale
    range (0.25-0.4 of the frame: a ratio up to 1.6 either way), centres aligned."""
    g = np.linspace(-1.6, 1.6, n)
    u, v = np.meshgrid(g, g)
    a = sdf_a(u, v) < 0
    best = 0.0
    for ang in np.radians(np.arange(0, 180, 5)):
        ca, sa = np.cos(ang), np.sin(ang)
        for s in 1.6 ** np.linspace(-1, 1, 9):  # includes 1
            uu, vv = (ca * u + sa * v) / s, (-sa * u + ca * v) / s
            b = sdf_b(uu, vv) < 0
            best = max(best, (a & b).sum() / max((a | b).sum(), 1))
    return float(best)


def test_recognition_classes_are_distinguishable_under_the_augmentations():
    """No class is another one rotated or rescaled within the instance augmentations (the
    stripes' sign pattern and the masks are compared over rotations and scales)."""
    from tasks.synthetic.recognition import SHAPES, shape_sdf

    def sdf(name):
        return lambda u, v: shape_sdf(name, u, v)

    overlaps = {(a, b): _best_overlap(sdf(a), sdf(b)) for i, a in enumerate(SHAPES) for b in SHAPES[i + 1:]}
    assert max(overlaps.values()) < 0.9, sorted(overlaps.items(), key=lambda kv: -kv[1])[:3]
    # the check can fail: a square turned 45 deg and shrunk is a diamond, horizontal stripes turned are vertical ones
    assert _best_overlap(sdf("square"), lambda u, v: np.abs(u) + np.abs(v) - 0.8) > 0.9
    assert _best_overlap(sdf("stripes"), lambda u, v: np.maximum(np.sin(u * 8) * 0.2, np.maximum(np.abs(u), np.abs(v)) - 0.8)) > 0.9


def test_the_shape_oracle_recognises_clean_samples_and_caches(tmp_path):
    """The N-Caltech101-like ceiling oracle on freshly simulated samples (random position,
    rotation and scale, three saccades): it finds the class of nearly all of them, refuses
    classes it does not know, and reuses its cache only for the same samples."""
    from tasks.data.recognition import ncaltech101
    from tasks.experiments.generalisation.recognition_ceiling import oracle_accuracy
    from tasks.synthetic.recognition import write_ncaltech_like

    write_ncaltech_like(tmp_path, n_classes=10, per_class=2, seed=3, size=(120, 90))
    ds = ncaltech101(tmp_path, "train", seed=0)
    ds.items += ncaltech101(tmp_path, "val", seed=0).items + ncaltech101(tmp_path, "test", seed=0).items  # all 20 samples
    res = oracle_accuracy(ds, (120, 90), tmp_path / "ceiling.json")  # frames drawn up to 120x90
    assert res["samples"] == 20 and res["accuracy"] >= 0.9, res["correct"]
    # the cache answers for the same samples only
    stored = json.loads((tmp_path / "ceiling.json").read_text())
    stored["accuracy"] = -1.0
    (tmp_path / "ceiling.json").write_text(json.dumps(stored))
    assert oracle_accuracy(ds, (120, 90), tmp_path / "ceiling.json")["accuracy"] == -1.0
    ds.classes = ["plane" if c == "circle" else c for c in ds.classes]
    ds.items = ds.items[:3]
    with pytest.raises(ValueError, match="plane"):
        oracle_accuracy(ds, (120, 90), tmp_path / "ceiling.json")


def test_ncars_like_scenes_keep_the_car_in_view_and_are_seeded(tmp_path):
    """N-Cars-like scenes: intensities stay in the simulator's range, a drawn car is always at
    least half inside the view (cut by the frame edge at most), a static scene gives shot noise
    only, at the documented rate, and the writer is deterministic per seed."""
    from tasks.data.recognition import ncars
    from tasks.synthetic.esim import SimulatorConfig
    from tasks.synthetic.recognition import NCARS_NOISE_HZ, NCARS_SIZE, _car, moving_sample, street_scene, write_ncars_like

    w, h = NCARS_SIZE
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    big = np.mgrid[-h:2 * h, -w:2 * w].astype(np.float64)  # the car's whole mask, frame or not
    rng = np.random.default_rng(0)
    for i in range(30):
        img = street_scene(rng, w, h, with_car=bool(i % 2))(xs, ys)
        assert np.isfinite(img).all() and img.min() >= 0.04 and img.max() <= 1.0
        alpha, level = _car(rng, w, h, 0.4)
        assert alpha(xs, ys).sum() >= 0.5 * alpha(big[1], big[0]).sum() > 100
    still = moving_sample(street_scene(rng, w, h, True), w, h, (0.0, 0.0), SimulatorConfig(shot_noise_hz=NCARS_NOISE_HZ), seed=1)
    expected = NCARS_NOISE_HZ * w * h * 0.1
    assert abs(len(still) - expected) < 5 * np.sqrt(expected)
    assert set(np.unique(still["p"])) == {-1, 1}

    write_ncars_like(tmp_path / "a", 3, 2, seed=4)
    write_ncars_like(tmp_path / "b", 3, 2, seed=4)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*.dat"))
    assert len(files) == 10 and all((tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes() for f in files)
    test = ncars(tmp_path / "a", "test")
    assert [label for _, label in test.items] == [0, 0, 1, 1] and all(len(test[i][0]) > 100 for i in range(4))
