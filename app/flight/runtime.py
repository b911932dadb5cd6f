"""The concurrent loops that fly a mission: perception, control, setpoint stream, watchdog.

One :class:`Runtime` flies one mission through whatever drivers it is given (mock or
real) on whatever clock (wall or lock-step simulated): the same code in every case.

Loops (each sleeps to absolute deadlines, each input carries its time stamp):

- ``raw perception``: every camera frame, risk points from the sensed depth alone
  (short range, camera rate);
- ``network perception``: whenever the depth network is free, the newest frame through
  the network, depth completion and risk selection (long range, at the network's own
  rate: a network slower than the camera costs range, not safety); the points of both
  feed one short-term memory;
- ``control`` (``control_rate_hz``): state, risk points, reference -> NMPC -> setpoint, with
  the supervisor's decision applied (bridge, brake, land, stop);
- ``setpoint stream`` (``setpoint_rate_hz``): sends the newest setpoint; one older than
  ``setpoint_max_age_s`` stops offboard instead (MAVSDK would resend it forever);
- the mission sequence itself: connect, arm, take off, offboard, fly, hold, land.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from app.core.control.fallback import BrakeController
from app.core.control.nmpc import Nmpc
from app.core.perception.depth_net import DepthNet
from app.core.state_history import StateHistory
from app.core.types import FlightMode, VehicleState
from app.flight.build import build_control_step, build_memory, mission_limits, warm_up_control
from app.flight.control import ControlStep
from app.flight.controllers import Controller
from app.flight.faultlog import FaultLog
from app.flight.loop import IDLE_SNAPSHOT, ControlLoop, Progress
from app.flight.perceive import PerceptionLoops
from app.flight.phase import Phase
from app.flight.preflight import ensure_autopilot, read_hover_thrust, read_takeoff_acceptance, takeoff_request_m
from app.flight.requests import Requests
from app.flight.stream import SetpointStream
from app.flight.supervisor import GoalProgress, mission_verdict
from app.mission import Mission, MissionState
from app.records.events import EventKind
from app.records.record import FlightRecorder
from app.records.view import FlightView
from app.settings import Settings
from drivers.base import FlightController, FlightControllerError, RgbdCamera
from drivers.clock import Clock

log = logging.getLogger(__name__)


@dataclass
class Outcome:
    """How the mission ended, from rnav's point of view."""

    state: MissionState
    reason: str = ""
    reached_goal: bool = False
    t_start_s: float = math.nan
    t_end_s: float = math.nan
    faults: list[str] = field(default_factory=list)
    t_offboard_s: float = math.nan
    t_goal_s: float = math.nan
    setpoint_send_t_s: list[float] = field(default_factory=list)
    bridged_sends: int = 0

    @property
    def time_to_goal_s(self) -> float:
        """From the start of offboard flight to the goal, s (NaN if never reached)."""
        return self.t_goal_s - self.t_offboard_s


def build_nmpc(settings: Settings) -> Nmpc:
    return Nmpc(
        settings.controller_quad(),
        settings.nmpc_config(),
        codegen=settings.nmpc.codegen,
        cache_dir=settings.nmpc.cache_dir,
    )


def _num(x: float) -> float | None:
    return round(float(x), 4) if math.isfinite(x) else None


async def wait_until(clock: Clock, cond: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.02) -> None:
    """Poll ``cond`` every ``poll_s`` until it holds; after ``timeout_s`` a
    :class:`FlightControllerError` (``what``: timeout)."""
    t_end = clock.now() + timeout_s
    while not cond():
        if clock.now() > t_end:
            raise FlightControllerError(what, "timeout", f"not done within {timeout_s:.0f} s")
        await clock.sleep(poll_s)


class Runtime:
    """Flies one mission.

    Parameters
    ----------
    settings, mission : what to fly and how.
    fc, camera : the drivers.
    net : the depth network (None: sensed depth only).
    clock : wall or lock-step.
    recorder : where the flight is recorded.
    truth : the simulator's ground-truth state (None on a real drone: the estimate is recorded).
    progress : called about once per second with a :class:`Progress`.
    nmpc : a prebuilt solver (benchmarks reuse one); built from the settings otherwise.
    connect_drivers : connect the flight controller and start the camera first (False when
        a long-running service keeps them connected between missions).
    cancel_action : what a cancelled mission (SIGTERM, an abort) leaves: ``land`` (rnav
        commands the autopilot's landing and waits for the disarm) or ``hold`` (offboard
        stopped, the autopilot holds: the caller decides next, as ``rnav serve`` does).
    wrap_controller : wraps the controller built for the flight (fault injection's faulty controller).
    view : a live view (:mod:`app.records.view`), shown the frames and the control steps.
    """

    def __init__(
        self,
        settings: Settings,
        mission: Mission,
        fc: FlightController,
        camera: RgbdCamera,
        net: DepthNet | None,
        clock: Clock,
        recorder: FlightRecorder,
        truth: Callable[[], VehicleState] | None = None,
        truth_clearance: Callable[[], float] | None = None,
        progress: Callable[[Progress], None] | None = None,
        nmpc: Nmpc | None = None,
        connect_drivers: bool = True,
        cancel_action: str = "land",
        wrap_controller: Callable[[Controller], Controller] | None = None,
        view: FlightView | None = None,
    ) -> None:
        self.view = view
        self.s, self.mission, self.fc, self.camera, self.net, self.clock = settings, mission, fc, camera, net, clock
        self.rec, self.truth, self.truth_clearance, self.progress = recorder, truth, truth_clearance, progress
        self.connect_drivers = connect_drivers
        self.cancel_action = cancel_action
        rt = settings.runtime
        self.quad = settings.controller_quad()
        self.nmpc = nmpc if nmpc is not None else build_nmpc(settings)
        self.cfg = settings.nmpc_config()
        warm_up_control(self.cfg, self.quad)  # compile (or load) the kernels now, not in the first steps
        self.memory = build_memory(settings)
        self.history = StateHistory(1.0)
        self.outcome = Outcome(MissionState.IDLE)
        self.faults = FaultLog(self.outcome.faults, recorder.event, clock.now)
        self.perception = PerceptionLoops(
            settings, camera, net, clock, self.history, self.memory, recorder, self.faults, view
        )
        # The hover thrust is the autopilot's (MPC_THR_HOVER, read before arming) unless pinned;
        # the brake is built again with it then.
        self.brake = self._brake_for(settings.vehicle.hover_thrust or 0.5)
        self.mission_limits = mission_limits(settings, mission)
        self._takeoff_accept_m = 0.0  # the autopilot's take-off altitude acceptance (preflight), m
        self.phase = Phase()
        self.req = Requests()
        self.goal = GoalProgress(mission.path_m()[-1])
        # Built after the take-off (:meth:`_start_control`), with the autopilot's hover thrust.
        self.ctl: ControlStep | None = None
        self.control: ControlLoop | None = None
        self.wrap_controller = wrap_controller
        self.stream = SetpointStream(
            fc,
            clock,
            self.req,
            self.faults,
            lambda: self.phase.in_offboard,
            rt.setpoint_rate_hz,
            rt.setpoint_bridge_s,
            rt.setpoint_max_age_s,
            self.outcome.setpoint_send_t_s,
        )
        self._tasks: list[asyncio.Task[Any]] = []

    @property
    def state(self) -> MissionState:
        """The mission's state."""
        return self.phase.state

    # ------------------------------------------------------------------ helpers
    def _set_state(self, st: MissionState, detail: str = "") -> None:
        if st != self.state:
            log.info("mission: %s -> %s %s", self.state.value, st.value, detail)
            self.rec.event(
                self.clock.now(), EventKind.MISSION, f"{self.state.value}->{st.value} {detail}".strip(), state=st.value
            )
            self.phase.state = st

    def _fault(self, kind: str, detail: str) -> None:
        self.faults.fault(kind, detail)

    def _spawn(self, coro: Any, name: str) -> None:
        self._tasks.append(asyncio.create_task(coro, name=name))

    # ------------------------------------------------------------------ control
    def _start_control(self, state: VehicleState) -> None:
        """The control step of this flight, from where the vehicle is after the take-off."""
        ctl = build_control_step(
            self.s, self.mission, self.quad, self.nmpc, self.memory, self.brake, self.rec.event, self.faults.episode
        )
        if self.wrap_controller is not None:
            ctl.controller = self.wrap_controller(ctl.controller)
        self.ctl, self.stream.ctl = ctl, ctl
        ctl.reference.start(state)
        self.control = ControlLoop(
            ctl,
            self.fc,
            self.clock,
            self.s.runtime.control_rate_hz,
            self.phase,
            self.req,
            self.faults,
            self.stream,
            self.perception,
            self.history,
            self.goal,
            self.mission_limits,
            self.rec,
            self.truth,
            self.truth_clearance,
            self.progress,
            on_goal=lambda t: setattr(self.outcome, "t_goal_s", t),
            view=self.view,
        )

    def stop(self, reason: str) -> None:
        """Stop the mission from outside (a supervisor, a benchmark): offboard stops, the autopilot holds."""
        if self.req.stop(reason):
            self.faults.fault("stop", reason)

    def snapshot(self) -> dict[str, Any]:
        """What ``GET /status`` shows of a running mission (JSON-ready)."""
        return {
            "state": self.state.value,
            "reached_goal": self.goal.reached,
            **(IDLE_SNAPSHOT if self.control is None else self.control.snapshot()),
            "perception_ms": _num(self.rec.perception_ms[-1]) if self.rec.perception_ms else None,
            "faults": list(self.outcome.faults),
        }

    @property
    def last_control_t(self) -> float | None:
        """Time of the newest control step, s (None before the first)."""
        return None if self.control is None else self.control.last_control_t

    # ------------------------------------------------------------------ the mission
    async def run(self) -> Outcome:
        """Fly the mission. Whatever fails on rnav's side (a take-off timeout, a refused
        command, a stale input, an exception, a cancellation) ends in :meth:`_safe_exit`:
        the vehicle lands and disarms, or is left in a mode rnav did not command (a pilot's,
        the autopilot's own failsafe); a cancellation with ``cancel_action="hold"`` leaves it
        holding for the caller."""
        try:
            await self._run()
        except FlightControllerError as e:
            self._fault("flight_controller", str(e))
            self.outcome.state, self.outcome.reason = MissionState.FAILED, str(e)
            await self._safe_exit(str(e))
        except asyncio.CancelledError:
            self.outcome.state, self.outcome.reason = MissionState.ABORTED, "cancelled"
            await self._safe_exit("cancelled", self.cancel_action)
            raise
        except Exception as e:  # a bug must not leave the vehicle hovering with rnav gone
            log.exception("mission failed")
            self._fault("exception", f"{type(e).__name__}: {e}")
            self.outcome.state, self.outcome.reason = MissionState.FAILED, f"{type(e).__name__}: {e}"
            await self._safe_exit(self.outcome.reason)
        finally:
            for t in self._tasks:
                t.cancel()
            for t in self._tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
            self._tasks.clear()
            self.outcome.reached_goal = self.goal.reached
            self.outcome.bridged_sends = self.stream.bridged_sends
            self.outcome.t_end_s = self.clock.now()
            self._set_state(self.outcome.state)
        return self.outcome

    #: Modes rnav itself puts the vehicle in; any other (a pilot's, the autopilot's own RTL
    #: or landing) belongs to someone else and is left alone by :meth:`_safe_exit`.
    _OWN_MODES = (FlightMode.OFFBOARD, FlightMode.HOLD, FlightMode.TAKEOFF, FlightMode.UNKNOWN)

    async def _safe_exit(self, why: str, action: str = "land") -> None:
        """End safe after a failure: stop streaming, then, if the vehicle is armed in a mode
        of rnav's, land it and wait for the disarm (``action="land"``) or leave it holding
        (``"hold"``). If the landing command fails, the autopilot's own offboard-loss failsafe
        remains (PX4 without RC: RTL, which lands): it starts when rnav stops streaming."""
        self.req.stop(why)  # the streamer stops: no setpoint after this
        was_offboard, self.phase.in_offboard = self.phase.in_offboard, False
        self.rec.event(self.clock.now(), EventKind.SAFE_EXIT, why)
        st = self.fc.status()
        if not st.armed:
            return
        if st.mode not in self._OWN_MODES:
            self.rec.event(
                self.clock.now(), EventKind.SAFE_EXIT, f"left to the autopilot's {st.mode.value} (not rnav's mode)"
            )
            return
        if action == "hold":
            with contextlib.suppress(Exception):
                if was_offboard and st.mode == FlightMode.OFFBOARD:
                    await self.fc.stop_offboard()
            return
        try:
            await self._land(why)
        except Exception as e:
            self._fault("land_failed", f"land command failed ({e}): the autopilot's offboard-loss failsafe remains")

    async def _run(self) -> None:
        self.outcome.t_start_s = self.clock.now()
        await self._connect()
        await self._preflight()
        await self._take_off()
        await self._start_offboard()
        if await self._fly():
            await self._finish()

    async def _connect(self) -> None:
        """Drivers up, the loops that run from the start (state feed, perception), a first frame."""
        rt = self.s.runtime
        self._set_state(MissionState.CONNECTING)
        if self.connect_drivers:
            await self.fc.connect(rt.connect_timeout_s)
            await self.camera.start()
        for name, coro in self.perception.loops(self.fc):
            self._spawn(coro, name)
        await wait_until(self.clock, lambda: self.camera.latest() is not None, rt.connect_timeout_s, "camera")

    async def _preflight(self) -> None:
        """The autopilot's failsafe settings checked (and set), its hover thrust read."""
        await ensure_autopilot(self.fc, self.s.autopilot, self._preflight_note)
        hover = await read_hover_thrust(self.fc, self.s.vehicle, self._preflight_note)
        if hover.mismatch:
            self._fault("hover_thrust_mismatch", hover.reason)
        self._use_hover_thrust(hover.hover_thrust)
        self._takeoff_accept_m = await read_takeoff_acceptance(self.fc, self._preflight_note)

    async def _take_off(self) -> None:
        """Arm, the autopilot's take-off, until it holds at the mission's altitude; not before
        perception has seen (a processed, not blind frame): rnav never takes off blind."""
        rt, alt_m = self.s.runtime, self.mission.takeoff_altitude_m
        await wait_until(self.clock, lambda: self.perception.seen, rt.connect_timeout_s, "perception")
        self._set_state(MissionState.ARMING)
        await self.fc.arm()
        self._set_state(MissionState.TAKING_OFF)
        fence = self.mission.geofence  # asked NAV_MC_ALT_RAD higher: PX4 calls it done that far short
        await self.fc.takeoff(takeoff_request_m(alt_m, self._takeoff_accept_m, fence.max_altitude_m if fence else None))
        seen_takeoff = False

        def at_altitude() -> bool:
            # In the mission frame (origin where the vehicle armed, see FlightController.state).
            # Done when the autopilot holds near the altitude, or when it says its take-off is
            # complete (TAKEOFF, then HOLD) above half of it: PX4 judges its climb in its own
            # height reference, and its local estimate drifts from it by tenths of a metre.
            nonlocal seen_takeoff
            st, mode = self.fc.state(), self.fc.status().mode
            seen_takeoff = seen_takeoff or mode == FlightMode.TAKEOFF
            if st is None or mode != FlightMode.HOLD:
                return False
            alt = -st.p_world_m[2]
            return abs(alt - alt_m) < rt.takeoff_tolerance_m or (seen_takeoff and alt > 0.5 * alt_m)

        await wait_until(self.clock, at_altitude, rt.takeoff_timeout_s, "takeoff")

    async def _start_offboard(self) -> None:
        """The control loop and the setpoint stream from where the vehicle holds, then OFFBOARD."""
        self._set_state(MissionState.STARTING_OFFBOARD)
        state = self.fc.state()
        assert state is not None
        self._start_control(state)
        assert self.control is not None
        self._spawn(self.control.run(), "control")
        self._spawn(self.stream.loop(), "setpoints")
        await wait_until(self.clock, lambda: self.stream.setpoint is not None, 1.0, "first setpoint")
        await self.clock.sleep(0.3)  # PX4 wants a setpoint stream before the switch
        await self.fc.start_offboard()
        self.phase.in_offboard = True
        self.rec.event(self.clock.now(), EventKind.OFFBOARD, "started")

    async def _fly(self) -> bool:
        """Fly to the goal; True when it is reached. Otherwise the request or the verdict
        that ended the flight has been acted on (landed, braked, handed over)."""
        self._set_state(MissionState.FLYING)
        t_fly = self.clock.now()
        self.outcome.t_offboard_s = t_fly
        self.goal.best_t_s = t_fly
        while True:
            await self.clock.sleep(0.02)
            if self.req.stop_reason is not None:
                self.outcome.state, self.outcome.reason = MissionState.ABORTED, self.req.stop_reason
                await self._safe_exit(self.req.stop_reason)
                return False
            if self.req.land_reason is not None:
                await self._land(self.req.land_reason)
                self.outcome.state, self.outcome.reason = MissionState.ABORTED, self.req.land_reason
                return False
            if self.goal.reached:
                return True
            verdict = mission_verdict(self.clock.now(), t_fly, self.goal, self.mission_limits)
            if verdict is not None:
                self._fault(verdict.kind, verdict.detail)
                why = verdict.kind.replace("_", " ")
                await (self._unsafe_mission(why) if verdict.unsafe else self._abort_brake_land(why))
                return False

    async def _finish(self) -> None:
        """At the goal: hold, then land (or, ``end: hold``, hand over to the autopilot's hold)."""
        st = self.fc.state()
        assert st is not None and self.ctl is not None
        self.ctl.reference.hold_at(st, self.goal.goal_m)
        self._set_state(MissionState.HOLDING)
        await self.clock.sleep(self.s.runtime.hold_before_land_s)
        if self.mission.end == "hold":
            await self.fc.stop_offboard()
            self.phase.in_offboard = False
            self.outcome.state = MissionState.DONE
            return
        await self._land("mission complete")
        self.outcome.state = MissionState.DONE if self.outcome.state != MissionState.FAILED else self.outcome.state

    async def end_safe(self, why: str) -> None:
        """For a caller that exits after the mission (``rnav fly``): a vehicle left armed in
        rnav's hold (``end: hold``, ``unsafe_mission_action: hold``) lands; nothing else changes."""
        await self._safe_exit(why, "land")

    def _use_hover_thrust(self, hover_thrust: float) -> None:
        """Map thrust through ``hover_thrust`` from now on (the settings are frozen after this).

        With ``vehicle.thrust_from_hover`` the controller's full thrust is ``1 / hover_thrust``
        times the weight: an NMPC that plans with more thrust than the motors have sinks in
        every hard manoeuvre. It is built again (before arming) when that differs by > 5 %.
        """
        v = self.s.vehicle
        over: dict[str, float] = {"hover_thrust": hover_thrust}
        t_w = 1.0 / hover_thrust
        if v.thrust_from_hover and abs(t_w - v.thrust_to_weight) > 0.05 * v.thrust_to_weight:
            over["thrust_to_weight"] = t_w
        self.s = self.s.with_overrides({"vehicle": over})
        if "thrust_to_weight" in over:
            self.quad = self.s.controller_quad()
            self.nmpc = build_nmpc(self.s)
            self.rec.event(
                self.clock.now(),
                EventKind.THRUST_TO_WEIGHT,
                f"{t_w:.2f} from the hover thrust (was {v.thrust_to_weight:g})",
            )
        self.brake = self._brake_for(hover_thrust)
        self.rec.event(self.clock.now(), EventKind.HOVER_THRUST, f"{hover_thrust:g}")

    def _brake_for(self, hover_thrust: float) -> BrakeController:
        """The optimiser-free braking controller for the current model, never below the ground barrier's floor."""
        return BrakeController(
            self.quad, hover_thrust, self.s.runtime.brake_decel_m_s2, min_altitude_m=self.s.nmpc.min_altitude_m
        )

    def _preflight_note(self, msg: str) -> None:
        log.info("preflight: %s", msg)
        self.rec.event(self.clock.now(), EventKind.PREFLIGHT, msg)

    async def _abort_brake_land(self, why: str, then: str = "land") -> None:
        """Brake to a hover where the vehicle can stop (obstacles still constrained), hold
        ``runtime.abort_hold_s``, then land, or (``then="hold"``) hand over to the autopilot's
        position hold. Only in flight (the control step exists)."""
        st = self.fc.state()
        assert self.ctl is not None
        if st is not None:  # hold where a brake stops, not at a hold point from before the flight
            self.ctl.reference.hold_at(st, self.ctl.stop_point(st))
        self.req.brake(why)
        self._set_state(MissionState.BRAKING, why)
        await self.clock.sleep(self.s.runtime.abort_hold_s)
        if then == "hold":
            self.req.stop(why)
            self.phase.in_offboard = False
            await self.fc.stop_offboard()
        else:
            await self._land(why)
        self.outcome.state, self.outcome.reason = MissionState.ABORTED, why

    async def _unsafe_mission(self, why: str) -> None:
        """The mission cannot be flown safely (goal blocked, no progress): hold, then the configured action."""
        await self._abort_brake_land(why, self.s.runtime.unsafe_mission_action)

    async def _land(self, why: str) -> None:
        self._set_state(MissionState.LANDING, why)
        # Stop streaming first, so the mode change is not mistaken for a pilot's.
        self.req.stop("landing")
        self.phase.in_offboard = False
        await self.fc.land()  # the autopilot leaves offboard and lands
        with contextlib.suppress(FlightControllerError):
            await wait_until(self.clock, lambda: not self.fc.status().armed, self.s.runtime.landed_timeout_s, "land")
