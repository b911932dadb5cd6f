"""Fault injection: each fault of the control path, its defined response, and how to inject it.

A fault is injected into a simulated flight (``fly_simulated(faults=injector(fault))``) a
fixed time after offboard flight starts, through the mock drivers' hooks or the faulty
network and controller the composition root wraps around the real ones (nothing patched);
it lasts ``duration_s`` (None: to the end). The flight record gets an ``inject`` event,
and the runtime's own events (``action`` changes, ``fault`` lines, the autopilot's mode
changes) show the response. :func:`reaction_s` measures the time from the injection
to the first sign of the defined safe response.

The process-level faults (SIGKILL, SIGTERM) need a separate autopilot process: see
:mod:`app.verify.bench.faults` and the contract tests against ``rnav mock-px4``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.core.control.disturbance import Disturbance
from app.core.perception.depth_net import DepthNet, DepthNetError
from app.core.types import FlightMode, RgbdFrame, VehicleState
from app.flight.controllers import Controller, ControlRequest, ControlResult
from app.records.events import Event, EventKind
from sitl.autopilot import Event as AutopilotEvent


@dataclass
class FaultContext:
    """What an injection may touch: the simulation, the mock drivers, the clock, and the
    faulty network and controller the composition root built around the real ones."""

    sim: Any
    drone: Any
    camera: Any
    clock: Any
    net: FaultyNet | None = None
    controller: FaultyController | None = None


@dataclass(frozen=True)
class Fault:
    """One fault and its defined response.

    Attributes
    ----------
    name : identifier (``rnav bench faults`` keys).
    what : what goes wrong.
    response : the defined, safe response.
    safe : markers of that response, any of which ends the reaction time: ``action:<a>``
        (the supervisor's action), ``fault:<kind>`` (a fault line of the runtime),
        ``mode:<m>`` (the autopilot's mode); empty: no response is due (the data is legal,
        the outcome is the test).
    outcomes : mission end states that are acceptable (``done``: it recovered and reached
        the goal; ``aborted``: it stopped safely).
    duration_s : how long the fault lasts (None: to the end of the flight).
    realtime : the fault only exists on a wall clock (time over budget): fly in real time.
    max_reaction_s : the response must start within this, s (from the default settings:
        e.g. risk points stale after perception_hover_age_s 0.25 s, plus a frame; the
        state estimate stopping commands after state_stop_age_s 0.2 s, plus a control step).
    """

    name: str
    what: str
    response: str
    safe: tuple[str, ...]
    outcomes: tuple[str, ...]
    apply: Callable[[FaultContext], None]
    revert: Callable[[FaultContext], None] | None = None
    duration_s: float | None = None
    realtime: bool = False
    max_reaction_s: float = 0.4


# --------------------------------------------------------------------------- camera
def _pause(ctx: FaultContext) -> None:
    ctx.camera.paused = True


def _unpause(ctx: FaultContext) -> None:
    ctx.camera.paused = False


def _late(ctx: FaultContext) -> None:
    ctx.camera.extra_delay_s = 0.5


def _on_time(ctx: FaultContext) -> None:
    ctx.camera.extra_delay_s = 0.0


def _set_transform(fn: Callable[[RgbdFrame], RgbdFrame]) -> Callable[[FaultContext], None]:
    def apply(ctx: FaultContext) -> None:
        ctx.camera.transform = fn

    return apply


def _clear_transform(ctx: FaultContext) -> None:
    ctx.camera.transform = None


def _depth(value: float) -> Callable[[RgbdFrame], RgbdFrame]:
    def fn(f: RgbdFrame) -> RgbdFrame:
        return dataclasses.replace(f, depth_m=np.full_like(f.depth_m, value))

    return fn


def _no_rgb(f: RgbdFrame) -> RgbdFrame:
    return dataclasses.replace(f, rgb=None)


# --------------------------------------------------------------------------- network
class FaultyNet:
    """A depth network that fails on command (``mode``): ``raise`` (inference errors),
    ``slow`` (each inference takes twice ``deadline_s``; lock-step: charged to the simulated
    clock), ``nan`` (non-finite output); None: the network itself."""

    def __init__(self, inner: DepthNet, deadline_s: float, lockstep: bool) -> None:
        self.inner, self.deadline_s, self.lockstep = inner, deadline_s, lockstep
        self.name, self.device = inner.name, inner.device
        self.mode: str | None = None

    @property
    def sim_latency_s(self) -> float:
        return 2.0 * self.deadline_s if self.mode == "slow" else self.inner.sim_latency_s

    def relative_depth(self, rgb: np.ndarray) -> np.ndarray:
        return self.inner.relative_depth(rgb)

    def relative_depth_for(self, frame: RgbdFrame) -> np.ndarray:
        mode = self.mode  # an inference that started before the injection is not faulty
        if mode == "raise":
            raise DepthNetError(self.name, None, "injected: inference failed (CUDA error)")
        if mode == "slow" and not self.lockstep:
            time.sleep(2.0 * self.deadline_s)
        out = self.inner.relative_depth_for(frame)
        return np.full_like(out, np.nan) if mode == "nan" else out


def _net(mode: str | None) -> Callable[[FaultContext], None]:
    def apply(ctx: FaultContext) -> None:
        if ctx.net is not None:
            ctx.net.mode = mode

    return apply


# --------------------------------------------------------------------------- controller
class FaultyController:
    """A controller that fails on command (``mode``): ``fail`` (QP_FAILED), ``nan`` (a plan
    with non-finite thrusts), ``slow`` (each step takes ``slow_ms`` more; lock-step: charged
    to the simulated clock); None: the controller itself."""

    def __init__(self, inner: Controller, slow_ms: float, lockstep: bool) -> None:
        self.inner, self.slow_ms, self.lockstep = inner, slow_ms, lockstep
        self.name = inner.name
        self.mode: str | None = None
        self.since_s = -math.inf  # the time the mode was set, s

    @property
    def sim_latency_s(self) -> float:
        return self.slow_ms / 1e3 if self.mode == "slow" and self.lockstep else self.inner.sim_latency_s

    def reset(self) -> None:
        self.inner.reset()

    def use_hover_thrust(self, hover_thrust: float) -> None:
        self.inner.use_hover_thrust(hover_thrust)

    def use_disturbance(self, d: Disturbance) -> None:
        self.inner.use_disturbance(d)

    def solve(self, req: ControlRequest) -> ControlResult:
        # A step of a time before the injection is not faulty (it may start in the control
        # lane just after the injection).
        mode = self.mode if req.now_s >= self.since_s else None
        res = self.inner.solve(req)
        if mode == "fail":
            return res.failed()
        if mode == "nan" and res.plan is not None:
            plan = dataclasses.replace(res.plan, u0=np.full_like(res.plan.u0, np.nan))
            return dataclasses.replace(res, plan=plan)
        if mode == "slow" and not self.lockstep:
            time.sleep(self.slow_ms / 1e3)
            return dataclasses.replace(res, solve_ms=res.solve_ms + self.slow_ms)
        return res


def _controller(mode: str | None, slow_ms: float | None = None) -> Callable[[FaultContext], None]:
    """``slow``: each step takes ``slow_ms`` more (default 1.5x ``nmpc.late_ms``: too late to fly)."""

    def apply(ctx: FaultContext) -> None:
        if ctx.controller is not None:
            ctx.controller.mode, ctx.controller.since_s = mode, ctx.clock.now()
            if slow_ms is not None:
                ctx.controller.slow_ms = slow_ms

    return apply


# --------------------------------------------------------------------------- state, link, pilot
def _state_transform(fn: Callable[[VehicleState], VehicleState]) -> Callable[[FaultContext], None]:
    def apply(ctx: FaultContext) -> None:
        ctx.drone.state_transform = fn

    return apply


def _jump(s: VehicleState) -> VehicleState:
    return dataclasses.replace(s, p_world_m=s.p_world_m + np.array([0.0, 5.0, 0.0]))


def _nan_state(s: VehicleState) -> VehicleState:
    return dataclasses.replace(s, p_world_m=np.full(3, np.nan))


def _stale(ctx: FaultContext) -> None:
    ctx.drone.telemetry_paused = True


def thrust_times(factor: float) -> Callable[[FaultContext], None]:
    """From now on each offboard thrust command makes ``factor`` of its thrust (the simulated
    vehicle: thrust-to-weight 4, MPC_THR_HOVER 0.25; rnav's estimate corrects that by 30 % at most).
    0.42 (a damaged propeller, a failing battery): it can still hover, at 0.6 = 2.4 x what the
    autopilot and rnav believe, and the NMPC flies it low: it sinks. 0.7 (a tired battery under
    load): hovering needs 1.43 x, under runtime.thrust_loss_ratio."""

    def apply(ctx: FaultContext) -> None:
        ap = ctx.sim.autopilot
        ap.cfg = dataclasses.replace(ap.cfg, thrust_scale=factor * ap.cfg.thrust_scale)

    return apply


def _link(ctx: FaultContext) -> None:
    ctx.drone.link_lost = True


def _pilot(ctx: FaultContext) -> None:
    ctx.sim.autopilot.pilot_switch(ctx.clock.now(), FlightMode.POSITION)


FAULTS: dict[str, Fault] = {
    f.name: f
    for f in [
        Fault(
            "camera_stop",
            "camera frames stop for good (USB unplugged)",
            "brake to a hover with the last obstacles constrained; land after perception_land_age_s",
            ("action:brake",),
            ("aborted",),
            _pause,
        ),
        Fault(
            "camera_stall",
            "camera frames stop for 1 s (USB stall), then come back",
            "brake to a hover; resume when fresh frames come back",
            ("action:brake",),
            ("done",),
            _pause,
            _unpause,
            duration_s=1.0,
        ),
        Fault(
            "camera_late",
            "frames arrive 0.5 s late for 2 s",
            "late risk points are stale: brake; resume when they are fresh",
            ("action:brake",),
            ("done",),
            _late,
            _on_time,
            duration_s=2.0,
        ),
        Fault(
            "camera_burst",
            "frames held back 0.5 s, then delivered in a burst",
            "brake while stale; take the newest of the burst, resume",
            ("action:brake",),
            ("done",),
            _late,
            _on_time,
            duration_s=0.5,
        ),
        Fault(
            "depth_empty",
            "depth all zero (the sensor's no-data value) for 1.5 s",
            "nothing within the sensor's range, as in open space (half the frames of a normal "
            "flight): the far field from the network on the last fit; keep flying",
            (),
            ("done",),
            _set_transform(_depth(0.0)),
            _clear_transform,
            duration_s=1.5,
        ),
        Fault(
            "depth_nan",
            "depth all NaN for 1.5 s",
            "sanitised to invalid; a blind frame: brake; resume",
            ("action:brake",),
            ("done",),
            _set_transform(_depth(float("nan"))),
            _clear_transform,
            duration_s=1.5,
        ),
        Fault(
            "depth_inf",
            "depth all +inf for 1.5 s",
            "sanitised to invalid; a blind frame: brake; resume",
            ("action:brake",),
            ("done",),
            _set_transform(_depth(float("inf"))),
            _clear_transform,
            duration_s=1.5,
        ),
        Fault(
            "depth_saturated",
            "depth saturated (65.535 m, the 16-bit maximum) for 1.5 s",
            "beyond the sensor's range is invalid; a blind frame: brake; resume",
            ("action:brake",),
            ("done",),
            _set_transform(_depth(65.535)),
            _clear_transform,
            duration_s=1.5,
        ),
        Fault(
            "depth_blind",
            "depth all NaN for good (a failed sensor)",
            "brake to a hover, then land after perception_land_age_s",
            ("action:brake",),
            ("aborted",),
            _set_transform(_depth(float("nan"))),
        ),
        Fault(
            "rgb_missing",
            "RGB image missing for 3 s",
            "no network input: the sensed depth alone, near field; keep flying",
            ("fault:rgb_missing",),
            ("done",),
            _set_transform(_no_rgb),
            _clear_transform,
            duration_s=3.0,
            max_reaction_s=0.1,
        ),
        Fault(
            "net_raises",
            "the depth network raises for 3 s",
            "the sensed depth alone; keep flying",
            ("fault:depth_net_error",),
            ("done",),
            _net("raise"),
            _net(None),
            duration_s=3.0,
            max_reaction_s=0.1,
        ),
        Fault(
            "net_slow",
            "inference takes twice its deadline for 3 s",
            "past the deadline: the sensed depth alone; keep flying",
            ("fault:depth_net_deadline",),
            ("done",),
            _net("slow"),
            _net(None),
            duration_s=3.0,
            max_reaction_s=0.3,
        ),
        Fault(
            "net_nan",
            "the depth network outputs NaN for 3 s",
            "completion refuses it: the sensed depth alone; keep flying",
            ("fault:depth_net_output",),
            ("done",),
            _net("nan"),
            _net(None),
            duration_s=3.0,
            max_reaction_s=0.1,
        ),
        Fault(
            "nmpc_fail_short",
            "the NMPC fails 5 steps (25 ms)",
            "fly the shifted previous solution (bridge); resume",
            ("action:bridge",),
            ("done",),
            _controller("fail"),
            _controller(None),
            duration_s=0.025,
            max_reaction_s=0.02,
        ),
        Fault(
            "nmpc_fail_long",
            "the NMPC fails for 1 s",
            "bridge for nmpc_fail_steps, then the optimiser-free braking controller; resume",
            ("action:bridge",),
            ("done",),
            _controller("fail"),
            _controller(None),
            duration_s=1.0,
            max_reaction_s=0.02,
        ),
        Fault(
            "nmpc_nan",
            "the NMPC returns NaN thrusts for 1 s",
            "a non-finite solution is a failed step: bridge, then brake; resume",
            ("action:bridge",),
            ("done",),
            _controller("nan"),
            _controller(None),
            duration_s=1.0,
            max_reaction_s=0.02,
        ),
        Fault(
            "nmpc_slow",
            "every NMPC step takes 1.5x nmpc.late_ms for 0.5 s (charged to the simulated clock; "
            "tests/app/test_faults.py also flies it in real time)",
            "a step too late to fly is a failed step: bridge, then brake; resume",
            ("action:bridge",),
            ("done",),
            _controller("slow"),
            _controller(None),
            duration_s=0.5,
            max_reaction_s=0.05,
        ),
        Fault(
            "state_stale",
            "the state estimate stops updating",
            "bridge (the previous solution) while the estimate is younger than state_stop_age_s "
            "(0.2 s), then stop commanding and land (or the autopilot's own failsafe)",
            ("action:stop",),
            ("aborted",),
            _stale,
            max_reaction_s=0.25,
        ),
        Fault(
            "state_jump",
            "the state estimate jumps 5 m sideways",
            "stop commanding at once; the autopilot holds",
            ("action:stop",),
            ("aborted",),
            _state_transform(_jump),
            max_reaction_s=0.1,
        ),
        Fault(
            "state_nan",
            "the state estimate becomes NaN",
            "stop commanding at once; the autopilot holds",
            ("action:stop",),
            ("aborted",),
            _state_transform(_nan_state),
            max_reaction_s=0.1,
        ),
        Fault(
            "thrust_loss",
            "the motors lose 58 % of their thrust: hovering needs 2.4 x MPC_THR_HOVER (full thrust still "
            "lifts 1.7 x the weight), more than the hover-thrust estimate may correct: the vehicle sinks",
            "hovering needs more than runtime.thrust_loss_ratio x MPC_THR_HOVER over "
            "runtime.thrust_loss_window_s: land (the autopilot lands and disarms)",
            ("action:land",),
            ("aborted",),
            thrust_times(0.42),
            # the motors' lag, then half the 1 s window measured: in near-level flight above
            # runtime.ground_contact_height_m (lower, the ground watch's 1 s)
            max_reaction_s=3.0,
        ),
        Fault(
            "thrust_sag",
            "the motors lose 30 % of their thrust: hovering needs 1.43 x MPC_THR_HOVER",
            "fly on: under runtime.thrust_loss_ratio the thrust watch does not land; the hover-thrust "
            "estimate corrects MPC_THR_HOVER by up to 30 %",
            (),
            ("done",),
            thrust_times(0.7),
        ),
        Fault(
            "link_lost",
            "the autopilot link is lost",
            "stop commanding at once; the autopilot's offboard-loss failsafe holds, then lands",
            ("action:stop",),
            ("aborted",),
            _link,
            max_reaction_s=0.1,
        ),
        Fault(
            "rc_takeover",
            "the pilot switches to POSITION mode on the RC",
            "stop commanding at once, never switch back: the pilot flies",
            ("action:stop",),
            ("aborted",),
            _pilot,
            max_reaction_s=0.1,
        ),
    ]
}


class Injector:
    """Injects one fault into a simulated flight (``fly_simulated(faults=...)``).

    The composition root binds it to the flight (:meth:`bind`), then wraps the depth network
    (:meth:`wrap_net`) and the flight's controller (:meth:`wrap_controller`) in their faulty
    versions, which behave as the real ones until the fault is applied; :meth:`start`
    schedules the fault ``after_s`` into the offboard flight, for ``fault.duration_s`` (None:
    to the end). Nothing of the runtime is patched.
    """

    def __init__(self, fault: Fault, after_s: float = 2.0) -> None:
        self.fault, self.after_s = fault, after_s
        self.net: FaultyNet | None = None
        self.controller: FaultyController | None = None
        self.task: asyncio.Task[None] | None = None
        self._flight: tuple[Any, bool] | None = None  # (settings, lock-step) of the flight

    def bind(self, settings: Any, lockstep: bool) -> None:
        """The flight the wrappers are built for (its settings, its clock's kind)."""
        self._flight = (settings, lockstep)

    def wrap_net(self, net: DepthNet | None) -> DepthNet | None:
        assert self._flight is not None, "bind() first"
        settings, lockstep = self._flight
        if net is None:
            return None
        self.net = FaultyNet(net, settings.perception.depth_net.deadline_ms / 1e3, lockstep)
        return self.net

    def wrap_controller(self, controller: Controller) -> Controller:
        assert self._flight is not None, "bind() first"
        settings, lockstep = self._flight
        self.controller = FaultyController(controller, 1.5 * settings.nmpc.late_ms, lockstep)
        return self.controller

    def start(self, sim: Any, drone: Any, camera: Any, rt: Any, clock: Any) -> None:
        """Schedule the fault in the running flight of ``rt``."""
        fault = self.fault

        async def run() -> None:
            while rt.state.value != "flying":
                await clock.sleep(0.01)
            await clock.sleep(self.after_s)
            ctx = FaultContext(sim, drone, camera, clock, self.net, self.controller)
            rt.rec.event(clock.now(), EventKind.INJECT, fault.name, fault=fault.name, what=fault.what)
            fault.apply(ctx)
            if fault.duration_s is not None and fault.revert is not None:
                await clock.sleep(fault.duration_s)
                fault.revert(ctx)
                rt.rec.event(clock.now(), EventKind.INJECT_END, fault.name, fault=fault.name)

        self.task = asyncio.get_running_loop().create_task(run(), name=f"inject-{fault.name}")


def injector(fault: Fault, after_s: float = 2.0) -> Injector:
    """An :class:`Injector` of ``fault``, ``after_s`` into the offboard flight."""
    return Injector(fault, after_s)


def markers(events: list[Event], autopilot_events: list[AutopilotEvent]) -> list[tuple[float, str]]:
    """Time-ordered response markers of a flight record (``action:…``, ``fault:…``, ``mode:…``)."""
    out: list[tuple[float, str]] = []
    for e in events:
        if e.kind == EventKind.ACTION:
            out.append((e.t_s, f"action:{e.action}"))
        elif e.kind == EventKind.FAULT:
            out.append((e.t_s, f"fault:{e.fault}"))
    out += [(e.t_s, f"mode:{e.mode}") for e in autopilot_events if e.kind == "mode"]
    return sorted(out)


def reaction_s(fault: Fault, events: list[Event], autopilot_events: list[AutopilotEvent]) -> float:
    """Seconds from the injection to the first safe-response marker (inf: none).

    0 when the supervisor's action in force at the injection already is the defined response
    (actions are recorded when they change: a step that ran over budget just before an
    ``nmpc_slow`` injection leaves the runtime bridging, and the fault's steps keep it so).
    """
    t_inj = None
    in_force = "action:normal"
    for e in events:
        if e.kind == EventKind.INJECT:
            t_inj = e.t_s
            break
        if e.kind == EventKind.ACTION:
            in_force = f"action:{e.action}"
    if t_inj is None:
        return math.inf
    if in_force in fault.safe:
        return 0.0
    for t, m in markers(events, autopilot_events):
        if t >= t_inj - 1e-6 and m in fault.safe:  # the autopilot's clock: float sums
            return float(t - t_inj)
    return math.inf
