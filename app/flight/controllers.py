"""The controllers, peers behind one interface: the NMPC, the CBF-QP safety filter, tracking.

Each takes a :class:`ControlRequest` (the state to plan from, the reference, the risk
points) and returns a :class:`ControlResult`: a status, the setpoint to fly if it solved,
and (the NMPC only) the predicted plan the supervisor may bridge with. What is done with a
result (fly it, bridge, brake) is the supervisor's decision, the same for every controller.
Synchronous and pure of the application: the async layer runs :meth:`Controller.solve`
in the control lane.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from app.core.control.baselines import CbfQpFilter
from app.core.control.disturbance import NO_DISTURBANCE, Disturbance
from app.core.control.fallback import TrackingGains, tracking_setpoint
from app.core.control.nmpc import Nmpc, NmpcConfig, NmpcReference
from app.core.control.output import attitude_thrust_setpoint, motor_setpoint, rate_thrust_setpoint
from app.core.control.quad_model import QuadParams
from app.core.types import NmpcResult, NmpcStatus, Setpoint, VehicleState
from app.flight.reference import Tracking


@dataclass(frozen=True)
class ControlRequest:
    """One control step's question.

    Attributes
    ----------
    now_s : the step's time, s.
    state : the newest state estimate (mission frame, NED).
    t_plan_s, x_plan : the time and state (13,) to plan from (the estimate, or the estimate
        predicted to when this step's setpoint takes effect).
    ref : the reference over the horizon.
    tracking : its current node, for the one-node controllers.
    points_m : (K, 3) risk points, mission frame, m, where they are at ``points_t_s``.
    nu : the tracking-weight scale (sigmoid of the minimum TTC; 1 = nominal).
    points_v_m_s : (K, 3) their velocities, NED m/s (None: all static).
    points_t_s : the time of ``points_m``, s (None: ``now_s``).
    """

    now_s: float
    state: VehicleState
    t_plan_s: float
    x_plan: np.ndarray
    ref: NmpcReference
    tracking: Tracking
    points_m: np.ndarray
    nu: float
    points_v_m_s: np.ndarray | None = None
    points_t_s: float | None = None

    def points_at(self, t_s: float) -> np.ndarray:
        """(K, 3) the points where they are at ``t_s`` (s): moved along their velocities."""
        if self.points_v_m_s is None:
            return self.points_m
        t0 = self.now_s if self.points_t_s is None else self.points_t_s
        return self.points_m + self.points_v_m_s * (t_s - t0)


@dataclass(frozen=True, eq=False)
class ControlResult:
    """One controller's answer.

    Attributes
    ----------
    status : OK / SOFTENED fly; anything else failed (the supervisor bridges or brakes).
    setpoint : what to send if it solved (None otherwise).
    plan : the NMPC's prediction (bridged from when a later step fails); None for the baselines.
    solve_ms : wall time of the step, ms.
    qp_iter : QP iterations (0 without a QP).
    slack : largest constraint slack used (inf: the filter found no solution).
    nu : the tracking-weight scale used.
    """

    status: NmpcStatus
    setpoint: Setpoint | None
    plan: NmpcResult | None
    solve_ms: float
    qp_iter: int
    slack: float
    nu: float

    @property
    def ok(self) -> bool:
        return self.status in (NmpcStatus.OK, NmpcStatus.SOFTENED)

    def failed(self, status: NmpcStatus = NmpcStatus.QP_FAILED) -> ControlResult:
        """This result refused (too late, not finite): nothing to fly, nothing to bridge from."""
        plan = None if self.plan is None else dataclasses.replace(self.plan, status=status)
        return dataclasses.replace(self, status=status, setpoint=None, plan=plan)


class Controller(Protocol):
    """A controller of the control step.

    ``sim_latency_s``: lock-step only, the simulated time one step is charged (0: instantaneous).
    """

    name: str
    sim_latency_s: float

    def reset(self) -> None:
        """Forget warm starts (a new flight)."""

    def solve(self, req: ControlRequest) -> ControlResult:
        """One step. Never raises for a failed solve: the status says so."""
        ...

    def use_hover_thrust(self, hover_thrust: float) -> None:
        """Map thrust through ``hover_thrust`` (normalised) from the next step on (the online estimate)."""

    def use_disturbance(self, d: Disturbance) -> None:
        """Plan with the disturbance ``d`` from the next step on (the online estimate,
        :mod:`app.core.control.disturbance`)."""


@dataclass
class OutputMap:
    """The NMPC's plan -> the setpoint the autopilot takes (``drivers.mavsdk.setpoint_mode``).

    ``hover_thrust`` maps thrust to PX4's normalised thrust (the online estimate replaces it:
    :meth:`ControlStep.use_hover_thrust`); ``lookahead_s`` reads the rates a little ahead along
    the plan (``nmpc.rate_lookahead_s``).
    """

    mode: str
    quad: QuadParams
    hover_thrust: float
    dt_s: float
    lookahead_s: float
    cfg: NmpcConfig

    def __call__(self, now_s: float, res: NmpcResult) -> Setpoint:
        inputs = self.cfg.inputs
        if self.mode == "attitude":
            return attitude_thrust_setpoint(
                now_s, res, self.quad, self.hover_thrust, self.dt_s, self.lookahead_s, inputs
            )
        if self.mode == "motors":
            return motor_setpoint(now_s, res, self.quad, inputs)
        return rate_thrust_setpoint(now_s, res, self.quad, self.hover_thrust, self.dt_s, self.lookahead_s, inputs)

    def shifted(self, now_s: float, res: NmpcResult, since_s: float) -> Setpoint:
        """The plan ``res``, computed ``since_s`` ago, shifted to now (the bridge)."""
        k = min(int(since_s / self.dt_s), len(res.u_pred) - 1)
        whole = len(res.x_pred) - k >= 2  # else the plan's last interval
        x, u = (res.x_pred[k:], res.u_pred[k:]) if whole else (res.x_pred[-2:], res.u_pred[-1:])
        shifted = dataclasses.replace(res, u0=u[0], x_pred=x, u_pred=u, solve_ms=0.0, qp_iter=0)
        return self(now_s, shifted)


class NmpcController:
    """The paper's NMPC: second-order CBFs on the risk points, TTC-scaled weights."""

    name = "nmpc"
    sim_latency_s = 0.0

    def __init__(self, nmpc: Nmpc, output: OutputMap) -> None:
        self.nmpc, self.output = nmpc, output

    def reset(self) -> None:
        self.nmpc.reset()

    def use_hover_thrust(self, hover_thrust: float) -> None:
        self.output.hover_thrust = hover_thrust

    def use_disturbance(self, d: Disturbance) -> None:
        self.nmpc.set_disturbance(d)

    def solve(self, req: ControlRequest) -> ControlResult:
        res = self.nmpc.step(req.t_plan_s, req.x_plan, req.ref, req.nu, req.points_at(req.t_plan_s), req.points_v_m_s)
        sp = self.output(req.now_s, res) if res.ok else None
        return ControlResult(res.status, sp, res, res.solve_ms, res.qp_iter, res.slack, res.nu)


class TrackingController:
    """The benchmark's baselines: PX4-like cascaded tracking of the reference's current node,
    its acceleration through the CBF-QP safety filter (``cbf_qp``) or not (``tracking``)."""

    sim_latency_s = 0.0

    def __init__(
        self, name: str, quad: QuadParams, hover_thrust: float, gains: TrackingGains, cbf: CbfQpFilter | None
    ) -> None:
        self.name, self.quad, self.hover_thrust, self.gains, self.cbf = name, quad, hover_thrust, gains, cbf
        self.disturbance = NO_DISTURBANCE  # what the model lacks: the command subtracts it

    def reset(self) -> None:
        pass

    def use_hover_thrust(self, hover_thrust: float) -> None:
        self.hover_thrust = hover_thrust

    def use_disturbance(self, d: Disturbance) -> None:
        self.disturbance = d

    def solve(self, req: ControlRequest) -> ControlResult:
        t0 = time.perf_counter()
        st, tr, g = req.state, req.tracking, self.gains
        acc = tr.a_m_s2 + g.pos_1_s * g.vel_1_s * (tr.p_m - st.p_world_m) + g.vel_1_s * (tr.v_m_s - st.v_world_m_s)
        ok = True
        slack = 0.0 if self.cbf is None else self.cbf.last_slack
        if self.cbf is not None and len(req.points_m):
            acc = self.cbf.filter(st.p_world_m, st.v_world_m_s, acc, req.points_at(st.t_s), req.points_v_m_s)
            slack = self.cbf.last_slack
            ok = math.isfinite(slack)
        # The filter bounds the acceleration the vehicle gets; the thrust makes it less the
        # external acceleration that comes anyway.
        acc = acc - self.disturbance.accel(st.v_world_m_s)
        sp, _ = tracking_setpoint(
            req.now_s, st, tr.p_m, tr.v_m_s, tr.a_m_s2, tr.yaw_rad, self.quad, self.hover_thrust, g, acc_override=acc
        )
        ms = (time.perf_counter() - t0) * 1e3
        # A filter that found no solution brakes by itself; counted as a failed step.
        return ControlResult(NmpcStatus.OK if ok else NmpcStatus.QP_FAILED, sp, None, ms, 0, slack, req.nu)
