"""Velocities of risk points (#19): the fit, the clusters, the free-space test, the tracker's
gates, the memory moving points along their velocities, and the moving-point barrier in the
NMPC and the CBF-QP filter."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core.control.baselines import CbfQpFilter
from app.core.control.nmpc import Nmpc, NmpcReference
from app.core.geometry import R_BODY_CAM_FORWARD
from app.core.perception.tracks import FreeSpaceEvidence, PointTracker, clusters, fit_velocity
from app.core.perception.ttc import RiskMemory
from app.core.types import CameraExtrinsics, CameraIntrinsics, RiskPoint

INTR = CameraIntrinsics(320, 240, 307.0, 307.0, 159.5, 119.5)
EXTR = CameraExtrinsics(R_BODY_CAM_FORWARD, np.zeros(3))
LEVEL = np.eye(3)


def test_fit_velocity_recovers_a_line_and_its_uncertainty_grows_with_noise(rng: np.random.Generator) -> None:
    ts = np.arange(0.0, 0.3, 1 / 60)
    cs = np.outer(ts, [1.0, -2.0]) + np.array([3.0, 4.0])
    v, sigma = fit_velocity(ts, cs)
    np.testing.assert_allclose(v, [1.0, -2.0], atol=1e-9)
    assert sigma < 1e-9
    _, s_noisy = fit_velocity(ts, cs + rng.normal(0, 0.05, cs.shape))
    assert 0.05 < s_noisy < 1.0
    assert fit_velocity(ts[:2], cs[:2])[1] == math.inf


def test_clusters_link_points_closer_than_the_link() -> None:
    pts = np.array([[0, 0, 0], [0.5, 0, 0], [1.0, 0, 0], [5, 0, 0], [5.2, 0, 0], [9, 9, 9]], dtype=float)
    labels = clusters(pts, 0.6)
    assert labels[0] == labels[1] == labels[2]  # a chain
    assert labels[3] == labels[4] != labels[0]
    assert len(set(labels.tolist())) == 3


def _frame_points(c: np.ndarray, n: int = 6) -> np.ndarray:
    """n points on the near side of a 0.3 m object centred at ``c`` (3,)."""
    ang = np.linspace(-0.6, 0.6, n)
    return c + np.stack([-0.3 * np.cos(ang), 0.3 * np.sin(ang), np.linspace(-0.2, 0.2, n)], axis=1)


def test_a_tracked_object_moves_only_with_free_space_evidence() -> None:
    """The same centroids at 1.2 m/s: with points that came into free space the track is
    moving at that velocity (horizontal); with none (a surface the view slides along) static."""
    for evidence, moving in ((1, True), (0, False), (-1, False)):
        tr = PointTracker()
        for k in range(20):
            t = k / 60
            pts = _frame_points(np.array([5.0, 1.0 - 1.2 * t, -1.5 + 0.5 * t]))
            ids = tr.update(t, pts, np.full(len(pts), evidence))
        v = tr.velocity(int(ids[0]))
        if moving:
            np.testing.assert_allclose(v, [0.0, -1.2, 0.0], atol=0.02)  # vertical: not estimated
        else:
            assert not v.any()


def test_tracks_stay_apart_and_edge_frames_are_not_fitted() -> None:
    """Two objects, one moving one still, get two tracks; frames where the moving one was at
    the view's border (its centroid sliding) are associated but not fitted."""
    tr = PointTracker()
    for k in range(24):
        t = k / 60
        a = _frame_points(np.array([4.0, 1.0 - 1.2 * t, -1.5]))
        b = _frame_points(np.array([6.0, -2.0, -1.5]))
        pts = np.vstack([a, b])
        moved = np.r_[np.ones(len(a), dtype=int), np.zeros(len(b), dtype=int)]
        # the first 10 frames: the moving one cut off at the border, its centroid 3 m/s off
        edge = np.r_[np.full(len(a), k < 10), np.zeros(len(b), dtype=bool)]
        if k < 10:
            pts[: len(a), 0] -= 3.0 * t
        ids = tr.update(t, pts, moved, edge)
    ia, ib = int(ids[0]), int(ids[-1])
    assert ia != ib
    np.testing.assert_allclose(tr.velocity(ia), [0.0, -1.2, 0.0], atol=0.02)
    assert not tr.velocity(ib).any()


def test_the_centroid_is_the_profiles_where_an_object_has_one() -> None:
    """An object at 1.2 m/s seen as one profile point a column plus a pile of the size
    filter's points in one column, a column that jumps 0.4 m half way through (the filter's border
    crossing the object): the velocity comes from the profile; all points' mean is off."""
    out = []
    for profile in (True, False):
        tr = PointTracker()
        for k in range(24):
            t = k / 60
            c = np.array([4.0, 1.0 - 1.2 * t, -1.5])
            prof = _frame_points(c)
            pile = np.tile(c + np.array([-0.3, 0.2 if k < 12 else -0.2, 0.0]), (10, 1))
            pile[:, 2] += np.linspace(-0.5, 0.5, 10)
            pts = np.vstack([prof, pile])
            flags = np.r_[np.ones(len(prof), dtype=bool), np.zeros(len(pile), dtype=bool)]
            ids = tr.update(t, pts, np.ones(len(pts), dtype=int), profile=flags if profile else None)
        out.append(tr.tracks[int(ids[0])].velocity_m_s)
    np.testing.assert_allclose(out[0], [0.0, -1.2, 0.0], atol=0.02)
    assert np.abs(out[1] - [0.0, -1.2, 0.0]).max() > 0.2


def test_a_moving_object_at_the_border_keeps_its_velocity_for_hold_s() -> None:
    """Walking out of the view (or the vehicle turning away from it), a moving object's frames
    at the border are not fitted, and its velocity is held for ``hold_s``: dropped to zero there,
    a person walking into the vehicle's side was constrained where it was last fitted (dev seed
    14, crossing at 5 m/s)."""
    tr = PointTracker()
    v = np.array([0.0, -1.2, 0.0])
    for k in range(75):
        t = k / 60
        pts = _frame_points(np.array([4.0, 1.0, -1.5]) + v * t)
        ids = tr.update(t, pts, np.ones(len(pts), dtype=int), np.full(len(pts), k >= 30))
        if k == 29:
            np.testing.assert_allclose(tr.velocity(int(ids[0])), v, atol=0.05)
        if k >= 30:  # at the border from 0.5 s: held for hold_s, then refitted (no frames: static)
            held = tr.velocity(int(ids[0]))
            assert bool(held.any()) == (t - 29 / 60 <= tr.cfg.hold_s + 1e-9), (k, held)
            if held.any():
                np.testing.assert_allclose(held, v, atol=0.05)
    assert not tr.velocity(int(ids[0])).any()


def test_a_wide_or_implausibly_fast_object_is_static() -> None:
    """A 3 m wide object (a wall the size filter's window slides along) or one at 20 m/s (an
    association error) is static, with free-space evidence or not."""
    for width, speed in ((3.0, 1.2), (0.3, 20.0)):
        tr = PointTracker()
        for k in range(20):
            t = k / 60
            east = np.linspace(-width / 2, width / 2, 7) - speed * t
            pts = np.stack([np.full(7, 5.0), east, np.full(7, -1.5)], axis=1)
            ids = tr.update(t, pts, np.ones(len(pts), dtype=int))
        assert len(set(ids.tolist())) == 1
        assert not tr.velocity(int(ids[0])).any(), (width, speed)


def _wall(depth_m: float) -> np.ndarray:
    return np.full((INTR.height, INTR.width), depth_m, dtype=np.float32)


def test_free_space_evidence_says_moved_on_occupied_or_unknown() -> None:
    """Camera at the origin facing north, a wall 5 m ahead seen 0.3 s earlier: a point on the
    wall lies on what was seen (0); one 3 m ahead is in space seen free then (1); one 7 m
    ahead was hidden behind the wall (unknown, -1); no frame old enough: unknown."""
    ev = FreeSpaceEvidence(INTR, EXTR)
    p0 = np.zeros(3)
    assert (ev.test(0.0, np.array([[5.0, 0.0, 0.0]]), _wall(5.0), LEVEL, p0) == -1).all()
    pts = np.array([[5.0, 0.3, 0.1], [3.0, 0.0, 0.0], [7.0, 0.0, 0.0], [5.0, 40.0, 0.0]])
    out = ev.test(0.3, pts, _wall(5.0), LEVEL, p0)
    assert out.tolist() == [0, 1, -1, -1]  # the last one: out of that frame's view
    # no depth at the projection (a hole): says nothing
    holes = _wall(5.0)
    holes[:] = np.inf
    ev2 = FreeSpaceEvidence(INTR, EXTR)
    ev2.test(0.0, np.zeros((0, 3)), holes, LEVEL, p0)
    assert ev2.test(0.3, pts[1:2], _wall(5.0), LEVEL, p0).tolist() == [-1]


def _moving_memory(**kw: float) -> RiskMemory:
    return RiskMemory(memory_s=3.0, max_points=20, r_safe_m=0.5, trackers={"raw": PointTracker()}, **kw)


def _feed(mem: RiskMemory, t_end: float, v: np.ndarray, c0: np.ndarray, moved: int = 1) -> None:
    for k in range(int(t_end * 60) + 1):
        t = k / 60
        pts = _frame_points(c0 + v * t)
        mem.add(t, [RiskPoint(p, 1.0, (160, 120), 3.0, moved=moved) for p in pts], "raw")


def test_the_memory_moves_a_moving_objects_points_and_its_trail_with_it() -> None:
    """A person crossing at 1.2 m/s: the points constrained are where the person is now, the
    ones seen before its motion was known (the trail) included; they carry its velocity; they
    are forgotten moving_memory_s after they were seen; they never block a goal."""
    mem = _moving_memory(moving_memory_s=1.0)
    v, c0 = np.array([0.0, -1.2, 0.0]), np.array([5.0, 1.0, -1.5])
    _feed(mem, 0.5, v, c0)
    pts, vel, _ttc = mem.current(0.5, np.zeros(3), np.zeros(3))
    assert len(pts)
    np.testing.assert_allclose(vel, np.tile(v, (len(vel), 1)), atol=0.05)
    now = c0 + v * 0.5
    assert np.linalg.norm(pts[:, :2] - now[:2], axis=1).max() < 0.45  # no trail left behind
    later, _, _ = mem.current(1.2, np.zeros(3), np.zeros(3))  # unseen since 0.5 s: moved on
    assert np.abs(later[:, 1].mean() - (now[1] + v[1] * 0.7)) < 0.1
    assert mem.frames_seeing(now, 0.6, 0.5) < 10  # only its static frames (before motion was known)
    assert len(mem.current(1.6, np.zeros(3), np.zeros(3))[0]) == 0  # forgotten after 1 s


def test_a_static_object_keeps_its_points_and_the_memory_without_trackers_is_static() -> None:
    mem = _moving_memory()
    _feed(mem, 0.5, np.zeros(3), np.array([5.0, 1.0, -1.5]), moved=0)
    pts, vel, _ = mem.current(2.5, np.zeros(3), np.zeros(3))
    assert len(pts) and not vel.any()
    static = RiskMemory(memory_s=3.0, max_points=20, r_safe_m=0.5)
    _feed(static, 0.5, np.array([0.0, -1.2, 0.0]), np.array([5.0, 1.0, -1.5]))
    assert not static.current(0.5, np.zeros(3), np.zeros(3))[1].any()


def test_inferred_points_are_never_tracked() -> None:
    """A surface continued past the image's border (:attr:`RiskPoint.inferred`) is no
    observation of an object: even with free-space evidence it is static and untracked, and no
    evidence of a surface for the blocked-goal test."""
    mem = _moving_memory()
    v, c0 = np.array([0.0, -1.2, 0.0]), np.array([5.0, 1.0, -1.5])
    for k in range(31):
        t = k / 60
        pts = _frame_points(c0 + v * t)
        mem.add(t, [RiskPoint(p, 1.0, (160, -200), 3.0, moved=1, sensed=False, inferred=True) for p in pts], "raw")
    pts, vel, _ = mem.current(0.5, np.zeros(3), np.zeros(3))
    assert len(pts) and not vel.any()
    assert mem.trackers is not None and not mem.trackers["raw"].tracks
    assert mem.frames_seeing(c0, 0.6, 0.5) == 0


def test_watched_points_are_kept_only_while_their_object_moves() -> None:
    """Points beside the size filter (``watch``) go to the tracker with the frame's others; a
    person walking towards the path from the side is constrained (with its velocity) before it
    enters the filter, a trunk standing beside the path is not constrained at all."""
    for v, moved, kept in ((np.array([0.0, -1.2, 0.0]), 1, True), (np.zeros(3), 0, False)):
        mem = _moving_memory()
        c0 = np.array([5.0, 2.5, -1.5])
        for k in range(31):
            t = k / 60
            side = [RiskPoint(p, 2.0, (300, 120), 5.0, moved=moved, watch=True) for p in _frame_points(c0 + v * t)]
            mem.add(t, [], "raw", None, side)
        pts, vel, _ = mem.current(0.5, np.zeros(3), np.zeros(3))
        assert bool(len(pts)) == kept
        if kept:
            np.testing.assert_allclose(vel, np.tile(v, (len(vel), 1)), atol=0.1)
            assert mem.frames_seeing(c0 + v * 0.5, 0.6, 0.5) == 0  # a moving object is no surface
    # Without trackers (rnav_static) nothing beside the filter is kept.
    static = RiskMemory(memory_s=3.0, max_points=20, r_safe_m=0.5)
    static.add(0.0, [], "raw", None, [RiskPoint(np.array([5.0, 2.5, -1.5]), 2.0, (300, 120), 5.0, watch=True)])
    assert len(static) == 0


def test_an_object_that_moved_and_stopped_beside_the_vehicle_is_not_kept_for_ever() -> None:
    """Points near the vehicle are kept past their age (a pole beside it is out of view), but not
    those of an object that has moved: a person who walked up and stopped 0.6 m away is
    forgotten moving_memory_s after it was last seen; a pole there is kept."""
    here = np.array([5.0, 0.4, -1.5])
    walker = _moving_memory(moving_memory_s=1.0, keep_near_m=1.5)
    v = np.array([0.0, -1.2, 0.0])
    _feed(walker, 0.5, v, np.array([5.0, 1.6, -1.5]))
    c = np.array([5.0, 1.0, -1.5])
    for k in range(1, 31):  # then it stands there, seen for 0.5 s more
        walker.add(0.5 + k / 60, [RiskPoint(p, 1.0, (160, 120), 3.0, moved=0) for p in _frame_points(c)], "raw")
    assert len(walker.current(1.0, here, np.zeros(3))[0])
    assert len(walker.current(2.1, here, np.zeros(3))[0]) == 0
    pole = _moving_memory(moving_memory_s=1.0, keep_near_m=1.5)
    _feed(pole, 0.5, np.zeros(3), c, moved=0)
    assert len(pole.current(10.0, here, np.zeros(3))[0])


def test_ttc_ranks_by_the_relative_velocity() -> None:
    """Hovering: a ball 4 m ahead flying at the vehicle at 2 m/s has a TTC of ~2 s; static it
    would have none."""
    mem = _moving_memory()
    _feed(mem, 0.5, np.array([-2.0, 0.0, 0.0]), np.array([5.0, 0.0, -1.5]))
    pts, _vel, ttc = mem.current(0.5, np.array([0.0, 0.0, -1.5]), np.zeros(3))
    d = float(np.min(np.linalg.norm(pts - [0.0, 0.0, -1.5], axis=1)))
    assert ttc == pytest.approx(d / 2.0, rel=0.1)


def test_the_cbf_qp_filter_pushes_away_from_a_point_flying_at_the_vehicle() -> None:
    f = CbfQpFilter(0.5, 3.0)
    p, v, a_nom = np.zeros(3), np.zeros(3), np.zeros(3)
    pts = np.array([[1.5, 0.0, 0.0]])
    np.testing.assert_allclose(f.filter(p, v, a_nom, pts), 0.0, atol=1e-9)  # static: no threat
    np.testing.assert_allclose(f.filter(p, v, a_nom, pts, np.zeros((1, 3))), 0.0, atol=1e-9)
    a = f.filter(p, v, a_nom, pts, np.array([[-2.0, 0.0, 0.0]]))
    assert a[0] < -1.0  # the time-varying barrier: back off


def test_the_nmpc_plans_around_where_a_moving_point_will_be(nmpc_rates: Nmpc) -> None:
    """Hovering, a point 1.6 m ahead coming at 2 m/s: planned as static the vehicle stays and
    the point's predicted path runs through it; with its velocity the plan keeps r_safe from
    the point wherever it is at each node. Zero velocities give the static plan bit for bit."""
    nmpc = nmpc_rates
    N, dt, r = nmpc.N, nmpc.cfg.dt_s, nmpc.cfg.r_safe_m
    x0 = np.zeros(13)
    x0[2], x0[6] = -1.5, 1.0
    xr = np.zeros((N, 13))
    xr[:, 2], xr[:, 6] = -1.5, 1.0
    ref = NmpcReference(xr, np.tile(nmpc.hover_input(), (N, 1)))
    pts, vel = np.array([[1.6, 0.05, -1.5]]), np.array([[-2.0, 0.0, 0.0]])

    def clearance(res) -> float:
        path = pts[0] + vel[0] * dt * np.arange(N + 1)[:, None]
        return float(np.min(np.linalg.norm(res.x_pred[:, :3] - path, axis=1)))

    results = {}
    for name, v in (("static", None), ("zero", np.zeros((1, 3))), ("moving", vel)):
        nmpc.reset()
        for _k in range(30):  # converge the RTI on the same problem
            res = nmpc.step(0.0, x0, ref, 1.0, pts, v)
            assert res.ok
        results[name] = res
    np.testing.assert_array_equal(results["zero"].u_pred, results["static"].u_pred)
    if N * dt * 2.0 > 1.6 - r:  # the point reaches the vehicle within the horizon
        assert clearance(results["static"]) < r
    assert clearance(results["moving"]) > r - 0.05
    assert clearance(results["moving"]) > clearance(results["static"]) + 0.2


def test_the_free_space_kernel_is_the_per_point_numpy_test_bit_for_bit() -> None:
    """The compiled patch test (:func:`app.core.perception.kernels.free_space_test`) against
    the numpy loop it replaced, on depth with holes and points on, before and behind it."""
    from app.core.perception.kernels import free_space_test

    rng = np.random.default_rng(2)
    H, W, fx, fy, cx, cy, w, tol_m, tol_rel = 240, 320, 307.0, 307.0, 159.5, 119.5, 2, 0.12, 0.03
    D = rng.uniform(1.0, 8.0, (H, W)).astype(np.float32)
    D[rng.random((H, W)) < 0.2] = np.inf
    D[rng.random((H, W)) < 0.1] = 0.0
    n = 4000
    z = rng.uniform(-0.5, 9.0, n)
    u, v = rng.uniform(-20, W + 20, n), rng.uniform(-20, H + 20, n)
    s = np.column_stack([(u - cx) * z / fx, (v - cy) * z / fy, z])
    k = rng.integers(0, n, 800)  # some exactly on the depth of their pixel
    s[k, 2] = D[np.clip(np.round(v[k]).astype(int), 0, H - 1), np.clip(np.round(u[k]).astype(int), 0, W - 1)]
    s[~np.isfinite(s[:, 2]), 2] = 3.0
    want = np.full(n, -1, dtype=int)
    for m in range(n):
        zz = s[m, 2]
        if zz <= 0.05:
            continue
        uu = round(fx * s[m, 0] / zz + cx)
        vv = round(fy * s[m, 1] / zz + cy)
        if not (w <= uu < W - w and w <= vv < H - w):
            continue
        patch = D[vv - w : vv + w + 1, uu - w : uu + w + 1]
        seen = patch[np.isfinite(patch) & (patch > 0)]
        if not len(seen):
            continue
        tol = tol_m + tol_rel * zz
        if np.any(np.abs(seen - zz) <= tol):
            want[m] = 0
        elif np.all(seen > zz + tol):
            want[m] = 1
    got = np.full(n, -1, dtype=int)
    free_space_test(s, D, fx, fy, cx, cy, w, tol_m, tol_rel, got)
    np.testing.assert_array_equal(got, want)
    assert {-1, 0, 1} <= set(got.tolist())
