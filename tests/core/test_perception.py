"""Perception steps against hand-computed cases."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from app.core.geometry import (
    R_BODY_CAM_FORWARD,
    cam_to_world,
    camera_extrinsics,
    euler_to_quat,
    pixel_rays,
    quat_to_rot,
    world_to_cam,
)
from app.core.perception.completion import CompletionConfig, DepthCompletion
from app.core.perception.pipeline import Perception, PerceptionConfig
from app.core.perception.ttc import RiskMemory, RiskSelector, SelectorConfig, min_pool, ttc_map
from app.core.types import CameraIntrinsics, RgbdFrame, RiskPoint, VehicleState
from app.settings import Settings

INTR = CameraIntrinsics(320, 240, 307.0, 307.0, 159.5, 119.5)
#: The core configurations have no defaults: rnav's settings give them (the cases change a few).
RNAV = Settings().perception_config()


def completion_cfg(**changes: object) -> CompletionConfig:
    """rnav's completion with ``changes``; the fit's cases feed relative depth drawn pixel by
    pixel (no image to filter), so the median filter is off unless a case turns it on."""
    return dataclasses.replace(RNAV.completion, **{"rel_median_px": 0, **changes})  # type: ignore[arg-type]


def selector_cfg(**changes: object) -> SelectorConfig:
    return dataclasses.replace(RNAV.selector, **changes)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- completion
def test_known_quadratic_relation_is_recovered_exactly(rng: np.random.Generator) -> None:
    rel = rng.uniform(0.2, 2.0, (60, 80)).astype(np.float32)
    true = 0.7 * rel**2 - 0.4 * rel + 1.3
    sensed = np.where(true < 2.2, true, 0.0).astype(np.float32)  # a range limit
    comp = DepthCompletion(
        completion_cfg(order=2, space="depth", ema_alpha=None, keep_sensed=False, depth_max_m=50.0, min_valid_px=50)
    )
    res = comp.complete(sensed, rel)
    np.testing.assert_allclose(res.coeffs, [1.3, -0.4, 0.7], atol=1e-6)
    np.testing.assert_allclose(res.depth_m, true, rtol=1e-5)


def test_affine_inverse_depth_is_exact_in_disparity_space(rng: np.random.Generator) -> None:
    depth = rng.uniform(0.5, 20.0, (60, 80)).astype(np.float32)
    rel = (2.0 / depth + 0.05).astype(np.float32)  # what a depth network gives, up to an affine map
    sensed = np.where(depth < 3.0, depth, 0.0).astype(np.float32)
    comp = DepthCompletion(
        completion_cfg(order=1, space="disparity", ema_alpha=None, keep_sensed=False, depth_max_m=50.0, min_valid_px=50)
    )
    res = comp.complete(sensed, rel)
    np.testing.assert_allclose(res.depth_m, depth, rtol=1e-4)


def test_beyond_the_far_limit_is_no_surface(rng: np.random.Generator) -> None:
    """What the fit puts past depth_max_m is inf (no risk points at the clamp: phantoms in open
    space), unless beyond_range is "clamp"; within range both agree."""
    depth = rng.uniform(0.5, 40.0, (60, 80)).astype(np.float32)
    rel = (2.0 / depth + 0.05).astype(np.float32)
    sensed = np.where(depth < 3.0, depth, 0.0).astype(np.float32)
    out = {}
    for mode in ("none", "clamp"):
        cfg = completion_cfg(order=1, ema_alpha=None, keep_sensed=False, min_valid_px=50, beyond_range=mode)
        out[mode] = DepthCompletion(cfg).complete(sensed, rel).depth_m
    far = depth >= 20.0 * 1.001
    assert far.sum() > 100
    assert np.isinf(out["none"][far]).all()
    np.testing.assert_allclose(out["clamp"][far], 20.0)
    near = depth < 19.9
    np.testing.assert_allclose(out["none"][near], depth[near], rtol=1e-4)
    np.testing.assert_array_equal(out["none"][near], out["clamp"][near])


def test_the_completion_reaches_only_so_far_past_its_fit(rng: np.random.Generator) -> None:
    """With a narrow band sensed (the ground 2.5-3 m away, all an open field shows) the fit is
    trusted ``max_extrapolation`` widths of its disparity band past it: nearer, the completed
    depth is the fit's; farther, no surface (or a wall at that reach with beyond_range clamp);
    without the bound, the fit up to depth_max_m. A wide band reaches depth_max_m."""
    depth = rng.uniform(2.5, 40.0, (60, 80)).astype(np.float32)
    rel = (2.0 / depth + 0.05).astype(np.float32)
    sensed = np.where(depth < 3.0, depth, 0.0).astype(np.float32)
    base = completion_cfg(order=1, ema_alpha=None, keep_sensed=False, min_valid_px=50, max_extrapolation=3.0)
    res = DepthCompletion(base).complete(sensed, rel)
    lo, hi = np.percentile(1.0 / sensed[sensed > 0].astype(np.float64), (5.0, 95.0))
    reach = 1.0 / (lo - 3.0 * (hi - lo))
    assert 5.0 < reach < 9.0
    assert res.diagnostics["trusted_depth_m"] == pytest.approx(reach, rel=1e-6)
    near, far = depth < 0.999 * reach, depth > 1.001 * reach
    assert near.sum() > 100 and far.sum() > 1000
    np.testing.assert_allclose(res.depth_m[near], depth[near], rtol=1e-4)
    assert np.isinf(res.depth_m[far]).all()
    clamp = DepthCompletion(dataclasses.replace(base, beyond_range="clamp")).complete(sensed, rel)
    np.testing.assert_allclose(clamp.depth_m[far], reach, rtol=1e-5)
    unbounded = DepthCompletion(dataclasses.replace(base, max_extrapolation=None)).complete(sensed, rel)
    within = depth < 19.9
    np.testing.assert_allclose(unbounded.depth_m[within], depth[within], rtol=1e-4)
    assert unbounded.diagnostics["trusted_depth_m"] == base.depth_max_m
    wide_depth = rng.uniform(0.5, 40.0, (60, 80)).astype(np.float32)
    wide = np.where(wide_depth < 3.0, wide_depth, 0.0).astype(np.float32)
    res = DepthCompletion(base).complete(wide, (2.0 / wide_depth + 0.05).astype(np.float32))
    assert res.diagnostics["trusted_depth_m"] == base.depth_max_m


def test_masked_pixels_do_not_influence_the_fit(rng: np.random.Generator) -> None:
    rel = rng.uniform(0.2, 2.0, (60, 80)).astype(np.float32)
    true = (1.5 * rel + 0.5).astype(np.float32)
    sensed = true.copy()
    sensed[::2] = 0.0  # invalid rows
    cfg = completion_cfg(order=1, space="depth", ema_alpha=None, keep_sensed=False, depth_max_m=50.0)
    a = DepthCompletion(cfg).complete(sensed, rel)
    rel2 = rel.copy()
    rel2[::2] = 1e3  # garbage where the sensor had nothing
    b = DepthCompletion(cfg).complete(sensed, rel2)
    np.testing.assert_allclose(a.coeffs, b.coeffs, atol=1e-9)
    np.testing.assert_allclose(a.coeffs, [0.5, 1.5], atol=1e-6)


def test_too_few_valid_pixels_keep_the_previous_fit(rng: np.random.Generator) -> None:
    cfg = completion_cfg(order=1, space="depth", ema_alpha=None, min_valid_px=300, depth_max_m=50.0)
    comp = DepthCompletion(cfg)
    rel = rng.uniform(0.2, 2.0, (60, 80)).astype(np.float32)
    first = comp.complete((2.0 * rel + 1).astype(np.float32), rel)
    assert first.status == "ok"
    sparse = np.zeros_like(rel)
    sparse[0, :10] = 5.0
    second = comp.complete(sparse, rel)
    assert second.status == "previous"
    assert "fallback" in second.diagnostics
    np.testing.assert_allclose(second.coeffs, first.coeffs)
    none = DepthCompletion(cfg).complete(sparse, rel)
    assert none.status == "none" and none.coeffs is None
    assert np.isinf(none.depth_m[5, 5]) and none.depth_m[0, 0] == 5.0


def test_ema_smooths_the_coefficients(rng: np.random.Generator) -> None:
    comp = DepthCompletion(completion_cfg(order=1, space="depth", ema_alpha=0.25, depth_max_m=50.0))
    rel = rng.uniform(0.2, 2.0, (60, 80)).astype(np.float32)
    comp.complete((1.0 * rel + 1).astype(np.float32), rel)
    res = comp.complete((3.0 * rel + 1).astype(np.float32), rel)
    np.testing.assert_allclose(res.coeffs, [1.0, 0.25 * 3 + 0.75 * 1], atol=1e-6)


@pytest.mark.parametrize("robust", ["irls", "ransac"])
def test_robust_fits_ignore_outliers(robust: str, rng: np.random.Generator) -> None:
    rel = rng.uniform(0.2, 2.0, (60, 80)).astype(np.float32)
    sensed = (2.0 * rel + 1.0).astype(np.float32)
    bad = rng.random(rel.shape) < 0.15
    sensed[bad] = rng.uniform(5, 10, bad.sum())
    plain = DepthCompletion(completion_cfg(order=1, space="depth", ema_alpha=None, depth_max_m=50.0)).complete(
        sensed, rel
    )
    rob = DepthCompletion(
        completion_cfg(
            order=1,
            space="depth",
            ema_alpha=None,
            robust=robust,  # type: ignore[arg-type]
            depth_max_m=50.0,
        )
    ).complete(sensed, rel)
    assert np.abs(rob.coeffs - [1.0, 2.0]).max() < 0.1
    assert np.abs(plain.coeffs - [1.0, 2.0]).max() > np.abs(rob.coeffs - [1.0, 2.0]).max()


def _ramp_scene(rng: np.random.Generator, noise: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(true depth, sensed depth, network output) (120, 160): a floor-like ramp from 1.2 m
    (bottom row) to 9 m (top), sensed within 3 m; the network's inverse depth with white
    noise of ``noise`` (relative) on each pixel, as the simulated network has."""
    rows = np.linspace(9.0, 1.2, 120, dtype=np.float32)
    depth = np.repeat(rows[:, None], 160, axis=1)
    sensed = np.where(depth < 3.0, depth, 0.0).astype(np.float32)
    rel = (2.0 / depth * (1.0 + noise * rng.standard_normal(depth.shape)) + 0.05).astype(np.float32)
    return depth, sensed, rel


def test_the_median_filter_takes_the_noise_out_of_the_far_fields_minimum(rng: np.random.Generator) -> None:
    """The pooled minimum of the completed depth picks the noise's low tail, and the
    extrapolation magnifies it: 1 % noise on the network's output puts the minimum of each
    17 px cell of the far field (5-9 m, unsensed) 3-4 % too near (in the median cell). A 3 px
    median before the fit and the completion takes most of that out (and leaves a clean map as it is)."""
    depth, sensed, rel = _ramp_scene(rng, 0.01)
    rows = np.flatnonzero(depth[:, 0] > 5.0)
    rows = rows[: len(rows) // 17 * 17]  # whole 17 px cells of the far field
    worst = {}
    for k in (0, 3):
        cfg = completion_cfg(order=1, ema_alpha=None, keep_sensed=False, min_valid_px=50, rel_median_px=k)
        out = DepthCompletion(cfg).complete(sensed, rel).depth_m
        ratio = (out / depth)[rows, :153].reshape(-1, 17, 9, 17)
        worst[k] = float(np.median(ratio.min(axis=(1, 3))))
    assert worst[0] < 0.975  # measured 0.965
    assert worst[3] > 0.985 and (1.0 - worst[3]) < 0.4 * (1.0 - worst[0])  # 0.992
    depth, sensed, clean = _ramp_scene(rng, 0.0)
    cfg = completion_cfg(order=1, ema_alpha=None, keep_sensed=False, min_valid_px=50, rel_median_px=3)
    out = DepthCompletion(cfg).complete(sensed, clean).depth_m
    np.testing.assert_allclose(out[1:-1], depth[1:-1], rtol=1e-3)


def test_the_median_filter_keeps_a_trunks_edges() -> None:
    """A trunk 4 m away against a background 12 m away: the filtered completion has each side's
    depth and nothing between them (a mean would blur the edge into phantoms beside the trunk)."""
    depth = np.full((60, 80), 12.0, dtype=np.float32)
    depth[:, 30:41] = 4.0
    depth[45:] = np.linspace(2.0, 1.0, 15, dtype=np.float32)[:, None]  # something sensed to fit on
    sensed = np.where(depth < 3.0, depth, 0.0).astype(np.float32)
    rel = (2.0 / depth + 0.05).astype(np.float32)
    for k in (3, 5):
        cfg = completion_cfg(order=1, ema_alpha=None, keep_sensed=False, min_valid_px=50, rel_median_px=k)
        out = DepthCompletion(cfg).complete(sensed, rel).depth_m[:40]
        assert np.isclose(out, 4.0, rtol=1e-3).sum() >= 40 * 11 - 4 * k
        between = (out > 4.0 * 1.05) & (out < 12.0 * 0.95)
        assert not between.any()


def test_the_median_filter_leaves_unknown_pixels_unknown() -> None:
    """Non-finite network pixels stay non-finite and never pull a neighbour nearer."""
    from app.core.perception.completion import denoise_relative

    rel = np.full((20, 20), 0.5, dtype=np.float32)
    rel[10, 10] = np.nan
    rel[5, 5] = np.inf
    out = denoise_relative(rel, 3)
    assert np.isnan(out[10, 10]) and np.isnan(out[5, 5])
    finite = np.isfinite(out)
    assert finite.sum() == 398 and (out[finite] <= 0.5).all()
    assert denoise_relative(rel, 0) is rel


# ----------------------------------------------------------------------------- TTC, pooling
def test_fronto_parallel_wall_ttc_is_depth_over_closing_speed() -> None:
    rays = pixel_rays(INTR)
    depth = np.full((240, 320), 5.0, dtype=np.float32)
    v = np.array([0.3, -0.2, 2.0])
    ttc = ttc_map(depth, rays, v, 0.1)
    expected = 5.0 / (rays @ v)
    np.testing.assert_allclose(ttc, expected, rtol=1e-5)
    assert ttc[120, 160] == pytest.approx(5.0 / 2.0, rel=1e-3)


def test_receding_and_slow_pixels_are_not_threats() -> None:
    rays = pixel_rays(INTR)
    depth = np.full((240, 320), 5.0, dtype=np.float32)
    assert np.isinf(ttc_map(depth, rays, np.array([0.0, 0.0, -2.0]), 0.1)).all()
    assert np.isinf(ttc_map(depth, rays, np.array([0.0, 0.0, 0.05]), 0.1)).all()
    sideways = ttc_map(depth, rays, np.array([2.0, 0.0, 0.0]), 0.1)
    assert np.isfinite(sideways[:, 200:]).all() and np.isinf(sideways[:, :150]).all()


def test_a_hovering_vehicle_still_sees_what_is_ahead() -> None:
    """Below min_speed the selector takes the vehicle to creep along the optical axis: a
    pole 1 m in front of a hovering vehicle stays a risk point (TTC = depth / min_speed)."""
    cfg = selector_cfg(max_points=5, footprint_margin_m=0.3, min_speed_m_s=0.2, ground_ignore_m=None)
    sel = RiskSelector(INTR, camera_extrinsics(), cfg)
    depth = np.full((240, 320), 0.0, dtype=np.float32)  # nothing in range ...
    depth[:, 150:170] = 1.0  # ... but a pole straight ahead at 1 m
    for v in (np.zeros(3), np.array([0.0, 0.05, -0.1])):  # at rest, or drifting back slowly
        pts, _ = sel.select(depth, v, np.eye(3), np.zeros(3))
        assert pts and all(150 <= p.pixel_uv[0] < 170 for p in pts)
        assert min(p.ttc_s for p in pts) == pytest.approx(1.0 / 0.2, rel=0.02)
    # Moving at speed, the real velocity counts: backing away, nothing approaches.
    pts, _ = sel.select(depth, np.array([0.0, 0.0, -1.0]), np.eye(3), np.zeros(3))
    assert pts == []


def test_min_pool_keeps_partial_border_cells() -> None:
    t = np.full((20, 30), 9.0, dtype=np.float32)
    t[19, 29] = 1.0  # bottom-right pixel, in a partial cell
    t[3, 4] = 2.0
    tmin, us, vs = min_pool(t, 17)
    assert tmin.shape == (2, 2)
    assert tmin[1, 1] == 1.0 and (us[1, 1], vs[1, 1]) == (29, 19)
    assert tmin[0, 0] == 2.0 and (us[0, 0], vs[0, 0]) == (4, 3)


def test_a_point_is_at_the_edge_only_where_its_surface_reaches_the_border() -> None:
    """A post 2 m ahead in the right border's pooling cell, the background 10 m behind it: cut
    off (its centroid would slide as more comes in) only when it reaches the last column;
    ending 6 px inside it, it is wholly in view."""
    sel = RiskSelector(INTR, camera_extrinsics(), selector_cfg(max_points=50, border_extension_m=(0.0, 0.0)))
    P = sel.cfg.pool_size_px
    for last, cut in ((INTR.width - 1, True), (INTR.width - 7, False)):
        depth = np.full((240, 320), 10.0, dtype=np.float32)
        depth[60:180, last - 20 : last + 1] = 2.0
        pts, _ = sel.select(depth, np.array([0.0, 0.0, 2.0]), np.eye(3), np.zeros(3))
        border = [p for p in pts if p.pixel_uv[0] >= INTR.width - P and p.depth_m < 3.0]
        assert border and all(p.at_edge == cut for p in border), (last, [(p.pixel_uv, p.at_edge) for p in border])


def test_size_filter_keeps_only_the_footprint() -> None:
    extr = camera_extrinsics()
    sel = RiskSelector(
        INTR,
        extr,
        selector_cfg(
            max_points=50,
            size_m=(0.4, 0.4),
            footprint_margin_m=0.0,
            footprint_center="principal_point",
            ground_ignore_m=None,
        ),
    )
    depth = np.full((240, 320), 4.0, dtype=np.float32)
    pts, _ = sel.select(depth, np.array([0.0, 0.0, 2.0]), np.eye(3), np.zeros(3))
    half = 0.2 * 307.0 / 4.0  # Qx fx / (2 D) = 15.35 px
    risk = [p for p in pts if not p.watch]
    assert risk
    for p in risk:
        assert abs(p.pixel_uv[0] - 159.5) <= half and abs(p.pixel_uv[1] - 119.5) <= half
    # Watched for the tracker: one point per pooling column (19 of 17 px), the footprint's
    # columns too (an object's whole profile), in the slab the vehicle flies through (its
    # height and 0.5 m more each way).
    watch = [p for p in pts if p.watch]
    cols = [p.pixel_uv[0] // 17 for p in watch]
    assert len(cols) == len(set(cols)) == 19
    slab = (0.2 + 0.5) * 307.0 / 4.0
    assert all(abs(p.pixel_uv[1] - 119.5) <= slab for p in watch)
    assert any(abs(p.pixel_uv[0] - 159.5) <= half for p in watch)
    # Without watch_completed only what the sensor measured is watched: the completion's far
    # field beside the path (the right half here) is not; a footprint point keeps its measured
    # flag either way.
    measured = np.ones(depth.shape, dtype=bool)
    measured[:, 160:] = False
    sel_m = RiskSelector(INTR, extr, dataclasses.replace(sel.cfg, watch_completed=False))
    pts_m, _ = sel_m.select(depth, np.array([0.0, 0.0, 2.0]), np.eye(3), np.zeros(3), measured)
    watch_m = [p for p in pts_m if p.watch]
    assert watch_m and all(p.pixel_uv[0] < 160 and p.sensed for p in watch_m)
    assert {p.pixel_uv for p in watch_m} == {p.pixel_uv for p in watch if p.pixel_uv[0] < 160}
    risk_m = [p for p in pts_m if not p.watch]
    assert [p.pixel_uv for p in risk_m] == [p.pixel_uv for p in risk]
    assert all(p.sensed == (p.pixel_uv[0] < 160) for p in risk_m) and not all(p.sensed for p in risk_m)
    # With it (the default), the completed half is watched as well, flagged as not sensed.
    pts_c, _ = sel.select(depth, np.array([0.0, 0.0, 2.0]), np.eye(3), np.zeros(3), measured)
    watch_c = [p for p in pts_c if p.watch]
    assert {p.pixel_uv for p in watch_c} == {p.pixel_uv for p in watch}
    assert all(p.sensed == (p.pixel_uv[0] < 160) for p in watch_c)
    # Without watching (track_motion off), only the footprint.
    sel0 = RiskSelector(INTR, extr, dataclasses.replace(sel.cfg, watch_points=0))
    assert [p.pixel_uv for p in sel0.select(depth, np.array([0.0, 0.0, 2.0]), np.eye(3), np.zeros(3))[0]] == [
        p.pixel_uv for p in risk
    ]


def test_a_surface_cut_by_the_image_border_is_continued_past_it() -> None:
    """Close to a wall the camera sees +-0.39 m of it at 1 m (half its 42 deg vertical field):
    for a vehicle climbing at it, the wall it will meet is above what it sees. A measured
    surface in the border pooling cells is continued ``border_extension_m`` (top and bottom,
    left and right) past the border at the same optical depth, as inferred points (not
    sensed), and ranks first when the vehicle moves that way; nothing is continued where the
    border cells measured nothing."""
    cfg = selector_cfg(max_points=10, ground_ignore_m=None, watch_points=0, border_extension_m=(1.0, 0.0))
    sel = RiskSelector(INTR, camera_extrinsics(), cfg)
    wall = np.full((240, 320), 1.0, dtype=np.float32)
    climbing = np.array([0.0, -1.0, 1.0])  # camera frame: forward and up at 45 deg
    top = 119.5 / 307.0  # the top border's height above the axis at 1 m
    blind = RiskSelector(INTR, camera_extrinsics(), dataclasses.replace(cfg, border_extension_m=(0.0, 0.0)))
    seen = blind.select(wall, climbing, np.eye(3), np.zeros(3))[0]
    assert seen and min(p.p_world_m[2] for p in seen) >= -top - 1e-9  # level camera: NED down = camera y
    pts, _ = sel.select(wall, climbing, np.eye(3), np.zeros(3))
    assert pts and all(p.inferred and not p.sensed for p in pts)
    for p in pts:
        np.testing.assert_allclose(p.p_world_m[0], 1.0)  # on the wall's plane
        assert -(top + 1.0) - 0.01 <= p.p_world_m[2] <= -(top + 1.0) + 17 / 307.0
    # Flying level at it, the measured wall ahead ranks first; the continuations are there too
    # (the footprint at 1 m reaches past both borders), below and above.
    every = RiskSelector(INTR, camera_extrinsics(), dataclasses.replace(cfg, max_points=1000))
    level, _ = every.select(wall, np.array([0.0, 0.0, 1.0]), np.eye(3), np.zeros(3))
    assert level[0].sensed and not level[0].inferred
    assert {p.p_world_m[2] < 0 for p in level if p.inferred} == {True, False}
    # Where the border rows measured nothing (the completion's extrapolation), nothing is inferred.
    measured = np.ones(wall.shape, dtype=bool)
    measured[:17] = measured[-17:] = False
    assert not any(p.inferred for p in sel.select(wall, climbing, np.eye(3), np.zeros(3), measured)[0])
    # A pole crossing the whole image at 1 m is continued in its own columns only.
    pole = np.zeros_like(wall)
    pole[:, 150:170] = 1.0
    got = [p for p in every.select(pole, np.array([0.0, 0.0, 1.0]), np.eye(3), np.zeros(3))[0] if p.inferred]
    assert got and all(150 <= p.pixel_uv[0] < 170 for p in got)
    # Left and right alike: sliding sideways along the wall, the continuation past the side
    # border ranks first (east = camera x at a level camera looking north).
    side = RiskSelector(INTR, camera_extrinsics(), dataclasses.replace(cfg, border_extension_m=(0.0, 0.5)))
    sliding, _ = side.select(wall, np.array([1.0, 0.0, 0.3]), np.eye(3), np.zeros(3))
    right = 159.5 / 307.0  # the right border's offset at 1 m
    assert sliding and all(p.inferred for p in sliding)
    assert all(right - 17 / 307.0 + 0.5 - 0.01 <= p.p_world_m[1] <= right + 0.5 + 0.01 for p in sliding)


def test_velocity_centred_footprint_follows_the_velocity() -> None:
    extr = camera_extrinsics()
    cfg = selector_cfg(
        max_points=50, size_m=(0.4, 0.4), footprint_margin_m=0.0, footprint_center="velocity", ground_ignore_m=None
    )
    sel = RiskSelector(INTR, extr, cfg)
    v_cam = np.array([1.0, 0.0, 2.0])  # 26.6 deg to the right
    uc, vc = sel.footprint_center(v_cam)
    assert uc == pytest.approx(159.5 + 307.0 * 0.5) and vc == pytest.approx(119.5)


def test_back_projection_with_extrinsics_and_attitude(rng: np.random.Generator) -> None:
    extr = camera_extrinsics(pitch_up_deg=12.0, t_body_cam_m=np.array([0.1, 0.02, -0.05]))
    R_wb = quat_to_rot(euler_to_quat(0.1, -0.2, 1.0))
    p_w = np.array([3.0, -2.0, -1.5])
    s_cam = rng.normal(size=(10, 3)) + np.array([0.0, 0.0, 5.0])
    s_w = cam_to_world(s_cam, extr, R_wb, p_w)
    np.testing.assert_allclose(world_to_cam(s_w, extr, R_wb, p_w), s_cam, atol=1e-12)
    # A point straight ahead of a level, untilted camera is ahead of the vehicle along body x.
    s = cam_to_world(np.array([[0.0, 0.0, 2.0]]), camera_extrinsics(), np.eye(3), np.zeros(3))
    np.testing.assert_allclose(s, [[2.0, 0.0, 0.0]])
    np.testing.assert_allclose(R_BODY_CAM_FORWARD @ [0, 0, 1], [1, 0, 0])


def test_selected_points_lie_on_the_pole(sim_settings) -> None:
    """A rendered pole 5 m ahead: every risk point is on its surface, lowest TTC first."""
    from sitl.render import Renderer
    from sitl.world import WorldFile, build_world

    world = build_world(
        WorldFile.model_validate(
            {"obstacles": [{"type": "cylinder", "north_m": 5.0, "east_m": 0.1, "radius_m": 0.25, "height_m": 5.0}]}
        )
    )
    extr = camera_extrinsics()
    state = VehicleState(
        0.0, np.array([0.0, 0.0, -1.5]), np.array([3.0, 0.0, 0.0]), np.array([1.0, 0, 0, 0]), np.zeros(3)
    )
    view = Renderer(world, INTR).render(state.p_world_m, R_BODY_CAM_FORWARD)
    frame = RgbdFrame(0.0, 1, view.rgb, np.where(np.isfinite(view.depth_m), view.depth_m, 0).astype(np.float32), INTR)
    perc = Perception(
        INTR,
        extr,
        PerceptionConfig(
            selector_cfg(max_points=10, footprint_margin_m=0.3, ground_ignore_m=None),
            completion_cfg(order=2, ema_alpha=None),
            raw_depth_max_m=20.0,
            motion_evidence=None,
        ),
    )
    res, _ = perc.process(frame, state, None)
    assert len(res.points) == 10
    ttcs = [p.ttc_s for p in res.points]
    assert ttcs == sorted(ttcs)
    for p in res.points:
        r = math.hypot(p.p_world_m[0] - 5.0, p.p_world_m[1] - 0.1)
        assert r == pytest.approx(0.25, abs=0.02)
    assert res.min_ttc_s == pytest.approx((5.0 - 0.25) / 3.0, rel=0.05)
    assert all(p.sensed for p in res.points)  # measured within raw_depth_max_m
    # The sensor trusted to 3 m only: the pole at 4.75 m comes from the completion (a perfect
    # network here), so its points are not sensed ones.
    perc3 = Perception(INTR, extr, dataclasses.replace(perc.cfg, raw_depth_max_m=3.0))
    rel = np.where(np.isfinite(view.depth_m), 1.0 / view.depth_m, 0.0).astype(np.float32)
    res3, _ = perc3.process(frame, state, rel)
    assert res3.source == "completed" and res3.points and not any(p.sensed for p in res3.points)


def test_risk_memory_keeps_the_pole_beside_the_vehicle() -> None:
    mem = RiskMemory(memory_s=1.0, max_points=2, r_safe_m=0.5)
    ahead = RiskPoint(np.array([5.0, 0.0, -1.5]), 1.5, (160, 120), 5.0)
    beside = RiskPoint(np.array([0.0, 0.7, -1.5]), math.inf, (300, 120), 0.1)
    far = RiskPoint(np.array([9.0, 3.0, -1.5]), 3.0, (200, 120), 9.0)
    mem.add(0.0, [ahead, beside, far])
    pts, vel, ttc = mem.current(0.1, np.array([0.0, 0.0, -1.5]), np.array([3.0, 0.0, 0.0]))
    assert not vel.any()  # no trackers: every point static
    assert len(pts) == 2
    assert any(np.allclose(p, beside.p_world_m) for p in pts)  # 0.2 m from the margin, not approaching
    assert ttc == pytest.approx(5.0 / 3.0)
    assert len(mem.current(1.5, np.zeros(3), np.zeros(3))[0]) == 0  # forgotten after memory_s


def test_risk_memory_keeps_what_is_near_the_vehicle_past_its_age() -> None:
    """Hovering beside a pole (out of the camera's view): its points are not forgotten while
    the vehicle is within keep_near_m of them, and are once it has moved away."""
    mem = RiskMemory(memory_s=1.0, max_points=5, r_safe_m=0.5, keep_near_m=1.5)
    pole = RiskPoint(np.array([0.0, 0.7, -1.5]), 1.0, (300, 120), 1.0)
    far = RiskPoint(np.array([6.0, 0.0, -1.5]), 2.0, (160, 120), 6.0)
    mem.add(0.0, [pole, far])
    here = np.array([0.0, 0.0, -1.5])
    pts, _, _ = mem.current(30.0, here, np.zeros(3))
    assert len(pts) == 1 and np.allclose(pts[0], pole.p_world_m)  # the far one aged out
    assert len(mem.current(31.0, here + np.array([3.0, 0, 0]), np.zeros(3))[0]) == 0  # moved on: gone
    assert len(mem) == 0


def test_risk_memory_counts_the_frames_that_saw_a_place() -> None:
    """frames_seeing: frames of the last memory_s with a point within the radius, whichever
    loop added them and in whatever order (the completed loop's frames arrive older)."""
    mem = RiskMemory(memory_s=1.0, max_points=5, r_safe_m=0.5)
    q = np.array([10.0, 0.0, -1.5])
    near = RiskPoint(q + np.array([0.2, 0.0, 0.0]), 1.0, (160, 120), 3.0)
    away = RiskPoint(q + np.array([0.0, 2.0, 0.0]), 1.0, (300, 120), 3.0)
    mem.add(0.0, [near])
    mem.add(0.1, [away])
    mem.add(0.05, [near, away])  # a completed frame, older than the last raw one
    mem.add(0.2, [])
    assert mem.frames_seeing(q, 0.5, 0.2) == 2
    assert mem.frames_seeing(q, 0.1, 0.2) == 0
    assert mem.frames_seeing(q, 0.5, 1.02) == 1  # the frame of t = 0 is older than memory_s
    mem.add(1.2, [away])  # pruned as time goes on
    assert mem.frames_seeing(q, 0.5, 1.2) == 0
    mem.clear()
    assert mem.frames_seeing(q + np.array([0.0, 2.0, 0.0]), 0.5, 1.2) == 0


def test_kernels_match_the_array_formulation(rng: np.random.Generator) -> None:
    from app.core.perception.kernels import ttc_pool

    rays = pixel_rays(INTR)
    depth = rng.uniform(0.5, 12.0, (240, 320)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    v = np.array([0.4, -0.3, 2.5])
    ref = ttc_map(depth, rays, v, 0.1)
    out = np.empty_like(ref)
    ct = np.empty((15, 19), np.float32)
    cu = np.empty((15, 19), np.int64)
    cv = np.empty((15, 19), np.int64)
    ttc_pool(depth, np.ascontiguousarray(np.moveaxis(rays, -1, 0)), *v, 17, out, ct, cu, cv)
    np.testing.assert_array_equal(out, ref)  # same float32 operations in the same order
    tmin, us, vs = min_pool(ref, 17)
    np.testing.assert_array_equal(ct, tmin)
    np.testing.assert_array_equal(cu, us)
    np.testing.assert_array_equal(cv, vs)


def test_the_measured_depth_kernel_is_the_numpy_masks(rng: np.random.Generator) -> None:
    from app.core.perception.kernels import measured_depth

    depth = rng.uniform(0.0, 6.0, (240, 320)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0.0
    depth[rng.random(depth.shape) < 0.05] = np.float32(3.0)  # on the trusted range's limit
    for max_m in (3.0, 2.9999999, 0.1):
        measured, raw = np.empty(depth.shape, bool), np.empty_like(depth)
        n = measured_depth(depth, np.float32(max_m), measured, raw)
        want = (depth > 0.0) & (depth <= max_m)
        np.testing.assert_array_equal(measured, want)
        np.testing.assert_array_equal(raw, np.where(want, depth, np.float32(np.inf)).astype(np.float32))
        assert n == int(want.sum())


def test_frames_seeing_counts_frames_added_out_of_order() -> None:
    """Both perception loops add, the completed one's frames older: the evidence is counted
    and pruned by the frames' times, whatever the order they came in."""
    mem = RiskMemory(memory_s=1.0, max_points=5)
    q = np.array([5.0, 0.0, -1.5])
    times = [0.0, 0.3, 0.1, 0.6, 0.45, 1.05, 0.9, 1.5, 1.35]
    for t in times:
        mem.add(t, [RiskPoint(q + np.array([0.0, 0.01 * t, 0.0]), 1.0, (0, 0), 5.0)])
    newest = max(times)
    kept = [t for t in times if t >= newest - 1.0]
    for t_ask in (0.9, 1.2, 1.5, 2.0):
        want = sum(1 for t in kept if t_ask - 1.0 <= t <= t_ask)
        assert mem.frames_seeing(q, 0.3, t_ask) == want


def test_broken_network_output_falls_back_to_sensed_depth(rng: np.random.Generator) -> None:
    comp = DepthCompletion(completion_cfg(order=1, space="disparity", ema_alpha=None))
    sensed = rng.uniform(0.5, 3.0, (60, 80)).astype(np.float32)
    rel = np.full((60, 80), np.nan, dtype=np.float32)
    res = comp.complete(sensed, rel)
    assert res.status == "none" and "non-finite" in str(res.diagnostics["fallback"])
    np.testing.assert_array_equal(res.depth_m, sensed)


@pytest.mark.parametrize("space", ["depth", "disparity"])
@pytest.mark.parametrize("order", [1, 2, 3])
def test_compiled_fit_and_completion_match_numpy(space: str, order: int, rng: np.random.Generator) -> None:
    from app.core.perception.completion import _fit_poly

    comp = DepthCompletion(completion_cfg(order=order, space=space, ema_alpha=None, min_valid_px=50))  # type: ignore[arg-type]
    rel = rng.uniform(0.1, 1.0, (48, 64)).astype(np.float32)
    sensed = rng.uniform(0.5, 8.0, (48, 64)).astype(np.float32)
    sensed[rng.random(sensed.shape) < 0.5] = 0.0
    res = comp.complete(sensed, rel)
    valid = sensed > 0
    x, y = rel[valid].astype(np.float64), sensed[valid].astype(np.float64)
    ref, _ = _fit_poly(x, 1.0 / y if space == "disparity" else y, order)
    np.testing.assert_allclose(res.coeffs, ref, rtol=1e-6, atol=1e-9)
    # Where the sensor did not measure: the polynomial, inverted in disparity space, clamped
    # below; at or beyond the far limit no surface (inf), not one at the limit.
    p = np.polyval(ref[::-1], rel.astype(np.float64))
    with np.errstate(divide="ignore"):
        d = np.where(p > 1 / 20.0, 1.0 / p, 20.0) if space == "disparity" else p
    d = np.clip(d, 0.1, 20.0)
    d[d >= 20.0] = np.inf
    np.testing.assert_allclose(res.depth_m[~valid], d[~valid], rtol=1e-5)
    np.testing.assert_array_equal(res.depth_m[valid], sensed[valid])
