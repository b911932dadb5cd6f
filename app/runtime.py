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
import collections
import contextlib
import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.clock import Clock
from app.core.control.baselines import CbfQpFilter
from app.core.control.detour import Detour, DetourConfig
from app.core.control.fallback import BrakeController, stop_point, tracking_setpoint
from app.core.control.latency import predict_state
from app.core.control.nmpc import Nmpc, NmpcReference
from app.core.control.output import attitude_thrust_setpoint, motor_setpoint, rate_thrust_setpoint, rates_input
from app.core.control.trajectory import (
    MinJerkTrajectory,
    ReferenceTable,
    TrajectoryError,
    progress_times,
)
from app.core.control.weights import sigmoid_nu
from app.core.geometry import quat_to_euler
from app.core.perception.completion import CompletionConfig
from app.core.perception.depth_net import DepthNet
from app.core.perception.pipeline import Perception, PerceptionConfig
from app.core.perception.ttc import RiskMemory, SelectorConfig
from app.core.state_history import StateHistory
from app.core.types import (
    FlightMode,
    NmpcResult,
    NmpcStatus,
    PerceptionResult,
    RateThrustSetpoint,
    RgbdFrame,
    Setpoint,
    VehicleState,
)
from app.mission import Mission, MissionState
from app.preflight import ensure_autopilot, read_hover_thrust
from app.record import FlightRecorder
from app.settings import Settings
from app.supervisor import Action, Inputs, Limits, decide, goal_blocked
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
        self.detour = Detour(
            DetourConfig(offset_m=settings.runtime.detour_offset_m, stall_s=settings.runtime.detour_stall_s)
        )
        # The hover thrust is the autopilot's (MPC_THR_HOVER, read before arming) unless pinned;
        # the brake is built again with it then.
        self.brake = self._brake_for(settings.vehicle.hover_thrust or 0.5)
        self._cbf_filter = CbfQpFilter(self.cfg.r_safe_m, self.cfg.cbf_lambda)
        self.limits = Limits(
            state_max_age_s=rt.state_max_age_s,
            state_stop_age_s=rt.state_stop_age_s,
            perception_hover_age_s=rt.perception_hover_age_s,
            perception_land_age_s=rt.perception_land_age_s,
            nmpc_fail_steps=rt.nmpc_fail_steps,
        )
        self.state = MissionState.IDLE
        self.outcome = Outcome(MissionState.IDLE)
        self._setpoint: Setpoint | None = None
        self._setpoint_t = -math.inf
        self._perception_t: float | None = None
        self._last_frame_seq = 0
        self._table: ReferenceTable | None = None
        self._hold_point: np.ndarray | None = None
        self._hold_yaw = 0.0
        self._tau = 0.0
        self._ref_speed_scale = 1.0
        self._ref_accel = np.zeros(3)
        self._last_result: NmpcResult | None = None
        self._last_result_t = -math.inf
        # Rates commands sent (t, [collective N, rates rad/s]), for the latency compensation.
        self._cmd_t: collections.deque[float] = collections.deque(maxlen=64)
        self._cmd_u: collections.deque[np.ndarray] = collections.deque(maxlen=64)
        self._fail_streak = 0
        self._action = Action.NORMAL
        self._stop_reason: str | None = None
        self._land_requested: str | None = None
        self._brake_requested = False
        self._in_offboard = False
        self._tasks: list[asyncio.Task[Any]] = []
        self._min_ttc = math.inf
        self._n_points = 0
        self._net_busy = False
        self._episodes: set[str] = set()
        self._empty_since: float | None = None
        self._blind_empty = False
        dn = settings.perception.depth_net
        # Latency charged to the simulated clock for one inference (lock-step); faults change it.
        self.net_latency_s = dn.simulated_latency_ms / 1e3 if net is not None and net.name == "simulated" else 0.0
        # Lock-step: the simulated time one NMPC step takes (0: instantaneous); faults change it.
        self.nmpc_latency_s = 0.0
        self._prev_state: VehicleState | None = None
        self._goal = mission.path_m()[-1]
        self._best_goal_dist = math.inf
        self._best_goal_t = 0.0
        self._goal_blocked_t: float | None = None
        self.reached_goal = False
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

    # ------------------------------------------------------------------ reference
    def _reference(self, now: float, state: VehicleState, pts: np.ndarray) -> tuple[NmpcReference, np.ndarray]:
        N, dt = self.cfg.horizon_steps, self.cfg.dt_s
        braking = self._action in (Action.BRAKE, Action.BRAKE_FALLBACK)
        if self._table is not None and self.state == MissionState.FLYING and not braking:
            # The reference is followed as a path from where the vehicle is along it, and
            # re-accelerates from the vehicle's speed (see progress_times).
            self._tau, ts, scale = progress_times(
                self._table,
                self._tau,
                state.p_world_m,
                state.v_world_m_s,
                N,
                dt,
                self.mission.accel_max_m_s2,
            )
            xr, _ = self._table.lookup(ts)
            xr[:, 3:6] *= scale[:, None]
            if self.s.runtime.detour_offset_m > 0.0:
                traj = self._table.traj
                leg = traj.leg_at(self._tau)
                shifts = self.detour.shifts
                off = self.detour.update(
                    now,
                    state.p_world_m,
                    state.v_world_m_s,
                    traj.waypoints_m[leg + 1] - traj.waypoints_m[leg],
                    pts,
                )
                if self.detour.shifts != shifts:
                    self.rec.event(
                        now,
                        "detour",
                        f"stopped by an obstacle: the reference steps {self.s.runtime.detour_offset_m:g} m "
                        f"to the {self.detour.side} of the path",
                    )
                xr[:, 0:3] += off
            xu, um = self._table.lookup(np.concatenate([[self._tau], ts[:-1]]))
            ur = self.cfg.inputs.from_motors(um, xu[:, 10:13])
            self._ref_speed_scale = float(scale[0])
            # The re-acceleration the horizon plans, for the baselines' feed-forward (they see
            # one node, not the horizon's ramp).
            v_dir = xr[0, 3:6] / max(float(np.linalg.norm(xr[0, 3:6])), 1e-6)
            self._ref_accel = self.mission.accel_max_m_s2 * v_dir if scale[0] < 1.0 else np.zeros(3)
            return NmpcReference(xr, ur), xr[0, 0:3]
        # Holding (before and after the mission's flight) or braking: to rest at the hold
        # point (braking: the stop point ahead), the obstacles still constrained.
        hold = self._hold_point if self._hold_point is not None else state.p_world_m
        xr = np.zeros((N, 13))
        xr[:, 0:3] = hold
        cy, sy = math.cos(self._hold_yaw / 2), math.sin(self._hold_yaw / 2)
        xr[:, 6] = cy
        xr[:, 9] = sy
        ur = np.tile(self.cfg.inputs.hover(self.quad), (N, 1))
        return NmpcReference(xr, ur), hold

    def _begin_hold(self, state: VehicleState, point: np.ndarray | None = None) -> None:
        self._hold_point = state.p_world_m.copy() if point is None else np.asarray(point, float).copy()
        self._hold_yaw = quat_to_euler(state.q_wxyz)[2]

    # ------------------------------------------------------------------ control
    def _to_setpoint(self, now: float, res: NmpcResult) -> Setpoint:
        mode = self.s.drivers.mavsdk.setpoint_mode
        ht = self.s.vehicle.hover_thrust
        look = self.s.nmpc.rate_lookahead_s
        inputs = self.cfg.inputs
        if mode == "attitude":
            return attitude_thrust_setpoint(now, res, self.quad, ht, self.cfg.dt_s, look, inputs)
        if mode == "motors":
            return motor_setpoint(now, res, self.quad, inputs)
        return rate_thrust_setpoint(now, res, self.quad, ht, self.cfg.dt_s, look, inputs)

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
            await self._control_step(now, period)
            if self.progress is not None and now - last_progress >= 1.0:
                last_progress = now
                self._report_progress(now)

    def _report_progress(self, now: float) -> None:
        st = self.fc.state()
        if st is None or self.progress is None:
            return
        self.progress(
            Progress(
                now,
                self.state,
                st.p_world_m.copy(),
                float(np.linalg.norm(st.v_world_m_s)),
                float(np.linalg.norm(st.p_world_m - self._goal)),
                self._min_ttc,
                self._n_points,
                self._action.value,
            )
        )

    def stop(self, reason: str) -> None:
        """Stop the mission from outside (a supervisor, a benchmark): offboard stops, the autopilot holds."""
        if self._stop_reason is None:
            self._stop_reason = reason
            self._fault("stop", reason)

    def snapshot(self) -> dict[str, Any]:
        """What ``GET /status`` shows of a running mission (JSON-ready)."""
        res = self._last_result

        def num(x: float) -> float | None:
            return round(float(x), 4) if x is not None and math.isfinite(x) else None

        return {
            "state": self.state.value,
            "action": self._action.value,
            "reached_goal": self.reached_goal,
            "min_ttc_s": num(self._min_ttc),
            "risk_points": self._n_points,
            "nmpc_ms": None if res is None else num(res.solve_ms),
            "nmpc_status": None if res is None else res.status.name,
            "perception_ms": num(self.rec.perception_ms[-1]) if self.rec.perception_ms else None,
            "faults": list(self.outcome.faults),
            "last_control_age_s": None if self.last_control_t is None else num(self.clock.now() - self.last_control_t),
        }

    async def _control_step(self, now: float, period: float) -> None:
        self.last_control_t = now
        state = self.fc.state()
        status = self.fc.status()
        jump = 0.0
        if state is not None:
            self.history.add(state)
            if self._prev_state is not None and state.t_s > self._prev_state.t_s:
                predicted = self._prev_state.p_world_m + self._prev_state.v_world_m_s * (
                    state.t_s - self._prev_state.t_s
                )
                jump = float(np.linalg.norm(state.p_world_m - predicted))
            self._prev_state = state
        pilot = self._in_offboard and status.mode not in (FlightMode.OFFBOARD,) and self._stop_reason is None
        # The NMPC runs only while rnav commands (or is about to): during the autopilot's own
        # landing it would be unused, and below the ground barrier's floor its QP iterates
        # hundreds of times for no plan (most of the over-budget steps of the PX4 flights).
        commanding = (self._in_offboard or self.state == MissionState.STARTING_OFFBOARD) and self._stop_reason is None
        res: NmpcResult | None = None
        baseline_sp: Setpoint | None = None
        pts = np.zeros((0, 3))
        if state is not None and state.is_finite():
            frozen = self._action in (Action.BRAKE, Action.BRAKE_FALLBACK)
            # While braking on stale perception the last obstacles stay constrained.
            pts, min_ttc = self.memory.current(
                now if not frozen else min(now, (self._perception_t or now) + self.s.perception.point_memory_s),
                state.p_world_m,
                state.v_world_m_s,
            )
            self._min_ttc, self._n_points = min_ttc, len(pts)
            nu = 1.0
            if self.s.nmpc.adaptive_weights:
                nu = sigmoid_nu(min_ttc, self.s.nmpc.sigmoid_a, self.s.nmpc.sigmoid_b, self.s.nmpc.nu_min)
            ref, p_ref = self._reference(now, state, pts)
            if not commanding:
                pass  # the autopilot flies (take-off, its landing): no step to solve
            elif self.s.runtime.controller != "nmpc":
                # The baselines propose a setpoint; the supervisor decides for them as for the NMPC.
                res, baseline_sp = self._baseline_step(now, state, pts, p_ref, nu)
            else:
                lat = self.nmpc_latency_s
                t_plan, x_plan = self._planning_state(now, state)
                res = await self.clock.offload(
                    self.nmpc.step, t_plan, x_plan, ref, nu, pts, sim_latency_s=lat, lane="control"
                )
            # Too late to fly (nmpc.late_ms; over budget_ms only counts). Lock-step, the
            # step's time is the modelled one.
            if res is not None and res.ok:
                took_ms = self.nmpc_latency_s * 1e3 if self.clock.lockstep else res.solve_ms
                if took_ms > self.s.nmpc.late_ms:
                    res = dataclasses.replace(res, status=NmpcStatus.QP_FAILED)
        else:
            p_ref = np.full(3, math.nan)
        if res is not None and res.ok and not (np.isfinite(res.u0).all() and np.isfinite(res.x_pred).all()):
            res = dataclasses.replace(res, status=NmpcStatus.QP_FAILED)  # a non-finite solution is no solution
        # Not commanding, nothing was solved and nothing failed.
        ok = res.ok if res is not None else (not commanding and state is not None and state.is_finite())
        if res is not None:
            self._episode("nmpc_failed", not ok, f"NMPC step failed ({res.status.name}, {res.solve_ms:.1f} ms)")
        self._fail_streak = 0 if ok else self._fail_streak + 1
        decision = decide(
            Inputs(
                now_s=now,
                state_t_s=None if state is None else state.t_s,
                state_finite=state is not None and state.is_finite(),
                state_jump_m=jump,
                perception_t_s=self._perception_t,
                nmpc_ok=ok,
                nmpc_fail_streak=self._fail_streak,
                link_ok=status.connected,
                pilot_override=pilot,
                brake_requested=self._brake_requested,
            ),
            self.limits,
        )
        if decision.action != self._action:
            self.rec.event(
                now,
                "action",
                f"{self._action.value}->{decision.action.value}",
                reasons=list(decision.reasons),
            )
            if decision.action in (Action.BRAKE, Action.BRAKE_FALLBACK) and state is not None:
                self.brake.reset()
                self._begin_hold(state, self._stop_point(state))
            elif decision.action == Action.BRIDGE:
                self.brake.reset()  # if it brakes (nothing to bridge with), from where it is now
            if (
                self._action in (Action.BRAKE, Action.BRAKE_FALLBACK)
                and decision.action == Action.NORMAL
                and state is not None
            ):
                self._replan(state)
            self._action = decision.action
        sp: Setpoint | None = None
        if decision.action == Action.STOP:
            if self._stop_reason is None and self._in_offboard:
                self._stop_reason = "; ".join(decision.reasons)
                self._fault("stop", self._stop_reason)
        elif decision.action == Action.LAND:
            if self._land_requested is None and self._in_offboard:
                self._land_requested = "; ".join(decision.reasons)
                self._fault("land", self._land_requested)
        elif decision.action == Action.BRAKE_FALLBACK and state is not None:
            sp = self.brake.step(now, state)
        elif decision.action == Action.BRIDGE:
            if self._last_result is not None and now - self._last_result_t < 0.5:
                sp = self._bridge(now)
            elif state is not None:
                sp = self.brake.step(now, state)
        elif baseline_sp is not None and res is not None and res.ok:
            sp = baseline_sp  # no prediction to bridge with: a baseline's failure brakes
        elif res is not None and res.ok:
            sp = self._to_setpoint(now, res)
            self._last_result, self._last_result_t = res, now
        if sp is not None and self._stop_reason is None:
            self._setpoint, self._setpoint_t = sp, now
            if isinstance(sp, RateThrustSetpoint):
                self._cmd_t.append(now)
                self._cmd_u.append(rates_input(sp, self.quad, self.s.vehicle.hover_thrust or 0.5))
        self._record(now, state, res, decision.action, sp, p_ref, pts)
        if state is not None:
            self._track_goal(now, state, pts)

    def _planning_state(self, now: float, state: VehicleState) -> tuple[float, np.ndarray]:
        """(time, state (13,)) the NMPC plans from: with ``vehicle.setpoint_latency_s`` and the
        rates model sending rates, the estimate predicted to when this step's setpoint takes
        effect (its age plus the dead time), under the commands already sent; else the estimate."""
        lat = self.s.vehicle.setpoint_latency_s
        x = state.as_vector()
        rates_sent = self.s.drivers.mavsdk.setpoint_mode == "rates" and self.cfg.rate_tau_s is not None
        if lat <= 0.0 or not rates_sent or not self._cmd_t or not self._in_offboard:
            return state.t_s, x
        t1 = now + lat
        x1 = predict_state(
            x, state.t_s, t1, np.fromiter(self._cmd_t, float), np.array(self._cmd_u), lat, self.quad, self.cfg.inputs
        )
        return t1, x1

    def _baseline_step(
        self, now: float, state: VehicleState, pts: np.ndarray, p_ref: np.ndarray, nu: float
    ) -> tuple[NmpcResult, Setpoint]:
        """The benchmark's baselines: tracking only, or tracking through a CBF-QP filter.

        Returns the step's result (``QP_FAILED`` when the filter found no solution and fell
        back to braking, so the supervisor counts it as a failed step) and the proposed setpoint;
        the caller applies the supervisor's decision to it as to the NMPC's. While braking the
        reference is the stop point at rest, as for the NMPC.
        """
        t0 = time.perf_counter()
        braking = self._action in (Action.BRAKE, Action.BRAKE_FALLBACK)
        if self._table is not None and self.state == MissionState.FLYING and not braking:
            xr, _ = self._table.lookup(np.array([self._tau]))
            v_ref = xr[0, 3:6] * self._ref_speed_scale
            a_ref = self._table.accel(self._tau) + self._ref_accel
            yaw = quat_to_euler(xr[0, 6:10])[2]
        else:
            v_ref, a_ref, yaw = np.zeros(3), np.zeros(3), self._hold_yaw
        g = self.brake.gains
        acc = a_ref + g.pos_1_s * g.vel_1_s * (p_ref - state.p_world_m) + g.vel_1_s * (v_ref - state.v_world_m_s)
        filter_ok = True
        if self.s.runtime.controller == "cbf_qp" and len(pts):
            acc = self._cbf_filter.filter(state.p_world_m, state.v_world_m_s, acc, pts)
            filter_ok = math.isfinite(self._cbf_filter.last_slack)
        sp, _ = tracking_setpoint(
            now, state, p_ref, v_ref, a_ref, yaw, self.quad, self.s.vehicle.hover_thrust, g, acc_override=acc
        )
        ms = (time.perf_counter() - t0) * 1e3
        res = NmpcResult(
            NmpcStatus.OK if filter_ok else NmpcStatus.QP_FAILED,
            np.zeros(4),
            np.zeros((2, 13)),
            np.zeros((1, 4)),
            self._cbf_filter.last_slack,
            math.nan,
            ms,
            0,
            nu,
        )
        return res, sp

    def _replan(self, state: VehicleState) -> None:
        """After a brake: a new min-jerk reference from where the vehicle is (near rest) along
        the rest of the mission, so it accelerates smoothly instead of chasing the old one."""
        if self._table is None or self.state != MissionState.FLYING:
            return
        m = self.mission
        traj = self._table.traj
        nxt = traj.waypoints_m[traj.leg_at(self._tau) + 1]
        path = m.path_m()
        j = next((k for k in range(1, len(path)) if np.allclose(path[k], nxt)), len(path) - 1)
        yaw = m.yaw_rad()
        try:
            new = MinJerkTrajectory(
                np.vstack([state.p_world_m, path[j:]]),
                m.cruise_speed_m_s,
                m.accel_max_m_s2,
                None if yaw is None else np.concatenate([[yaw[j - 1]], yaw[j:]]),
            )
        except TrajectoryError:  # already at the last waypoint: the old reference holds there
            return
        self._table, self._tau = ReferenceTable(new, self.quad), 0.0
        self.rec.event(self.clock.now(), "replan", f"from {np.round(state.p_world_m, 2).tolist()} to waypoint {j}")

    def _stop_point(self, state: VehicleState) -> np.ndarray:
        return stop_point(state.p_world_m, state.v_world_m_s, self.brake.decel, self.s.nmpc.min_altitude_m)

    def _bridge(self, now: float) -> Setpoint:
        """The previous solution, shifted by the time since it was computed."""
        res = self._last_result
        assert res is not None
        k = int((now - self._last_result_t) / self.cfg.dt_s)
        k = min(k, len(res.u_pred) - 1)
        shifted = NmpcResult(
            res.status,
            res.u_pred[k],
            res.x_pred[k:],
            res.u_pred[k:],
            res.slack,
            res.min_cbf_pred,
            0.0,
            0,
            res.nu,
        )
        if len(shifted.x_pred) < 2:
            shifted = NmpcResult(
                res.status,
                res.u_pred[-1],
                res.x_pred[-2:],
                res.u_pred[-1:],
                res.slack,
                res.min_cbf_pred,
                0.0,
                0,
                res.nu,
            )
        return self._to_setpoint(now, shifted)

    def _record(
        self,
        now: float,
        state: VehicleState | None,
        res: NmpcResult | None,
        action: Action,
        sp: Setpoint | None,
        p_ref: np.ndarray,
        pts: np.ndarray,
    ) -> None:
        truth = self.truth() if self.truth is not None else state
        if truth is None:
            return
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
            "min_ttc_s": self._min_ttc,
            "n_points": len(pts),
            "action": action.value,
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
            if hasattr(sp, "roll_rate_rad_s"):
                vals.update(
                    sp_roll_rate_rad_s=sp.roll_rate_rad_s,
                    sp_pitch_rate_rad_s=sp.pitch_rate_rad_s,
                    sp_yaw_rate_rad_s=sp.yaw_rate_rad_s,
                )
        if self.truth_clearance is not None:
            vals["clearance_m"] = self.truth_clearance()
        self.rec.row(**vals)

    def _track_goal(self, now: float, state: VehicleState, pts: np.ndarray) -> None:
        d = float(np.linalg.norm(state.p_world_m - self._goal))
        if d < self._best_goal_dist - 0.5:
            self._best_goal_dist, self._best_goal_t = d, now
        if self.state == MissionState.FLYING and d < self.mission.goal_radius_m:
            if not self.reached_goal:
                self.outcome.t_goal_s = now
            self.reached_goal = True
        if goal_blocked(self._goal, pts, self.s.vehicle.r_safe_m):
            if self._goal_blocked_t is None:
                self._goal_blocked_t = now
        else:
            self._goal_blocked_t = None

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
            if self._stop_reason is not None:
                return
            sp = self._setpoint
            if sp is None:
                continue
            age = now - self._setpoint_t
            if age > rt.setpoint_max_age_s:
                if self._in_offboard:
                    self._stop_reason = f"setpoint {1e3 * age:.0f} ms old"
                    self._fault("setpoint_stale", self._stop_reason)
                    return
                continue
            if age > rt.setpoint_bridge_s and self._last_result is not None and self._last_result_t == self._setpoint_t:
                sp = self._bridge(now)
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
            self.outcome.reached_goal = self.reached_goal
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
        self._stop_reason = self._stop_reason or why  # the streamer stops: no setpoint after this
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
        self._begin_hold(state)
        path = m.path_m()
        path[0] = state.p_world_m
        traj = MinJerkTrajectory(path, m.cruise_speed_m_s, m.accel_max_m_s2, m.yaw_rad())
        self._table = ReferenceTable(traj, self.quad)
        self.nmpc.reset()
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
        self._best_goal_t = t_fly
        limit = m.time_limit_s or self.s.sim.time_limit_s
        while True:
            await self.clock.sleep(0.02)
            now = self.clock.now()
            if self._stop_reason is not None:
                self.outcome.state, self.outcome.reason = MissionState.ABORTED, self._stop_reason
                await self._safe_exit(self._stop_reason)
                return
            if self._land_requested is not None:
                await self._land(self._land_requested)
                self.outcome.state, self.outcome.reason = MissionState.ABORTED, self._land_requested
                return
            if self.reached_goal:
                break
            if self._goal_blocked_t is not None and now - self._goal_blocked_t > rt.goal_blocked_s:
                r = self.s.vehicle.r_safe_m
                self._fault("goal_blocked", f"the goal is within r_safe ({r:.2f} m) of an obstacle: unreachable")
                await self._unsafe_mission("goal blocked")
                return
            if now - self._best_goal_t > rt.no_progress_s:
                self._fault("no_progress", f"no progress towards the goal for {rt.no_progress_s:.0f} s")
                await self._unsafe_mission("no progress")
                return
            if now - t_fly > limit:
                self._fault("time_limit", f"mission time limit {limit:.0f} s")
                await self._abort_brake_land("time limit")
                return

        st = self.fc.state()
        assert st is not None
        self._begin_hold(st, self._goal)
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
            self._begin_hold(st, self._stop_point(st))
        self._brake_requested = True
        self._set_state(MissionState.BRAKING, why)
        await self.clock.sleep(2.0)
        if then == "hold":
            self._stop_reason = self._stop_reason or why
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
        self._stop_reason = self._stop_reason or "landing"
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
