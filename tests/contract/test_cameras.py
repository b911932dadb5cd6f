"""The camera contract on the mock cameras (the RealSense driver's own tests use pyrealsense2)."""

from __future__ import annotations

import asyncio

import numpy as np

from app.core.types import VehicleState
from app.settings import load_settings
from drivers.base import RgbdCamera
from drivers.clock import Clock, run


async def _take(cam: RgbdCamera, clock: Clock, n: int) -> list:
    """The next ``n`` frames the camera delivers, each with its time of arrival (s)."""
    frames, seq = [], 0
    while len(frames) < n:
        f = await cam.wait_frame(seq, timeout_s=1.0)
        assert f is not None
        assert f.seq > seq
        seq = f.seq
        frames.append((f, clock.now()))
    return frames


async def _exercise(cam: RgbdCamera, clock: Clock, n: int = 12) -> list:
    await cam.start()
    frames = await _take(cam, clock, n)
    seq = frames[-1][0].seq
    # A slow consumer: sleep several frame periods, then the newest frame comes, not the next one.
    await clock.sleep(0.1)
    f = await cam.wait_frame(seq, timeout_s=1.0)
    assert f is not None and f.seq >= seq + 4
    assert cam.latest() is not None
    await cam.stop()
    return frames


def _check(frames: list, rate_hz: float) -> None:
    i = frames[0][0].intrinsics
    for f, t_recv in frames:
        assert f.depth_m.shape == (i.height, i.width) and f.depth_m.dtype == np.float32
        assert f.rgb is not None and f.rgb.shape == (i.height, i.width, 3)
        assert f.t_s <= t_recv + 1e-9
    ts = np.array([f.t_s for f, _ in frames])
    assert np.median(np.diff(ts)) == np.float64(1.0 / rate_hz) or abs(np.median(np.diff(ts)) - 1 / rate_hz) < 2e-3


def test_mock_camera_contract() -> None:
    from drivers.mock.camera import MockCamera
    from sitl.sim import Simulation
    from sitl.world import load_world

    s = load_settings("sim")

    async def main(clock: Clock) -> list:
        sim = Simulation(s.sim_spec(), load_world("forest"), 0)
        sim.plant.x[2] = -1.5
        return await _exercise(MockCamera(sim, clock, s.camera.rate_hz), clock)

    _check(run(main, lockstep=True), 60.0)


def test_mock_camera_latency_jitter_and_drops() -> None:
    """Frames keep their exposure stamps and arrive 40-50 ms later; a fifth of them never arrive."""
    from drivers.mock.camera import MockCamera
    from sitl.sim import Simulation
    from sitl.world import load_world

    s = load_settings("sim")

    async def main(clock: Clock) -> tuple[list, int]:
        sim = Simulation(s.sim_spec(), load_world("forest"), 0)
        sim.plant.x[2] = -1.5
        cam = MockCamera(sim, clock, 60.0, latency_s=0.04, jitter_s=0.01, drop_fraction=0.2)
        await cam.start()
        got = [(f.seq, f.t_s, t_recv) for f, t_recv in await _take(cam, clock, 60)]
        await cam.stop()
        return got, cam.dropped

    got, dropped = run(main, lockstep=True)
    ages = np.array([t_recv - t for _, t, t_recv in got])
    assert ages.min() >= 0.04 - 1e-9 and ages.max() <= 0.05 + 1e-9 and ages.std() > 1e-3
    seqs = np.array([q for q, _, _ in got])
    lost = int(seqs[-1] - seqs[0] + 1 - len(seqs))
    assert dropped >= lost > 5  # about a fifth of ~75 frames


def test_a_lockstep_mock_camera_delivers_the_frames_rendered_inline() -> None:
    """Lock-step, the mock camera renders on the simulation's render thread while the link's
    latency passes: every delivered frame is the one a twin simulation renders inline at the
    same exposure (depth, RGB, truth, bit for bit), dropped frames included in the noise's
    sequence, and the vehicle moves between frames (the pose is taken at the exposure)."""
    from drivers.mock.camera import MockCamera
    from sitl.sim import Simulation
    from sitl.world import load_world

    s = load_settings("sim")

    def sim() -> Simulation:
        out = Simulation(s.sim_spec(), load_world("forest"), 3)
        out.plant.x[2] = -1.5
        out.plant.x[3] = 2.0  # flying north at 2 m/s: each frame from another place
        return out

    async def main(clock: Clock) -> tuple[list, Simulation]:
        live = sim()
        cam = MockCamera(live, clock, 60.0, latency_s=0.045, jitter_s=0.01, drop_fraction=0.2)
        await cam.start()
        got = [f for f, _ in await _take(cam, clock, 20)]
        await cam.stop()
        return got, live

    got, live = run(main, lockstep=True)
    twin = sim()
    seqs = [f.seq for f in got]
    assert seqs[-1] - seqs[0] + 1 > len(seqs)  # some frames were dropped on the link
    frames, t = {}, 0.0
    for q in range(1, seqs[-1] + 1):  # every frame rendered, delivered or not, in order
        t += 1.0 / 60.0  # the camera's own clock: period by period
        frames[q] = twin.capture(t, q)
    assert len({f.truth_depth_m.tobytes() for f in got}) == len(got)  # each from another place
    for f in got:
        ref = frames[f.seq]
        assert f.t_s == ref.t_s
        np.testing.assert_array_equal(f.depth_m, ref.depth_m)
        np.testing.assert_array_equal(f.rgb, ref.rgb)
        np.testing.assert_array_equal(f.truth_depth_m, ref.truth_depth_m)
    assert live.frames_rendered >= seqs[-1]


def test_pose_camera_renders_at_the_reported_pose() -> None:
    from drivers.mock.camera import PoseCamera
    from sitl.world import load_world

    s = load_settings("sim")

    async def main(clock: Clock) -> list:
        pose = VehicleState.hover(0.0, np.array([0.0, 0.0, -1.5]))
        cam = PoseCamera(
            load_world("forest"),
            s,
            clock,
            lambda: VehicleState(clock.now(), pose.p_world_m, pose.v_world_m_s, pose.q_wxyz, pose.omega_body_rad_s),
        )
        frames = await _exercise(cam, clock)
        from app.core.geometry import R_BODY_CAM_FORWARD
        from sitl.render import Renderer

        ext = s.camera.camera_extrinsics()
        expected = Renderer(load_world("forest"), s.camera.camera_intrinsics()).render(
            pose.p_world_m + ext.t_body_cam_m, R_BODY_CAM_FORWARD
        )
        np.testing.assert_array_equal(frames[-1][0].truth_depth_m, expected.depth_m)  # rendered at that pose
        return frames

    _check(run(main, lockstep=True), 60.0)


def test_cameras_meet_the_protocol() -> None:
    from drivers.mock.camera import MockCamera, PoseCamera
    from drivers.realsense import RealSenseCamera

    for cls in (MockCamera, PoseCamera, RealSenseCamera):
        for name in ("start", "stop", "latest", "wait_frame", "intrinsics"):
            assert hasattr(cls, name), (cls, name)
    assert asyncio.iscoroutinefunction(RealSenseCamera.wait_frame)
