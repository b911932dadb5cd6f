"""The PX4-like autopilot on the plant: take-off, hold, land, offboard rules and its failsafe."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core.types import FlightMode
from app.settings import Settings
from sitl.autopilot import AutopilotConfig, CommandResult, SimAutopilot
from sitl.physics import Plant
from sitl.sim import Simulation
from sitl.world import load_world


@pytest.fixture()
def ap() -> SimAutopilot:
    s = Settings()
    return SimAutopilot(Plant(s.plant_quad(), 1000.0, 0.02), AutopilotConfig(offboard_loss_timeout_s=1.0))


def _fly(ap: SimAutopilot, t0: float, t1: float, dt: float = 0.01, rates: tuple | None = None) -> float:
    t = t0
    while t < t1 - 1e-9:
        t += dt
        if rates is not None:
            ap.set_rates(t, np.array(rates[:3]), rates[3])
        ap.advance_to(t)
    return t


def test_takeoff_hold_and_land_with_auto_disarm(ap: SimAutopilot) -> None:
    assert ap.arm(0.0) == CommandResult.ACCEPTED
    assert ap.takeoff(0.0, 2.0) == CommandResult.ACCEPTED
    t = _fly(ap, 0.0, 6.0)
    assert ap.mode == FlightMode.HOLD
    # As PX4: complete NAV_MC_ALT_RAD (0.8 m) short of the altitude, then held where it was
    # (PX4 SIH, campaign of 953cb6c: HOLD at 0.7-0.8 m above home for a 1.5 m take-off).
    assert ap.param("NAV_MC_ALT_RAD") == 0.8
    assert 1.2 <= -ap.plant.x[2] < 1.5
    assert np.linalg.norm(ap.plant.x[3:6]) < 0.05
    z_hold = ap.plant.x[2]
    t = _fly(ap, t, t + 2.0)
    assert ap.plant.x[2] == pytest.approx(z_hold, abs=0.02)  # it climbs no further
    assert ap.land(t) == CommandResult.ACCEPTED
    t = _fly(ap, t, t + 8.0)
    assert ap.plant.on_ground and not ap.armed
    assert ap.plant.max_impact_m_s < 1.0


def test_takeoff_acceptance_is_a_parameter_within_px4s_range(ap: SimAutopilot) -> None:
    assert not ap.set_param("NAV_MC_ALT_RAD", 0.0) and not ap.set_param("NAV_MC_ALT_RAD", math.nan)
    assert ap.set_param("NAV_MC_ALT_RAD", 0.1)
    ap.arm(0.0)
    ap.takeoff(0.0, 2.0)
    _fly(ap, 0.0, 6.0)
    assert -ap.plant.x[2] == pytest.approx(2.0, abs=0.12)


def test_commands_are_refused_when_they_should_be(ap: SimAutopilot) -> None:
    assert ap.takeoff(0.0, 2.0) == CommandResult.DENIED  # not armed
    assert ap.set_offboard(0.0) == CommandResult.TEMPORARILY_REJECTED  # no setpoint stream


def test_offboard_after_one_setpoint_and_hover_thrust_holds_altitude(ap: SimAutopilot) -> None:
    ap.arm(0.0)
    ap.takeoff(0.0, 1.5)
    t = _fly(ap, 0.0, 4.0)
    hover = (0.0, 0.0, 0.0, ap.hover_thrust_norm)
    assert ap.set_offboard(t) == CommandResult.TEMPORARILY_REJECTED  # no setpoint yet
    ap.set_rates(t, np.zeros(3), ap.hover_thrust_norm)
    assert ap.set_offboard(t) == CommandResult.ACCEPTED  # one is enough, as PX4 (SIH) did
    assert ap.mode == FlightMode.OFFBOARD
    z0 = ap.plant.x[2]
    t = _fly(ap, t, t + 2.0, rates=hover)
    assert ap.plant.x[2] == pytest.approx(z0, abs=0.05)


def test_offboard_loss_holds_then_lands(ap: SimAutopilot) -> None:
    ap.arm(0.0)
    ap.takeoff(0.0, 1.5)
    t = _fly(ap, 0.0, 4.0)
    hover = (0.0, 0.0, 0.0, ap.hover_thrust_norm)
    t = _fly(ap, t, t + 0.3, rates=hover)
    assert ap.set_offboard(t) == CommandResult.ACCEPTED
    t_last = t
    t = _fly(ap, t, t + 0.9)  # silence shorter than COM_OF_LOSS_T
    assert ap.mode == FlightMode.OFFBOARD
    t = _fly(ap, t, t + 0.3)
    assert ap.mode == FlightMode.HOLD
    loss = [e for e in ap.events if e.kind == "failsafe"]
    assert loss and loss[0].t_s - t_last == pytest.approx(1.0, abs=0.02)
    t = _fly(ap, t, t + 2.5)
    assert ap.mode == FlightMode.LAND
    _fly(ap, t, t + 6.0)
    assert not ap.armed


def test_malformed_setpoints_do_not_break_it(ap: SimAutopilot) -> None:
    ap.arm(0.0)
    ap.set_rates(0.1, np.array([np.nan, np.inf, -1e9]), float("nan"))
    ap.set_attitude(0.2, np.zeros(4), 7.0)
    ap.set_motors(0.3, np.array([np.nan, 2.0, -3.0, 0.5]))
    ap.advance_to(1.0)
    assert np.isfinite(ap.plant.x).all()


def test_start_clock_moves_the_time_origin_without_integrating_the_gap(ap: SimAutopilot) -> None:
    """Against a monotonic wall clock (uptime ~1e5 s) the simulation starts at that time."""
    ap.start_clock(1e5)
    assert ap.t_s == ap.plant.t_s == 1e5
    ap.advance_to(1e5 + 0.5)
    assert ap.t_s == pytest.approx(1e5 + 0.5)
    assert ap.arm(1e5 + 0.5) == CommandResult.ACCEPTED
    assert ap.takeoff(1e5 + 0.5, 2.0) == CommandResult.ACCEPTED
    _fly(ap, 1e5 + 0.5, 1e5 + 6.5)
    assert ap.mode == FlightMode.HOLD and 1.2 <= -ap.plant.x[2] < 1.5  # NAV_MC_ALT_RAD short
    ap.start_clock(2e5)  # once something ran, the origin stays
    assert ap.t_s == pytest.approx(1e5 + 6.5)


def _airborne_sim(ground_impact_limit_m_s: float = 1.5) -> tuple[Simulation, float]:
    s = Settings().with_overrides({"sim": {"ground_impact_limit_m_s": ground_impact_limit_m_s}})
    sim = Simulation(s.sim_spec(), load_world("empty"), seed=0)
    ap = sim.autopilot
    ap.arm(0.0)
    ap.takeoff(0.0, 2.0)
    t = 0.0
    while t < 5.0:
        t += 0.01
        sim.advance_to(t)
    assert ap.mode == FlightMode.HOLD and not sim.collisions.collided
    return sim, t


def test_a_landing_is_not_a_crash_but_flying_into_the_ground_is() -> None:
    sim, t = _airborne_sim()
    sim.autopilot.land(t)
    for _ in range(800):
        t += 0.01
        sim.advance_to(t)
    assert sim.plant.on_ground and not sim.autopilot.armed
    assert not sim.collisions.collided and 0.3 < sim.collisions.ground_impact_m_s < 1.0

    sim, t = _airborne_sim()
    ap = sim.autopilot
    rates = (np.array([3.0, 0.0, 0.0]), ap.hover_thrust_norm)  # a held roll rate: it rolls over
    for _ in range(30):
        t += 0.01
        ap.set_rates(t, *rates)
        sim.advance_to(t)
    ap.set_offboard(t)
    assert ap.mode == FlightMode.OFFBOARD
    while not sim.plant.on_ground and t < 20.0:
        t += 0.01
        ap.set_rates(t, *rates)
        sim.advance_to(t)
    c = sim.collisions
    assert c.collided and c.min_clearance_m > 0  # no obstacle in the empty world: the ground
    assert c.ground_impact_m_s > 1.5 and c.first_collision_t_s == pytest.approx(t, abs=0.02)


def _px4_like() -> SimAutopilot:
    """The autopilot as ``rnav mock-px4`` configures it (PX4 SIH's behaviour)."""
    s = Settings()
    cfg = AutopilotConfig(
        offboard_loss_timeout_s=0.3,
        offboard_loss_action="rtl",
        hover_thrust_norm=0.5,
        auto_disarm_s=4.0,
        mode_after_disarm="previous",
    )
    return SimAutopilot(Plant(s.plant_quad(), 1000.0, 0.02), cfg)


def test_px4_like_hover_thrust_of_its_own_holds_altitude() -> None:
    ap = _px4_like()
    assert ap.hover_thrust_norm == 0.5 and ap.param("MPC_THR_HOVER") == 0.5
    ap.arm(0.0)
    ap.takeoff(0.0, 1.5)
    t = _fly(ap, 0.0, 4.0)
    hover = (0.0, 0.0, 0.0, 0.5)
    ap.set_rates(t, np.zeros(3), 0.5)
    assert ap.set_offboard(t) == CommandResult.ACCEPTED
    z0 = ap.plant.x[2]
    t = _fly(ap, t, t + 2.0, rates=hover)
    assert ap.plant.x[2] == pytest.approx(z0, abs=0.05)


def test_px4_like_offboard_loss_returns_lands_disarms_then_offboard_again() -> None:
    ap = _px4_like()
    ap.arm(0.0)
    ap.takeoff(0.0, 1.5)
    t = _fly(ap, 0.0, 4.0)
    t = _fly(ap, t, t + 1.0, rates=(0.0, 0.0, 0.0, 0.5))
    ap.set_offboard(t)
    t = _fly(ap, t, t + 2.0, rates=(0.0, 0.0, 0.0, 0.5))
    ap.plant.x[0] += 3.0  # moved 3 m north of home (the test is about the way back)
    t_last = t
    t = _fly(ap, t, t + 0.5)
    assert ap.mode == FlightMode.RETURN
    fs = next(e for e in ap.events if e.kind == "failsafe")
    assert fs.t_s - t_last == pytest.approx(0.3, abs=0.02)
    high = 0.0
    while ap.armed and t < t_last + 40.0:
        t = _fly(ap, t, t + 0.1)
        high = max(high, -ap.plant.x[2])
    assert 4.7 < high < 5.6  # climbed to the return altitude (5 m)
    assert not ap.armed and abs(ap.plant.x[0]) < 0.5  # landed at home, disarmed
    modes = [e.detail for e in ap.events if e.kind == "mode"]
    assert modes[-3].startswith("offboard->return")
    assert modes[-2:] == ["return->land", "land->offboard landed"]  # back to OFFBOARD, disarmed
    touch = next(e.t_s for e in ap.events if e.kind == "disarmed")
    assert touch > fs.t_s + 4.0  # the landing detection waited its 4 s


def test_the_simulated_rate_response_is_as_late_as_px4_sihs() -> None:
    """The simulated autopilot (in-process and rnav mock-px4, the same defaults) follows a
    body-rate step as late as PX4 SIH's true rates followed rnav's setpoints: 84-96 ms to 63 %
    (best-lag fit; tests/px4 checks PX4's side), nothing before its dead time."""
    from sitl.mock_px4 import SIH_RATE_BANDWIDTH_1_S, SIH_SETPOINT_DELAY_S

    s = Settings()
    assert s.sim.rate_bandwidth_1_s == SIH_RATE_BANDWIDTH_1_S
    assert s.sim.setpoint_delay_s == SIH_SETPOINT_DELAY_S
    sim = Simulation(s.sim_spec(), load_world("empty"), seed=0)
    ap = sim.autopilot
    ap.arm(0.0)
    ap.takeoff(0.0, 1.5)
    t0 = _fly(ap, 0.0, 4.0, dt=0.004)
    hover = ap.hover_thrust_norm
    ap.set_rates(t0, np.zeros(3), hover)
    assert ap.set_offboard(t0) == CommandResult.ACCEPTED
    t0 = _fly(ap, t0, t0 + 0.5, dt=0.004, rates=(0.0, 0.0, 0.0, hover))
    t, w_at_dead = t0, None
    while ap.plant.x[10] < 0.632 and t < t0 + 0.5:
        t = _fly(ap, t, t + 0.001, dt=0.001, rates=(1.0, 0.0, 0.0, hover))
        if w_at_dead is None and t - t0 >= SIH_SETPOINT_DELAY_S - 0.005:
            w_at_dead = ap.plant.x[10]
    assert w_at_dead is not None and abs(w_at_dead) < 0.05  # the dead time: nothing yet
    assert 0.075 < t - t0 < 0.105, t - t0
