"""The quadrotor model against hand-computed cases, and the three implementations against each other."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core.control.quad_model import (
    GRAVITY_M_S2,
    InputModel,
    QuadParams,
    allocation_matrix,
    dynamics_numpy,
    export_casadi_model,
    motors_from_wrench,
    rk4_numpy,
)
from sitl.physics import MODE_MOTORS, Plant

P = QuadParams()


def _level(p: tuple[float, float, float] = (0.0, 0.0, -2.0)) -> np.ndarray:
    x = np.zeros(13)
    x[0:3] = p
    x[6] = 1.0
    return x


def test_hover_thrust_balances_gravity() -> None:
    u = np.full(4, P.mass_kg * GRAVITY_M_S2 / 4)
    xdot = dynamics_numpy(_level(), u, P)
    np.testing.assert_allclose(xdot, np.zeros(13), atol=1e-12)


def test_free_fall_accelerates_down_at_g() -> None:
    xdot = dynamics_numpy(_level(), np.zeros(4), P)
    np.testing.assert_allclose(xdot[3:6], [0.0, 0.0, GRAVITY_M_S2])
    np.testing.assert_allclose(xdot[10:13], 0.0)


def test_yaw_torque_from_spin_directions() -> None:
    # Motors 1 and 2 (CCW) push 1 N more, 3 and 4 (CW) 1 N less: same collective thrust,
    # yaw torque 4 * k * 1 N about FRD z (clockwise seen from above), no roll or pitch.
    h = P.mass_kg * GRAVITY_M_S2 / 4
    u = np.array([h + 1, h + 1, h - 1, h - 1])
    xdot = dynamics_numpy(_level(), u, P)
    expected = 4 * P.yaw_coeff_m / P.inertia_kg_m2[2]
    assert xdot[12] == pytest.approx(expected)
    np.testing.assert_allclose(xdot[10:12], 0.0, atol=1e-12)
    np.testing.assert_allclose(xdot[3:6], 0.0, atol=1e-12)


def test_roll_and_pitch_torque_signs() -> None:
    h = P.mass_kg * GRAVITY_M_S2 / 4
    # More thrust on the left motors (2 rear-left, 3 front-left) rolls right (positive roll).
    xdot = dynamics_numpy(_level(), np.array([h - 0.5, h + 0.5, h + 0.5, h - 0.5]), P)
    a = P.arm_length_m / math.sqrt(2)
    assert xdot[10] == pytest.approx(4 * 0.5 * a / P.inertia_kg_m2[0])
    # More thrust on the front motors (1, 3) pitches up (positive pitch).
    xdot = dynamics_numpy(_level(), np.array([h + 0.5, h - 0.5, h + 0.5, h - 0.5]), P)
    assert xdot[11] == pytest.approx(4 * 0.5 * a / P.inertia_kg_m2[1])


def test_allocation_round_trip() -> None:
    u = motors_from_wrench(P, 15.0, np.array([0.1, -0.2, 0.03]))
    np.testing.assert_allclose(allocation_matrix(P) @ u, [15.0, 0.1, -0.2, 0.03])


def _random_state(rng: np.random.Generator) -> np.ndarray:
    """A state (13,) at 2 m with random velocity, attitude and body rates."""
    x = _level()
    x[3:6] = rng.normal(0, 3, 3)
    q = rng.normal(size=4)
    x[6:10] = q / np.linalg.norm(q)
    x[10:13] = rng.normal(0, 2, 3)
    return x


def test_casadi_and_numpy_models_agree(rng: np.random.Generator) -> None:
    m = export_casadi_model(P, dt_s=0.02)
    for _ in range(20):
        x = _random_state(rng)
        u = rng.uniform(0, P.motor_thrust_max_N, 4)
        np.testing.assert_allclose(np.array(m.f_cont(x, u)).ravel(), dynamics_numpy(x, u, P), rtol=1e-10, atol=1e-10)
        xn_ca = np.array(m.f_disc(x, u)).ravel()
        xn_np = rk4_numpy(x, u, 0.02, P)
        xn_ca[6:10] /= np.linalg.norm(xn_ca[6:10])
        np.testing.assert_allclose(xn_ca, xn_np, atol=1e-9)


def test_simulator_plant_matches_the_model(rng: np.random.Generator) -> None:
    """The numba plant (motor lag off, direct motor commands) integrates the same equations."""
    plant = Plant(P, rate_hz=1000.0, motor_time_constant_s=0.0)
    x0 = _level()
    x0[3:6] = [2.0, -1.0, 0.5]
    x0[10:13] = [0.5, -0.3, 0.2]
    plant.reset(x0)
    plant.armed = True
    plant.mode = MODE_MOTORS
    u = np.array([3.5, 2.5, 3.2, 2.9])
    plant.motor_cmd_N[:] = u
    plant.motors_N[:] = u
    x = x0.copy()
    for _ in range(200):
        x = rk4_numpy(x, u, 0.001, P)
    plant.advance(0.2)
    np.testing.assert_allclose(plant.x, x, atol=1e-9)


RATES = InputModel((0.09, 0.09, 0.14))


def test_rates_model_casadi_and_numpy_agree(rng: np.random.Generator) -> None:
    m = export_casadi_model(P, dt_s=0.02, inputs=RATES)
    lo, hi = RATES.bounds(P, np.array([8.0, 8.0, 1.5]))
    for _ in range(20):
        x = _random_state(rng)
        u = rng.uniform(lo, hi)
        xdot = dynamics_numpy(x, u, P, inputs=RATES)
        np.testing.assert_allclose(np.array(m.f_cont(x, u)).ravel(), xdot, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(xdot[10:13], (u[1:4] - x[10:13]) / np.array(RATES.rate_tau_s))
        xn_ca = np.array(m.f_disc(x, u)).ravel()
        xn_ca[6:10] /= np.linalg.norm(xn_ca[6:10])
        np.testing.assert_allclose(xn_ca, rk4_numpy(x, u, 0.02, P, inputs=RATES), atol=1e-9)


def test_rates_model_hover_and_step_response() -> None:
    """Hover input holds still; a rate command is followed as a first-order lag: 63 % after tau."""
    x = _level()
    np.testing.assert_allclose(dynamics_numpy(x, RATES.hover(P), P, inputs=RATES), 0.0, atol=1e-12)
    assert RATES.thrust_N(RATES.hover(P)) == pytest.approx(P.mass_kg * 9.81)
    u = RATES.hover(P) + np.array([0.0, 1.0, 0.0, 0.0])
    for _ in range(90):  # 90 ms = tau
        x = rk4_numpy(x, u, 0.001, P, inputs=RATES)
    assert x[10] == pytest.approx(1 - math.exp(-1), rel=1e-3)


def test_rates_model_follows_the_simulated_rate_loop() -> None:
    """The NMPC's rates model against the simulator's plant behind its dead time (rate loop
    25 1/s, motor lag 20 ms; the dead time is the autopilot's, tests/sitl): both reach 63 % of
    a rate step within 12 ms of each other and differ by at most 0.25 of the step (the
    plant's response is second order) over 0.3 s."""
    from app.settings import Settings
    from sitl.physics import MODE_RATES

    s = Settings()
    inputs = InputModel(s.vehicle.rate_time_constant_s)
    plant = Plant(s.plant_quad(), 1000.0, s.sim.motor_time_constant_s, rate_gains_1_s=s.sim.rate_bandwidth_1_s)
    plant.x[2], plant.armed, plant.mode = -2.0, True, MODE_RATES
    plant.thrust_sp_N = s.plant_quad().mass_kg * 9.81
    plant.rate_sp[:] = [1.0, 0.0, 0.0]
    x = plant.x.copy()
    u = np.r_[plant.thrust_sp_N, 1.0, 0.0, 0.0]
    worst, t63_plant, t63_model = 0.0, None, None
    for k in range(1, 301):
        plant.advance(0.001)
        x = rk4_numpy(x, u, 0.001, s.controller_quad(), inputs=inputs)
        worst = max(worst, abs(plant.x[10] - x[10]))
        t63_plant = t63_plant or (k if plant.x[10] >= 1 - math.exp(-1) else None)
        t63_model = t63_model or (k if x[10] >= 1 - math.exp(-1) else None)
    assert t63_plant is not None and t63_model is not None
    assert abs(t63_plant - t63_model) <= 12, (t63_plant, t63_model)
    assert worst < 0.25, worst
