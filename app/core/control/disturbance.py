"""Offset-free tracking: an estimate of the external acceleration the NMPC's model lacks.

Wind, a drag coefficient that is not the plant's, an attitude estimate that is off by a
degree: each is a force the model does not have, and a model-based controller without it
tracks with a steady offset (it plans for an acceleration that does not come). The standard
remedy (offset-free MPC: an input or output disturbance estimated from the model's residual,
fed back into the prediction model) is what this module does, for the translational
dynamics of :mod:`app.core.control.quad_model`:

    a_meas - a_model(v, q, T) = f - c v

with ``a_meas`` the velocity estimate's change over a window, ``a_model`` the model's
acceleration at each estimate within the window (its thrust the command that acts then: the
newest one sent ``delay_s`` earlier, along the measured body axis), ``f`` (3,) a constant
external acceleration (the wind's push on the vehicle at rest, a tilted attitude estimate) and
``c`` a linear drag the model lacks, 1/s. Why the drag term: a constant ``d`` learned at
cruise is the drag of that speed, and carried into a brake it promises a deceleration that
fades as the vehicle slows (a constant-force estimate cost 2 of 12 dev flights at 7 m/s
this way); ``-c v`` fades with it. One Kalman filter on ``(c, f_n, f_e[, f_d])``, a random walk
each, fuses the window's residual per axis (regressor ``[-v_mean, 1]``); ``c`` and ``|f|`` are
bounded. The windows chain end to start, so the velocity noise telescopes instead of adding
up. The vertical force is the hover-thrust estimate's job (:mod:`app.core.control.hover`)
unless ``vertical`` is set: two estimators on one axis would fight. Pure and synchronous: the
flight feeds it the commands it sent and the estimates it received; the result is a parameter
of the NMPC's model (:meth:`app.core.control.nmpc.Nmpc.set_disturbance`).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np

from app.core.control.quad_model import QuadParams, translational_accel
from app.core.types import FloatArray


@dataclass(frozen=True)
class Disturbance:
    """What the model lacks: ``force_m_s2`` (3,), a constant external acceleration, NED m/s^2,
    and ``drag_1_s``, a linear drag on the velocity, 1/s."""

    force_m_s2: FloatArray
    drag_1_s: float

    def accel(self, v_m_s: FloatArray) -> FloatArray:
        """(3,) the external acceleration at velocity ``v_m_s`` (3,) NED m/s, m/s^2."""
        return np.asarray(self.force_m_s2, dtype=float) - self.drag_1_s * np.asarray(v_m_s, dtype=float)

    def as_vector(self) -> FloatArray:
        """(4,) ``[f_n, f_e, f_d, c]``: the NMPC's model parameter."""
        return np.array([*np.asarray(self.force_m_s2, dtype=float), float(self.drag_1_s)])


#: Nothing the model lacks.
NO_DISTURBANCE = Disturbance(np.zeros(3), 0.0)


@dataclass(frozen=True)
class DisturbanceConfig:
    """How the estimate moves (no defaults: rnav's ``vehicle.disturbance_estimate`` settings give them).

    Attributes
    ----------
    window_s : one residual per window of this length, s.
    delay_s : from a thrust command being sent to the thrust it makes, s.
    force_std_m_s2 : prior standard deviation of each force component, m/s^2.
    force_walk_m_s2_sqrt_s : its random walk, m/s^2 per sqrt(s).
    drag_std_1_s : prior standard deviation of the drag, 1/s.
    drag_walk_1_s_sqrt_s : its random walk, 1/s per sqrt(s).
    residual_std_m_s2 : a window's residual noise (the velocity's, the model's), m/s^2.
    max_m_s2 : the force's norm stays within this, m/s^2.
    drag_bounds_1_s : the drag stays within (low, high), 1/s (low may be negative: less drag
        than the model has).
    vertical : estimate the vertical (down) force too (else it stays 0).
    """

    window_s: float
    delay_s: float
    force_std_m_s2: float
    force_walk_m_s2_sqrt_s: float
    drag_std_1_s: float
    drag_walk_1_s_sqrt_s: float
    residual_std_m_s2: float
    max_m_s2: float
    drag_bounds_1_s: tuple[float, float]
    vertical: bool


class DisturbanceEstimator:
    """The :class:`Disturbance` and its covariance (see the module docstring).

    :meth:`command` for each collective thrust command sent (N, the NMPC's model units);
    :meth:`state` for each state estimate, which returns the new estimate at a window's end
    (None otherwise). State ``theta = [c, f_n, f_e, f_d]``.
    """

    def __init__(self, quad: QuadParams, cfg: DisturbanceConfig) -> None:
        self.quad, self.cfg = quad, cfg
        self.theta = np.zeros(4)
        self.P = np.diag([cfg.drag_std_1_s**2] + [cfg.force_std_m_s2**2] * 3)
        self._Q = np.array([cfg.drag_walk_1_s_sqrt_s**2] + [cfg.force_walk_m_s2_sqrt_s**2] * 3)
        self.updates = 0
        self._cmd: collections.deque[tuple[float, float]] = collections.deque(maxlen=2048)
        self._start: tuple[float, FloatArray] | None = None  # (t, v) at the window's start
        self._last_t = -math.inf
        self._sum = np.zeros(3)  # the model's accelerations in the window
        self._vsum = np.zeros(3)  # and the velocities
        self._n = 0

    @property
    def estimate(self) -> Disturbance:
        return Disturbance(self.theta[1:4].copy(), float(self.theta[0]))

    def command(self, t_s: float, thrust_N: float) -> None:
        """A collective thrust command ``thrust_N`` (N) was sent at ``t_s`` (s)."""
        self._cmd.append((t_s, float(thrust_N)))

    def interrupt(self) -> None:
        """The next state starts a new window (a stretch that must not be fused: see the flight's gate)."""
        self._start = None

    def _acting(self, t_s: float) -> float | None:
        """The thrust (N) acting at ``t_s``: the newest command sent ``delay_s`` or more before."""
        ts = t_s - self.cfg.delay_s
        for t, u in reversed(self._cmd):
            if t <= ts + 1e-12:
                return u
        return None

    def _restart(self, t_s: float, v: FloatArray, a_model: FloatArray | None) -> None:
        self._start = (t_s, v.copy())
        self._sum[:] = 0.0 if a_model is None else a_model
        self._vsum[:] = 0.0 if a_model is None else v
        self._n = 0 if a_model is None else 1

    def state(self, t_s: float, v_m_s: FloatArray, q_wxyz: FloatArray) -> Disturbance | None:
        """A state estimate at ``t_s`` (s): velocity ``v_m_s`` (3,) NED m/s, attitude ``q_wxyz`` (4,).
        Returns the updated estimate when a window ended, else None."""
        v = np.asarray(v_m_s, dtype=float)
        thrust = self._acting(t_s)
        gap = t_s - self._last_t > 0.5 * self.cfg.window_s
        self._last_t = t_s
        if thrust is None or not (np.isfinite(v).all() and np.isfinite(q_wxyz).all()):
            self._start = None  # the autopilot flies (or a bad sample): no residual over it
            return None
        a_model = translational_accel(self.quad, v, q_wxyz, thrust)
        if self._start is None or gap:
            self._restart(t_s, v, None)
        t0, v0 = self._start  # type: ignore[misc]
        self._sum += a_model
        self._vsum += v
        self._n += 1
        dt = t_s - t0
        if dt < self.cfg.window_s - 1e-9 or self._n < 2:
            return None
        # The samples' means (a window's end sample is the next one's start, counted in both).
        residual = (v - v0) / dt - self._sum / self._n
        self._fuse(dt, residual, self._vsum / self._n)
        self._restart(t_s, v, a_model)
        return self.estimate

    def _fuse(self, dt: float, residual: FloatArray, v_mean: FloatArray) -> None:
        """Predict (random walk over ``dt``), then one scalar update per axis: ``r_i = -c v_i + f_i``."""
        cfg = self.cfg
        self.P[np.diag_indices(4)] += self._Q * dt
        R = cfg.residual_std_m_s2**2
        for i in range(3 if cfg.vertical else 2):
            H = np.zeros(4)
            H[0], H[1 + i] = -v_mean[i], 1.0
            S = float(H @ self.P @ H) + R
            K = self.P @ H / S
            self.theta += K * (residual[i] - float(H @ self.theta))
            self.P -= np.outer(K, H @ self.P)
        self.P = 0.5 * (self.P + self.P.T)
        self.theta[0] = float(np.clip(self.theta[0], *cfg.drag_bounds_1_s))
        if not cfg.vertical:
            self.theta[3] = 0.0
        n = float(np.linalg.norm(self.theta[1:4]))
        if n > cfg.max_m_s2:
            self.theta[1:4] *= cfg.max_m_s2 / n
        self.updates += 1
