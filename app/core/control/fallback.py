"""A braking controller that needs no optimiser: decelerate to a hover, level, at a point.

Used when the NMPC has failed for longer than the previous solution can bridge, and as
the reference-tracking controller of the "CBF as a filter" baseline. Cascaded as PX4's:
position/velocity error -> desired acceleration (tilt-limited) -> desired attitude and
thrust -> body rates by a proportional attitude law. Output: body rates + normalised thrust.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.core.control.output import thrust_to_norm
from app.core.control.quad_model import GRAVITY_M_S2, QuadParams
from app.core.geometry import quat_mul, rot_to_quat
from app.core.types import FloatArray, RateThrustSetpoint, VehicleState


@dataclass(frozen=True)
class TrackingGains:
    pos_1_s: float = 1.5
    vel_1_s: float = 3.0
    att_1_s: tuple[float, float, float] = (8.0, 8.0, 3.0)
    accel_max_m_s2: float = 8.0
    tilt_max_deg: float = 45.0
    rate_max_rad_s: float = 6.0


def desired_attitude(acc_world: FloatArray, yaw_rad: float, params: QuadParams) -> tuple[FloatArray, float]:
    """Attitude (quaternion) and collective thrust (N) that produce ``acc_world`` (NED) at ``yaw_rad``."""
    f = params.mass_kg * (np.asarray(acc_world, dtype=float) - np.array([0.0, 0.0, GRAVITY_M_S2]))
    T = float(np.linalg.norm(f))
    z_b = -f / max(T, 1e-6)
    x_c = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    y_b = np.cross(z_b, x_c)
    y_b /= np.linalg.norm(y_b)
    x_b = np.cross(y_b, z_b)
    return rot_to_quat(np.column_stack([x_b, y_b, z_b])), T


def attitude_to_rates(q: FloatArray, q_sp: FloatArray, gains: TrackingGains) -> FloatArray:
    """Proportional attitude law: body rates (3,) towards ``q_sp``."""
    qe = quat_mul(np.array([q[0], -q[1], -q[2], -q[3]]), q_sp)
    if qe[0] < 0:
        qe = -qe
    rates = 2.0 * np.asarray(gains.att_1_s) * qe[1:4]
    return np.clip(rates, -gains.rate_max_rad_s, gains.rate_max_rad_s)


def limit_accel(acc: FloatArray, gains: TrackingGains) -> FloatArray:
    a = np.array(acc, dtype=float)
    h = math.hypot(a[0], a[1])
    hmax = min(gains.accel_max_m_s2, GRAVITY_M_S2 * math.tan(math.radians(gains.tilt_max_deg)))
    if h > hmax:
        a[0:2] *= hmax / h
    a[2] = float(np.clip(a[2], -gains.accel_max_m_s2, 0.6 * GRAVITY_M_S2))
    return a


def tracking_setpoint(
    t_s: float,
    state: VehicleState,
    p_ref: FloatArray,
    v_ref: FloatArray,
    a_ref: FloatArray,
    yaw_ref: float,
    params: QuadParams,
    hover_thrust: float,
    gains: TrackingGains = TrackingGains(),
    acc_override: FloatArray | None = None,
) -> tuple[RateThrustSetpoint, FloatArray]:
    """Rates + thrust tracking a reference; returns the setpoint and the commanded acceleration.

    ``acc_override`` replaces the computed acceleration (the CBF-QP filter uses it).
    """
    if acc_override is None:
        acc = (
            a_ref
            + gains.pos_1_s * gains.vel_1_s * (p_ref - state.p_world_m)
            + gains.vel_1_s * (v_ref - state.v_world_m_s)
        )
        acc = limit_accel(acc, gains)
    else:
        acc = limit_accel(acc_override, gains)
    q_sp, T = desired_attitude(acc, yaw_ref, params)
    rates = attitude_to_rates(state.q_wxyz, q_sp, gains)
    sp = RateThrustSetpoint(
        t_s, float(rates[0]), float(rates[1]), float(rates[2]), thrust_to_norm(T, params, hover_thrust)
    )
    return sp, acc


def stop_point(p_world_m: FloatArray, v_world_m_s: FloatArray, decel_m_s2: float, min_altitude_m: float) -> FloatArray:
    """Where a vehicle at ``p_world_m`` moving at ``v_world_m_s`` (NED) stops under a constant
    ``decel_m_s2``, raised to ``min_altitude_m`` above the take-off ground if it lies below (3,)."""
    v = np.asarray(v_world_m_s, dtype=float)
    speed = float(np.linalg.norm(v))
    p = np.asarray(p_world_m, dtype=float) + (v * speed / (2 * decel_m_s2) if speed > 1e-3 else 0.0)
    p[2] = min(p[2], -min_altitude_m)
    return p


class BrakeController:
    """Brake to a hover: zero velocity target, hold where the vehicle stops.

    The hold point is set on the first call after :meth:`reset` to the point where the
    vehicle would stop under ``decel_m_s2`` (so it brakes, it does not fly back), never lower
    than ``min_altitude_m`` above the take-off ground (the NMPC's ground barrier's floor).
    """

    def __init__(
        self,
        params: QuadParams,
        hover_thrust: float,
        decel_m_s2: float = 5.0,
        gains: TrackingGains = TrackingGains(),
        min_altitude_m: float = 0.5,
    ) -> None:
        self.params, self.hover_thrust, self.decel, self.gains = params, hover_thrust, decel_m_s2, gains
        self.min_altitude_m = min_altitude_m
        self._hold: FloatArray | None = None
        self._yaw = 0.0

    def reset(self) -> None:
        self._hold = None

    def step(self, t_s: float, state: VehicleState) -> RateThrustSetpoint:
        from app.core.geometry import quat_to_euler

        if self._hold is None:
            self._hold = stop_point(state.p_world_m, state.v_world_m_s, self.decel, self.min_altitude_m)
            self._yaw = quat_to_euler(state.q_wxyz)[2]
        sp, _ = tracking_setpoint(
            t_s,
            state,
            self._hold,
            np.zeros(3),
            np.zeros(3),
            self._yaw,
            self.params,
            self.hover_thrust,
            self.gains,
        )
        return sp
