"""From an NMPC solution to what the autopilot accepts.

- Body rates + collective thrust (PX4 >= 1.14 over MAVLink): with the ``rates`` input model
  the first input's rate command itself (the model already has the autopilot's rate loop
  follow it); with the paper's ``motors`` model the rates of the predicted state
  ``lookahead_s`` ahead (linear between nodes 0 and 1; ``lookahead_s = dt`` is the paper's
  "predicted next state"). The first input's collective thrust is normalised to PX4's 0..1
  scale through the hover point: ``thrust_norm = hover_thrust * T / (m g)`` (exact for a
  linear thrust curve, PX4's default THR_MDL_FAC = 0, with MPC_THR_HOVER = hover_thrust).
- Attitude + thrust: the predicted attitude at ``lookahead_s``, same thrust.
- Motor thrusts normalised by the per-motor maximum, for autopilots that take them (with the
  ``rates`` model: the torque that makes the rate loop's response, through the mixer).
"""

from __future__ import annotations

import numpy as np

from app.core.control.quad_model import GRAVITY_M_S2, MOTORS, InputModel, QuadParams, motors_from_wrench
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
    t_s: float,
    res: NmpcResult,
    params: QuadParams,
    hover_thrust: float,
    dt_s: float,
    lookahead_s: float,
    inputs: InputModel = MOTORS,
) -> RateThrustSetpoint:
    """Body rates (FRD, rad/s) and normalised thrust for the autopilot's rate loop."""
    w = _interp_state(res.x_pred, dt_s, lookahead_s)[10:13] if inputs.rate_tau_s is None else res.u0[1:4]
    return RateThrustSetpoint(
        t_s,
        float(w[0]),
        float(w[1]),
        float(w[2]),
        thrust_to_norm(inputs.thrust_N(res.u0), params, hover_thrust),
    )


def rates_input(sp: RateThrustSetpoint, params: QuadParams, hover_thrust: float) -> FloatArray:
    """(4,) the ``rates`` model's input a rates setpoint commands: [collective thrust N, body
    rates FRD rad/s] (the inverse of :func:`rate_thrust_setpoint` for that model)."""
    return np.array(
        [
            norm_to_thrust(sp.thrust_norm, params, hover_thrust),
            sp.roll_rate_rad_s,
            sp.pitch_rate_rad_s,
            sp.yaw_rate_rad_s,
        ]
    )


def attitude_thrust_setpoint(
    t_s: float,
    res: NmpcResult,
    params: QuadParams,
    hover_thrust: float,
    dt_s: float,
    lookahead_s: float,
    inputs: InputModel = MOTORS,
) -> AttitudeThrustSetpoint:
    """The predicted attitude ``lookahead_s`` ahead and normalised thrust."""
    x = _interp_state(res.x_pred, dt_s, lookahead_s)
    return AttitudeThrustSetpoint(t_s, x[6:10].copy(), thrust_to_norm(inputs.thrust_N(res.u0), params, hover_thrust))


def motor_setpoint(t_s: float, res: NmpcResult, params: QuadParams, inputs: InputModel = MOTORS) -> MotorSetpoint:
    """Motor commands 0..1 (PX4 quad-x order)."""
    if inputs.rate_tau_s is None:
        u = res.u0
    else:
        J = np.asarray(params.inertia_kg_m2, dtype=float)
        w = res.x_pred[0, 10:13]
        torque = J * (res.u0[1:4] - w) / np.asarray(inputs.rate_tau_s) + np.cross(w, J * w)
        u = motors_from_wrench(params, float(res.u0[0]), torque)
    return MotorSetpoint(t_s, np.clip(u / params.motor_thrust_max_N, 0.0, 1.0))
