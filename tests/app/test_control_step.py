"""The synchronous control step, without asyncio or a simulator: controller -> supervisor -> command.

A scripted controller stands in for the NMPC (a plan it returns, a status it is told to
return), so each policy of the supervisor is checked on its own: fly, refuse a late or
non-finite plan and bridge it, brake when the bridge is too old, stop on a stale state,
land on stale perception, nothing solved while not commanding, the baselines under the
same rules, and the mission-level verdicts.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from app.core.control.fallback import BrakeController
from app.core.perception.ttc import RiskMemory
from app.core.types import FcStatus, FlightMode, NmpcResult, NmpcStatus, RateThrustSetpoint, RiskPoint, VehicleState
from app.flight.build import build_control_step
from app.flight.control import CommandKind, ControlStep, StepContext
from app.flight.controllers import ControlRequest, ControlResult, OutputMap
from app.flight.requests import Requests
from app.flight.supervisor import Action, GoalProgress, MissionLimits, mission_verdict
from app.settings import Settings
from tests.missions import straight_north

ALT = 1.5


class Scripted:
    """A controller that returns a hover plan with the status it is given (and counts its calls)."""

    name = "scripted"

    def __init__(self, output: OutputMap, n: int) -> None:
        self.output, self.n = output, n
        self.status = NmpcStatus.OK
        self.solve_ms = 1.0
        self.nan = False
        self.calls = 0
        self.thrust_over_weight = 1.0  # the plan's collective thrust over the weight

    def reset(self) -> None:
        pass

    def use_hover_thrust(self, hover_thrust: float) -> None:
        pass

    def use_disturbance(self, d: Any) -> None:
        self.disturbance = d

    def solve(self, req: ControlRequest) -> ControlResult:
        self.calls += 1
        q = self.output.quad
        # collective N, rates: a marker per call
        u = np.array([self.thrust_over_weight * q.mass_kg * 9.81, 0.1 * self.calls, 0.0, 0.0])
        x = np.tile(req.x_plan, (self.n + 1, 1))
        if self.nan:
            x[3, 0] = math.nan
        plan = NmpcResult(self.status, u, x, np.tile(u, (self.n, 1)), 0.0, math.inf, self.solve_ms, 3, req.nu)
        sp = self.output(req.now_s, plan) if plan.ok else None
        return ControlResult(self.status, sp, plan, self.solve_ms, 3, 0.0, req.nu)


def _state(t: float, north: float = 0.0, v_north: float = 0.0, alt: float = ALT, v_up: float = 0.0) -> VehicleState:
    s = VehicleState.hover(t)
    s.p_world_m[:] = [north, 0.0, -alt]
    s.v_world_m_s[:] = [v_north, 0.0, -v_up]
    return s


def _status(t: float, mode: FlightMode = FlightMode.OFFBOARD) -> FcStatus:
    return FcStatus(t, True, mode, True, math.nan, math.nan, True)


def _ctx(**kw: Any) -> StepContext:
    base = dict(following=True, commanding=True, in_offboard=True, stopping=False, brake_requested=False)
    base.update(kw)
    base.setdefault("perception_t_s", None)
    return StepContext(**base)  # type: ignore[arg-type]


@pytest.fixture()
def step(sim_settings: Settings) -> tuple[ControlStep, Scripted, list[tuple[str, str]]]:
    s = sim_settings.with_overrides({"vehicle": {"hover_thrust": 0.5}})
    quad = s.controller_quad()
    cfg = s.nmpc_config()
    events: list[tuple[str, str]] = []
    memory = RiskMemory(s.perception.point_memory_s, cfg.max_points, cfg.r_safe_m)
    brake = BrakeController(quad, 0.5, min_altitude_m=s.nmpc.min_altitude_m)
    # Built as the tracking baseline (no NMPC to compile), then given the scripted controller.
    ctl = build_control_step(
        s.with_overrides({"runtime": {"controller": "tracking"}}),
        straight_north(20.0),
        quad,
        None,  # type: ignore[arg-type]
        memory,
        brake,
        lambda t, kind, detail, **kw: events.append((kind, detail)),
        lambda kind, active, detail: events.append((f"episode:{kind}", str(active))),
    )
    scripted = Scripted(ctl.output, cfg.horizon_steps)
    ctl.controller = scripted
    ctl.reference.start(_state(0.0))
    return ctl, scripted, events


def _fly(ctl: ControlStep, t: float, **ctx: Any) -> Any:
    ctx.setdefault("perception_t_s", t)
    return ctl.run(t, _state(t), _status(t), _ctx(**ctx))


def test_a_solved_step_is_flown(step: Any) -> None:
    ctl, sc, _ = step
    rep = _fly(ctl, 1.0)
    assert rep.action == Action.NORMAL and rep.command.kind == CommandKind.FLY
    assert isinstance(rep.command.setpoint, RateThrustSetpoint)
    assert sc.calls == 1


def test_a_failed_step_bridges_the_previous_plan_then_brakes_when_it_is_too_old(step: Any) -> None:
    ctl, sc, events = step
    flown = _fly(ctl, 1.0).command.setpoint
    sc.status = NmpcStatus.QP_FAILED
    rep = _fly(ctl, 1.005)
    assert rep.action == Action.BRIDGE and rep.command.kind == CommandKind.BRIDGE
    # The bridged setpoint is the flown plan's (marker 0.1 rad/s of call 1), not the failed one's.
    assert rep.command.setpoint.roll_rate_rad_s == pytest.approx(flown.roll_rate_rad_s)
    assert ("episode:nmpc_failed", "True") in events
    rep = _fly(ctl, 1.0 + ctl.bridge_max_s + 0.01)  # the plan is older than the bridge may fly
    assert rep.action == Action.BRIDGE and rep.command.kind == CommandKind.BRAKE


def test_a_step_past_late_ms_is_refused_one_within_it_is_flown(step: Any) -> None:
    ctl, sc, _ = step
    _fly(ctl, 1.0)
    sc.solve_ms = ctl.late_ms - 1.0
    assert _fly(ctl, 1.005).command.kind == CommandKind.FLY
    sc.solve_ms = ctl.late_ms + 1.0
    rep = _fly(ctl, 1.010)
    assert rep.result.status == NmpcStatus.QP_FAILED and rep.command.kind == CommandKind.BRIDGE


def test_a_non_finite_plan_is_no_plan(step: Any) -> None:
    ctl, sc, _ = step
    _fly(ctl, 1.0)
    sc.nan = True
    rep = _fly(ctl, 1.005)
    assert not rep.result.ok and rep.command.kind == CommandKind.BRIDGE


def test_sustained_failure_falls_back_to_the_brake(step: Any) -> None:
    ctl, sc, _ = step
    _fly(ctl, 1.0)
    sc.status = NmpcStatus.NAN
    kinds = [_fly(ctl, 1.0 + 0.005 * k).action for k in range(1, ctl.limits.nmpc_fail_steps + 3)]
    assert kinds[0] == Action.BRIDGE and kinds[-1] == Action.BRAKE_FALLBACK


def test_a_stale_state_stops_commanding(step: Any) -> None:
    ctl, _, _ = step
    now = 2.0
    old = _state(now - ctl.limits.state_stop_age_s - 0.01)
    rep = ctl.run(now, old, _status(now), _ctx(perception_t_s=now))
    assert rep.action == Action.STOP and rep.command.kind == CommandKind.STOP and rep.command.setpoint is None


def test_stale_perception_brakes_then_lands(step: Any) -> None:
    ctl, _, _ = step
    lim = ctl.limits
    rep = _fly(ctl, 3.0, perception_t_s=3.0 - lim.perception_hover_age_s - 0.01)
    assert rep.action == Action.BRAKE and rep.command.kind == CommandKind.FLY  # the NMPC brakes
    rep = _fly(ctl, 3.0, perception_t_s=3.0 - lim.perception_land_age_s - 0.01)
    assert rep.action == Action.LAND and rep.command.kind == CommandKind.LAND


def test_the_pilot_taking_over_stops_commanding(step: Any) -> None:
    ctl, _, _ = step
    rep = ctl.run(1.0, _state(1.0), _status(1.0, FlightMode.POSITION), _ctx(perception_t_s=1.0))
    assert rep.command.kind == CommandKind.STOP and "pilot" in rep.command.reason


def test_nothing_is_solved_while_not_commanding(step: Any) -> None:
    ctl, sc, _ = step
    rep = _fly(ctl, 1.0, commanding=False, in_offboard=False)
    assert sc.calls == 0 and rep.result is None and rep.command.kind == CommandKind.NONE
    assert rep.action == Action.NORMAL  # not a failure


def test_a_brake_holds_at_the_stop_point_ahead(step: Any) -> None:
    ctl, _, _ = step
    _fly(ctl, 1.0)
    st = _state(1.005, north=2.0, v_north=5.0)
    ctl.run(1.005, st, _status(1.005), _ctx(perception_t_s=1.005, brake_requested=True))
    assert ctl.action == Action.BRAKE
    hold = ctl.reference.hold_point
    assert hold is not None and hold[0] > st.p_world_m[0] + 1.0  # ahead, where a brake stops


def _hold(ctl: ControlStep, seconds: float, alt: float, v_up: float = 0.0) -> list[Any]:
    """Steps at 200 Hz for ``seconds`` with the vehicle held at ``alt`` (m), rising at ``v_up``."""
    reps = []
    for k in range(int(seconds * 200)):
        t = 1.0 + k / 200
        reps.append(ctl.run(t, _state(t, alt=alt, v_up=v_up), _status(t), _ctx(perception_t_s=t)))
    return reps


def test_held_on_the_ground_while_commanding_a_climb_lands(step: Any) -> None:
    ctl, sc, _ = step
    sc.thrust_over_weight = 1.6  # the plan asks for 0.6 g up
    reps = _hold(ctl, ctl.limits.ground_contact_s + 0.2, alt=0.05)
    assert reps[0].action == Action.NORMAL
    assert reps[-1].action == Action.LAND and reps[-1].command.kind == CommandKind.LAND
    assert "on the ground" in reps[-1].command.reason
    t_land = next(k for k, r in enumerate(reps) if r.action == Action.LAND) / 200
    assert ctl.limits.ground_contact_s <= t_land <= ctl.limits.ground_contact_s + 0.02


@pytest.mark.parametrize(
    ("alt", "v_up", "thrust_over_weight"),
    [(ALT, 0.0, 1.6), (0.05, 1.0, 1.6), (0.05, 0.0, 1.0)],
    ids=["in_the_air", "rising", "hover_thrust"],
)
def test_the_ground_watch_lets_a_vehicle_fly(step: Any, alt: float, v_up: float, thrust_over_weight: float) -> None:
    ctl, sc, _ = step
    sc.thrust_over_weight = thrust_over_weight
    reps = _hold(ctl, 2.0 * ctl.limits.ground_contact_s, alt=alt, v_up=v_up)
    assert all(r.action == Action.NORMAL for r in reps)


def test_the_cbf_filter_baseline_is_under_the_same_supervisor(sim_settings: Settings) -> None:
    """A baseline's failed step is bridged like the NMPC's: with no plan to bridge it brakes."""
    s = sim_settings.with_overrides({"vehicle": {"hover_thrust": 0.5}, "runtime": {"controller": "cbf_qp"}})
    quad, cfg = s.controller_quad(), s.nmpc_config()
    memory = RiskMemory(s.perception.point_memory_s, cfg.max_points, cfg.r_safe_m)
    ctl = build_control_step(
        s,
        straight_north(20.0),
        quad,
        None,  # type: ignore[arg-type]
        memory,
        BrakeController(quad, 0.5),
        lambda *a, **k: None,
        lambda *a: None,
    )
    ctl.reference.start(_state(0.0))
    rep = _fly(ctl, 1.0)
    assert rep.command.kind == CommandKind.FLY and rep.result.plan is None
    ctl.late_ms = -1.0  # every step now too late
    rep = _fly(ctl, 1.005)
    assert rep.action == Action.BRIDGE and rep.command.kind == CommandKind.BRAKE


def test_requests_keep_the_first_reason() -> None:
    r = Requests()
    assert not r.stopping and r.stop("a") and not r.stop("b") and r.stop_reason == "a"
    assert r.land("x") and not r.land("y") and r.land_reason == "x"
    assert r.brake("z") and r.braking


def test_mission_verdicts() -> None:
    lim = MissionLimits(goal_blocked_s=1.0, no_progress_s=5.0, time_limit_s=60.0, r_safe_m=0.6, goal_radius_m=1.0)
    goal = np.array([20.0, 0.0, -1.5])
    g = GoalProgress(goal, best_t_s=0.0)
    g.update(0.0, np.zeros(3), np.zeros((0, 3)), True, lim)
    assert mission_verdict(1.0, 0.0, g, lim) is None
    assert mission_verdict(5.5, 0.0, g, lim).kind == "no_progress"
    g.update(5.0, np.array([10.0, 0, -1.5]), goal[None] + 0.1, True, lim)  # progress, goal blocked
    assert mission_verdict(5.5, 0.0, g, lim) is None
    v = mission_verdict(6.1, 0.0, g, lim)
    assert v is not None and v.kind == "goal_blocked" and v.unsafe
    g.update(58.0, np.array([15.0, 0, -1.5]), np.zeros((0, 3)), True, lim)  # progress, unblocked
    v = mission_verdict(61.0, 0.0, g, lim)
    assert v is not None and v.kind == "time_limit" and not v.unsafe
    g.update(62.0, goal, np.zeros((0, 3)), True, lim)
    assert g.reached and g.t_reached_s == 62.0


def test_one_frames_phantom_at_the_goal_does_not_block_it() -> None:
    """A point within r_safe of the goal that one frame saw (the memory keeps it for seconds)
    does not end the mission; three frames' do (a real flight against the MAVLink mock ended
    'goal blocked' on one completed-depth point 1.35 m in front of a pole)."""
    lim = MissionLimits(goal_blocked_s=0.5, no_progress_s=15.0, time_limit_s=60.0, r_safe_m=0.5, goal_radius_m=1.0)
    goal = np.array([14.0, 0.0, -1.5])
    mem = RiskMemory(memory_s=3.0, max_points=20, r_safe_m=0.5)
    phantom = RiskPoint(np.array([14.35, 0.18, -1.24]), 1.2, (160, 120), 3.5)
    mem.add(0.0, [phantom])
    g = GoalProgress(goal, best_t_s=0.0)
    here = np.array([12.0, 0.0, -1.5])
    for t in np.arange(0.0, 2.0, 0.005):
        g.update(float(t), here, mem.positions(), True, lim, mem.frames_seeing)
        assert mission_verdict(float(t), 0.0, g, lim) is None
    for k in (1, 2):  # seen again: a surface
        mem.add(2.0 + 0.033 * k, [phantom])
    for t in np.arange(2.1, 2.7, 0.005):
        g.update(float(t), here, mem.positions(), True, lim, mem.frames_seeing)
    v = mission_verdict(2.7, 0.0, g, lim)
    assert v is not None and v.kind == "goal_blocked"


def test_the_completions_far_field_at_the_goal_does_not_block_it() -> None:
    """Points that only the completion put there (no sensed depth at their pixels) are no
    evidence of a surface, however many frames repeat them: in a world empty but for one
    moving sphere, the far field put surfaces 5 m ahead frame after frame and three dev flights
    ended "goal blocked" 2-4 m short of a free goal. The sensor's own points are."""
    lim = MissionLimits(goal_blocked_s=0.5, no_progress_s=15.0, time_limit_s=60.0, r_safe_m=0.5, goal_radius_m=1.0)
    goal = np.array([14.0, 0.0, -1.5])
    here = np.array([9.0, 0.0, -1.5])
    for sensed, blocked in ((False, False), (True, True)):
        mem = RiskMemory(memory_s=3.0, max_points=20, r_safe_m=0.5)
        g = GoalProgress(goal, best_t_s=0.0)
        point = RiskPoint(np.array([14.2, 0.1, -1.4]), 1.2, (160, 120), 5.0, sensed=sensed)
        for t in np.arange(0.0, 2.0, 0.005):
            if round(t / 0.005) % 7 == 0:  # a frame every 35 ms
                mem.add(float(t), [point])
            g.update(float(t), here, mem.positions(), True, lim, mem.frames_seeing)
        v = mission_verdict(2.0, 0.0, g, lim)
        assert (v is not None and v.kind == "goal_blocked") == blocked


def test_the_step_that_starts_a_brake_already_solves_towards_the_stop_point(step: Any) -> None:
    """The braking-step order: the supervisor's brake decision comes before the reference, so
    the first braking step's reference is the stop point at rest, not the trajectory's node."""
    ctl, _, events = step
    _fly(ctl, 1.0)
    st = _state(1.005, north=2.0, v_north=5.0)
    rep = ctl.run(1.005, st, _status(1.005), _ctx(perception_t_s=1.005, brake_requested=True))
    assert rep.action == Action.BRAKE
    np.testing.assert_allclose(rep.p_ref_m, ctl.stop_point(st))
    # ... and the step that ends it follows the new reference, planned from where it is.
    st2 = _state(1.5, north=4.0, v_north=0.2)
    rep = ctl.run(1.5, st2, _status(1.5), _ctx(perception_t_s=1.5))
    assert rep.action == Action.NORMAL
    assert ("replan" in [k for k, _ in events]) and np.linalg.norm(rep.p_ref_m - st2.p_world_m) < 0.5


def test_no_simulator_field_reaches_the_controllers_model(settings: Settings) -> None:
    """The simulator's mass error is the plant's (sim.plant_mass_scale), never the NMPC's: a real
    flight with a sim profile flies rnav's vehicle settings (the named change of the redesign)."""
    heavy = settings.with_overrides({"sim": {"plant_mass_scale": 1.2, "drag_coeff_1_s": 0.3}})
    assert heavy.controller_quad() == settings.controller_quad()
    assert heavy.plant_quad().mass_kg == pytest.approx(1.2 * settings.vehicle.mass_kg)
    assert heavy.plant_quad().drag_coeff_1_s == 0.3


def test_the_core_configs_come_whole_from_the_settings(settings: Settings) -> None:
    """The core configurations have no defaults: each field comes from a setting, a field no
    setting gives (or a name the configuration lacks) is an error, not a silent default."""
    import dataclasses

    from app.core.control.nmpc import NmpcConfig
    from app.settings import derive

    for cfg in (settings.nmpc_config(), settings.perception_config()):
        assert all(f.default is dataclasses.MISSING for f in dataclasses.fields(cfg))
    assert settings.nmpc_config().cbf_lambda == settings.nmpc.cbf_lambda
    assert settings.nmpc_config().r_safe_m == settings.vehicle.r_safe_m
    assert settings.perception_config().selector.size_m == settings.vehicle.size_m
    assert settings.perception_config().completion.order == settings.perception.completion.order
    with pytest.raises(TypeError, match="r_safe_m: no setting gives it"):
        derive(NmpcConfig, settings.nmpc, rate_tau_s=None, fov=None)
    with pytest.raises(TypeError, match="no field"):
        derive(NmpcConfig, settings.nmpc, settings.vehicle, rate_tau_s=None, max_points=20, typo=1)


def test_the_plan_starts_from_the_estimates_own_time(step: Any) -> None:
    """An estimate ``vehicle.estimate_delay_s`` old on arrival is predicted from its own time: at
    2 m/s north, 20 ms more of prediction puts the planning state 4 cm further north."""
    ctl, _, _ = step
    _fly(ctl, 0.0)
    st = _state(0.005, v_north=2.0)
    plans = {}
    for delay in (0.0, 0.02):
        ctl.estimate_delay_s = delay
        p = ctl.prepare(0.005, st, _status(0.005), _ctx(perception_t_s=0.005))
        plans[delay] = p.request.x_plan
    assert plans[0.02][0] - plans[0.0][0] == pytest.approx(0.04, abs=2e-3)


def test_the_disturbance_estimate_reaches_the_controller(step: Any) -> None:
    """Hover commands while the estimates accelerate 0.5 m/s^2 north: the force the step
    learns goes to the controller and into the record's report."""
    ctl, scripted, _ = step
    assert ctl.disturbance is not None
    rep = None
    for k in range(200):  # 1 s
        t = k * 0.005
        s = _state(t, north=0.25 * t * t, v_north=0.5 * t)
        rep = ctl.run(t, s, _status(t), _ctx(perception_t_s=t))
    assert rep is not None and rep.disturbance.force_m_s2[0] > 0.1
    assert scripted.disturbance is rep.disturbance


def test_a_new_flight_does_not_inherit_the_previous_flights_disturbance(
    sim_settings: Settings, nmpc_rates: Any
) -> None:
    """One NMPC build serves many flights (a benchmark worker's): a new flight's control step
    plans without the disturbance the previous flight estimated (it did: the same flight
    flown twice in one process came out different, 0.67 then 0.71 m clearance)."""
    from app.core.control.disturbance import Disturbance

    s = sim_settings
    quad, cfg = s.controller_quad(), s.nmpc_config()
    nmpc_rates.set_disturbance(Disturbance(np.array([0.3, -0.2, 0.5]), 0.1))
    ctl = build_control_step(
        s,
        straight_north(20.0),
        quad,
        nmpc_rates,
        RiskMemory(s.perception.point_memory_s, cfg.max_points, cfg.r_safe_m),
        BrakeController(quad, 0.5, min_altitude_m=s.nmpc.min_altitude_m),
        lambda t, kind, detail, **kw: None,
        lambda kind, active, detail: None,
    )
    assert not nmpc_rates.disturbance.as_vector().any()
    assert not ctl.disturbance_in_use.as_vector().any()
