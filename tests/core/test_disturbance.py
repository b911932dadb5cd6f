"""Offset-free tracking: the external-acceleration estimate, against hand-computed cases, and
the NMPC that plans with it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from app.core.control.disturbance import (
    NO_DISTURBANCE,
    Disturbance,
    DisturbanceConfig,
    DisturbanceEstimator,
)
from app.core.control.latency import predict_state
from app.core.control.nmpc import Nmpc, NmpcReference
from app.core.control.quad_model import GRAVITY_M_S2, InputModel, QuadParams, rk4_numpy, translational_accel

P = dataclasses.replace(QuadParams(), drag_coeff_1_s=0.0)
CFG = DisturbanceConfig(
    window_s=0.2,
    delay_s=0.05,
    force_std_m_s2=0.3,
    force_walk_m_s2_sqrt_s=0.05,
    drag_std_1_s=0.2,
    drag_walk_1_s_sqrt_s=0.01,
    residual_std_m_s2=0.4,
    max_m_s2=1.5,
    drag_bounds_1_s=(0.0, 0.4),
    vertical=False,
)
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
HOVER_N = P.mass_kg * GRAVITY_M_S2
#: The first update's gain on a force component at rest (v = 0: the drag is not observed):
#: P = 0.3^2 + 0.05^2 * 0.2, K = P / (P + 0.4^2).
K_FIRST = (0.09 + 0.0005) / (0.09 + 0.0005 + 0.16)


def _feed(est: DisturbanceEstimator, t_end: float, v_of_t, q=LEVEL, thrust_N: float = HOVER_N, rate_hz: float = 100):
    """Commands from t = -1 s, states from t = 0 at ``rate_hz``; the estimates returned."""
    for t in np.arange(-1.0, t_end + 1e-9, 0.005):
        est.command(float(t), thrust_N)
    out = []
    for i in range(round(t_end * rate_hz) + 1):
        t = i / rate_hz
        d = est.state(t, v_of_t(t), q)
        if d is not None:
            out.append(d)
    return out


def _rolled(deg: float) -> np.ndarray:
    phi = math.radians(deg)
    return np.array([math.cos(phi / 2), math.sin(phi / 2), 0.0, 0.0])


def test_tilted_at_rest_the_residual_is_the_missing_force() -> None:
    """Rolled 5 deg right with the thrust that holds height (m g / cos): the model accelerates
    east at g tan 5 deg; at rest, the force it lacks is that, westward. First window: the Kalman
    gain of a random-walk scalar (K_FIRST) times the residual; after 10 s, the residual itself."""
    phi = math.radians(5.0)
    q = _rolled(5.0)
    np.testing.assert_allclose(
        translational_accel(P, np.zeros(3), q, HOVER_N / math.cos(phi)),
        [0.0, GRAVITY_M_S2 * math.tan(phi), 0.0],
        atol=1e-12,
    )
    out = _feed(DisturbanceEstimator(P, CFG), 10.0, lambda t: np.zeros(3), q=q, thrust_N=HOVER_N / math.cos(phi))
    west = -GRAVITY_M_S2 * math.tan(phi)
    np.testing.assert_allclose(out[0].force_m_s2, [0.0, K_FIRST * west, 0.0], atol=1e-9)
    assert out[0].drag_1_s == 0.0  # at rest the drag is not observed
    np.testing.assert_allclose(out[-1].force_m_s2, [0.0, west, 0.0], atol=0.01)
    np.testing.assert_allclose(out[-1].accel(np.zeros(3)), out[-1].force_m_s2)


def test_a_drag_the_model_lacks_is_learned_as_a_drag() -> None:
    """Level, the thrust that holds height, the velocity decaying as v0 exp(-0.15 t): the residual
    is -0.15 v, a drag of 0.15 1/s and no force (a constant force would promise a braking that
    fades as the vehicle slows). After 8 s (measured: 0.12 and 0.04 m/s^2 of force)."""
    out = _feed(DisturbanceEstimator(P, CFG), 8.0, lambda t: np.array([3.0 * math.exp(-0.15 * t), 0.0, 0.0]))
    assert out[-1].drag_1_s == pytest.approx(0.15, abs=0.04)
    assert np.linalg.norm(out[-1].force_m_s2) < 0.06
    assert 3.0 * out[0].drag_1_s > 2 * abs(out[0].force_m_s2[0])  # at 3 m/s the first residual is mostly drag


def test_the_vertical_is_the_hover_estimates_unless_asked() -> None:
    """10 % more thrust than holds, at rest: the model climbs at 0.1 g, the force it lacks is 0.1 g down."""
    out = _feed(DisturbanceEstimator(P, CFG), 0.2, lambda t: np.zeros(3), thrust_N=1.1 * HOVER_N)
    assert out[-1].force_m_s2[2] == 0.0
    vert = dataclasses.replace(CFG, vertical=True)
    out = _feed(DisturbanceEstimator(P, vert), 0.2, lambda t: np.zeros(3), thrust_N=1.1 * HOVER_N)
    np.testing.assert_allclose(out[-1].force_m_s2, [0.0, 0.0, K_FIRST * 0.1 * GRAVITY_M_S2], atol=1e-9)


def test_the_force_is_bounded() -> None:
    q = _rolled(30.0)  # the model accelerates 5.7 m/s^2 east that never comes
    out = _feed(DisturbanceEstimator(P, CFG), 3.0, lambda t: np.zeros(3), q=q, thrust_N=HOVER_N / math.cos(0.5236))
    assert np.linalg.norm(out[-1].force_m_s2) == pytest.approx(1.5)


def test_no_residual_while_no_command_of_rnavs_acts() -> None:
    """States before the first command has acted (the autopilot flew): nothing learned, nothing returned."""
    est = DisturbanceEstimator(P, CFG)
    est.command(1.0, HOVER_N)
    for t in np.arange(0.0, 1.04, 0.01):  # the command acts from 1.05 s
        assert est.state(float(t), np.array([t, 0.0, 0.0]), LEVEL) is None
    assert est.updates == 0 and not est.theta.any()


def test_the_thrust_acting_is_the_one_sent_a_delay_earlier() -> None:
    """Hover thrust, then 10 % more sent at 0.5 s; with a 50 ms delay it acts from 0.55 s. A window
    of states 0.45-0.65 s (21 samples, at rest): 11 samples under the extra thrust, whose model
    acceleration is 0.1 g up; the residual is 0.1 g 11/21 down (vertical estimated here)."""
    est = DisturbanceEstimator(P, dataclasses.replace(CFG, vertical=True))
    est.command(0.0, HOVER_N)
    est.command(0.5, 1.1 * HOVER_N)
    out = [est.state(round(0.45 + 0.01 * i, 3), np.zeros(3), LEVEL) for i in range(21)]
    assert all(d is None for d in out[:-1]) and out[-1] is not None
    np.testing.assert_allclose(out[-1].force_m_s2, [0.0, 0.0, K_FIRST * 0.1 * GRAVITY_M_S2 * 11 / 21], atol=1e-9)


RATES = InputModel((0.06, 0.06, 0.14))


def _hover_x(v_north: float = 0.0) -> np.ndarray:
    x = np.zeros(13)
    x[2], x[3], x[6] = -1.5, v_north, 1.0
    return x


def test_prediction_carries_the_disturbance() -> None:
    """Hover commands: a 0.4 m/s^2 push north moves 0.5 f t^2 in 0.1 s; a drag of 0.5 1/s slows
    2 m/s to 2 exp(-0.05) and covers 4 (1 - exp(-0.05)) m."""
    u = RATES.hover(P)[None]
    push = Disturbance(np.array([0.4, 0.0, 0.0]), 0.0)
    x1 = predict_state(_hover_x(), 0.0, 0.1, np.array([-0.1]), u, 0.045, P, RATES, max_step_s=0.001, disturbance=push)
    np.testing.assert_allclose(x1[0:6], [0.5 * 0.4 * 0.01, 0, -1.5, 0.04, 0, 0], atol=1e-9)
    drag = Disturbance(np.zeros(3), 0.5)
    x1 = predict_state(
        _hover_x(2.0), 0.0, 0.1, np.array([-0.1]), u, 0.045, P, RATES, max_step_s=0.001, disturbance=drag
    )
    np.testing.assert_allclose(x1[[0, 3]], [4.0 * (1 - math.exp(-0.05)), 2.0 * math.exp(-0.05)], atol=1e-9)


def _hover_offset(nmpc: Nmpc, estimate: bool | Disturbance, seconds: float = 6.0) -> float:
    """Hover at 1.5 m in a wind that pushes 0.4 m/s^2 north (plant drag 0.1 1/s, 4 m/s): the
    horizontal distance from the hover point at the end. ``estimate``: a known disturbance,
    the online estimate (True) or none (False)."""
    quad, dt = nmpc.quad, 0.005
    plant = dataclasses.replace(quad, drag_coeff_1_s=0.1)
    wind = np.array([4.0, 0.0, 0.0])
    N = nmpc.N
    xr = np.zeros((N, 13))
    xr[:, 2], xr[:, 6] = -1.5, 1.0
    ref = NmpcReference(xr, np.tile(nmpc.hover_input(), (N, 1)))
    est = DisturbanceEstimator(quad, dataclasses.replace(CFG, delay_s=0.0)) if estimate is True else None
    x = np.zeros(13)
    x[2], x[6] = -1.5, 1.0
    nmpc.reset()
    nmpc.set_disturbance(estimate if isinstance(estimate, Disturbance) else NO_DISTURBANCE)
    try:
        for k in range(int(seconds / dt)):
            t = k * dt
            if est is not None:
                d = est.state(t, x[3:6], x[6:10])
                if d is not None:
                    nmpc.set_disturbance(d)
            r = nmpc.step(t, x, ref, 1.0)
            assert r.ok
            if est is not None:
                est.command(t, float(r.u0[0]))
            x = rk4_numpy(x, r.u0, dt, plant, wind, inputs=nmpc.inputs)
    finally:
        nmpc.set_disturbance(NO_DISTURBANCE)
    return float(np.linalg.norm(x[0:2]))


def test_the_nmpc_holds_its_point_against_a_force_it_knows_or_learns(nmpc_rates: Nmpc) -> None:
    """Measured: 0.087 m offset without the disturbance, < 1 mm with it known, the online estimate
    close to the known one."""
    without = _hover_offset(nmpc_rates, False)
    known = _hover_offset(nmpc_rates, Disturbance(np.array([0.4, 0.0, 0.0]), 0.1))
    learned = _hover_offset(nmpc_rates, True)
    assert without > 0.05
    assert known < 0.005
    assert learned < 0.02


def test_a_non_finite_disturbance_is_refused(nmpc_rates: Nmpc) -> None:
    with pytest.raises(ValueError, match="finite"):
        nmpc_rates.set_disturbance(Disturbance(np.array([np.nan, 0.0, 0.0]), 0.0))
    assert not nmpc_rates.disturbance.as_vector().any()
