"""From an NMPC solution to what the autopilot accepts.

- Body rates + collective thrust (PX4 >= 1.14 over MAVLink): the rates of the predicted
  state ``lookahead_s`` ahead (linear between nodes 0 and 1; ``lookahead_s = dt`` is the
  paper's "predicted next state"), and the first input's total thrust normalised to PX4's
  0..1 scale through the hover point: ``thrust_norm = hover_thrust * T / (m g)`` (exact for a
  linear thrust curve, PX4's default THR_MDL_FAC = 0, with MPC_THR_HOVER = hover_thrust).
- Attitude + thrust: the predicted attitude at ``lookahead_s``, same thrust.
- Motor thrusts normalised by the per-motor maximum, for autopilots that take them.
"""

from __future__ import annotations

import numpy as np

from app.core.control.quad_model import GRAVITY_M_S2, QuadParams
from app.core.types import (
    AttitudeThrustSetpoint,
    FloatArray,
    MotorSetpoint,
    NmpcResult,
    RateThrustSetpoint,
)


def thrust_to_norm(total_thrust_N: float, params: QuadParams, hover_thrust: float) -> float:
    """Collective thrust, N -> PX4's normalised 0..1 thrust (linear through the hover point)."""
    return float(np.clip(hover_thrust * total_thrust_N / (params.mass_kg * GRAVITY_M_S2), 0.0, 1.0))


def norm_to_thrust(thrust_norm: float, params: QuadParams, hover_thrust: float) -> float:
    """Inverse of :func:`thrust_to_norm`, N."""
    return thrust_norm * params.mass_kg * GRAVITY_M_S2 / hover_thrust


def _interp_state(x_pred: FloatArray, dt_s: float, lookahead_s: float) -> FloatArray:
    a = float(np.clip(lookahead_s / dt_s, 0.0, 1.0))
    x = (1 - a) * x_pred[0] + a * x_pred[1]
    x[6:10] /= np.linalg.norm(x[6:10])
    return x


def rate_thrust_setpoint(
    t_s: float, res: NmpcResult, params: QuadParams, hover_thrust: float, dt_s: float, lookahead_s: float
) -> RateThrustSetpoint:
    x = _interp_state(res.x_pred, dt_s, lookahead_s)
    w = x[10:13]
    return RateThrustSetpoint(
        t_s,
        float(w[0]),
        float(w[1]),
        float(w[2]),
        thrust_to_norm(float(res.u_motor_N.sum()), params, hover_thrust),
    )


def attitude_thrust_setpoint(
    t_s: float, res: NmpcResult, params: QuadParams, hover_thrust: float, dt_s: float, lookahead_s: float
) -> AttitudeThrustSetpoint:
    x = _interp_state(res.x_pred, dt_s, lookahead_s)
    return AttitudeThrustSetpoint(t_s, x[6:10].copy(), thrust_to_norm(float(res.u_motor_N.sum()), params, hover_thrust))


def motor_setpoint(t_s: float, res: NmpcResult, params: QuadParams) -> MotorSetpoint:
    return MotorSetpoint(t_s, np.clip(res.u_motor_N / params.motor_thrust_max_N, 0.0, 1.0))
