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
import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.clock import Clock
from app.core.control.fallback import BrakeController
from app.core.control.latency import predict_state
from app.core.control.nmpc import Nmpc
from app.core.perception.completion import CompletionConfig
from app.core.perception.depth_net import DepthNet
from app.core.perception.pipeline import Perception, PerceptionConfig
from app.core.perception.ttc import RiskMemory, SelectorConfig
from app.core.state_history import StateHistory
from app.core.types import FlightMode, PerceptionResult, RateThrustSetpoint, RgbdFrame, Setpoint, VehicleState
from app.flight.build import build_control_step
from app.flight.control import CommandKind, ControlStep, StepContext, StepReport
from app.flight.reference import Reference
from app.flight.requests import Requests
from app.mission import Mission, MissionState
from app.preflight import ensure_autopilot, read_hover_thrust
from app.record import FlightRecorder
from app.settings import Settings
from app.supervisor import Action, GoalProgress, MissionLimits, mission_verdict
from drivers.aio import Timeout, wait_timeout
from drivers.base import FlightController, FlightControllerError, RgbdCamera

log = logging.getLogger(__name__)


@dataclass
class Progress:
    """What the progress display shows, once per simulated second or so."""

    t_s: float
    state: MissionState
    p_world_m: np.ndarray
    speed_m_s: float
    dist_to_goal_m: float
    min_ttc_s: float
    n_points: int
    action: str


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


def build_perception(settings: Settings, intr: Any, extr: Any, seed: int = 0) -> Perception:
    p = settings.perception
    c = p.completion
    cfg = PerceptionConfig(
        selector=SelectorConfig(
            pool_size_px=p.pool_size_px,
            max_points=p.max_points,
            size_m=settings.vehicle.size_m,
            footprint_margin_m=p.footprint_margin_m,
            footprint_center=p.footprint_center,
            min_speed_m_s=p.min_speed_m_s,
            max_ttc_s=p.max_ttc_s,
            ground_ignore_m=p.ground_ignore_m,
        ),
        completion=CompletionConfig(
            order=c.order,
            space=c.space,
            ema_alpha=c.ema_alpha,
            robust=c.robust,
            depth_min_m=c.depth_min_m,
            depth_max_m=c.depth_max_m,
            min_valid_px=c.min_valid_px,
            max_fit_px=c.max_fit_px,
            max_condition=c.max_condition,
            keep_sensed=c.keep_sensed,
            beyond_range=c.beyond_range,
        ),
        raw_depth_max_m=p.raw_depth_max_m,
    )
    return Perception(intr, extr, cfg, seed)


def build_nmpc(settings: Settings) -> Nmpc:
    return Nmpc(
        settings.controller_quad(),
        settings.nmpc_config(),
        codegen=settings.nmpc.codegen,
        cache_dir=settings.nmpc.cache_dir,
    )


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
    ) -> None:
        self.s, self.mission, self.fc, self.camera, self.net, self.clock = (
            settings,
            mission,
            fc,
            camera,
            net,
            clock,
        )
        self.rec, self.truth, self.truth_clearance, self.progress = recorder, truth, truth_clearance, progress
        self.connect_drivers = connect_drivers
        self.cancel_action = cancel_action
        rt = settings.runtime
        self.quad = settings.controller_quad()
        self.nmpc = nmpc if nmpc is not None else build_nmpc(settings)
        self.cfg = settings.nmpc_config()
        self.perception_raw = build_perception(settings, camera.intrinsics, settings.camera.camera_extrinsics())
        self.perception_net = build_perception(settings, camera.intrinsics, settings.camera.camera_extrinsics())
        self.perception_raw.warmup()  # compile (or load) the kernels now, not in the first control steps
        if self.cfg.rate_tau_s is not None:  # the latency compensation's kernel, likewise
            x = VehicleState.hover(0.0).as_vector()
            predict_state(
                x, 0.0, 0.01, np.zeros(1), self.cfg.inputs.hover(self.quad)[None], 0.005, self.quad, self.cfg.inputs
            )
        self.memory = RiskMemory(
            settings.perception.point_memory_s,
            self.cfg.max_points,
            self.cfg.r_safe_m,
            merge_m=settings.perception.point_merge_m,
            keep_near_m=settings.perception.point_keep_near_m,
        )
        self.history = StateHistory(1.0)
        # The hover thrust is the autopilot's (MPC_THR_HOVER, read before arming) unless pinned;
        # the brake is built again with it then.
        self.brake = self._brake_for(settings.vehicle.hover_thrust or 0.5)
        self.mission_limits = MissionLimits(
            goal_blocked_s=rt.goal_blocked_s,
            no_progress_s=rt.no_progress_s,
            time_limit_s=mission.time_limit_s or settings.sim.time_limit_s,
            r_safe_m=settings.vehicle.r_safe_m,
            goal_radius_m=mission.goal_radius_m,
        )
        self.state = MissionState.IDLE
        self.outcome = Outcome(MissionState.IDLE)
        self.req = Requests()
        self.goal = GoalProgress(mission.path_m()[-1])
        # Built after the take-off (:meth:`_start_control`), with the autopilot's hover thrust.
        self.reference: Reference
        self.ctl: ControlStep | None = None
        self._setpoint: Setpoint | None = None
        self._setpoint_t = -math.inf
        self._perception_t: float | None = None
        self._in_offboard = False
        self._tasks: list[asyncio.Task[Any]] = []
        self._episodes: set[str] = set()
        self._empty_since: float | None = None
        self._blind_empty = False
        dn = settings.perception.depth_net
        # Latency charged to the simulated clock for one inference (lock-step); faults change it.
        self.net_latency_s = dn.simulated_latency_ms / 1e3 if net is not None and net.name == "simulated" else 0.0
        # Lock-step: the simulated time one NMPC step takes (0: instantaneous); faults change it.
        self.nmpc_latency_s = 0.0
        self.last_control_t: float | None = None

    # ------------------------------------------------------------------ helpers
    def _set_state(self, st: MissionState, detail: str = "") -> None:
        if st != self.state:
            log.info("mission: %s -> %s %s", self.state.value, st.value, detail)
            self.rec.event(self.clock.now(), "mission", f"{self.state.value}->{st.value} {detail}".strip())
            self.state = st

    def _fault(self, kind: str, detail: str) -> None:
        if kind not in self.outcome.faults:
            self.outcome.faults.append(kind)
        log.warning("fault %s: %s", kind, detail)
        self.rec.event(self.clock.now(), "fault", detail, fault=kind)

    def _episode(self, kind: str, active: bool, detail: str = "") -> None:
        """A fault that lasts (per frame, per step): one fault line when it starts, one when it ends."""
        if active and kind not in self._episodes:
            self._episodes.add(kind)
            self._fault(kind, detail)
        elif not active and kind in self._episodes:
            self._episodes.discard(kind)
            log.info("fault %s cleared", kind)
            self.rec.event(self.clock.now(), "fault_end", kind, fault=kind)

    def _fresh(self, frame: RgbdFrame, res: PerceptionResult, source: str) -> None:
        """Count ``res`` as perception unless the frame was blind: mostly corrupt depth, or
        (if configured) no valid depth for longer than ``perception.empty_depth_blind_s``."""
        p = self.s.perception
        blind = res.corrupt_fraction > p.max_corrupt_fraction
        if source == "raw":
            self._episode(
                "depth_corrupt",
                blind,
                f"{res.corrupt_fraction * 100:.0f} % corrupt depth pixels (> {p.max_corrupt_fraction * 100:.0f} %)",
            )
            if res.valid_fraction > 0.0:
                self._empty_since = None
            elif self._empty_since is None:
                self._empty_since = frame.t_s
            empty = (
                p.empty_depth_blind_s is not None
                and self._empty_since is not None
                and frame.t_s - self._empty_since > p.empty_depth_blind_s
            )
            self._episode("depth_empty", empty, f"no valid depth for over {p.empty_depth_blind_s} s: blind")
            self._blind_empty = empty
        if blind or self._blind_empty:
            return
        self._perception_t = frame.t_s if self._perception_t is None else max(self._perception_t, frame.t_s)

    def _spawn(self, coro: Any, name: str) -> None:
        self._tasks.append(asyncio.create_task(coro, name=name))

    # ------------------------------------------------------------------ perception
    def _publish(self, frame: RgbdFrame, pts: np.ndarray, source: str) -> None:
        self.rec.points(frame.t_s, pts, source)

    async def _raw_perception_loop(self) -> None:
        """Every frame: risk points from the sensed depth (near field)."""
        seq = 0
        while True:
            frame = await self.camera.wait_frame(seq, timeout_s=0.5)
            if frame is None:
                continue
            seq = frame.seq
            state = self.history.at(frame.t_s)
            if state is None:
                continue
            res, _ = await self.clock.offload(self.perception_raw.process, frame, state, None)
            self.memory.add(frame.t_s, res.points)
            self.rec.perception_ms.append(float(res.diagnostics.get("perception_ms", math.nan)))
            if res.points:
                self._publish(frame, res.points_world(), "raw")
            self._fresh(frame, res, "raw")

    async def _net_perception_loop(self) -> None:
        """Whenever the network is free: the newest frame, completed, for long-range points."""
        assert self.net is not None
        net = self.net
        seq = 0
        deadline_s = self.s.perception.depth_net.deadline_ms / 1e3
        while True:
            frame = await self.camera.wait_frame(seq, timeout_s=0.5)
            if frame is None:
                continue
            seq = frame.seq
            # No RGB, no network input: the sensed-depth loop goes on alone (near field).
            self._episode("rgb_missing", frame.rgb is None, "frame without RGB: sensed depth only")
            if frame.rgb is None:
                continue
            t0 = self.clock.now()
            latency = self.net_latency_s
            try:
                rel = await wait_timeout(
                    self.clock.offload(net.relative_depth_for, frame, sim_latency_s=latency), deadline_s
                )
            except Timeout:
                self._episode(
                    "depth_net_deadline", True, f"inference over {deadline_s * 1e3:.0f} ms: sensed depth only"
                )
                continue
            except Exception as e:  # a network failure must not stop the flight
                self._episode("depth_net_error", True, f"{type(e).__name__}: {e}: sensed depth only")
                await self.clock.sleep(0.1)
                continue
            self._episode("depth_net_deadline", False)
            self._episode("depth_net_error", False)
            finite = bool(np.isfinite(rel).all())
            self._episode("depth_net_output", not finite, "non-finite network output refused: sensed depth only")
            if not finite:
                continue
            self.rec.network_ms.append((self.clock.now() - t0) * 1e3 if self.clock.lockstep is False else latency * 1e3)
            state = self.history.at(frame.t_s)
            if state is None:
                continue
            res, _ = await self.clock.offload(self.perception_net.process, frame, state, rel)
            self.memory.add(frame.t_s, res.points)
            self.rec.perception_ms.append(float(res.diagnostics.get("perception_ms", math.nan)))
            if res.points:
                self._publish(frame, res.points_world(), "completed")
            self._fresh(frame, res, "completed")

    # ------------------------------------------------------------------ control
    def _start_control(self, state: VehicleState) -> None:
        """The control step of this flight, from where the vehicle is after the take-off."""
        self.ctl = build_control_step(
            self.s, self.mission, self.quad, self.nmpc, self.memory, self.brake, self.rec.event, self._episode
        )
        self.reference = self.ctl.reference
        self.reference.start(state)

    async def _control_loop(self) -> None:
        period = 1.0 / self.s.runtime.control_rate_hz
        t_next = self.clock.now()
        last_progress = -math.inf
        while True:
            t_next += period
            await self.clock.sleep_until(t_next)
            now = self.clock.now()
            if now - t_next > period:  # overran: do not try to catch up
                t_next = now
            await self._control_step(now)
            if self.progress is not None and now - last_progress >= 1.0:
                last_progress = now
                self._report_progress(now)

    def _report_progress(self, now: float) -> None:
        st = self.fc.state()
        if st is None or self.progress is None or self.ctl is None:
            return
        self.progress(
            Progress(
                now,
                self.state,
                st.p_world_m.copy(),
                float(np.linalg.norm(st.v_world_m_s)),
                float(np.linalg.norm(st.p_world_m - self.goal.goal_m)),
                self.ctl.min_ttc_s,
                self.ctl.n_points,
                self.ctl.action.value,
            )
        )

    def stop(self, reason: str) -> None:
        """Stop the mission from outside (a supervisor, a benchmark): offboard stops, the autopilot holds."""
        if self.req.stop(reason):
            self._fault("stop", reason)

    def snapshot(self) -> dict[str, Any]:
        """What ``GET /status`` shows of a running mission (JSON-ready)."""
        ctl = self.ctl
        res = None if ctl is None else ctl.last_result

        def num(x: float) -> float | None:
            return round(float(x), 4) if x is not None and math.isfinite(x) else None

        return {
            "state": self.state.value,
            "action": Action.NORMAL.value if ctl is None else ctl.action.value,
            "reached_goal": self.goal.reached,
            "min_ttc_s": None if ctl is None else num(ctl.min_ttc_s),
            "risk_points": 0 if ctl is None else ctl.n_points,
            "nmpc_ms": None if res is None else num(res.solve_ms),
            "nmpc_status": None if res is None else res.status.name,
            "perception_ms": num(self.rec.perception_ms[-1]) if self.rec.perception_ms else None,
            "faults": list(self.outcome.faults),
            "last_control_age_s": None if self.last_control_t is None else num(self.clock.now() - self.last_control_t),
        }

    async def _control_step(self, now: float) -> None:
        """One control step: the synchronous :class:`ControlStep`, its controller in the control
        lane, and its command applied (the setpoint to stream, a landing or a stop asked for)."""
        ctl = self.ctl
        assert ctl is not None
        self.last_control_t = now
        state = self.fc.state()
        status = self.fc.status()
        if state is not None:
            self.history.add(state)
        # The controller runs only while rnav commands (or is about to): during the autopilot's
        # own landing it would be unused, and below the ground barrier's floor the NMPC's QP
        # iterates hundreds of times for no plan (most of the over-budget steps against PX4).
        stopping = self.req.stopping
        ctx = StepContext(
            following=self.state == MissionState.FLYING,
            commanding=(self._in_offboard or self.state == MissionState.STARTING_OFFBOARD) and not stopping,
            in_offboard=self._in_offboard,
            stopping=stopping,
            brake_requested=self.req.braking,
            perception_t_s=self._perception_t,
        )
        pending = ctl.prepare(now, state, status, ctx)
        res = None
        if pending.request is not None:
            res = await self.clock.offload(ctl.solve, pending, sim_latency_s=self.nmpc_latency_s, lane="control")
        # Lock-step, the step's time is the modelled one.
        rep = ctl.conclude(pending, res, self.nmpc_latency_s * 1e3 if self.clock.lockstep else None)
        cmd = rep.command
        if cmd.kind == CommandKind.STOP and self._in_offboard and self.req.stop(cmd.reason):
            self._fault("stop", cmd.reason)
        elif cmd.kind == CommandKind.LAND and self._in_offboard and self.req.land(cmd.reason):
            self._fault("land", cmd.reason)
        if cmd.setpoint is not None and not self.req.stopping:
            self._setpoint, self._setpoint_t = cmd.setpoint, now
        self._record(now, state, rep)
        if state is not None:
            was = self.goal.reached
            self.goal.update(now, state.p_world_m, rep.points_m, self.state == MissionState.FLYING, self.mission_limits)
            if self.goal.reached and not was:
                self.outcome.t_goal_s = now

    def _record(self, now: float, state: VehicleState | None, rep: StepReport) -> None:
        truth = self.truth() if self.truth is not None else state
        if truth is None:
            return
        pts, p_ref, res, sp = rep.points_m, rep.p_ref_m, rep.result, rep.command.setpoint
        min_cbf = math.nan
        if state is not None and len(pts):
            d2 = ((pts - state.p_world_m) ** 2).sum(axis=1)
            min_cbf = float(d2.min() - self.cfg.r_safe_m**2)
        vals: dict[str, Any] = {
            "t_s": now,
            "north_m": truth.p_world_m[0],
            "east_m": truth.p_world_m[1],
            "down_m": truth.p_world_m[2],
            "vn_m_s": truth.v_world_m_s[0],
            "ve_m_s": truth.v_world_m_s[1],
            "vd_m_s": truth.v_world_m_s[2],
            "qw": truth.q_wxyz[0],
            "qx": truth.q_wxyz[1],
            "qy": truth.q_wxyz[2],
            "qz": truth.q_wxyz[3],
            "min_cbf": min_cbf,
            "min_ttc_s": rep.min_ttc_s,
            "n_points": len(pts),
            "action": rep.action.value,
            "mission_state": self.state.value,
            "ref_north_m": p_ref[0],
            "ref_east_m": p_ref[1],
            "ref_down_m": p_ref[2],
        }
        if state is not None:
            vals.update(est_north_m=state.p_world_m[0], est_east_m=state.p_world_m[1], est_down_m=state.p_world_m[2])
        if res is not None:
            vals.update(
                nu=res.nu,
                nmpc_ms=res.solve_ms,
                nmpc_status=res.status.name,
                qp_iter=res.qp_iter,
                slack=res.slack,
            )
        else:
            vals.update(nmpc_status="none")
        if sp is not None and hasattr(sp, "thrust_norm"):
            vals["sp_thrust"] = sp.thrust_norm
            if isinstance(sp, RateThrustSetpoint):
                vals.update(
                    sp_roll_rate_rad_s=sp.roll_rate_rad_s,
                    sp_pitch_rate_rad_s=sp.pitch_rate_rad_s,
                    sp_yaw_rate_rad_s=sp.yaw_rate_rad_s,
                )
        if self.truth_clearance is not None:
            vals["clearance_m"] = self.truth_clearance()
        self.rec.row(**vals)

    # ------------------------------------------------------------------ setpoint stream
    async def _stream_loop(self) -> None:
        """Send the newest setpoint every ``1 / setpoint_rate_hz`` s (absolute deadlines).

        A setpoint older than ``runtime.setpoint_bridge_s`` (a slow NMPC step, a late
        wake-up of the control loop) is bridged: the last NMPC prediction, shifted to now, is
        sent instead, so one slow step is never an abort. One older than
        ``runtime.setpoint_max_age_s`` is a sustained stall: rnav stops commanding and the
        mission sequence lands (MAVSDK would resend the last setpoint forever). Every send's
        time goes to ``outcome.setpoint_send_t_s`` (the gaps are measured from it).
        """
        rt = self.s.runtime
        period = 1.0 / rt.setpoint_rate_hz
        t_next = self.clock.now()
        while True:
            t_next += period
            await self.clock.sleep_until(t_next)
            now = self.clock.now()
            if now - t_next > period:  # woke up late: no burst of catch-up sends
                t_next = now
            if self.req.stopping:
                return
            sp = self._setpoint
            if sp is None:
                continue
            age = now - self._setpoint_t
            if age > rt.setpoint_max_age_s:
                if self._in_offboard:
                    why = f"setpoint {1e3 * age:.0f} ms old"
                    self.req.stop(why)
                    self._fault("setpoint_stale", why)
                    return
                continue
            if age > rt.setpoint_bridge_s and self.ctl is not None and self.ctl.bridgeable(self._setpoint_t):
                sp = self.ctl.bridge(now)
                self.outcome.bridged_sends += 1
            try:
                await self.fc.send(sp)
            except FlightControllerError as e:
                self._fault("send_failed", str(e))
                continue
            if self._in_offboard:
                self.outcome.setpoint_send_t_s.append(now)

    # ------------------------------------------------------------------ the mission
    async def _wait(self, cond: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.02) -> None:
        t_end = self.clock.now() + timeout_s
        while not cond():
            if self.clock.now() > t_end:
                raise FlightControllerError(what, "timeout", f"not done within {timeout_s:.0f} s")
            await self.clock.sleep(poll_s)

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
        was_offboard, self._in_offboard = self._in_offboard, False
        self.rec.event(self.clock.now(), "safe_exit", why)
        st = self.fc.status()
        if not st.armed:
            return
        if st.mode not in self._OWN_MODES:
            self.rec.event(self.clock.now(), "safe_exit", f"left to the autopilot's {st.mode.value} (not rnav's mode)")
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
        rt = self.s.runtime
        m = self.mission
        self.outcome.t_start_s = self.clock.now()
        self._set_state(MissionState.CONNECTING)
        if self.connect_drivers:
            await self.fc.connect(rt.connect_timeout_s)
            await self.camera.start()
        self._spawn(self._state_feed(), "state-feed")
        self._spawn(self._raw_perception_loop(), "perception-raw")
        if self.net is not None:
            self._spawn(self._net_perception_loop(), "perception-net")
        await self._wait(lambda: self.camera.latest() is not None, rt.connect_timeout_s, "camera")

        await ensure_autopilot(self.fc, self.s.autopilot, self._preflight_note)
        hover = await read_hover_thrust(self.fc, self.s.vehicle, self._preflight_note)
        if hover.mismatch:
            self._fault("hover_thrust_mismatch", hover.reason)
        self._use_hover_thrust(hover.hover_thrust)

        self._set_state(MissionState.ARMING)
        await self.fc.arm()
        self._set_state(MissionState.TAKING_OFF)
        await self.fc.takeoff(m.takeoff_altitude_m)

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
            return abs(alt - m.takeoff_altitude_m) < rt.takeoff_tolerance_m or (
                seen_takeoff and alt > 0.5 * m.takeoff_altitude_m
            )

        await self._wait(at_altitude, rt.takeoff_timeout_s, "takeoff")

        self._set_state(MissionState.STARTING_OFFBOARD)
        state = self.fc.state()
        assert state is not None
        self._start_control(state)
        self._spawn(self._control_loop(), "control")
        self._spawn(self._stream_loop(), "setpoints")
        await self._wait(lambda: self._setpoint is not None, 1.0, "first setpoint")
        await self.clock.sleep(0.3)  # PX4 wants a setpoint stream before the switch
        await self.fc.start_offboard()
        self._in_offboard = True
        self.rec.event(self.clock.now(), "offboard", "started")

        self._set_state(MissionState.FLYING)
        t_fly = self.clock.now()
        self.outcome.t_offboard_s = t_fly
        self.goal.best_t_s = t_fly
        lim = dataclasses.replace(self.mission_limits, time_limit_s=m.time_limit_s or self.s.sim.time_limit_s)
        while True:
            await self.clock.sleep(0.02)
            now = self.clock.now()
            if self.req.stop_reason is not None:
                self.outcome.state, self.outcome.reason = MissionState.ABORTED, self.req.stop_reason
                await self._safe_exit(self.req.stop_reason)
                return
            if self.req.land_reason is not None:
                await self._land(self.req.land_reason)
                self.outcome.state, self.outcome.reason = MissionState.ABORTED, self.req.land_reason
                return
            if self.goal.reached:
                break
            verdict = mission_verdict(now, t_fly, self.goal, lim)
            if verdict is not None:
                self._fault(verdict.kind, verdict.detail)
                if verdict.unsafe:
                    await self._unsafe_mission(verdict.kind.replace("_", " "))
                else:
                    await self._abort_brake_land(verdict.kind.replace("_", " "))
                return

        st = self.fc.state()
        assert st is not None
        self.reference.hold_at(st, self.goal.goal_m)
        self._set_state(MissionState.HOLDING)
        await self.clock.sleep(rt.hold_before_land_s)
        if m.end == "hold":
            await self.fc.stop_offboard()
            self._in_offboard = False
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
                self.clock.now(), "thrust_to_weight", f"{t_w:.2f} from the hover thrust (was {v.thrust_to_weight:g})"
            )
        self.brake = self._brake_for(hover_thrust)
        self.rec.event(self.clock.now(), "hover_thrust", f"{hover_thrust:g}")

    def _brake_for(self, hover_thrust: float) -> BrakeController:
        """The optimiser-free braking controller for the current model, never below the ground barrier's floor."""
        return BrakeController(self.quad, hover_thrust, min_altitude_m=self.s.nmpc.min_altitude_m)

    def _preflight_note(self, msg: str) -> None:
        log.info("preflight: %s", msg)
        self.rec.event(self.clock.now(), "preflight", msg)

    async def _abort_brake_land(self, why: str, then: str = "land") -> None:
        """Brake to a hover where the vehicle can stop (obstacles still constrained), hold 2 s,
        then land, or (``then="hold"``) hand over to the autopilot's position hold."""
        st = self.fc.state()
        if st is not None:  # hold where a brake stops, not at a hold point from before the flight
            self.reference.hold_at(st, self.ctl.stop_point(st) if self.ctl is not None else st.p_world_m)
        self.req.brake(why)
        self._set_state(MissionState.BRAKING, why)
        await self.clock.sleep(2.0)
        if then == "hold":
            self.req.stop(why)
            self._in_offboard = False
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
        self._in_offboard = False
        await self.fc.land()  # the autopilot leaves offboard and lands
        with contextlib.suppress(FlightControllerError):
            await self._wait(lambda: not self.fc.status().armed, self.s.runtime.landed_timeout_s, "land")

    async def _state_feed(self) -> None:
        """Keeps the state history current for frame alignment between control steps."""
        period = 1.0 / 200.0
        t_next = self.clock.now()
        while True:
            t_next += period
            await self.clock.sleep_until(t_next)
            st = self.fc.state()
            if st is not None:
                self.history.add(st)
