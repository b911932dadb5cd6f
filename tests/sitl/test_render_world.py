"""The renderer against analytic depths, and the worlds' ground-truth distances."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core.geometry import R_BODY_CAM_FORWARD, pixel_rays
from app.core.types import CameraIntrinsics
from sitl.render import Renderer
from sitl.world import WorldFile, build_world, load_world, shipped_worlds

INTR = CameraIntrinsics(320, 240, 307.0, 307.0, 159.5, 119.5)


def _world(*obstacles: dict) -> object:
    return build_world(WorldFile.model_validate({"obstacles": list(obstacles)}))


def test_wall_depth_is_its_distance_everywhere() -> None:
    w = _world({"type": "box", "north_m": 10.0, "east_m": 0.0, "down_m": -5.0, "size_m": [1.0, 100.0, 20.0]})
    view = Renderer(w, INTR).render(np.array([0.0, 0.0, -1.5]), R_BODY_CAM_FORWARD)
    # Front face at 9.5 m: the optical depth is constant, down to the rows where the ground
    # (1.5 m below) is nearer, ray angle atan((v - cy) / fy) >= atan(1.5 / 9.5).
    v_ground = math.ceil(119.5 + 307.0 * 1.5 / 9.5)
    np.testing.assert_allclose(view.depth_m[:v_ground], 9.5, rtol=1e-5)
    assert (view.object_id[:v_ground] == 1).all() and (view.object_id[v_ground + 1 :] == 0).all()


def test_ground_plane_depth_matches_the_analytic_ray() -> None:
    w = _world()
    o = np.array([0.0, 0.0, -2.0])
    view = Renderer(w, INTR).render(o, R_BODY_CAM_FORWARD)
    rays = pixel_rays(INTR, np.float64)
    v = 200  # a row below the horizon: ray down component = y / norm
    for u in (10, 160, 300):
        r = rays[v, u]
        t = 2.0 / r[1]  # the camera's y axis is body down = world down (level camera)
        assert view.depth_m[v, u] == pytest.approx(t * r[2], rel=1e-5)
        assert view.object_id[v, u] == 0
    assert np.isinf(view.depth_m[10, 160]) and view.object_id[10, 160] == -1  # sky


def test_cylinder_and_sphere_depths() -> None:
    w = _world(
        {"type": "cylinder", "north_m": 6.0, "east_m": 0.0, "radius_m": 0.5, "height_m": 10.0},
        {"type": "sphere", "north_m": 4.0, "east_m": 0.0, "down_m": -2.5, "radius_m": 0.3},
    )
    view = Renderer(w, INTR).render(np.array([0.0, 0.0, -1.5]), R_BODY_CAM_FORWARD)
    # Centre pixel (half a pixel off the axis): the pole's front surface at 5.5 m.
    assert view.depth_m[119, 159] == pytest.approx(5.5, abs=2e-3)
    assert view.object_id[119, 159] == 1
    # The sphere's centre is 1 m above the camera at 4 m: along that ray, its near surface.
    d = math.hypot(4.0, 1.0)
    v = round(119.5 - 307.0 * 1.0 / 4.0)
    assert view.object_id[v, 160] == 2
    ray_len = view.depth_m[v, 160] / pixel_rays(INTR, np.float64)[v, 160, 2]
    assert ray_len == pytest.approx(d - 0.3, abs=0.02)


def test_forest_renders_fast_enough_for_the_loop() -> None:
    """Not a timing assertion: the budget is measured by `rnav bench render`; this checks the output."""
    w = load_world("forest")
    view = Renderer(w, INTR).render(np.array([0.0, 0.0, -1.5]), R_BODY_CAM_FORWARD)
    assert view.rgb.shape == (240, 320, 3) and view.rgb.dtype == np.uint8
    assert (view.object_id > 0).mean() > 0.2  # trees fill a good part of the view


def test_distance_to_each_primitive() -> None:
    w = _world(
        {"type": "cylinder", "north_m": 0.0, "east_m": 0.0, "radius_m": 1.0, "height_m": 3.0},
        {"type": "box", "north_m": 10.0, "east_m": 0.0, "down_m": -1.0, "size_m": [2.0, 2.0, 2.0], "yaw_deg": 45},
        {"type": "sphere", "north_m": 0.0, "east_m": 20.0, "down_m": -5.0, "radius_m": 1.0},
    )
    assert w.distance(np.array([0.0, 3.0, -1.0])) == pytest.approx(2.0)  # beside the pole
    assert w.distance(np.array([0.0, 0.0, -5.0])) == pytest.approx(2.0)  # above it
    assert w.distance(np.array([0.0, 0.5, -1.0])) == pytest.approx(-0.5)  # inside
    assert w.distance(np.array([10.0 - math.sqrt(2) - 1.0, 0.0, -1.0])) == pytest.approx(1.0, abs=1e-9)  # a corner
    assert w.distance(np.array([0.0, 17.0, -5.0])) == pytest.approx(2.0)


def test_distances_of_many_points_match_one_by_one(rng: np.random.Generator) -> None:
    w = _world(
        {"type": "cylinder", "north_m": 0.0, "east_m": 0.0, "radius_m": 1.0, "height_m": 3.0},
        {"type": "box", "north_m": 10.0, "east_m": 0.0, "down_m": -1.0, "size_m": [2.0, 2.0, 2.0], "yaw_deg": 45},
        {"type": "sphere", "north_m": 0.0, "east_m": 20.0, "down_m": -5.0, "radius_m": 1.0},
    )
    P = rng.uniform([-5, -5, -8], [15, 25, 0], (500, 3))
    d = w.distances(P, chunk=64)
    assert d.shape == (500,)
    np.testing.assert_allclose(d, [w.distance(p) for p in P])
    assert w.distance(np.array([0.0, 3.0, -1.0])) == pytest.approx(2.0)
    assert np.isinf(_world().distances(P)).all()


def test_free_way_finds_the_gap_in_a_wall() -> None:
    """A wall across the path with a 2 m opening: a way with 0.5 m of clearance, none with 1.2 m;
    closed, no way at all (the margin keeps the search from going round the wall's ends)."""
    wall = [
        {"type": "box", "north_m": 5.0, "east_m": -5.0, "down_m": -2.0, "size_m": [0.2, 8.0, 4.0]},
        {"type": "box", "north_m": 5.0, "east_m": 5.0, "down_m": -2.0, "size_m": [0.2, 8.0, 4.0]},
    ]
    start, goal = np.array([0.0, 0.0, -1.5]), np.array([10.0, 0.0, -1.5])
    w = _world(*wall)
    assert w.free_way(start, goal, 0.5, margin_m=3.0)
    assert not w.free_way(start, goal, 1.2, margin_m=3.0)
    closed = _world(*wall, {"type": "box", "north_m": 5.0, "east_m": 0.0, "down_m": -2.0, "size_m": [0.2, 2.5, 4.0]})
    assert not closed.free_way(start, goal, 0.3, margin_m=3.0)


def test_forest_generator_is_seeded_and_keeps_gaps() -> None:
    a, b = load_world("forest"), load_world("forest")
    np.testing.assert_array_equal(a.cylinders, b.cylinders)
    c = load_world("forest", seed_override=99)
    assert not np.array_equal(a.cylinders, c.cylinders)
    cyl = a.cylinders
    for i in range(len(cyl)):
        for j in range(i):
            gap = math.hypot(cyl[i, 0] - cyl[j, 0], cyl[i, 1] - cyl[j, 1]) - cyl[i, 2] - cyl[j, 2]
            assert gap >= 1.2 - 1e-9


def test_shipped_worlds_load() -> None:
    names = shipped_worlds()
    assert {"forest", "poles", "soccer_goal", "indoor", "empty"} <= set(names)
    for n in names:
        load_world(n)


def test_free_way_starts_beside_a_trunk() -> None:
    """A vehicle stopped 0.3 m from a trunk (inside the clearance) can still back away."""
    w = _world({"type": "cylinder", "north_m": 5.0, "east_m": 0.0, "radius_m": 0.3, "height_m": 4.0})
    start = np.array([5.0, 0.6, -1.5])
    assert w.distance(start) < 0.5
    assert w.free_way(start, np.array([10.0, 0.0, -1.5]), 0.5, margin_m=3.0)
    assert not w.free_way(start, np.array([10.0, 0.0, -1.5]), 0.5, margin_m=3.0, start_radius_m=0.05)


def test_an_unshaded_render_has_the_same_depth_and_a_black_read_only_image() -> None:
    intr = CameraIntrinsics(320, 240, 307.0, 307.0, 159.5, 119.5)
    r = Renderer(load_world("indoor"), intr)
    p = np.array([1.0, 0.5, -1.5])
    shaded, plain = r.render(p, R_BODY_CAM_FORWARD), r.render(p, R_BODY_CAM_FORWARD, rgb=False)
    np.testing.assert_array_equal(plain.depth_m, shaded.depth_m)
    np.testing.assert_array_equal(plain.object_id, shaded.object_id)
    assert shaded.rgb.any() and not plain.rgb.any() and not plain.rgb.flags.writeable


def test_the_colour_image_is_shaded_only_where_its_pixels_are_read() -> None:
    """The simulated network reads the true depth: without a view the mock camera's frames
    are not shaded; a view, or a network that reads pixels, gets them shaded."""
    from app.compose import build
    from app.settings import load_settings
    from drivers.clock import Clock

    s = load_settings("sim")
    world = load_world("forest")
    assert not build(s, "sim", Clock(lockstep=True), world=world).sim.shade_rgb
    viewed = s.with_overrides({"viz": {"rerun": "out/x.rrd"}})
    assert build(viewed, "sim", Clock(lockstep=True), world=world).sim.shade_rgb

    class PixelNet:  # any other network reads the image
        name, device, sim_latency_s = "pixels", "cpu", 0.0

    assert build(s, "sim", Clock(lockstep=True), world=world, net=PixelNet()).sim.shade_rgb  # type: ignore[arg-type]
