"""Latency compensation: the state at the time a setpoint computed now takes effect.

A rates + thrust setpoint reaches PX4's rate controller tens of milliseconds after rnav
computed it (the stream's hold, MAVLink, PX4's own scheduling: 40-45 ms of dead time in
PX4 SIH, on top of the rate loop's lag), and the state estimate is older than "now" too.
A controller that plans from the measured state therefore plans for a moment that has
passed by the time its first input acts. The standard remedy: predict the state forward,
through the NMPC's own model, over the estimate's age plus the dead time, with the
commands already sent (which are the ones acting in that interval), and plan from there.

Pure and synchronous (numba): the runtime keeps the history of commands it sent.
Only the ``rates`` input model is covered; with the paper's ``motors`` model the runtime
plans from the measured state.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from app.core.control.disturbance import Disturbance
from app.core.control.quad_model import GRAVITY_M_S2, InputModel, QuadParams
from app.core.types import FloatArray


@nb.njit(cache=True, nogil=False)  # keeps the GIL: see condensing.condense
def _deriv(x, u, mass, tau, drag, dist, out):  # pragma: no cover - compiled
    # quad_model's rates input model: u = [collective thrust N, body-rate command rad/s];
    # dist: [f (3,), c], the NMPC's model adds f - c v (NED, m/s^2).
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    wx, wy, wz = x[10], x[11], x[12]
    a = u[0] / mass
    out[0], out[1], out[2] = x[3], x[4], x[5]
    out[3] = -a * 2 * (qx * qz + qw * qy) - (drag + dist[3]) * x[3] + dist[0]
    out[4] = -a * 2 * (qy * qz - qw * qx) - (drag + dist[3]) * x[4] + dist[1]
    out[5] = -a * (1 - 2 * (qx * qx + qy * qy)) + GRAVITY_M_S2 - (drag + dist[3]) * x[5] + dist[2]
    out[6] = 0.5 * (-qx * wx - qy * wy - qz * wz)
    out[7] = 0.5 * (qw * wx + qy * wz - qz * wy)
    out[8] = 0.5 * (qw * wy - qx * wz + qz * wx)
    out[9] = 0.5 * (qw * wz + qx * wy - qy * wx)
    out[10] = (u[1] - wx) / tau[0]
    out[11] = (u[2] - wy) / tau[1]
    out[12] = (u[3] - wz) / tau[2]


@nb.njit(cache=True, nogil=False)  # keeps the GIL: see condensing.condense
def _predict(x0, t0, t1, cmd_t, cmd_u, n_cmd, dead, u_default, mass, tau, drag, dist, max_step):  # pragma: no cover
    x = x0.copy()
    k1, k2, k3, k4, xt = np.empty(13), np.empty(13), np.empty(13), np.empty(13), np.empty(13)
    t = t0
    while t < t1 - 1e-9:
        # The command acting at t is the newest one sent at or before t - dead.
        ts = t - dead
        u = u_default
        nxt = t1
        for i in range(n_cmd):
            if cmd_t[i] <= ts + 1e-12:
                u = cmd_u[i]
            else:
                nxt = min(nxt, cmd_t[i] + dead)  # the next command takes over then
                break
        h = min(max_step, t1 - t, max(nxt - t, 1e-6))
        _deriv(x, u, mass, tau, drag, dist, k1)
        for s in range(13):
            xt[s] = x[s] + 0.5 * h * k1[s]
        _deriv(xt, u, mass, tau, drag, dist, k2)
        for s in range(13):
            xt[s] = x[s] + 0.5 * h * k2[s]
        _deriv(xt, u, mass, tau, drag, dist, k3)
        for s in range(13):
            xt[s] = x[s] + h * k3[s]
        _deriv(xt, u, mass, tau, drag, dist, k4)
        for s in range(13):
            x[s] += h / 6.0 * (k1[s] + 2 * k2[s] + 2 * k3[s] + k4[s])
        n = np.sqrt(x[6] ** 2 + x[7] ** 2 + x[8] ** 2 + x[9] ** 2)
        for s in range(6, 10):
            x[s] /= n
        t += h
    return x


def predict_state(
    x0: FloatArray,
    t0_s: float,
    t1_s: float,
    cmd_t_s: FloatArray,
    cmd_u: FloatArray,
    dead_time_s: float,
    params: QuadParams,
    inputs: InputModel,
    max_step_s: float = 0.005,
    disturbance: Disturbance | None = None,
) -> FloatArray:
    """The state (13,) at ``t1_s`` from the estimate ``x0`` (13,) at ``t0_s``, under the commands sent.

    Parameters
    ----------
    cmd_t_s : (n,) send times of the commands, s, ascending.
    cmd_u : (n, 4) the commands in the ``rates`` model's units (collective thrust N, body
        rates FRD rad/s); the one acting at time t is the newest sent at or before
        ``t - dead_time_s`` (before the first: the first).
    dead_time_s : from sending a command to the autopilot acting on it, s.
    inputs : must be the ``rates`` model (ValueError otherwise).
    disturbance : what the NMPC's model adds (None: nothing).
    """
    if inputs.rate_tau_s is None:
        raise ValueError("latency compensation needs the rates input model")
    if t1_s <= t0_s or len(cmd_t_s) == 0:
        return np.asarray(x0, dtype=float).copy()
    cmd_u = np.ascontiguousarray(cmd_u, dtype=float)
    return _predict(
        np.asarray(x0, dtype=float),
        float(t0_s),
        float(t1_s),
        np.ascontiguousarray(cmd_t_s, dtype=float),
        cmd_u,
        len(cmd_t_s),
        float(dead_time_s),
        cmd_u[0].copy(),
        params.mass_kg,
        np.asarray(inputs.rate_tau_s, dtype=float),
        params.drag_coeff_1_s,
        np.zeros(4) if disturbance is None else disturbance.as_vector(),
        float(max_step_s),
    )
