"""One control step, synchronous: state + risk points + reference -> controller -> supervisor -> command.

:class:`ControlStep` holds what lasts between steps (the reference, the supervisor's
action, the plan to bridge with, the commands sent for the latency compensation) and
answers each step with one :class:`Command`: fly a setpoint (the controller's, a bridged
plan, the brake's), or ask to land or to stop commanding. It does not sleep, send or
await: the async runtime calls :meth:`ControlStep.prepare`, runs the controller in the
control lane, and calls :meth:`ControlStep.conclude`; :meth:`ControlStep.run` does all
three in one call (tests, lock-step tools).
"""

from __future__ import annotations

import collections
import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from app.core.control.disturbance import NO_DISTURBANCE, Disturbance, DisturbanceEstimator
from app.core.control.fallback import BrakeController, stop_point
from app.core.control.hover import OnlineHoverThrust, ThrustWatch
from app.core.control.latency import predict_state
from app.core.control.nmpc import NmpcConfig
from app.core.control.output import rates_input
from app.core.control.quad_model import QuadParams
from app.core.control.weights import sigmoid_nu
from app.core.geometry import cos_tilt
from app.core.perception.ttc import RiskMemory
from app.core.types import FcStatus, FlightMode, NmpcResult, RateThrustSetpoint, Setpoint, VehicleState
from app.flight.controllers import Controller, ControlRequest, ControlResult, OutputMap
from app.flight.reference import Reference
from app.flight.supervisor import Action, Decision, GroundWatch, Inputs, Limits, decide, vet
from app.records.events import EventKind, EventSink

#: ``(kind, active, detail)``: a fault that lasts (see ``Runtime._episode``).
Episodes = Callable[[str, bool, str], None]

BRAKING = (Action.BRAKE, Action.BRAKE_FALLBACK)


class CommandKind(str, enum.Enum):
    """What the step asks of the rest of rnav."""

    FLY = "fly"  # send the setpoint (the controller's solution, or the NMPC braking)
    BRIDGE = "bridge"  # send the setpoint: the previous plan shifted to now
    BRAKE = "brake"  # send the setpoint: the optimiser-free brake
    LAND = "land"  # hand over to the autopilot's landing
    STOP = "stop"  # stop commanding at once
    NONE = "none"  # nothing to send this step


@dataclass(frozen=True)
class Command:
    """The step's one answer: ``setpoint`` for FLY / BRIDGE / BRAKE; ``reason`` for LAND / STOP."""

    kind: CommandKind
    setpoint: Setpoint | None = None
    reason: str = ""


@dataclass(frozen=True)
class StepContext:
    """What the mission sequence tells the step.

    Attributes
    ----------
    following : the mission is in flight (the reference follows the trajectory).
    commanding : rnav commands (offboard, or about to start it) and nothing stopped it.
    in_offboard : rnav started offboard and has not handed it back.
    stopping : a stop was asked for (the streamer is stopping).
    brake_requested : the mission asks to brake (an abort, no progress).
    perception_t_s : time stamp of the frame behind the newest risk points (None: never).
    """

    following: bool
    commanding: bool
    in_offboard: bool
    stopping: bool
    brake_requested: bool
    perception_t_s: float | None


@dataclass
class Pending:
    """A step between :meth:`ControlStep.prepare` and :meth:`ControlStep.conclude`."""

    now_s: float
    state: VehicleState | None
    status: FcStatus
    ctx: StepContext
    jump_m: float
    points_m: np.ndarray
    p_ref_m: np.ndarray
    request: ControlRequest | None  # None: nothing to solve (not commanding, no finite state)
    began_brake: bool = False  # this step starts a brake: the hold point is the stop point ahead
    ended_brake: bool = False  # this step ends a brake: the reference was planned again
    points_v_m_s: np.ndarray | None = None  # (K, 3) the points' velocities, NED m/s (None: all static)


@dataclass(frozen=True)
class StepReport:
    """What the step did, for the flight record and the status display."""

    result: ControlResult | None
    action: Action
    command: Command
    points_m: np.ndarray
    p_ref_m: np.ndarray
    min_ttc_s: float
    hover_thrust: float  # the normalised hover thrust the thrust mapping used (the online estimate)
    disturbance: Disturbance  # what the controller planned with beyond its model (the online estimate)
    points_v_m_s: np.ndarray | None = None  # (K, 3) the points' velocities, NED m/s (None: all static)


class ControlStep:
    """The control step of one flight (see the module docstring).

    Parameters
    ----------
    controller : the NMPC or a baseline.
    output : the NMPC plan -> setpoint mapping (bridging).
    reference : the mission's reference (shared with the mission sequence: it sets hold points).
    memory : the risk points of both perception loops.
    brake : the optimiser-free braking controller.
    limits : the supervisor's thresholds.
    cfg : the NMPC's configuration (horizon, inputs, r_safe, latency model).
    """

    def __init__(
        self,
        controller: Controller,
        output: OutputMap,
        reference: Reference,
        memory: RiskMemory,
        brake: BrakeController,
        limits: Limits,
        cfg: NmpcConfig,
        quad: QuadParams,
        *,
        adaptive_weights: bool,
        sigmoid: tuple[float, float, float],
        point_memory_s: float,
        late_ms: float,
        bridge_max_s: float,
        min_altitude_m: float,
        setpoint_latency_s: float,
        rates_sent: bool,
        hover_thrust: float,
        events: EventSink,
        episodes: Episodes,
        hover_estimator: OnlineHoverThrust | None = None,
        disturbance: DisturbanceEstimator | None = None,
        estimate_delay_s: float = 0.0,
        ground: GroundWatch | None = None,
        thrust_watch: ThrustWatch | None = None,
    ) -> None:
        self.controller, self.output, self.reference, self.memory = controller, output, reference, memory
        self.brake, self.limits, self.cfg, self.quad = brake, limits, cfg, quad
        self.adaptive_weights, self.sigmoid = adaptive_weights, sigmoid
        self.point_memory_s, self.late_ms, self.bridge_max_s = point_memory_s, late_ms, bridge_max_s
        self.min_altitude_m, self.setpoint_latency_s, self.rates_sent = min_altitude_m, setpoint_latency_s, rates_sent
        self.hover_thrust = hover_thrust
        #: the online hover-thrust estimate and what feeds it (None: the autopilot's value throughout)
        self.hover_estimator = hover_estimator
        #: the external-acceleration estimate (None: the NMPC plans without one)
        self.disturbance = disturbance
        # A new flight plans without a disturbance: the controller (a benchmark worker reuses
        # one NMPC build for its flights) must not keep the previous flight's estimate.
        self.use_disturbance(NO_DISTURBANCE)
        #: how old a state estimate is on arrival, s (the NMPC predicts from its own time)
        self.estimate_delay_s = estimate_delay_s
        self.events, self.episodes = events, episodes
        #: notice the vehicle held on the ground while commanded to climb, and the thrust lost in
        #: the air (both land; thrust_watch None: a setpoint mode without a normalised thrust)
        self.ground = ground if ground is not None else GroundWatch()
        self.thrust_watch = thrust_watch
        #: seconds held so far; the hover thrust needed over the autopilot's (NaN: not measured now)
        self.grounded_s, self.thrust_needed_ratio = 0.0, math.nan
        self._thrust_ratio = math.nan  # the last thrust sent over the hover thrust (NaN: none)
        self.action, self.fail_streak = Action.NORMAL, 0
        self.min_ttc_s, self.n_points = math.inf, 0
        self.last_result: ControlResult | None = None  # the newest result (status display)
        self._plan: NmpcResult | None = None  # the newest flown NMPC plan (bridging)
        self._plan_t = -math.inf
        self._prev_state: VehicleState | None = None
        # Rates commands sent (t, [collective N, rates rad/s]), for the latency compensation.
        self._cmd_t: collections.deque[float] = collections.deque(maxlen=64)
        self._cmd_u: collections.deque[np.ndarray] = collections.deque(maxlen=64)

    # ------------------------------------------------------------------ the three phases
    def prepare(self, now: float, state: VehicleState | None, status: FcStatus, ctx: StepContext) -> Pending:
        """Everything before the solve: the state's jump, the risk points, the reference."""
        jump = 0.0
        if state is not None:
            prev = self._prev_state
            if prev is not None and state.t_s > prev.t_s:
                jump = float(
                    np.linalg.norm(state.p_world_m - (prev.p_world_m + prev.v_world_m_s * (state.t_s - prev.t_s)))
                )
            self._prev_state = state
            self._observe(now, state, ctx)
        else:
            self._observe_nothing()
        if state is None or not state.is_finite():
            return Pending(now, state, status, ctx, jump, np.zeros((0, 3)), np.full(3, math.nan), None)
        # The supervisor's decision on what is known before the solve (brake or not), so that
        # the step that starts a brake already solves towards the stop point, and the step
        # that ends one follows the new reference (not the previous step's).
        pre = decide(self._inputs(now, state, status, ctx, jump, True), self.limits).action
        began = ended = False
        if pre == Action.BRAKE and self.action not in BRAKING:
            self._begin_brake(state)
            began = True
        elif pre == Action.NORMAL and self.action == Action.BRAKE and ctx.following:
            self.reference.replan(now, state)
            ended = True
        braking = (self.action in BRAKING or began) and not ended
        # While braking on stale perception the last obstacles stay constrained.
        t_pts = now if not braking else min(now, (ctx.perception_t_s or now) + self.point_memory_s)
        pts, vel, min_ttc = self.memory.current(t_pts, state.p_world_m, state.v_world_m_s)
        moving = vel if vel.any() else None
        self.min_ttc_s, self.n_points = min_ttc, len(pts)
        nu = sigmoid_nu(min_ttc, *self.sigmoid) if self.adaptive_weights else 1.0
        follow = ctx.following and not braking
        ref, p_ref = self.reference.at(now, state, pts, follow, self.memory.sensed)
        req = None
        if ctx.commanding:  # else the autopilot flies (take-off, its landing): nothing to solve
            t_plan, x_plan = self._planning_state(now, state, ctx.in_offboard)
            tracking = self.reference.tracking(p_ref, follow)
            req = ControlRequest(now, state, t_plan, x_plan, ref, tracking, pts, nu, moving, t_pts)
        return Pending(now, state, status, ctx, jump, pts, p_ref, req, began, ended, moving)

    def solve(self, pending: Pending) -> ControlResult | None:
        """The controller (thread-safe with respect to the event loop: touches only the controller)."""
        return None if pending.request is None else self.controller.solve(pending.request)

    def conclude(self, p: Pending, result: ControlResult | None, took_ms: float | None = None) -> StepReport:
        """The supervisor's decision on the result, and the command. ``took_ms``: how long the
        step took (default: the result's own wall time; lock-step: the modelled one)."""
        now, state, ctx = p.now_s, p.state, p.ctx
        if result is not None:
            result = vet(result, result.solve_ms if took_ms is None else took_ms, self.late_ms)
        # Not commanding, nothing was solved and nothing failed.
        ok = result.ok if result is not None else (not ctx.commanding and state is not None and state.is_finite())
        if result is not None:
            self.last_result = result
            self.episodes("nmpc_failed", not ok, f"NMPC step failed ({result.status.name}, {result.solve_ms:.1f} ms)")
        self.fail_streak = 0 if ok else self.fail_streak + 1
        decision = decide(self._inputs(now, state, p.status, ctx, p.jump_m, ok), self.limits)
        self._transition(p, decision)
        cmd = self._command(now, state, decision, result)
        sp = cmd.setpoint
        if sp is not None and not ctx.stopping:  # the autopilot flies the last one sent until the next
            thrust = getattr(sp, "thrust_norm", None)
            self._thrust_ratio = (math.nan if thrust is None else thrust) / self.hover_thrust
            if self.thrust_watch is not None and thrust is not None and state is not None and ctx.in_offboard:
                c = cos_tilt(state.q_wxyz)
                if c > STEADY_COS_TILT:  # near level (see ThrustWatch)
                    self.thrust_watch.command(now, thrust * c)
        if sp is not None and not ctx.stopping and isinstance(sp, RateThrustSetpoint):
            self._cmd_t.append(now)
            self._cmd_u.append(rates_input(sp, self.quad, self.hover_thrust))
            if self.disturbance is not None:
                self.disturbance.command(now, float(self._cmd_u[-1][0]))
            if (
                self.hover_estimator is not None
                and state is not None
                and ctx.in_offboard
                and _steady(state)
                and not self.ground.low(-float(state.p_world_m[2]))
            ):
                # Only near hover: in a hard manoeuvre the thrust's direction changes within the
                # command's delay, and the measured acceleration is not the model's (a window with
                # such a step is not fused: see HoverFeed).
                self.hover_estimator.command(now, sp.thrust_norm * cos_tilt(state.q_wxyz))
        return StepReport(
            result,
            decision.action,
            cmd,
            p.points_m,
            p.p_ref_m,
            self.min_ttc_s,
            self.hover_thrust,
            self.disturbance_in_use,
            p.points_v_m_s,
        )

    def run(self, now: float, state: VehicleState | None, status: FcStatus, ctx: StepContext) -> StepReport:
        """:meth:`prepare`, :meth:`solve`, :meth:`conclude` in one call."""
        p = self.prepare(now, state, status, ctx)
        return self.conclude(p, self.solve(p))

    # ------------------------------------------------------------------ helpers
    def use_hover_thrust(self, hover_thrust: float) -> None:
        """Map thrust through ``hover_thrust`` from now on: the plan's output, the controller,
        the braking controller and the latency compensation alike."""
        self.hover_thrust = hover_thrust
        self.output.hover_thrust = hover_thrust
        self.controller.use_hover_thrust(hover_thrust)
        self.brake.hover_thrust = hover_thrust

    def use_disturbance(self, d: Disturbance) -> None:
        """Plan with the disturbance ``d`` from now on: the controller and the latency
        compensation alike."""
        self.disturbance_in_use = d
        self.controller.use_disturbance(d)

    def _observe(self, now: float, state: VehicleState, ctx: StepContext) -> None:
        """Feed the estimates (hover thrust, disturbance) and the ground watch with ``state``."""
        flying = ctx.in_offboard and ctx.commanding and state.is_finite()
        if not flying:
            self._observe_nothing()
        # On the ground (or near it) the ground carries part of the weight: neither estimate
        # learns there (a vehicle held on the ground at full thrust would teach the hover
        # estimate a hover thrust that hides it from the ground watch).
        airborne = flying and not self.ground.low(-float(state.p_world_m[2]))
        est = self.hover_estimator
        if est is not None and airborne:
            hover = est.state(state.t_s, -float(state.v_world_m_s[2]))
            if hover is not None:
                self.use_hover_thrust(hover)
        dist = self.disturbance
        if dist is not None and airborne and _steady(state):
            d = dist.state(state.t_s - self.estimate_delay_s, state.v_world_m_s, state.q_wxyz)
            if d is not None:
                self.use_disturbance(d)
        elif dist is not None:
            # As the hover-thrust estimate: only near level, steady flight. In a hard manoeuvre
            # (or chattering against a wall) the thrust's direction turns within the command's
            # delay and the residual is the rate loop's lag, not a force: fused, it grew a
            # phantom 0.1 m/s^2 push while the NMPC chattered at the wall of
            # tests/app/test_faults.py::test_no_progress_holds_then_lands.
            dist.interrupt()
        if flying:
            h, v_up = -float(state.p_world_m[2]), -float(state.v_world_m_s[2])
            self.grounded_s = self.ground.update(now, h, v_up, self._thrust_ratio)
            watch = self.thrust_watch
            if watch is not None:
                watch.state(state.t_s, v_up)
                self.thrust_needed_ratio = watch.ratio(state.t_s)

    def _observe_nothing(self) -> None:
        self.ground.reset()
        self.grounded_s = 0.0
        self.thrust_needed_ratio = math.nan
        if self.thrust_watch is not None:
            self.thrust_watch.reset()

    def _inputs(
        self, now: float, state: VehicleState | None, status: FcStatus, ctx: StepContext, jump_m: float, ok: bool
    ) -> Inputs:
        pilot = ctx.in_offboard and status.mode not in (FlightMode.OFFBOARD,) and not ctx.stopping
        return Inputs(
            now_s=now,
            state_t_s=None if state is None else state.t_s,
            state_finite=state is not None and state.is_finite(),
            state_jump_m=jump_m,
            perception_t_s=ctx.perception_t_s,
            nmpc_ok=ok,
            nmpc_fail_streak=self.fail_streak if not ok else 0,
            link_ok=status.connected,
            pilot_override=pilot,
            brake_requested=ctx.brake_requested,
            grounded_s=self.grounded_s,
            thrust_needed_ratio=self.thrust_needed_ratio,
        )

    def _begin_brake(self, state: VehicleState) -> None:
        self.brake.reset()
        self.reference.hold_at(state, self.stop_point(state))

    def _transition(self, p: Pending, decision: Decision) -> None:
        now, state = p.now_s, p.state
        if decision.action == self.action:
            return
        self.events(
            now,
            EventKind.ACTION,
            f"{self.action.value}->{decision.action.value}",
            action=decision.action.value,
            reasons=decision.reasons,
        )
        if decision.action in BRAKING and state is not None:
            if not p.began_brake:
                self._begin_brake(state)
        elif decision.action == Action.BRIDGE:
            self.brake.reset()  # if it brakes (nothing to bridge with), from where it is now
        ended = self.action in BRAKING and decision.action == Action.NORMAL
        if ended and state is not None and p.ctx.following and not p.ended_brake:
            self.reference.replan(now, state)
        self.action = decision.action

    def _command(
        self, now: float, state: VehicleState | None, decision: Decision, result: ControlResult | None
    ) -> Command:
        a = decision.action
        why = "; ".join(decision.reasons)
        if a == Action.STOP:
            return Command(CommandKind.STOP, reason=why)
        if a == Action.LAND:
            return Command(CommandKind.LAND, reason=why)
        if a == Action.BRAKE_FALLBACK:
            return (
                Command(CommandKind.BRAKE, self.brake.step(now, state))
                if state is not None
                else Command(CommandKind.NONE)
            )
        if a == Action.BRIDGE:
            if self._plan is not None and now - self._plan_t < self.bridge_max_s:
                return Command(CommandKind.BRIDGE, self.bridge(now))
            if state is not None:
                return Command(CommandKind.BRAKE, self.brake.step(now, state))
            return Command(CommandKind.NONE)
        if result is not None and result.ok and result.setpoint is not None:
            if result.plan is not None:
                self._plan, self._plan_t = result.plan, now
            return Command(CommandKind.FLY, result.setpoint)
        return Command(CommandKind.NONE)

    def bridge(self, now: float) -> Setpoint:
        """The newest flown plan, shifted by the time since it was computed."""
        assert self._plan is not None
        return self.output.shifted(now, self._plan, now - self._plan_t)

    def bridgeable(self, setpoint_t_s: float) -> bool:
        """The setpoint of time ``setpoint_t_s`` came from a plan that can be bridged."""
        return self._plan is not None and self._plan_t == setpoint_t_s

    def stop_point(self, state: VehicleState) -> np.ndarray:
        """Where a brake from ``state`` stops (never below the ground barrier's floor) (3,)."""
        return stop_point(state.p_world_m, state.v_world_m_s, self.brake.decel, self.min_altitude_m)

    def _planning_state(self, now: float, state: VehicleState, in_offboard: bool) -> tuple[float, np.ndarray]:
        """(time, state (13,)) the NMPC plans from: with ``vehicle.setpoint_latency_s`` and the
        rates model sending rates, the estimate predicted from its own time (its arrival less
        ``vehicle.estimate_delay_s``) to when this step's setpoint takes effect (the dead time
        ahead), under the commands already sent and the external acceleration; else the estimate."""
        lat = self.setpoint_latency_s
        x = state.as_vector()
        if lat <= 0.0 or not self.rates_sent or not self._cmd_t or not in_offboard:
            return state.t_s, x
        t1 = now + lat
        cmd_t, cmd_u = np.fromiter(self._cmd_t, float), np.array(self._cmd_u)
        t0 = state.t_s - self.estimate_delay_s
        return t1, predict_state(
            x, t0, t1, cmd_t, cmd_u, lat, self.quad, self.cfg.inputs, disturbance=self.disturbance_in_use
        )


#: The hover-thrust estimate learns from steps flown this close to level (cos of the tilt), and
#: with body rates below this (rad/s).
STEADY_COS_TILT, STEADY_RATE_RAD_S = math.cos(math.radians(20.0)), 0.5


def _steady(state: VehicleState) -> bool:
    return (
        cos_tilt(state.q_wxyz) > STEADY_COS_TILT and float(np.linalg.norm(state.omega_body_rad_s)) < STEADY_RATE_RAD_S
    )
