"""The control loop: the synchronous control step at ``control_rate_hz``, its command applied.

Each period: the newest state and status from the autopilot, :meth:`ControlStep.prepare`,
the controller in the control lane (:meth:`~drivers.clock.Clock.offload`), and
:meth:`ControlStep.conclude`; then the command is carried out (the setpoint to the stream,
a landing or a stop asked for on the request channel), the row recorded, and the progress
towards the goal updated.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.core.state_history import StateHistory
from app.core.types import VehicleState
from app.flight.control import CommandKind, ControlStep, StepContext
from app.flight.faultlog import FaultLog
from app.flight.perceive import PerceptionLoops
from app.flight.phase import Phase
from app.flight.requests import Requests
from app.flight.stream import SetpointStream
from app.flight.supervisor import Action, GoalProgress, MissionLimits
from app.mission import MissionState
from app.records.record import FlightRecorder, control_row
from app.records.view import FlightView
from drivers.base import FlightController
from drivers.clock import Clock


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


class ControlLoop:
    """Runs one flight's :class:`ControlStep` (see the module docstring).

    ``truth`` / ``truth_clearance``: the simulator's true state and centre-to-surface
    distance for the record (None on a real drone: the estimate is recorded).
    ``on_goal(t_s)``: called once, when the goal is first reached.
    """

    def __init__(
        self,
        ctl: ControlStep,
        fc: FlightController,
        clock: Clock,
        rate_hz: float,
        phase: Phase,
        req: Requests,
        faults: FaultLog,
        stream: SetpointStream,
        perception: PerceptionLoops,
        history: StateHistory,
        goal: GoalProgress,
        limits: MissionLimits,
        rec: FlightRecorder,
        truth: Callable[[], VehicleState] | None,
        truth_clearance: Callable[[], float] | None,
        progress: Callable[[Progress], None] | None,
        on_goal: Callable[[float], None],
        view: FlightView | None = None,
    ) -> None:
        self.ctl, self.fc, self.clock, self.period_s = ctl, fc, clock, 1.0 / rate_hz
        self.phase, self.req, self.faults, self.stream = phase, req, faults, stream
        self.perception, self.history, self.goal, self.limits = perception, history, goal, limits
        self.rec, self.truth, self.truth_clearance, self.progress = rec, truth, truth_clearance, progress
        self.on_goal = on_goal
        self.view = view
        self.last_control_t: float | None = None

    async def run(self) -> None:
        t_next = self.clock.now()
        last_progress = -math.inf
        while True:
            t_next += self.period_s
            await self.clock.sleep_until(t_next)
            now = self.clock.now()
            if now - t_next > self.period_s:  # overran: do not try to catch up
                t_next = now
            await self.step(now)
            if self.progress is not None and now - last_progress >= 1.0:
                last_progress = now
                self._report_progress(now)

    async def step(self, now: float) -> None:
        """One control step at ``now`` (s)."""
        ctl = self.ctl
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
            following=self.phase.following,
            commanding=self.phase.commanding and not stopping,
            in_offboard=self.phase.in_offboard,
            stopping=stopping,
            brake_requested=self.req.braking,
            perception_t_s=self.perception.perception_t,
        )
        pending = ctl.prepare(now, state, status, ctx)
        res = None
        latency_s = ctl.controller.sim_latency_s
        if pending.request is not None:
            res = await self.clock.offload(ctl.solve, pending, sim_latency_s=latency_s, lane="control")
        # Lock-step, the step's time is the modelled one.
        rep = ctl.conclude(pending, res, latency_s * 1e3 if self.clock.lockstep else None)
        cmd = rep.command
        in_offboard = self.phase.in_offboard
        if cmd.kind == CommandKind.STOP and in_offboard and self.req.stop(cmd.reason):
            self.faults.fault("stop", cmd.reason)
        elif cmd.kind == CommandKind.LAND and in_offboard and self.req.land(cmd.reason):
            self.faults.fault("land", cmd.reason)
        if cmd.setpoint is not None and not self.req.stopping:
            self.stream.publish(cmd.setpoint, now)
        truth = self.truth() if self.truth is not None else state
        if rep.points_v_m_s is not None:
            self.rec.moving_steps += 1
        plan = rep.result.plan if rep.result is not None else None
        plan_m = ref_m = None
        if plan is not None and pending.request is not None:
            plan_m, ref_m = plan.x_pred[:, 0:3], pending.request.ref.x_ref[:, 0:3]
            self.rec.plan(now, plan_m, ref_m)
        if truth is not None:
            clearance = self.truth_clearance() if self.truth_clearance is not None else None
            row = control_row(now, truth, state, rep, self.phase.state.value, ctl.cfg.r_safe_m, clearance)
            self.rec.row(**row)
            if self.view is not None and self.view.step_due(now):
                self.view.step(now, row, plan_m, ref_m, ctl.memory.positions())
        if state is not None:
            was = self.goal.reached
            # A moving object passing the goal does not block it: only static points count.
            static = rep.points_m if rep.points_v_m_s is None else rep.points_m[~rep.points_v_m_s.any(axis=1)]
            self.goal.update(now, state.p_world_m, static, self.phase.following, self.limits, ctl.memory.frames_seeing)
            if self.goal.reached and not was:
                self.on_goal(now)

    def _report_progress(self, now: float) -> None:
        st = self.fc.state()
        if st is None or self.progress is None:
            return
        ctl = self.ctl
        self.progress(
            Progress(
                now,
                self.phase.state,
                st.p_world_m.copy(),
                float(np.linalg.norm(st.v_world_m_s)),
                float(np.linalg.norm(st.p_world_m - self.goal.goal_m)),
                ctl.min_ttc_s,
                ctl.n_points,
                ctl.action.value,
            )
        )

    def snapshot(self) -> dict[str, Any]:
        """The control step's part of ``GET /status`` (JSON-ready)."""
        ctl = self.ctl
        res = ctl.last_result

        def num(x: float) -> float | None:
            return round(float(x), 4) if x is not None and math.isfinite(x) else None

        return {
            "action": ctl.action.value,
            "min_ttc_s": num(ctl.min_ttc_s),
            "risk_points": ctl.n_points,
            "nmpc_ms": None if res is None else num(res.solve_ms),
            "nmpc_status": None if res is None else res.status.name,
            "last_control_age_s": None if self.last_control_t is None else num(self.clock.now() - self.last_control_t),
        }


IDLE_SNAPSHOT: dict[str, Any] = {
    "action": Action.NORMAL.value,
    "min_ttc_s": None,
    "risk_points": 0,
    "nmpc_ms": None,
    "nmpc_status": None,
    "last_control_age_s": None,
}
