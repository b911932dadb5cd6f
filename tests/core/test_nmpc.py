"""The CBF-NMPC: derivatives, condensed rows, tracking, avoidance, failure statuses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core.control.cbf import barrier_terms, cbf_gradients, cbf_value
from app.core.control.condensing import condense
from app.core.control.nmpc import Nmpc, NmpcReference, fov_rows_input
from app.core.control.quad_model import export_casadi_model, rk4_numpy
from app.core.control.weights import sigmoid_nu
from app.core.types import NmpcResult, NmpcStatus
from app.settings import Settings

BOTH = pytest.mark.parametrize("nmpc", ["rates", "motors"], indirect=True)


@pytest.fixture()
def nmpc(request: pytest.FixtureRequest) -> Nmpc:
    """The default NMPC (the ``rates`` input model), or the paper's ``motors`` model."""
    kind = getattr(request, "param", "rates")
    return request.getfixturevalue("nmpc_rates" if kind == "rates" else "nmpc_motors")


def _hover_ref(N: int, p: np.ndarray, hover: np.ndarray) -> NmpcReference:
    xr = np.zeros((N, 13))
    xr[:, 0:3] = p
    xr[:, 6] = 1.0
    return NmpcReference(xr, np.tile(hover, (N, 1)))


def _forward_ref(N: int, dt: float, t0: float, speed: float, hover: np.ndarray, alt: float = 1.5) -> NmpcReference:
    xr = np.zeros((N, 13))
    xr[:, 0] = speed * (t0 + dt * np.arange(1, N + 1))
    xr[:, 2] = -alt
    xr[:, 3] = speed
    xr[:, 6] = 1.0
    return NmpcReference(xr, np.tile(hover, (N, 1)))


def _random_inputs(nmpc: Nmpc, rng: np.random.Generator) -> np.ndarray:
    """(4N,) inputs near hover: motor thrusts +-0.2 N, or the collective +-0.8 N and rates +-0.5 rad/s."""
    scale = np.full(4, 0.2) if nmpc.inputs.rate_tau_s is None else np.array([0.8, 0.5, 0.5, 0.5])
    return np.tile(nmpc.hover_input(), nmpc.N) + rng.normal(0, 1, nmpc.nz) * np.tile(scale, nmpc.N)


def _heading_frame(x: np.ndarray) -> tuple[float, float, float, float]:
    """(forward, lateral, up) speed of state ``x`` in the heading frame of its yaw, m/s, and the yaw, rad."""
    w, qx, qy, qz = x[6:10]
    psi = math.atan2(2 * (w * qz + qx * qy), 1 - 2 * (qy**2 + qz**2))
    c, s = math.cos(psi), math.sin(psi)
    return c * x[3] + s * x[4], -s * x[3] + c * x[4], -x[5], psi


def test_cbf_derivatives_match_finite_differences(rng: np.random.Generator) -> None:
    q = rng.normal(size=(5, 3)) * 3
    p, v, a = rng.normal(size=3), rng.normal(size=3) * 2, rng.normal(size=3)
    h, hd, hdd = barrier_terms(q, p, v, a, 0.5)
    eps = 1e-6
    # hd = d/dt h along (p, v); hdd = d/dt hd along (p, v, a)
    h2, hd2, _ = barrier_terms(q, p + v * eps, v + a * eps, a, 0.5)
    np.testing.assert_allclose((h2 - h) / eps, hd, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose((hd2 - hd) / eps, hdd, rtol=1e-4, atol=1e-4)
    gp, gv, ga = cbf_gradients(q, p, v, a, 2.0)
    c0 = cbf_value(q, p, v, a, 0.5, 2.0)
    for i in range(3):
        e = np.zeros(3)
        e[i] = eps
        np.testing.assert_allclose((cbf_value(q, p + e, v, a, 0.5, 2.0) - c0) / eps, gp[:, i], atol=1e-3)
        np.testing.assert_allclose((cbf_value(q, p, v + e, a, 0.5, 2.0) - c0) / eps, gv[:, i], atol=1e-3)
        np.testing.assert_allclose((cbf_value(q, p, v, a + e, 0.5, 2.0) - c0) / eps, ga[:, i], atol=1e-3)


@BOTH
@pytest.mark.parametrize("moving", [False, True], ids=["static", "moving"])
def test_condensed_cbf_rows_match_finite_differences(
    nmpc: Nmpc, settings: Settings, rng: np.random.Generator, moving: bool
) -> None:
    """The QP's CBF rows and bounds are the linearisation of c(x_j(u), u) at every node; for
    moving points (the time-varying barrier) with each point where it is at the node's time
    and the derivatives of h along the relative velocity."""
    cfg, quad = nmpc.cfg, nmpc.quad
    N, K, nz = nmpc.N, nmpc.K, nmpc.nz
    x0 = np.zeros(13)
    x0[0:3] = [0, 0, -1.5]
    x0[3:6] = [3.0, 0.5, -0.2]
    x0[6:10] = [0.99, 0.05, -0.08, 0.02]
    x0[6:10] /= np.linalg.norm(x0[6:10])
    x0[10:13] = [0.3, -0.2, 0.1]
    u = _random_inputs(nmpc, rng)
    pts = rng.normal([4, 0.5, -1.5], 0.5, size=(K, 3))
    vel = rng.normal(0.0, 1.5, size=(K, 3)) if moving else np.zeros((K, 3))
    model = export_casadi_model(quad, cfg.dt_s, cfg.rk4_substeps, inputs=nmpc.inputs)

    def cvals(uu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """c and psi1 at nodes 1..N from the nonlinear rollout: in the frame that moves with
        each point the point is static and the vehicle's velocity is the relative one."""
        x, c, psi = x0.copy(), [], []
        for j in range(N):
            x = np.array(model.f_disc(x, uu[4 * j : 4 * j + 4])).ravel()
            ju = min(j + 1, N - 1)
            a = np.array(model.accel(x, uu[4 * ju : 4 * ju + 4])).ravel()
            q = pts + vel * (j + 1) * cfg.dt_s
            ck, pk = [], []
            for k in range(K):
                w = x[3:6] - vel[k]
                ck.append(cbf_value(q[k : k + 1], x[0:3], w, a, cfg.r_safe_m, cfg.cbf_lambda)[0])
                h, hd, _ = barrier_terms(q[k : k + 1], x[0:3], w, a, cfg.r_safe_m)
                pk.append(hd[0] + cfg.cbf_lambda * h[0])
            c.append(ck)
            psi.append(pk)
        return np.array(c), np.array(psi)

    nmpc._pts[:] = pts
    nmpc._vel[:] = vel
    _condense(nmpc, x0, u, K, -cfg.min_altitude_m, -1e30, nmpc._fov, nmpc._Abuf, nmpc._bl, nmpc._bu)
    c0, psi0 = cvals(u)
    base = nmpc._ns
    np.testing.assert_allclose(-nmpc._bl[nz + base : nz + base + K * N].reshape(N, K), c0, rtol=1e-9, atol=1e-8)
    np.testing.assert_allclose(-nmpc._bl[nz + base + K * N :].reshape(N, K), psi0, rtol=1e-9, atol=1e-8)
    rows = nmpc._Abuf[base:]
    eps = 1e-5
    for i in range(0, nz, 3):
        du = np.zeros(nz)
        du[i] = eps
        cp, pp = cvals(u + du)
        cm, pm = cvals(u - du)
        fd = np.concatenate([((cp - cm) / (2 * eps)).ravel(), ((pp - pm) / (2 * eps)).ravel()])
        np.testing.assert_allclose(rows[:, i], fd, rtol=1e-5, atol=1e-5)


def _condense(
    nmpc: Nmpc,
    x0: np.ndarray,
    u: np.ndarray,
    n_pts: int,
    floor_d: float,
    ceil_d: float,
    fov: np.ndarray,
    Amat: np.ndarray,
    bl: np.ndarray,
    bu: np.ndarray,
) -> None:
    """Linearise ``nmpc`` at (x0, u) and condense its QP, with the first ``n_pts`` of its point
    slots (``nmpc._pts``, ``nmpc._vel``), into (Amat, bl, bu)."""
    cfg, N, nz = nmpc.cfg, nmpc.N, nmpc.nz
    nmpc._x0_in[:] = x0
    nmpc._u_in[:] = u
    assert nmpc._fn() == 0
    X, A, B, acc, dax, dau = nmpc._lin_out
    condense(
        X, A, B, acc, dax, dau, np.tile(np.r_[np.zeros(6), 1.0, np.zeros(6)], (N, 1)), np.zeros(nz), u, nmpc._W,
        np.ones(13), nmpc._r_diag, nmpc._pts, nmpc._vel, cfg.dt_s, n_pts, cfg.cbf_lambda, cfg.r_safe_m**2,
        nmpc._cos_tilt, nmpc._rmax,
        cfg.speed_max_m_s**2, floor_d, ceil_d, cfg.ground_lambda, fov, nmpc._u_lo, nmpc._u_hi,
        nmpc._G, nmpc._H, nmpc._gvec, Amat, bl, bu,
    )  # fmt: skip


@BOTH
def test_condensed_ground_rows_match_finite_differences(nmpc: Nmpc, rng: np.random.Generator) -> None:
    """The ground barrier's rows (psi1 and the second-order condition, with a ceiling) are the
    linearisation of g1 = v_d + lam_g down and g2 = a_d + 2 lam_g v_d + lam_g^2 down at every node."""
    cfg, quad = nmpc.cfg, nmpc.quad
    N, nz, lg = nmpc.N, nmpc.nz, cfg.ground_lambda
    floor_d, ceil_d = -cfg.min_altitude_m, -4.0
    x0 = np.zeros(13)
    x0[2], x0[3:6] = -1.2, [4.0, 0.3, 1.5]  # diving at 1.5 m/s
    x0[6:10] = [0.97, 0.1, -0.2, 0.05]
    x0[6:10] /= np.linalg.norm(x0[6:10])
    u = _random_inputs(nmpc, rng)
    model = export_casadi_model(quad, cfg.dt_s, cfg.rk4_substeps, inputs=nmpc.inputs)

    def gvals(uu: np.ndarray) -> np.ndarray:
        x, g1, g2 = x0.copy(), [], []
        for j in range(N):
            x = np.array(model.f_disc(x, uu[4 * j : 4 * j + 4])).ravel()
            ju = min(j + 1, N - 1)
            a = np.array(model.accel(x, uu[4 * ju : 4 * ju + 4])).ravel()
            g1.append(x[5] + lg * x[2])
            g2.append(a[2] + 2 * lg * x[5] + lg**2 * x[2])
        return np.concatenate([g1, g2])

    _condense(nmpc, x0, u, 0, floor_d, ceil_d, nmpc._fov, nmpc._Abuf, nmpc._bl, nmpc._bu)
    g0 = gvals(u)
    rows = slice(5 * N, 7 * N)
    bound = np.r_[np.full(N, lg), np.full(N, lg**2)]
    np.testing.assert_allclose(nmpc._bu[nz:][rows], bound * floor_d - g0, rtol=1e-9, atol=1e-8)
    np.testing.assert_allclose(nmpc._bl[nz:][rows], bound * ceil_d - g0, rtol=1e-9, atol=1e-8)
    eps = 1e-5
    for i in range(0, nz, 3):
        du = np.zeros(nz)
        du[i] = eps
        fd = (gvals(u + du) - gvals(u - du)) / (2 * eps)
        np.testing.assert_allclose(nmpc._Abuf[rows, i], fd, rtol=1e-5, atol=1e-5)


@BOTH
def test_condensed_field_of_view_rows_match_finite_differences(nmpc: Nmpc, rng: np.random.Generator) -> None:
    """The field-of-view rows are the linearisation (in the velocity and the yaw: the QP may turn
    the camera) of lat - tan_h fwd <= v_free, lat + tan_h fwd >= -v_free, up - tan_up
    fwd <= v_free and up + tan_down fwd >= -v_free at every node."""
    cfg, quad = nmpc.cfg, nmpc.quad
    N, K, nz = nmpc.N, nmpc.K, nmpc.nz
    t_h, t_up, t_dn, v_free = 0.6, 0.4, 0.25, 0.3
    x0 = np.zeros(13)
    x0[2], x0[3:6] = -1.5, [1.0, 5.0, -3.0]  # sideways and climbing: outside the view
    x0[6:10] = [0.97, 0.1, -0.2, 0.15]
    x0[6:10] /= np.linalg.norm(x0[6:10])
    u = _random_inputs(nmpc, rng)
    model = export_casadi_model(quad, cfg.dt_s, cfg.rk4_substeps, inputs=nmpc.inputs)

    def rollout(uu: np.ndarray) -> list[np.ndarray]:
        x, out = x0.copy(), []
        for j in range(N):
            x = np.array(model.f_disc(x, uu[4 * j : 4 * j + 4])).ravel()
            out.append(x)
        return out

    def fvals(uu: np.ndarray) -> np.ndarray:
        out = []
        for x in rollout(uu):
            f, lat, up, _psi = _heading_frame(x)
            out += [lat - t_h * f, lat + t_h * f, up - t_up * f, up + t_dn * f]
        return np.array(out)

    m = 11 * N + 2 * K * N
    Amat, bl, bu = np.zeros((m, nz)), np.zeros(nz + m), np.zeros(nz + m)
    fov = fov_rows_input((t_h, t_up, t_dn, v_free))
    _condense(nmpc, x0, u, 0, -cfg.min_altitude_m, -1e30, fov, Amat, bl, bu)
    f0 = fvals(u)
    rows = slice(7 * N, 11 * N)
    upper = np.tile([True, False, True, False], N)
    np.testing.assert_allclose(bu[nz:][rows][upper], v_free - f0[upper], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(bl[nz:][rows][~upper], -v_free - f0[~upper], rtol=1e-9, atol=1e-9)
    assert (bl[nz:][rows][upper] < -1e29).all() and (bu[nz:][rows][~upper] > 1e29).all()
    assert (f0[upper] > v_free).any(), f"the test should start outside the view on some node: {f0}"
    eps = 1e-5
    for i in range(0, nz, 3):
        du = np.zeros(nz)
        du[i] = eps
        fd = (fvals(u + du) - fvals(u - du)) / (2 * eps)
        np.testing.assert_allclose(Amat[rows, i], fd, rtol=1e-5, atol=1e-6)


@BOTH
def test_a_reference_into_the_ground_stops_at_the_floor(nmpc: Nmpc) -> None:
    """A reference 1 m below the ground, from 2 m: the vehicle settles at the floor, never below,
    and every plan descends no faster than the barrier allows (lambda_g x height above the floor)."""
    nmpc.reset()
    quad, cfg, dt = nmpc.quad, nmpc.cfg, 0.005
    x = np.zeros(13)
    x[2], x[6] = -2.0, 1.0
    ref = _hover_ref(nmpc.N, np.array([3.0, 0.0, 1.0]), nmpc.hover_input())
    lowest = math.inf
    for k in range(800):  # 4 s
        r = nmpc.step(k * dt, x, ref, 1.0)
        assert r.ok, r.status
        x = rk4_numpy(x, r.u0, dt, quad, inputs=nmpc.inputs)
        lowest = min(lowest, -x[2] - cfg.min_altitude_m)
        h_plan = -r.x_pred[1:, 2] - cfg.min_altitude_m
        assert (-r.x_pred[1:, 5] + cfg.ground_lambda * h_plan).min() >= -1e-3  # psi1 >= 0 at the nodes
    assert lowest >= -0.02
    assert abs(-x[2] - cfg.min_altitude_m) < 0.1  # it did go down to the floor


@BOTH
def test_ground_is_kept_when_the_points_must_be_softened(nmpc: Nmpc) -> None:
    """Points that cannot all be kept (a wall ahead and points above, at 6 m/s and 1 m up): the QP
    is softened for the points, but the ground's own slack stays unused and no plan goes under."""
    nmpc.reset()
    cfg = nmpc.cfg
    x = np.zeros(13)
    x[2], x[3], x[5], x[6] = -1.0, 6.0, 1.0, 1.0  # 1 m up, diving at 1 m/s
    wall = [(1.2, e, d) for e in (-0.6, 0.0, 0.6) for d in (-1.5, -1.0)]
    above = [(0.6, e, -1.7) for e in (-0.5, 0.0, 0.5)]
    pts = np.array((wall + above)[: nmpc.K])
    ref = _forward_ref(nmpc.N, cfg.dt_s, 0.0, 6.0, nmpc.hover_input(), alt=1.0)
    r = nmpc.step(0.0, x, ref, 0.1, pts)
    assert r.status == NmpcStatus.SOFTENED
    # The plan keeps the ground barrier's safe set: psi1 = -v_d + lam_g h >= 0 at every node.
    h = -r.x_pred[1:, 2] - cfg.min_altitude_m
    psi1 = -r.x_pred[1:, 5] + cfg.ground_lambda * h
    assert psi1.min() >= -1e-3, psi1
    assert h.min() >= -1e-3


def _sideways_flight(nmpc: Nmpc, seconds: float = 2.0) -> list[tuple[float, float, float, float]]:
    """Closed loop on the model: a reference east at 3 m/s and 0.5 m/s up, the heading held north
    (the camera looking north); returns (forward, lateral, up) speed in the heading frame and the
    heading (rad) per step."""
    nmpc.reset()
    quad, dt, N = nmpc.quad, 0.005, nmpc.N
    x = np.zeros(13)
    x[2], x[6] = -2.0, 1.0
    out = []
    for k in range(int(seconds / dt)):
        t = k * dt
        xr = np.zeros((N, 13))
        tau = t + nmpc.cfg.dt_s * np.arange(1, N + 1)
        xr[:, 1], xr[:, 2], xr[:, 4], xr[:, 5], xr[:, 6] = 3.0 * tau, -2.0 - 0.5 * tau, 3.0, -0.5, 1.0
        r = nmpc.step(t, x, NmpcReference(xr, np.tile(nmpc.hover_input(), (N, 1))), 1.0)
        assert r.ok, r.status
        x = rk4_numpy(x, r.u0, dt, quad, inputs=nmpc.inputs)
        out.append(_heading_frame(x))
    return out


def test_the_velocity_stays_inside_the_cameras_view(settings: Settings) -> None:
    """A reference sideways (east, and climbing) while the camera looks north: without the
    field-of-view rows the vehicle flies it blind (east at > 2 m/s, heading north); with them
    its lateral speed stays within tan_h times its forward speed plus the free speed and its
    climb likewise, at every step (to the linearisation's error), and it turns the camera
    towards where it goes."""
    plain = _sideways_flight(Nmpc(settings.controller_quad(), settings.nmpc_config()))
    assert max(abs(lat) for _f, lat, _u, _y in plain) > 2.0
    assert max(abs(y) for *_v, y in plain) < math.radians(10)
    fov_settings = settings.with_overrides({"nmpc": {"fov_margin_deg": 5.0}})
    cfg = fov_settings.nmpc_config()
    assert cfg.fov is not None
    t_h, t_up, _t_dn, v_free = cfg.fov
    seen = _sideways_flight(Nmpc(fov_settings.controller_quad(), cfg))
    for f, lat, up, _y in seen:
        assert abs(lat) <= t_h * f + v_free + 0.1, (f, lat)
        assert up <= t_up * f + v_free + 0.1, (f, up)
    assert seen[-1][3] > math.radians(30)  # the camera turned east


def test_a_blind_start_turns_into_view_without_softening_the_points(settings: Settings) -> None:
    """Flying east at 4 m/s with the camera north (no input reaches the view within a node
    step). With a point 6 m ahead on the way, which the vehicle can keep clear of: only the
    view rows are relaxed (the step is not SOFTENED: the point's barrier and the bounds
    hold), and the plan turns the camera east (20 deg or more over the horizon) and brings
    the velocity towards the view.
    With the point 3 m ahead (too near to keep at 4 m/s) the step is SOFTENED, and its plan
    still turns the camera (the view has its own slack there, not dropped with the points').
    Without the view rows the plans keep the heading north."""
    fov_settings = settings.with_overrides({"nmpc": {"fov_margin_deg": 5.0}})
    t_h = fov_settings.nmpc_config().fov[0]  # type: ignore[index]
    x = np.zeros(13)
    x[2], x[4], x[6] = -2.0, 4.0, 1.0

    def plan(s: Settings, east_m: float) -> NmpcResult:
        nmpc = Nmpc(s.controller_quad(), s.nmpc_config())
        ref = _hover_ref(nmpc.N, np.array([0.0, 4.0, -2.0]), nmpc.hover_input())
        return nmpc.step(0.0, x, ref, 1.0, np.array([[0.0, east_m, -2.0]]))

    def excess(xj: np.ndarray) -> float:
        fwd, lat, _up, _psi = _heading_frame(xj)
        return abs(lat) - t_h * fwd

    r = plan(fov_settings, 6.0)
    assert r.status == NmpcStatus.OK and r.slack == 0.0
    assert r.min_cbf_pred > 0.0  # the plan stays outside r_safe of the point
    assert _heading_frame(r.x_pred[-1])[3] > math.radians(20)
    assert excess(r.x_pred[-1]) < excess(r.x_pred[0]) - 2.0
    r = plan(fov_settings, 3.0)
    assert r.status == NmpcStatus.SOFTENED
    assert _heading_frame(r.x_pred[-1])[3] > math.radians(20)
    for east_m in (6.0, 3.0):
        assert abs(_heading_frame(plan(settings, east_m).x_pred[-1])[3]) < math.radians(1)


@BOTH
def test_hover_stays_hover(nmpc: Nmpc) -> None:
    nmpc.reset()
    x0 = np.zeros(13)
    x0[0:3] = [1, 2, -1.5]
    x0[6] = 1
    ref = _hover_ref(nmpc.N, x0[0:3], nmpc.hover_input())
    for k in range(5):
        r = nmpc.step(k * 0.005, x0, ref, 1.0)
    assert r.status == NmpcStatus.OK
    np.testing.assert_allclose(r.u0, nmpc.hover_input(), rtol=1e-3)
    np.testing.assert_allclose(r.x_pred[:, 0:3], np.tile(x0[0:3], (nmpc.N + 1, 1)), atol=1e-3)
    assert math.isinf(r.min_cbf_pred)


@BOTH
def test_without_points_it_tracks_the_reference(nmpc: Nmpc) -> None:
    """Closed loop on the model: from hover at the origin to a reference 2 m away."""
    nmpc.reset()
    quad, dt = nmpc.quad, 0.005
    x = np.zeros(13)
    x[2] = -1.5
    x[6] = 1
    target = np.array([2.0, -1.0, -2.0])
    ref = _hover_ref(nmpc.N, target, nmpc.hover_input())
    for k in range(800):  # 4 s
        r = nmpc.step(k * dt, x, ref, 1.0)
        assert r.ok
        x = rk4_numpy(x, r.u0, dt, quad, inputs=nmpc.inputs)
    np.testing.assert_allclose(x[0:3], target, atol=0.05)
    assert np.linalg.norm(x[3:6]) < 0.1


@BOTH
def test_point_straight_ahead_keeps_h_nonnegative(nmpc: Nmpc) -> None:
    """Flying at 3 m/s at a column of points 6 m ahead: h >= 0 along every prediction and the flight.

    The start is 2 cm off the column's axis: exactly on it the problem is symmetric, a saddle
    the CBFs alone do not leave (the rates model stops in front; the runtime's detour is what
    breaks such a tie in flight)."""
    nmpc.reset()
    quad, cfg, dt = nmpc.quad, nmpc.cfg, 0.005
    x = np.zeros(13)
    x[1], x[2], x[3], x[6] = 0.02, -1.5, 3.0, 1.0
    pts = np.array([[6.0, 0.0, -1.5 + dz] for dz in np.linspace(-0.6, 0.6, 7)])
    worst_pred = math.inf
    worst = math.inf
    for k in range(600):  # 3 s: without avoidance it would hit at 2 s
        ref = _forward_ref(nmpc.N, cfg.dt_s, k * dt, 3.0, nmpc.hover_input())
        r = nmpc.step(k * dt, x, ref, sigmoid_nu(1.0, 3.0, 1.0, 0.05), pts)
        assert r.ok, r.status
        worst_pred = min(worst_pred, r.min_cbf_pred)
        x = rk4_numpy(x, r.u0, dt, quad, inputs=nmpc.inputs)
        worst = min(worst, float((((pts - x[0:3]) ** 2).sum(1)).min() - cfg.r_safe_m**2))
    assert worst_pred >= -1e-2
    assert worst >= 0.0
    assert x[0] > 6.5  # it went around the points and on, rather than stopping in front


def test_unused_slots_change_nothing(nmpc: Nmpc) -> None:
    nmpc.reset()
    x0 = np.zeros(13)
    x0[2], x0[3], x0[6] = -1.5, 2.0, 1.0
    ref = _forward_ref(nmpc.N, nmpc.cfg.dt_s, 0.0, 2.0, nmpc.hover_input())
    a = nmpc.step(0.0, x0, ref, 1.0, None)
    nmpc.reset()
    b = nmpc.step(0.0, x0, ref, 1.0, np.zeros((0, 3)))
    np.testing.assert_allclose(a.u_pred, b.u_pred, atol=1e-9)


def test_failures_are_statuses_not_exceptions(nmpc: Nmpc) -> None:
    nmpc.reset()
    x0 = np.zeros(13)
    x0[6] = 1
    x0[2] = np.nan
    ref = _hover_ref(nmpc.N, np.zeros(3), nmpc.hover_input())
    r = nmpc.step(0.0, x0, ref, 1.0)
    assert r.status == NmpcStatus.NAN and not r.ok
    assert np.all(np.isnan(r.u0))


def test_a_failed_step_restarts_from_hover(nmpc: Nmpc) -> None:
    """After a failure the next step linearises about hover from a cold active set, not about
    the plan that failed."""
    nmpc.reset()
    x0 = np.zeros(13)
    x0[2], x0[6] = -1.5, 1.0
    ref = _hover_ref(nmpc.N, np.array([3.0, 1.0, -2.5]), nmpc.hover_input())
    assert nmpc.step(0.0, x0, ref, 1.0).ok
    assert not np.allclose(nmpc._u_guess, np.tile(nmpc.hover_input(), nmpc.N))
    bad = x0.copy()
    bad[0] = np.nan
    assert nmpc.step(0.005, bad, ref, 1.0).status == NmpcStatus.NAN
    np.testing.assert_allclose(nmpc._u_guess, np.tile(nmpc.hover_input(), nmpc.N))
    assert not nmpc._warm.any()
    assert nmpc.step(0.01, x0, ref, 1.0).ok


@BOTH
def test_infeasible_points_are_softened_and_reported(nmpc: Nmpc) -> None:
    """A block of points 1 to 2.5 m ahead at 5 m/s cannot be avoided: the solve returns, with slack."""
    nmpc.reset()
    x0 = np.zeros(13)
    x0[2], x0[3], x0[6] = -1.5, 5.0, 1.0
    grid = [(x, y, z) for x in (1.0, 1.5, 2.0, 2.5) for y in (-0.5, 0.0, 0.5) for z in (-1.5,)]
    grid += [(x, 0.0, z) for x in (1.0, 1.5, 2.0, 2.5) for z in (-2.0, -1.0)]
    pts = np.array(grid[: nmpc.K])
    ref = _forward_ref(nmpc.N, nmpc.cfg.dt_s, 0.0, 5.0, nmpc.hover_input())
    r = nmpc.step(0.0, x0, ref, 0.1, pts)
    assert r.status == NmpcStatus.SOFTENED
    assert r.slack > 0
    assert np.all(np.isfinite(r.u0))


def test_compiled_and_interpreted_linearisations_agree(settings: Settings) -> None:
    cfg = settings.nmpc_config()
    from dataclasses import replace

    cfg = replace(cfg, max_points=3)
    quad = settings.controller_quad()
    a = Nmpc(quad, cfg, codegen=True)
    b = Nmpc(quad, cfg, codegen=False)
    assert a.backend == "compiled" and b.backend == "interpreted"
    x0 = np.zeros(13)
    x0[2], x0[3], x0[6] = -1.5, 2.0, 1.0
    pts = np.array([[4.0, 0.2, -1.5], [5.0, -0.3, -1.4], [6.0, 0.0, -1.6]])
    ref = _forward_ref(cfg.horizon_steps, cfg.dt_s, 0.0, 2.0, a.hover_input())
    ra, rb = a.step(0.0, x0, ref, 0.5, pts), b.step(0.0, x0, ref, 0.5, pts)
    np.testing.assert_allclose(ra.u_pred, rb.u_pred, atol=1e-8)
    np.testing.assert_allclose(ra.x_pred, rb.x_pred, atol=1e-8)


@pytest.mark.parametrize(
    ("ttc", "expected"),
    [(math.inf, 1.0), (1.0, 0.5), (0.0, 1 / (1 + math.exp(3.0))), (3.0, 1 / (1 + math.exp(-6.0)))],
)
def test_nu_follows_the_sigmoid(ttc: float, expected: float) -> None:
    assert sigmoid_nu(ttc, a=3.0, b=1.0) == pytest.approx(expected)


def test_nu_floor() -> None:
    assert sigmoid_nu(0.0, a=10.0, b=2.0, nu_min=0.05) == 0.05


def test_rates_model_setpoint_is_the_first_rate_command(nmpc: Nmpc) -> None:
    """With the rates input model the autopilot is sent the plan's first rate command and
    collective thrust (the model already lets its rate loop lag behind it), not a predicted rate."""
    from app.core.control.output import rate_thrust_setpoint, rates_input

    nmpc.reset()
    x0 = np.zeros(13)
    x0[2], x0[6] = -1.5, 1.0
    ref = _hover_ref(nmpc.N, np.array([2.0, 1.0, -1.5]), nmpc.hover_input())
    r = nmpc.step(0.0, x0, ref, 1.0)
    assert r.ok
    sp = rate_thrust_setpoint(0.0, r, nmpc.quad, 0.5, nmpc.cfg.dt_s, 0.05, nmpc.inputs)
    np.testing.assert_allclose([sp.roll_rate_rad_s, sp.pitch_rate_rad_s, sp.yaw_rate_rad_s], r.u0[1:4])
    assert abs(sp.roll_rate_rad_s) > 0.1  # it does command a rate toward the target
    assert sp.thrust_norm == pytest.approx(0.5 * r.u0[0] / (nmpc.quad.mass_kg * 9.81))
    np.testing.assert_allclose(rates_input(sp, nmpc.quad, 0.5), r.u0)  # what the latency history keeps
    # the plan's rates lag the command as the first-order loop does (node 1 is partway)
    tau = nmpc.cfg.rate_tau_s[0]
    expect = r.u0[1] * (1 - math.exp(-nmpc.cfg.dt_s / tau))
    assert r.x_pred[1, 10] == pytest.approx(expect, rel=0.05)


@BOTH
def test_a_point_that_cannot_be_kept_softens_only_its_own_rows(nmpc: Nmpc) -> None:
    """Hovering 1 m from a wall of points with one more point (noise) 0.1 m behind the
    vehicle, inside r_safe: the QP must be softened, and only that point's rows give way; the
    wall's (linearised) rows hold at every node. With one slack per node shared by all its
    points the wall's rows gave way by 2.3 too, and the plan closed on the wall."""
    nmpc.reset()
    cfg, N, K, nz = nmpc.cfg, nmpc.N, nmpc.K, nmpc.nz
    x = np.zeros(13)
    x[2], x[6] = -1.5, 1.0
    wall = [(1.0, e, d) for e in (-0.6, -0.2, 0.2, 0.6) for d in (-1.0, -1.5, -2.0)]
    pts = np.array([(-0.1, 0.0, -1.5), *wall][:K])
    ref = _forward_ref(N, cfg.dt_s, 0.0, 3.0, nmpc.hover_input())
    r = nmpc.step(0.0, x, ref, 0.1, pts)
    assert r.status == NmpcStatus.SOFTENED
    # The QP of that step is in the solver's buffers: solve its soft form again, read its rows.
    z, flag, _ = nmpc._solve_soft(nmpc._H, nmpc._gvec)
    assert flag >= 0
    A, bl = nmpc._Abuf, nmpc._bl[nz:]
    ns = nmpc._ns
    residual = (A[ns:] @ z[:nz] - bl[ns:]).reshape(-1, N, K)  # (row kind, node, point)
    assert residual[:, :, 0].min() < -1.0  # the point behind gave way
    assert residual[:, :, 1 : len(pts)].min() >= -1e-6  # every row of the wall held
    s_points = z[nz + 2 * N :]
    assert s_points[0] > 1.0 and np.abs(s_points[1:]).max() < 1e-6
