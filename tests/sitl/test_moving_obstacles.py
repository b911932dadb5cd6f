"""Moving obstacles in the simulator (#19): the motion models against their closed forms, the
renderer and the ground-truth clearance following them, a world file's bad motion rejected."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core.geometry import R_BODY_CAM_FORWARD
from app.core.types import CameraIntrinsics
from app.core.yamlio import InputError
from sitl.motion import LinearMotion, PendulumMotion, WaypointsMotion
from sitl.render import Renderer
from sitl.world import WorldFile, build_world, load_world, require_static

INTR = CameraIntrinsics(320, 240, 307.0, 307.0, 159.5, 119.5)


def _world(*obstacles: dict):
    return build_world(WorldFile.model_validate({"obstacles": list(obstacles)}))


def _fd(m, t: float, h: float = 1e-5) -> np.ndarray:
    return (m.offset(t + h) - m.offset(t - h)) / (2 * h)


def test_linear_motion_waits_moves_and_stops() -> None:
    m = LinearMotion(type="linear", velocity_m_s=(0.0, -1.2, 0.0), start_s=2.0, stop_s=5.0)
    np.testing.assert_allclose(m.offset(1.0), 0.0)
    np.testing.assert_allclose(m.offset(3.5), [0.0, -1.8, 0.0])
    np.testing.assert_allclose(m.offset(9.0), [0.0, -3.6, 0.0])
    np.testing.assert_allclose(m.velocity(3.0), [0.0, -1.2, 0.0])
    np.testing.assert_allclose(m.velocity(6.0), 0.0)
    np.testing.assert_allclose(_fd(m, 3.0), m.velocity(3.0), atol=1e-6)


def test_waypoints_motion_follows_its_path_at_its_speed() -> None:
    m = WaypointsMotion(type="waypoints", points_m=[(0, 0, -1), (4, 0, -1), (4, 3, -1)], speed_m_s=2.0)
    np.testing.assert_allclose(m.offset(1.0), [2.0, 0.0, 0.0])
    np.testing.assert_allclose(m.offset(2.5), [4.0, 1.0, 0.0])
    np.testing.assert_allclose(m.offset(100.0), [4.0, 3.0, 0.0])  # stays at the last point
    np.testing.assert_allclose(m.velocity(2.5), [0.0, 2.0, 0.0])
    np.testing.assert_allclose(m.velocity(100.0), 0.0)
    loop = WaypointsMotion(type="waypoints", points_m=[(0, 0, 0), (2, 0, 0)], speed_m_s=1.0, loop=True)
    np.testing.assert_allclose(loop.offset(3.0), [1.0, 0.0, 0.0])  # 2 m out, 1 m back
    np.testing.assert_allclose(loop.offset(4.5), [0.5, 0.0, 0.0])  # round again
    np.testing.assert_allclose(loop.velocity(3.0), [-1.0, 0.0, 0.0])


def test_pendulum_swings_at_its_length_from_the_pivot() -> None:
    m = PendulumMotion(type="pendulum", pivot_m=(10, 0, -4), length_m=2.5, amplitude_deg=40, period_s=4.0, axis_deg=90)
    np.testing.assert_allclose(m.offset(0.0), 0.0, atol=1e-12)  # at rest at t = 0 (phase 0)
    for t in np.linspace(0.0, 4.0, 17):
        p = m.position(float(t))
        assert np.linalg.norm(p - np.array([10, 0, -4])) == pytest.approx(2.5)
        assert p[0] == pytest.approx(10.0)  # in the east-west plane
        np.testing.assert_allclose(_fd(m, float(t)), m.velocity(float(t)), atol=1e-5)
    top = m.position(1.0)  # a quarter period: the full amplitude east
    assert top[1] == pytest.approx(2.5 * math.sin(math.radians(40)))


def test_the_renderer_and_the_clearance_follow_a_moving_obstacle() -> None:
    """A sphere 8 m ahead flying at the camera at 2 m/s: 1 s later the centre pixel's depth
    is 2 m less, and the world's distance from the camera too."""
    w = _world(
        {
            "type": "sphere",
            "north_m": 8.0,
            "east_m": 0.0,
            "down_m": -1.5,
            "radius_m": 0.5,
            "motion": {"type": "linear", "velocity_m_s": [-2.0, 0.0, 0.0]},
        }
    )
    cam = np.array([0.0, 0.0, -1.5])
    r = Renderer(w, INTR)
    d0 = float(r.render(cam, R_BODY_CAM_FORWARD, 0.0).depth_m[120, 160])
    d1 = float(r.render(cam, R_BODY_CAM_FORWARD, 1.0).depth_m[120, 160])
    assert d0 == pytest.approx(7.5, abs=0.01) and d1 == pytest.approx(5.5, abs=0.01)
    assert w.at(1.0).distance(cam) == pytest.approx(5.5)
    assert w.distance(cam) == pytest.approx(7.5)  # the declared world is not moved
    ((_kind, _i, v),) = w.velocities(0.5)
    np.testing.assert_allclose(v, [-2.0, 0.0, 0.0])


def test_the_simulation_counts_a_collision_with_a_moving_obstacle() -> None:
    """Hovering still, hit by a sphere: the ground truth is the obstacle where it is now."""
    from app.settings import load_settings
    from sitl.sim import Simulation

    w = _world(
        {
            "type": "sphere",
            "north_m": 6.0,
            "east_m": 0.0,
            "down_m": 0.0,
            "radius_m": 0.4,
            "motion": {"type": "linear", "velocity_m_s": [-3.0, 0.0, 0.0], "start_s": 1.0},
        }
    )
    spec = load_settings("sim").sim_spec()
    sim = Simulation(spec, w, 0)
    sim.advance_to(0.5)
    assert not sim.collisions.collided and sim.clearance() > 5.0
    for t in np.arange(0.51, 3.5, 0.01):  # the flight asks at the control rate, or faster
        sim.advance_to(float(t))
    assert sim.collisions.collided  # the sphere went through the origin at t = 3 s
    reach = 1.0 + (6.0 - 0.4 - spec.body_radius_m) / 3.0  # its surface at the body sphere
    assert sim.collisions.first_collision_t_s == pytest.approx(reach, abs=0.02)


PENDULUM = {"type": "pendulum", "pivot_m": [5, 0, -3], "length_m": 3, "amplitude_deg": 30, "period_s": 3}


@pytest.mark.parametrize(
    ("obstacle", "match"),
    [
        (
            {
                "type": "cylinder",
                "north_m": 5,
                "east_m": 0,
                "radius_m": 0.3,
                "height_m": 2,
                "motion": PENDULUM,
            },
            "not a cylinder",
        ),
        (
            {
                "type": "sphere",
                "north_m": 5,
                "east_m": 0,
                "down_m": -1,
                "radius_m": 0.3,
                "motion": PENDULUM,
            },
            "hangs at rest",
        ),
        (
            {
                "type": "box",
                "north_m": 5,
                "east_m": 0,
                "down_m": -1,
                "size_m": [1, 1, 1],
                "motion": {"type": "waypoints", "points_m": [[0, 0, -1], [5, 0, -1]], "speed_m_s": 1},
            },
            "where it starts",
        ),
        (
            {
                "type": "sphere",
                "north_m": 5,
                "east_m": 0,
                "down_m": -1,
                "radius_m": 0.3,
                "motion": {"type": "linear", "velocity_m_s": [1, 0, 0], "start_s": 3, "stop_s": 1},
            },
            "stop_s",
        ),
        (
            {"type": "sphere", "north_m": 5, "east_m": 0, "down_m": -1, "radius_m": 0.3, "motion": {"type": "spiral"}},
            "motion",
        ),
    ],
)
def test_a_bad_motion_is_rejected_with_its_field(tmp_path, obstacle: dict, match: str) -> None:
    import yaml

    f = tmp_path / "w.yaml"
    f.write_text(yaml.safe_dump({"name": "bad", "obstacles": [obstacle]}))
    with pytest.raises(InputError, match=match) as e:
        load_world(str(f))
    assert str(f) in str(e.value) and "obstacles" in str(e.value)


def test_the_shipped_moving_worlds_move_and_mavlink_flights_refuse_them() -> None:
    for name in ("crossing", "oncoming", "swinging"):
        w = load_world(name)
        assert w.moving
        assert not np.array_equal(
            np.vstack(
                [
                    w.at(0.0).cylinders[:, :2].reshape(-1, 2),
                    w.at(0.0).spheres[:, :2].reshape(-1, 2),
                    w.at(0.0).boxes[:, :2].reshape(-1, 2),
                ]
            ),
            np.vstack(
                [
                    w.at(8.0).cylinders[:, :2].reshape(-1, 2),
                    w.at(8.0).spheres[:, :2].reshape(-1, 2),
                    w.at(8.0).boxes[:, :2].reshape(-1, 2),
                ]
            ),
        )
        with pytest.raises(InputError, match="rnav sim only"):
            require_static(w, name, "in rnav mock-px4")
    assert require_static(load_world("poles"), "poles", "x").name == "poles"


def test_a_moving_world_is_refused_before_a_mavlink_flight_starts(tmp_path) -> None:
    """rnav sim --autopilot mavlink: the mock autopilot's process would not move them; refused
    with the world and the reason before any process starts."""
    from app.fly import fly_against_mock_px4
    from app.mission import load_mission
    from app.settings import load_settings

    with pytest.raises(InputError, match="rnav sim only"):
        fly_against_mock_px4(load_settings("sim"), load_mission("default"), "oncoming", tmp_path / "run")
    assert not (tmp_path / "run").exists()


def _track_through_the_pipeline(world, cam_v: np.ndarray, t_end: float, cam0: np.ndarray):
    """Render the world at 60 Hz from a camera at ``cam0`` moving at ``cam_v`` (level, facing
    north), run the sensed-depth loop's perception and the memory's trackers on every frame;
    returns [(t, velocities of the constrained points (n, 3), their positions (n, 3), whether
    each of the frame's points was at the view's border (m,))]."""
    from app.core.types import RgbdFrame, VehicleState
    from app.flight.build import build_memory
    from app.flight.perceive import build_perception
    from app.settings import load_settings

    s = load_settings("sim")
    intr = s.camera.camera_intrinsics()
    extr = s.camera.camera_extrinsics()
    perception = build_perception(s, intr, extr)
    memory = build_memory(s)
    r = Renderer(world, intr)
    out = []
    for k in range(round(t_end * 60) + 1):
        t = k / 60
        p = cam0 + cam_v * t
        st = VehicleState(t, p, cam_v.astype(float), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))
        cam_p = p + extr.t_body_cam_m
        depth = r.render(cam_p, extr.R_body_cam, t).depth_m
        res, _ = perception.process(RgbdFrame(t, k, None, depth, intr), st, None)
        memory.add(t, res.points, "raw", res.viewpoint_m, res.watch)  # as the runtime's loop does
        pts, vel, _ttc = memory.current(t, p, cam_v)
        out.append((t, vel, pts, np.array([q.at_edge for q in (*res.points, *res.watch)], dtype=bool)))
    return out


@pytest.mark.parametrize(
    "cam_speed",
    [0.0, 1.5],
    ids=["hovering", "flying"],
)
def test_a_crossing_cylinders_velocity_is_estimated_within_0_2_m_s_after_0_3_s(cam_speed: float) -> None:
    """A person-sized cylinder walks at 1.2 m/s into the view and across, 1.9 m ahead or more, seen by
    the sensed-depth loop (the D435i's range) from a hovering or a flying camera: from 0.3 s
    after it is wholly in view on, the points constrained
    carry its velocity within 0.2 m/s (the nearest points slide round it: their speed is the
    cylinder's x (1 - r / distance), 0.18 m/s less here, 0.1 m/s at 3 m). "Wholly in view":
    its silhouette inside the view's borders (the tangents from the camera, r x hypot(1, tan)
    beside its axis at the border's bearing) and within the sensor's range, from the camera's
    intrinsics, not from the points' border flags."""
    from app.settings import load_settings

    s = load_settings("sim")
    i, width = s.camera.intrinsics, s.camera.width
    r, v_walk, north0 = 0.28, 1.2, 1.9 + cam_speed * 1.4
    right, left = (width - 1 - i.cx) / i.fx, i.cx / i.fx  # tangents of the view's half angles
    # Its outline touches the view's right border last at t_in (1.8 m ahead of the hovering
    # camera; 2.8 m ahead of the flying one, inside the sensor's 3 m range): the tangent from
    # the camera at the border's bearing passes r from its axis.
    t_in = 0.55 if cam_speed == 0.0 else 0.75
    east0 = right * (north0 - 0.08 - cam_speed * t_in) - r * math.hypot(1.0, right) + v_walk * t_in
    w = _world(
        {
            "type": "cylinder",
            "north_m": north0,  # 1.9 m ahead when the flight ends
            "east_m": east0,
            "radius_m": r,
            "height_m": 1.8,
            "motion": {"type": "linear", "velocity_m_s": [0.0, -v_walk, 0.0]},
        }
    )
    frames = _track_through_the_pipeline(w, np.array([cam_speed, 0.0, 0.0]), 1.4, np.array([0.0, 0.0, -1.0]))

    def wholly_in_view(t: float) -> bool:
        d = north0 - (cam_speed * t + 0.08)  # along the optical axis, m
        east = east0 - v_walk * t
        return (
            d - r <= s.perception.raw_depth_max_m
            and east + r * math.hypot(1.0, right) <= right * d
            and east - r * math.hypot(1.0, left) >= -left * d
        )

    first = next(t for t, _v, _p, _e in frames if wholly_in_view(t))
    assert first > 0.2  # it walked (or was flown) into the view
    checked = 0
    for t, vel, pts, _edge in frames:
        if t >= first + 0.3 and len(pts):
            np.testing.assert_allclose(vel, np.tile([0.0, -v_walk, 0.0], (len(vel), 1)), atol=0.2, err_msg=f"t={t:.3f}")
            checked += 1
    assert checked >= 20


def test_a_static_trunk_passed_close_by_is_never_moving() -> None:
    """Flying at 3 m/s past a trunk 0.8 m beside the path (its nearest points slide round it
    and up and down with the view): every constrained point stays static."""
    w = _world({"type": "cylinder", "north_m": 4.0, "east_m": 0.8, "radius_m": 0.3, "height_m": 6.0})
    frames = _track_through_the_pipeline(w, np.array([3.0, 0.0, -0.3]), 1.3, np.array([0.0, 0.0, -1.0]))
    assert sum(len(pts) for _t, _v, pts, _e in frames) > 100
    for t, vel, _pts, _e in frames:
        assert not vel.any(), f"t={t:.3f}"
