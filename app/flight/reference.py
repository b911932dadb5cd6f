"""Where the vehicle should be: the mission's min-jerk reference, or a hold point.

Synchronous; one :class:`Reference` per flight, asked once per control step. Frames: the
mission frame (NED, m, origin where the vehicle armed); yaw in rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.core.control.detour import Detour, DetourConfig, hold_short_of_points
from app.core.control.nmpc import NmpcReference
from app.core.control.quad_model import InputModel, QuadParams
from app.core.control.trajectory import MinJerkTrajectory, ReferenceTable, TrajectoryError, progress_times
from app.core.geometry import quat_to_euler
from app.core.types import VehicleState
from app.mission import Mission
from app.records.events import EventKind, EventSink

#: ``(t_s, kind, detail)``: where the reference reports what it did (a detour, a replan).


@dataclass(frozen=True)
class Tracking:
    """The reference at the current node, for the controllers that see one node (the baselines).

    ``p_m`` (3,) position, ``v_m_s`` (3,) velocity, ``a_m_s2`` (3,) acceleration feed-forward
    (the path's plus the horizon's re-acceleration), ``yaw_rad``.
    """

    p_m: np.ndarray
    v_m_s: np.ndarray
    a_m_s2: np.ndarray
    yaw_rad: float


class Reference:
    """The NMPC's reference over its horizon, from the mission's trajectory or a hold point.

    Following the mission (``follow=True`` in :meth:`at`): the reference is the path from
    where the vehicle is along it, re-accelerating from the vehicle's speed
    (:func:`~app.core.control.trajectory.progress_times`), shifted sideways by the detour when
    an obstacle stalls the vehicle. Otherwise (before and after the mission's flight, and
    while braking): at rest at the hold point, level, at the hold yaw.
    """

    def __init__(
        self,
        mission: Mission,
        quad: QuadParams,
        inputs: InputModel,
        horizon_steps: int,
        dt_s: float,
        detour: DetourConfig,
        events: EventSink,
    ) -> None:
        self.mission, self.quad, self.inputs = mission, quad, inputs
        self.N, self.dt = horizon_steps, dt_s
        self.detour_offset_m = detour.offset_m
        self.detour = Detour(detour)
        self.events = events
        self.table: ReferenceTable | None = None
        self.tau = 0.0
        self.hold_point: np.ndarray | None = None
        self.hold_yaw = 0.0
        self.speed_scale = 1.0
        self.accel_ff = np.zeros(3)

    def start(self, state: VehicleState) -> None:
        """The mission's trajectory from the vehicle's position; hold there until it is followed."""
        m = self.mission
        self.hold_at(state)
        path = m.path_m()
        path[0] = state.p_world_m
        self.table = ReferenceTable(
            MinJerkTrajectory(path, m.cruise_speed_m_s, m.accel_max_m_s2, m.yaw_rad()), self.quad
        )
        self.tau = 0.0

    def hold_at(self, state: VehicleState, point: np.ndarray | None = None) -> None:
        """Hold at ``point`` (default: where the vehicle is), at its current yaw."""
        self.hold_point = state.p_world_m.copy() if point is None else np.asarray(point, float).copy()
        self.hold_yaw = quat_to_euler(state.q_wxyz)[2]

    def at(
        self, now: float, state: VehicleState, pts: np.ndarray, follow: bool, sensed: np.ndarray | None = None
    ) -> tuple[NmpcReference, np.ndarray]:
        """(reference over the horizon, position of its first node (3,)).

        ``pts`` (n, 3) NED m: the risk points constrained now; ``sensed`` (n,) bool: which of
        them the sensor measured (None: all). A detour's reference is held short of, and its
        step grown past, measured points only: the completion's far field puts phantom
        surfaces beside a wall's end, frame after frame, that would stall it for nothing."""
        if self.table is not None and follow:
            return self._follow(now, state, pts, pts if sensed is None else pts[sensed])
        hold = self.hold_point if self.hold_point is not None else state.p_world_m
        xr = np.zeros((self.N, 13))
        xr[:, 0:3] = hold
        cy, sy = math.cos(self.hold_yaw / 2), math.sin(self.hold_yaw / 2)
        xr[:, 6] = cy
        xr[:, 9] = sy
        ur = np.tile(self.inputs.hover(self.quad), (self.N, 1))
        return NmpcReference(xr, ur), hold

    def _follow(
        self, now: float, state: VehicleState, pts: np.ndarray, measured: np.ndarray
    ) -> tuple[NmpcReference, np.ndarray]:
        table = self.table
        assert table is not None
        self.tau, ts, scale = progress_times(
            table, self.tau, state.p_world_m, state.v_world_m_s, self.N, self.dt, self.mission.accel_max_m_s2
        )
        xr, _ = table.lookup(ts)
        xr[:, 3:6] *= scale[:, None]
        if self.detour_offset_m > 0.0:
            traj = table.traj
            leg = traj.leg_at(self.tau)
            shifts = self.detour.shifts
            path_dir = traj.waypoints_m[leg + 1] - traj.waypoints_m[leg]
            off = self.detour.update(now, state.p_world_m, state.v_world_m_s, path_dir, pts, xr[0, 0:3], measured)
            if self.detour.shifts != shifts:
                self.events(
                    now,
                    EventKind.DETOUR,
                    f"stopped by an obstacle: the reference steps {self.detour_offset_m:g} m "
                    f"to the {self.detour.side} of the path",
                )
            xr[:, 0:3] += off
            clear = self.detour.cfg.hold_clear_m
            if clear > 0.0 and (self.detour.active or bool(np.any(off))):
                hold_short_of_points(xr, path_dir, measured, clear, state.p_world_m)
        xu, um = table.lookup(np.concatenate([[self.tau], ts[:-1]]))
        ur = self.inputs.from_motors(um, xu[:, 10:13])
        self.speed_scale = float(scale[0])
        # The re-acceleration the horizon plans, for the baselines' feed-forward (they see
        # one node, not the horizon's ramp).
        v_dir = xr[0, 3:6] / max(float(np.linalg.norm(xr[0, 3:6])), 1e-6)
        self.accel_ff = self.mission.accel_max_m_s2 * v_dir if scale[0] < 1.0 else np.zeros(3)
        return NmpcReference(xr, ur), xr[0, 0:3]

    def tracking(self, p_ref: np.ndarray, follow: bool) -> Tracking:
        """The current node for the one-node controllers (after :meth:`at` this step)."""
        if self.table is not None and follow:
            xr, _ = self.table.lookup(np.array([self.tau]))
            return Tracking(
                p_ref,
                xr[0, 3:6] * self.speed_scale,
                self.table.accel(self.tau) + self.accel_ff,
                quat_to_euler(xr[0, 6:10])[2],
            )
        return Tracking(p_ref, np.zeros(3), np.zeros(3), self.hold_yaw)

    def replan(self, now: float, state: VehicleState) -> None:
        """After a brake: a new min-jerk reference from where the vehicle is (near rest) along
        the rest of the mission, so it accelerates smoothly instead of chasing the old one."""
        if self.table is None:
            return
        m = self.mission
        traj = self.table.traj
        nxt = traj.waypoints_m[traj.leg_at(self.tau) + 1]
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
        self.table, self.tau = ReferenceTable(new, self.quad), 0.0
        self.events(now, EventKind.REPLAN, f"from {np.round(state.p_world_m, 2).tolist()} to waypoint {j}")
