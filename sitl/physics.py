"""The simulated plant: rigid-body quadrotor with motor limits, motor lag, drag, wind and ground.

The rigid-body equations are those of :mod:`app.core.control.quad_model` (the NMPC's model;
a test checks that both agree). The inner loop (body-rate controller, mixer, motor lag and
RK4 integration at the physics rate) is compiled with numba, because it runs 1000 times
per simulated second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from app.core.control.quad_model import GRAVITY_M_S2, QuadParams, allocation_matrix
from app.core.types import FloatArray

MODE_RATES = 0  # body-rate setpoint + collective thrust through the rate controller
MODE_MOTORS = 1  # motor thrusts commanded directly


@nb.njit(cache=True, nogil=True)
def _deriv(x, thrust, wind, m, J, arm_a, kyaw, drag, out):  # pragma: no cover - compiled
    # Same equations as quad_model.dynamics_numpy (allocation written out).
    T = thrust[0] + thrust[1] + thrust[2] + thrust[3]
    tx = arm_a * (-thrust[0] + thrust[1] + thrust[2] - thrust[3])
    ty = arm_a * (thrust[0] - thrust[1] + thrust[2] - thrust[3])
    tz = kyaw * (thrust[0] + thrust[1] - thrust[2] - thrust[3])
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    wx, wy, wz = x[10], x[11], x[12]
    a = T / m
    out[0], out[1], out[2] = x[3], x[4], x[5]
    out[3] = -a * 2 * (qx * qz + qw * qy) - drag * (x[3] - wind[0])
    out[4] = -a * 2 * (qy * qz - qw * qx) - drag * (x[4] - wind[1])
    out[5] = -a * (1 - 2 * (qx * qx + qy * qy)) + GRAVITY_M_S2 - drag * (x[5] - wind[2])
    out[6] = 0.5 * (-qx * wx - qy * wy - qz * wz)
    out[7] = 0.5 * (qw * wx + qy * wz - qz * wy)
    out[8] = 0.5 * (qw * wy - qx * wz + qz * wx)
    out[9] = 0.5 * (qw * wz + qx * wy - qy * wx)
    out[10] = (tx - (wy * J[2] * wz - wz * J[1] * wy)) / J[0]
    out[11] = (ty - (wz * J[0] * wx - wx * J[2] * wz)) / J[1]
    out[12] = (tz - (wx * J[1] * wy - wy * J[0] * wx)) / J[2]


@nb.njit(cache=True, nogil=True)
def advance_kernel(
    x,
    motors,
    wind,
    n_steps,
    dt,
    mode,
    rate_sp,
    thrust_sp,
    motor_cmd,
    m,
    J,
    arm_a,
    kyaw,
    drag,
    tmax,
    alloc_inv,
    k_rate,
    tau_motor,
    armed,
):  # pragma: no cover - compiled
    """Integrate ``n_steps`` of ``dt``; ``x`` (13,) and ``motors`` (4,) actual thrusts, in place.

    Returns the largest downward speed at ground contact during the chunk (m/s, 0 if none).
    """
    k1 = np.empty(13)
    k2 = np.empty(13)
    k3 = np.empty(13)
    k4 = np.empty(13)
    xt = np.empty(13)
    cmd = np.empty(4)
    wrench = np.empty(4)
    impact = 0.0
    alpha = 1.0 if tau_motor <= 0 else 1.0 - math.exp(-dt / tau_motor)
    for _ in range(n_steps):
        if not armed:
            for i in range(4):
                cmd[i] = 0.0
        elif mode == 0:
            wx, wy, wz = x[10], x[11], x[12]
            # PX4-like rate loop: P on the rate error, plus the gyroscopic term.
            wrench[0] = thrust_sp
            wrench[1] = J[0] * k_rate[0] * (rate_sp[0] - wx) + (wy * J[2] * wz - wz * J[1] * wy)
            wrench[2] = J[1] * k_rate[1] * (rate_sp[1] - wy) + (wz * J[0] * wx - wx * J[2] * wz)
            wrench[3] = J[2] * k_rate[2] * (rate_sp[2] - wz) + (wx * J[1] * wy - wy * J[0] * wx)
            for i in range(4):
                s = 0.0
                for k in range(4):
                    s += alloc_inv[i, k] * wrench[k]
                cmd[i] = s
            # Saturation: keep the torques, shift the collective (PX4 "airmode" flavour).
            lo = min(cmd[0], cmd[1], cmd[2], cmd[3])
            hi = max(cmd[0], cmd[1], cmd[2], cmd[3])
            if hi - lo <= tmax:
                shift = 0.0
                if lo < 0.0:
                    shift = -lo
                elif hi > tmax:
                    shift = tmax - hi
                for i in range(4):
                    cmd[i] += shift
            for i in range(4):
                cmd[i] = min(max(cmd[i], 0.0), tmax)
        else:
            for i in range(4):
                cmd[i] = min(max(motor_cmd[i], 0.0), tmax)
        for i in range(4):
            motors[i] += alpha * (cmd[i] - motors[i])
        _deriv(x, motors, wind, m, J, arm_a, kyaw, drag, k1)
        for i in range(13):
            xt[i] = x[i] + 0.5 * dt * k1[i]
        _deriv(xt, motors, wind, m, J, arm_a, kyaw, drag, k2)
        for i in range(13):
            xt[i] = x[i] + 0.5 * dt * k2[i]
        _deriv(xt, motors, wind, m, J, arm_a, kyaw, drag, k3)
        for i in range(13):
            xt[i] = x[i] + dt * k3[i]
        _deriv(xt, motors, wind, m, J, arm_a, kyaw, drag, k4)
        for i in range(13):
            x[i] += dt / 6.0 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i])
        nq = math.sqrt(x[6] ** 2 + x[7] ** 2 + x[8] ** 2 + x[9] ** 2)
        for i in range(6, 10):
            x[i] /= nq
        if x[2] >= 0.0:  # ground contact (down = 0)
            if x[5] > impact:
                impact = x[5]
            x[2] = 0.0
            if x[5] > 0.0:
                x[3], x[4], x[5] = 0.0, 0.0, 0.0
                # Resting on the ground: level, keep the heading, no spin.
                yaw = math.atan2(2 * (x[6] * x[9] + x[7] * x[8]), 1 - 2 * (x[8] ** 2 + x[9] ** 2))
                x[6], x[7], x[8], x[9] = math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)
                x[10], x[11], x[12] = 0.0, 0.0, 0.0
    return impact


@dataclass
class WindModel:
    """Mean wind plus Ornstein-Uhlenbeck gusts, NED, m/s."""

    mean_m_s: FloatArray
    gust_std_m_s: float
    tau_s: float
    rng: np.random.Generator
    gust: FloatArray | None = None

    def step(self, dt_s: float) -> FloatArray:
        if self.gust is None:
            self.gust = np.zeros(3)
        if self.gust_std_m_s > 0:
            a = math.exp(-dt_s / self.tau_s)
            self.gust = a * self.gust + self.gust_std_m_s * math.sqrt(1 - a * a) * self.rng.standard_normal(3)
        return self.mean_m_s + self.gust


class Plant:
    """The true vehicle.

    Parameters
    ----------
    params : the true physical parameters (with the plant's drag).
    rate_hz : integration rate, Hz.
    motor_time_constant_s : first-order motor lag.
    rate_gains_1_s : body-rate loop bandwidth (roll, pitch, yaw), 1/s.
    wind : wind model, or None for still air.
    """

    def __init__(
        self,
        params: QuadParams,
        rate_hz: float = 1000.0,
        motor_time_constant_s: float = 0.02,
        rate_gains_1_s: tuple[float, float, float] = (25.0, 25.0, 8.0),
        wind: WindModel | None = None,
    ) -> None:
        self.params = params
        self.dt_s = 1.0 / rate_hz
        self.tau_motor = motor_time_constant_s
        self.k_rate = np.asarray(rate_gains_1_s, dtype=float)
        self.wind = wind
        self.x = np.zeros(13)
        self.x[6] = 1.0
        self.motors_N = np.zeros(4)
        self.t_s = 0.0
        self.max_impact_m_s = 0.0
        self._alloc_inv = np.linalg.inv(allocation_matrix(params))
        self._J = np.asarray(params.inertia_kg_m2, dtype=float)
        self._arm_a = params.arm_length_m / math.sqrt(2.0)
        self._wind_now = np.zeros(3)
        self.mode = MODE_RATES
        self.rate_sp = np.zeros(3)
        self.thrust_sp_N = 0.0
        self.motor_cmd_N = np.zeros(4)
        self.armed = False

    def reset(self, x: FloatArray, t_s: float = 0.0) -> None:
        self.x[:] = x
        self.t_s = t_s
        self.motors_N[:] = 0.0

    @property
    def on_ground(self) -> bool:
        return self.x[2] >= -1e-3

    def advance(self, dt_s: float) -> None:
        """Integrate the current commands for ``dt_s`` (rounded to whole physics steps)."""
        n = round(dt_s / self.dt_s)
        if n <= 0:
            return
        if self.wind is not None:
            self._wind_now = self.wind.step(n * self.dt_s)
        p = self.params
        impact = advance_kernel(
            self.x,
            self.motors_N,
            self._wind_now,
            n,
            self.dt_s,
            self.mode,
            self.rate_sp,
            self.thrust_sp_N,
            self.motor_cmd_N,
            p.mass_kg,
            self._J,
            self._arm_a,
            p.yaw_coeff_m,
            p.drag_coeff_1_s,
            p.motor_thrust_max_N,
            self._alloc_inv,
            self.k_rate,
            self.tau_motor,
            self.armed,
        )
        self.max_impact_m_s = max(self.max_impact_m_s, impact)
        self.t_s += n * self.dt_s

    @property
    def acceleration_world(self) -> FloatArray:
        """Current translational acceleration, NED, m/s^2 (for tests and records)."""
        x, f = self.x, self.motors_N
        qw, qx, qy, qz = x[6:10]
        a = f.sum() / self.params.mass_kg
        return np.array(
            [
                -a * 2 * (qx * qz + qw * qy),
                -a * 2 * (qy * qz - qw * qx),
                -a * (1 - 2 * (qx * qx + qy * qy)) + GRAVITY_M_S2,
            ]
        )
