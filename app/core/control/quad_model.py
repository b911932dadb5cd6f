"""The quadrotor rigid-body model, shared by the NMPC (CasADi) and the simulator (numpy).

State ``x`` (13,): ``p_world_m`` (NED), ``v_world_m_s`` (NED), ``q_wxyz`` (body FRD -> NED),
``omega_body_rad_s`` (FRD). Input ``u`` (4,), one of two models (:class:`InputModel`):

- ``motors`` (the paper's): motor thrusts, N, PX4 quad-x order: 1 front-right (CCW),
  2 rear-left (CCW), 3 front-left (CW), 4 rear-right (CW); the body rates follow from the
  torques through the inertia.
- ``rates`` (the autopilot's inner loop in the model): ``[T_N, wx, wy, wz]``, the collective
  thrust, N, and the body-rate command, FRD rad/s, that the autopilot's rate loop follows as a
  first-order lag, ``domega/dt = (omega_cmd - omega) / tau``. That is what PX4 does with a
  rates + thrust setpoint (its rate controller and the motors: 84-96 ms to 63 % of a step in
  SIH); a controller that plans with the bare rigid body asks for rate changes PX4 delivers a
  tenth of a second late, and its corrections grow into a limit cycle.

Each motor pushes along body -z (up). A CCW propeller (seen from above) drags the body
clockwise seen from above, which is a positive yaw torque about FRD z (down).
This module is the only place that knows the motor geometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from app.core.types import FloatArray

GRAVITY_M_S2 = 9.81

# Motor positions in units of arm_length / sqrt(2): (forward, right).
_MOTOR_XY = np.array([[1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0]])
# Spin direction as yaw-torque sign: +1 for CCW (1, 2), -1 for CW (3, 4).
_MOTOR_YAW_SIGN = np.array([1.0, 1.0, -1.0, -1.0])


@dataclass(frozen=True)
class QuadParams:
    """Physical parameters of the quadrotor.

    Attributes
    ----------
    mass_kg : total mass.
    inertia_kg_m2 : (Jxx, Jyy, Jzz), body FRD principal axes.
    arm_length_m : centre-to-motor distance (half the diagonal motor span).
    yaw_coeff_m : yaw torque per newton of thrust, N m / N.
    motor_thrust_max_N : thrust of one motor at full command.
    drag_coeff_1_s : linear aerodynamic drag, acceleration = -c * (v - wind), 1/s.
    """

    mass_kg: float = 1.2
    inertia_kg_m2: tuple[float, float, float] = (0.0060, 0.0060, 0.0105)
    arm_length_m: float = 0.125
    yaw_coeff_m: float = 0.016
    motor_thrust_max_N: float = 4.0 * 1.2 * GRAVITY_M_S2 / 4.0
    drag_coeff_1_s: float = 0.0

    @property
    def hover_thrust_per_motor_N(self) -> float:
        return self.mass_kg * GRAVITY_M_S2 / 4.0

    @property
    def thrust_to_weight(self) -> float:
        return 4.0 * self.motor_thrust_max_N / (self.mass_kg * GRAVITY_M_S2)


@dataclass(frozen=True)
class InputModel:
    """What the NMPC's input vector ``u`` (4,) means (see the module docstring).

    Attributes
    ----------
    rate_tau_s : None for the ``motors`` model; for ``rates``, the time constant of the
        autopilot's body-rate response (roll, pitch, yaw), s.
    """

    rate_tau_s: tuple[float, float, float] | None = None

    @property
    def kind(self) -> str:
        return "motors" if self.rate_tau_s is None else "rates"

    def hover(self, params: QuadParams) -> FloatArray:
        """(4,) the input that hovers level at rest."""
        if self.rate_tau_s is None:
            return np.full(4, params.hover_thrust_per_motor_N)
        return np.array([params.mass_kg * GRAVITY_M_S2, 0.0, 0.0, 0.0])

    def bounds(self, params: QuadParams, rate_max_rad_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(lower (4,), upper (4,)) input bounds: motor thrusts in [0, T_max], or the collective
        thrust in [0, 4 T_max] and the rate command within the rate bounds."""
        if self.rate_tau_s is None:
            return np.zeros(4), np.full(4, params.motor_thrust_max_N)
        r = np.asarray(rate_max_rad_s, dtype=float)
        return np.r_[0.0, -r], np.r_[4.0 * params.motor_thrust_max_N, r]

    def thrust_N(self, u: FloatArray) -> float:
        """The collective thrust of input ``u`` (4,), N."""
        return float(u.sum()) if self.rate_tau_s is None else float(u[0])

    def from_motors(self, u_motor_N: FloatArray, omega_rad_s: FloatArray) -> FloatArray:
        """Reference inputs (n, 4) in this model from motor thrusts (n, 4), N, and the body
        rates (n, 3), rad/s, of the same reference states (differential flatness)."""
        u_motor_N = np.atleast_2d(u_motor_N)
        if self.rate_tau_s is None:
            return u_motor_N.copy()
        return np.column_stack([u_motor_N.sum(axis=1), np.atleast_2d(omega_rad_s)])

    def weights(self, r_thrust: float, r_rate: float) -> FloatArray:
        """(4,) input weights: ``r_thrust`` per motor, N^-2 (the collective's weight is a
        quarter of it, the same cost for the same thrust spread evenly), ``r_rate`` on the
        rate command, (rad/s)^-2."""
        if self.rate_tau_s is None:
            return np.full(4, r_thrust)
        return np.r_[r_thrust / 4.0, np.full(3, r_rate)]


#: The paper's input model (motor thrusts), the default wherever a model is optional.
MOTORS = InputModel()


def allocation_matrix(params: QuadParams) -> FloatArray:
    """(4, 4) matrix ``A`` with ``[T_N, tau_x, tau_y, tau_z] = A @ motor_thrusts_N``.

    ``T_N`` is the collective thrust (along body -z); torques are FRD, N m.
    """
    a = params.arm_length_m / math.sqrt(2.0)
    x, y = _MOTOR_XY[:, 0] * a, _MOTOR_XY[:, 1] * a
    # tau = r x F with F = (0, 0, -T): tau_x = -y T, tau_y = x T.
    return np.vstack([np.ones(4), -y, x, _MOTOR_YAW_SIGN * params.yaw_coeff_m])


def motors_from_wrench(params: QuadParams, thrust_N: float, torque_Nm: FloatArray) -> FloatArray:
    """Motor thrusts (4,), N, that produce the collective thrust and FRD torque (unclipped)."""
    return np.linalg.solve(allocation_matrix(params), np.concatenate([[thrust_N], torque_Nm]))


def translational_accel(
    params: QuadParams,
    v_m_s: FloatArray,
    q_wxyz: FloatArray,
    thrust_N: float,
    wind_world_m_s: FloatArray | None = None,
) -> FloatArray:
    """(3,) the model's translational acceleration, NED m/s^2: collective thrust ``thrust_N`` along
    the body's up axis (attitude ``q_wxyz`` (4,), body FRD to NED), gravity, and the linear drag
    on the velocity ``v_m_s`` (3,) relative to the wind (NED m/s; None: still air)."""
    qw, qx, qy, qz = (float(c) for c in q_wxyz)
    T = thrust_N / params.mass_kg
    # Body -z in the world: third column of R(q), negated.
    acc = np.array(
        [
            -T * 2 * (qx * qz + qw * qy),
            -T * 2 * (qy * qz - qw * qx),
            -T * (1 - 2 * (qx * qx + qy * qy)) + GRAVITY_M_S2,
        ]
    )
    if params.drag_coeff_1_s:
        wind = np.zeros(3) if wind_world_m_s is None else wind_world_m_s
        acc = acc - params.drag_coeff_1_s * (np.asarray(v_m_s, dtype=float) - wind)
    return acc


def dynamics_numpy(
    x: FloatArray,
    u: FloatArray,
    params: QuadParams,
    wind_world_m_s: FloatArray | None = None,
    inputs: InputModel = MOTORS,
) -> FloatArray:
    """Continuous dynamics ``dx/dt`` (13,) for state ``x`` (13,) and input ``u`` (4,) of ``inputs``."""
    wrench = allocation_matrix(params) @ u if inputs.rate_tau_s is None else np.r_[u[0], 0.0, 0.0, 0.0]
    qw, qx, qy, qz = x[6:10]
    wx, wy, wz = x[10:13]
    acc = translational_accel(params, x[3:6], x[6:10], wrench[0], wind_world_m_s)
    qdot = 0.5 * np.array(
        [
            -qx * wx - qy * wy - qz * wz,
            qw * wx + qy * wz - qz * wy,
            qw * wy - qx * wz + qz * wx,
            qw * wz + qx * wy - qy * wx,
        ]
    )
    w = x[10:13]
    if inputs.rate_tau_s is None:
        J = np.asarray(params.inertia_kg_m2)
        wdot = (wrench[1:4] - np.cross(w, J * w)) / J
    else:
        wdot = (u[1:4] - w) / np.asarray(inputs.rate_tau_s)
    return np.concatenate([x[3:6], acc, qdot, wdot])


def rk4_numpy(
    x: FloatArray,
    u: FloatArray,
    dt_s: float,
    params: QuadParams,
    wind_world_m_s: FloatArray | None = None,
    inputs: InputModel = MOTORS,
) -> FloatArray:
    """One RK4 step of :func:`dynamics_numpy`, quaternion renormalised."""
    k1 = dynamics_numpy(x, u, params, wind_world_m_s, inputs)
    k2 = dynamics_numpy(x + 0.5 * dt_s * k1, u, params, wind_world_m_s, inputs)
    k3 = dynamics_numpy(x + 0.5 * dt_s * k2, u, params, wind_world_m_s, inputs)
    k4 = dynamics_numpy(x + dt_s * k3, u, params, wind_world_m_s, inputs)
    xn = x + dt_s / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    xn[6:10] /= np.linalg.norm(xn[6:10])
    return xn


@dataclass(frozen=True)
class CasadiModel:
    """The model exported for the OCP (acados' ``export_*_model`` shape).

    ``f_cont(x, u) -> xdot``, ``f_disc(x, u) -> x_next`` over ``dt_s`` with ``rk4_steps``
    RK4 sub-steps, and ``accel(x, u) -> a_world`` (3,), the translational acceleration.
    Exported with ``disturbance=True``, each takes a third input ``d`` (4,): ``[f (3,), c]``, the
    translational dynamics gain ``f - c v`` (a constant external acceleration, NED m/s^2, and a
    linear drag, 1/s: :class:`app.core.control.disturbance.Disturbance`).
    """

    f_cont: ca.Function
    f_disc: ca.Function
    accel: ca.Function
    dt_s: float
    nx: int = 13
    nu: int = 4


def export_casadi_model(
    params: QuadParams, dt_s: float, rk4_steps: int = 1, inputs: InputModel = MOTORS, disturbance: bool = False
) -> CasadiModel:
    """Build the CasADi functions of the model (pure: no state, no side effects).

    ``disturbance``: the functions take a third input, ``d`` (4,) (see :class:`CasadiModel`)."""
    x = ca.SX.sym("x", 13)
    u = ca.SX.sym("u", 4)
    d = ca.SX.sym("d", 4)
    args, names = ([x, u, d], ["x", "u", "d"]) if disturbance else ([x, u], ["x", "u"])
    if inputs.rate_tau_s is None:
        wrench = ca.mtimes(ca.DM(allocation_matrix(params)), u)
    else:
        wrench = ca.vertcat(u[0], 0.0, 0.0, 0.0)
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    wx, wy, wz = x[10], x[11], x[12]
    T = wrench[0] / params.mass_kg
    acc = ca.vertcat(
        -T * 2 * (qx * qz + qw * qy),
        -T * 2 * (qy * qz - qw * qx),
        -T * (1 - 2 * (qx * qx + qy * qy)) + GRAVITY_M_S2,
    )
    if params.drag_coeff_1_s:
        acc = acc - params.drag_coeff_1_s * x[3:6]
    if disturbance:
        acc = acc + d[0:3] - d[3] * x[3:6]
    qdot = 0.5 * ca.vertcat(
        -qx * wx - qy * wy - qz * wz,
        qw * wx + qy * wz - qz * wy,
        qw * wy - qx * wz + qz * wx,
        qw * wz + qx * wy - qy * wx,
    )
    J = params.inertia_kg_m2
    if inputs.rate_tau_s is None:
        wdot = ca.vertcat(
            (wrench[1] - (wy * J[2] * wz - wz * J[1] * wy)) / J[0],
            (wrench[2] - (wz * J[0] * wx - wx * J[2] * wz)) / J[1],
            (wrench[3] - (wx * J[1] * wy - wy * J[0] * wx)) / J[2],
        )
    else:
        tau = inputs.rate_tau_s
        wdot = ca.vertcat((u[1] - wx) / tau[0], (u[2] - wy) / tau[1], (u[3] - wz) / tau[2])
    xdot = ca.vertcat(x[3:6], acc, qdot, wdot)
    f_cont = ca.Function("f_cont", args, [xdot], names, ["xdot"])
    accel = ca.Function("accel", args, [acc], names, ["a"])
    extra = args[2:]

    h = dt_s / rk4_steps
    xk = x
    for _ in range(rk4_steps):
        k1 = f_cont(xk, u, *extra)
        k2 = f_cont(xk + 0.5 * h * k1, u, *extra)
        k3 = f_cont(xk + 0.5 * h * k2, u, *extra)
        k4 = f_cont(xk + h * k3, u, *extra)
        xk = xk + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    f_disc = ca.Function("f_disc", args, [xk], names, ["x_next"])
    return CasadiModel(f_cont=f_cont, f_disc=f_disc, accel=accel, dt_s=dt_s)
