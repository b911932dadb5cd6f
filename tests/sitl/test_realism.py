"""The simulator's realism models: the state estimate, the thrust-mapping error, the camera link."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core.types import FlightMode
from app.settings import Settings
from sitl.autopilot import AutopilotConfig, SimAutopilot
from sitl.estimate import EstimateModel
from sitl.physics import Plant
from sitl.settings import EstimateSettings

HOVER = np.array([0.0, 0.0, -1.5, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0])


def test_an_ideal_estimate_is_the_truth_and_draws_nothing() -> None:
    rng = np.random.default_rng(0)
    est = EstimateModel(EstimateSettings(), rng)
    state = rng.bit_generator.state
    x = HOVER + 0.1
    assert np.array_equal(est.estimate(1.0, x), x) and rng.bit_generator.state == state


def test_the_estimate_is_late_by_its_delay() -> None:
    est = EstimateModel(EstimateSettings(delay_s=0.02), np.random.default_rng(0))
    out = [est.estimate(0.005 * k, HOVER + np.r_[0.005 * k, np.zeros(12)])[0] for k in range(40)]
    # At 5 ms samples, the truth of 20 ms before: 4 samples back.
    assert out[-1] == pytest.approx(0.005 * 35)


def test_noise_and_bias_have_their_size() -> None:
    cfg = EstimateSettings(pos_noise_m=0.02, vel_noise_m_s=0.05, height_bias_m=0.3, bias_walk_m_sqrt_s=0.05)
    est = EstimateModel(cfg, np.random.default_rng(1))
    xs = np.array([est.estimate(0.01 * k, HOVER) for k in range(1, 3001)])  # 30 s at 100 Hz
    err_v = xs[:, 3:6] - HOVER[3:6]
    assert np.std(err_v) == pytest.approx(0.05, rel=0.1)
    assert abs(np.mean(xs[:, 2] - HOVER[2])) == pytest.approx(0.3, abs=0.01)  # the constant height bias
    # The horizontal bias walks: after 30 s about 0.05 * sqrt(30) = 0.27 m per axis (one draw: loose).
    drift = np.abs(np.mean(xs[-100:, 0:2] - HOVER[0:2], axis=0))
    assert 0.01 < drift.max() < cfg.bias_max_m + 0.05
    q = xs[:, 6:10]
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)


def _offboard_hover(cfg: AutopilotConfig, seconds: float) -> SimAutopilot:
    """Take off, then hold MPC_THR_HOVER in offboard for ``seconds``."""
    ap = SimAutopilot(Plant(Settings().plant_quad(), 1000.0, 0.02), cfg)
    ap.arm(0.0)
    ap.takeoff(0.0, 1.5 + cfg.takeoff_alt_acceptance_m)  # complete at 1.5 m (NAV_MC_ALT_RAD short)
    t = 0.0
    while t < 4.0:
        t += 0.01
        ap.advance_to(t)
    assert ap.mode == FlightMode.HOLD and -ap.plant.x[2] == pytest.approx(1.5, abs=0.1)  # its own mode compensates
    ap.set_rates(t, np.zeros(3), ap.hover_thrust_norm)
    ap.set_offboard(t)
    t_end = t + seconds
    while t < t_end:
        t += 0.01
        ap.set_rates(t, np.zeros(3), ap.hover_thrust_norm)
        ap.advance_to(t)
    return ap


def test_a_thrust_scale_error_moves_an_offboard_vehicle_that_holds_mpc_thr_hover() -> None:
    ok = _offboard_hover(AutopilotConfig(), 1.0)
    assert abs(ok.plant.x[5]) < 0.05  # MPC_THR_HOVER hovers
    weak = _offboard_hover(AutopilotConfig(thrust_scale=0.8), 1.0)
    # 20 % less thrust: about 0.2 g down, less the drag, after 1 s.
    assert weak.plant.x[5] > 1.2 and weak.hover_thrust_norm == ok.hover_thrust_norm  # PX4's parameter does not know


def test_the_battery_sags_with_time_armed() -> None:
    ap = _offboard_hover(AutopilotConfig(battery_sag_per_min=0.06), 5.0)
    minutes = ap.t_s / 60.0
    assert ap.thrust_scale == pytest.approx(1.0 - 0.06 * minutes)
    assert ap.plant.x[5] > 0.0  # sinking
    assert math.isfinite(ap.plant.x[2])
