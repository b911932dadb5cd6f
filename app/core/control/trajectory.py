"""Min-jerk reference through waypoints, and the flat outputs -> states and motor thrusts map.

The path is a quintic spline (C4 at the interior knots: the minimum-jerk interpolant)
through knots placed on the waypoint polyline at uniform times of a rest-to-rest speed
profile (min-jerk ramps to the cruise speed, cruise, ramp down), so the vehicle cruises at
a constant speed; the spline rounds the corners, and time is stretched until the peak
acceleration respects the limit.

Differential flatness (NED, thrust along body -z): with ``t = a - g``, the body z axis is
``z_B = -t / ||t||`` and the collective thrust ``T = m ||t||``; yaw fixes x_B through
``x_C = [cos psi, sin psi, 0]``; the body rates follow from the jerk,
``p = m y_B . j / T``, ``q = -m x_B . j / T``, ``r = psi_dot z_B[2]``; the torques from the
rates' derivative, and the motor thrusts from the allocation matrix.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numba as nb
import numpy as np

from app.core.control.quad_model import GRAVITY_M_S2, QuadParams, allocation_matrix, motors_from_wrench
from app.core.geometry import rot_to_quat, rot_to_quat_batch
from app.core.types import FloatArray


class TrajectoryError(ValueError):
    """The waypoints cannot be turned into a trajectory (e.g. fewer than two distinct points)."""


@dataclass(frozen=True)
class FlatSample:
    """Flat outputs and their derivatives at one time, NED.

    Attributes: ``p`` m, ``v`` m/s, ``a`` m/s^2, ``j`` m/s^3, ``s`` m/s^4 (each (3,)),
    ``yaw`` rad, ``yaw_rate`` rad/s.
    """

    p: FloatArray
    v: FloatArray
    a: FloatArray
    j: FloatArray
    s: FloatArray
    yaw: float
    yaw_rate: float


def _quintic_spline(knots: FloatArray, times: FloatArray) -> FloatArray:
    """Coefficients (M, 6, 3) of the C4 quintic spline through ``knots`` (M+1, 3) at ``times`` (M+1,).

    Rest-to-rest: zero velocity and acceleration at both ends. Segment i is
    ``sum_k c[i, k] tau^k`` with ``tau = t - times[i]``.

    The 6M x 6M system has at most 12 entries a row: it is built as triplets and solved
    sparse (CasADi's CSparse), a few ms for M = 150 where the dense solve took 50 ms: a replan
    after a brake runs inside the control step.
    """
    M = len(knots) - 1
    n = 6 * M
    T = np.diff(np.asarray(times, dtype=float))  # (M,)
    seg = np.arange(M)
    blocks: list[tuple[np.ndarray, np.ndarray, FloatArray]] = []  # (rows (r,), segments (r,), coefficients (r, 6))
    # Positions: each segment starts at knot i and ends at knot i + 1 (rows 2i, 2i + 1).
    blocks.append((2 * seg, seg, _deriv_rows(np.zeros(M), 0)))
    blocks.append((2 * seg + 1, seg, _deriv_rows(T, 0)))
    # Rest at both ends: velocity and acceleration zero (rows 2M .. 2M + 3).
    r = 2 * M
    for order in (1, 2):
        blocks.append((np.array([r]), np.array([0]), _deriv_rows(np.zeros(1), order)))
        blocks.append((np.array([r + 1]), np.array([M - 1]), _deriv_rows(T[-1:], order)))
        r += 2
    # C4 at the interior knots: derivatives 1..4 of segment i at its end = of i + 1 at its start.
    inner = seg[:-1]
    for order in (1, 2, 3, 4):
        rr = r + 4 * inner + (order - 1)
        blocks.append((rr, inner, _deriv_rows(T[:-1], order)))
        blocks.append((rr, inner + 1, -_deriv_rows(np.zeros(M - 1), order)))
    rows = np.concatenate([np.repeat(b[0], 6) for b in blocks])
    cols = np.concatenate([(6 * b[1][:, None] + np.arange(6)[None, :]).ravel() for b in blocks])
    vals = np.concatenate([b[2].ravel() for b in blocks])
    nz = vals != 0.0
    A = ca.DM.triplet(rows[nz].tolist(), cols[nz].tolist(), ca.DM(vals[nz]), n, n)
    rhs = np.zeros((n, 3))
    rhs[0 : 2 * M : 2] = knots[:-1]
    rhs[1 : 2 * M : 2] = knots[1:]
    coef: FloatArray = np.asarray(ca.solve(A, ca.DM(rhs), "csparse"), dtype=np.float64).reshape(M, 6, 3)
    return coef


def _deriv_rows(tau: FloatArray, order: int) -> FloatArray:
    """(n, 6): the ``order``-th derivative of ``sum_k c_k tau^k`` as coefficients of c_0..c_5."""
    k = np.arange(6)
    fac = np.array([_FACT[kk] / _FACT[kk - order] if kk >= order else 0.0 for kk in k])
    pw = np.maximum(k - order, 0)
    return fac[None, :] * np.asarray(tau, dtype=float)[:, None] ** pw[None, :]


_FACT = [math.factorial(k) for k in range(6)]


def _speed_profile(
    total_m: float, cruise_m_s: float, accel_max_m_s2: float
) -> tuple[Callable[[FloatArray], FloatArray], float]:
    """A rest-to-rest arc-length profile s(t) over ``total_m``; returns (s(t), duration).

    The speed ramps up along a min-jerk curve v(t) = v_c (10 s^3 - 15 s^4 + 6 s^5),
    s = t / T_r, whose peak acceleration 1.875 v_c / T_r equals ``accel_max_m_s2``; cruises
    at v_c; ramps down symmetrically. v_c is lowered when the path is too short to reach
    the cruise speed.
    """
    v_c = cruise_m_s
    ramp_dist = 0.9375 * v_c**2 / accel_max_m_s2
    if 2 * ramp_dist > total_m:
        v_c = math.sqrt(total_m * accel_max_m_s2 / 1.875)
        ramp_dist = total_m / 2
    T_r = 1.875 * v_c / accel_max_m_s2
    t_cruise = (total_m - 2 * ramp_dist) / v_c
    duration = 2 * T_r + t_cruise

    def s_ramp(x: FloatArray) -> FloatArray:
        return v_c * T_r * (2.5 * x**4 - 3 * x**5 + x**6)

    def s_of_t(t: FloatArray) -> FloatArray:
        t = np.clip(t, 0.0, duration)
        up = s_ramp(np.clip(t / T_r, 0.0, 1.0))
        cruise = ramp_dist + v_c * (t - T_r)
        down = total_m - s_ramp(np.clip((duration - t) / T_r, 0.0, 1.0))
        return np.where(t < T_r, up, np.where(t < T_r + t_cruise, cruise, down))

    return s_of_t, duration


class MinJerkTrajectory:
    """A min-jerk trajectory through waypoints at a cruise speed.

    Parameters
    ----------
    waypoints_m : (n, 3) NED waypoints, the first being the start.
    cruise_m_s : the speed to cruise at, m/s.
    accel_max_m_s2 : acceleration limit, m/s^2.
    yaw_rad : (n,) yaw to hold on each leg's end, rad; None faces along each leg.
    knot_dt_s : time between spline knots, s (at most 400 segments).
    """

    def __init__(
        self,
        waypoints_m: FloatArray,
        cruise_m_s: float,
        accel_max_m_s2: float = 4.0,
        yaw_rad: FloatArray | None = None,
        knot_dt_s: float = 0.2,
    ) -> None:
        wps = np.asarray(waypoints_m, dtype=float)
        keep = [0]
        for i in range(1, len(wps)):
            if np.linalg.norm(wps[i] - wps[keep[-1]]) > 1e-6:
                keep.append(i)
        if len(keep) < 2:
            raise TrajectoryError("need at least two distinct waypoints")
        if cruise_m_s <= 0 or accel_max_m_s2 <= 0:
            raise TrajectoryError(f"cruise speed and acceleration must be positive, got {cruise_m_s}, {accel_max_m_s2}")
        wps = wps[keep]
        self.waypoints_m = wps
        self.cruise_m_s = cruise_m_s
        self.accel_max_m_s2 = accel_max_m_s2
        legs = np.diff(wps, axis=0)
        if yaw_rad is None:
            leg_yaw = np.array([math.atan2(d[1], d[0]) if np.hypot(d[0], d[1]) > 1e-3 else 0.0 for d in legs])
        else:
            leg_yaw = np.asarray(yaw_rad, dtype=float)[keep][1:]
        self._leg_yaw = np.unwrap(leg_yaw)

        # Knots: the polyline sampled at uniform times along the speed profile, so the
        # spline follows the profile's ramps; corners are rounded by the spline.
        leg_len = np.linalg.norm(legs, axis=1)
        cum = np.concatenate([[0.0], np.cumsum(leg_len)])
        t_of_s, duration = _speed_profile(float(cum[-1]), cruise_m_s, accel_max_m_s2)
        n_seg = int(min(max(math.ceil(duration / knot_dt_s), 4), 400))
        times = np.linspace(0.0, duration, n_seg + 1)
        arc = t_of_s(times)
        leg_idx = np.clip(np.searchsorted(cum, arc, side="right") - 1, 0, len(legs) - 1)
        frac = ((arc - cum[leg_idx]) / leg_len[leg_idx])[:, None]
        self._knots = wps[leg_idx] + frac * legs[leg_idx]
        self._knots[-1] = wps[-1]
        self._knot_leg = leg_idx[1:]
        for _ in range(40):
            self._times, self._coef = times, _quintic_spline(self._knots, times)
            _vmax, amax = self._peaks()
            if amax <= accel_max_m_s2 * 1.03:
                break
            times = times * min(math.sqrt(amax / accel_max_m_s2), 1.25)
        self.duration_s = float(self._times[-1])

    def leg_at(self, t_s: float) -> int:
        """Index of the leg flown at ``t_s`` (leg i goes from ``waypoints_m[i]`` to ``[i + 1]``)."""
        t = min(max(t_s, 0.0), self._times[-1])
        i = int(np.searchsorted(self._times, t, side="right") - 1)
        return int(self._knot_leg[min(max(i, 0), len(self._knot_leg) - 1)])

    def _peaks(self) -> tuple[float, float]:
        ts = np.linspace(0.0, self._times[-1], max(400, int(self._times[-1] * 100)))
        d = self.derivatives(ts, 2)
        return float(np.linalg.norm(d[1], axis=1).max()), float(np.linalg.norm(d[2], axis=1).max())

    def derivatives(self, t_s: FloatArray, max_order: int) -> list[FloatArray]:
        """Position and derivatives up to ``max_order`` at times ``t_s`` (n,): a list of (n, 3)."""
        t = np.clip(np.asarray(t_s, dtype=float), 0.0, self._times[-1])
        i = np.clip(np.searchsorted(self._times, t, side="right") - 1, 0, len(self._coef) - 1)
        tau = t - self._times[i]
        c = self._coef[i]  # (n, 6, 3)
        out = []
        for order in range(max_order + 1):
            k = np.arange(order, 6)
            fac = np.array([math.factorial(kk) / math.factorial(kk - order) for kk in k])
            powers = tau[:, None] ** (k - order)[None, :] * fac[None, :]  # (n, 6 - order)
            out.append(np.einsum("nk,nkc->nc", powers, c[:, order:, :]))
        return out

    def _eval(self, t: float, max_order: int) -> list[FloatArray]:
        return [d[0] for d in self.derivatives(np.array([t]), max_order)]

    def _yaw(self, t: float) -> tuple[float, float]:
        """(yaw rad, yaw rate rad/s) at ``t``: :meth:`yaw_batch` at one time."""
        yaw, rate = self.yaw_batch(np.array([t]))
        return float(yaw[0]), float(rate[0])

    def yaw_batch(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Yaw at times ``t_s`` (n,): (yaw rad (n,), yaw rate rad/s (n,)). It blends between
        legs over the knot segment that starts each new leg."""
        t = np.clip(np.asarray(t_s, dtype=float), 0.0, self._times[-1])
        i = np.clip(np.searchsorted(self._times, t, side="right") - 1, 0, len(self._knot_leg) - 1)
        leg = self._knot_leg[i]
        yaw = self._leg_yaw[leg].astype(float)
        rate = np.zeros_like(t)
        prev_leg = np.where(i > 0, self._knot_leg[np.maximum(i - 1, 0)], -1)
        blend_here = (leg > 0) & ((i == 0) | (prev_leg != leg))
        if blend_here.any():
            b = np.nonzero(blend_here)[0]
            ib = i[b]
            T = self._times[ib + 1] - self._times[ib]
            sb = (t[b] - self._times[ib]) / T
            y0 = self._leg_yaw[leg[b] - 1]
            dy = yaw[b] - y0
            yaw[b] = y0 + sb * sb * (3 - 2 * sb) * dy
            rate[b] = 6 * sb * (1 - sb) / T * dy
        return yaw, rate

    def sample(self, t_s: float) -> FlatSample:
        """Flat outputs at time ``t_s`` after the start (held at the ends)."""
        p, v, a, j, s = self._eval(t_s, 4)
        if t_s <= 0.0 or t_s >= self._times[-1]:
            v, a, j, s = (np.zeros(3) for _ in range(4))
        yaw, yaw_rate = self._yaw(t_s)
        return FlatSample(p, v, a, j, s, yaw, yaw_rate)

    @property
    def goal_m(self) -> FloatArray:
        return self.waypoints_m[-1]


def flat_to_state(sample: FlatSample, params: QuadParams) -> tuple[FloatArray, float]:
    """State (13,) and collective thrust (N) of the flat sample.

    Raises nothing: at zero thrust (free fall) the attitude is taken level.
    """
    g = np.array([0.0, 0.0, GRAVITY_M_S2])
    t = sample.a - g
    tn = float(np.linalg.norm(t))
    z_b = -t / tn if tn > 1e-6 else np.array([0.0, 0.0, 1.0])
    x_c = np.array([math.cos(sample.yaw), math.sin(sample.yaw), 0.0])
    y_b = np.cross(z_b, x_c)
    y_b /= np.linalg.norm(y_b)
    x_b = np.cross(y_b, z_b)
    R = np.column_stack([x_b, y_b, z_b])
    T = params.mass_kg * tn
    j = sample.j
    if T > 1e-6:
        p_rate = params.mass_kg * float(y_b @ j) / T
        q_rate = -params.mass_kg * float(x_b @ j) / T
    else:
        p_rate = q_rate = 0.0
    r_rate = sample.yaw_rate * float(z_b[2])
    x = np.concatenate([sample.p, sample.v, rot_to_quat(R), [p_rate, q_rate, r_rate]])
    return x, T


def flat_to_reference(
    traj: MinJerkTrajectory, t_s: float, params: QuadParams, dt_fd_s: float = 1e-3
) -> tuple[FloatArray, FloatArray]:
    """Desired state (13,) and motor thrusts (4,), N, at ``t_s``.

    The torque needs the angular acceleration; it is the central difference of the
    flatness body rates over ``dt_fd_s`` (the rates themselves are analytic).
    """
    x, T = flat_to_state(traj.sample(t_s), params)
    w = x[10:13]
    wp = flat_to_state(traj.sample(t_s + dt_fd_s), params)[0][10:13]
    wm = flat_to_state(traj.sample(t_s - dt_fd_s), params)[0][10:13]
    wdot = (wp - wm) / (2 * dt_fd_s)
    J = np.asarray(params.inertia_kg_m2)
    tau = J * wdot + np.cross(w, J * w)
    u = motors_from_wrench(params, T, tau)
    return x, np.clip(u, 0.0, params.motor_thrust_max_N)


def flat_states(
    p: FloatArray,
    v: FloatArray,
    a: FloatArray,
    j: FloatArray,
    yaw: FloatArray,
    yaw_rate: FloatArray,
    params: QuadParams,
) -> tuple[FloatArray, FloatArray]:
    """Vectorised :func:`flat_to_state`: states (n, 13) and collective thrusts (n,), N."""
    t = a - np.array([0.0, 0.0, GRAVITY_M_S2])
    tn = np.linalg.norm(t, axis=1)
    z_b = np.where(tn[:, None] > 1e-6, -t / np.maximum(tn, 1e-9)[:, None], np.array([0.0, 0.0, 1.0]))
    x_c = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    y_b = np.cross(z_b, x_c)
    y_b /= np.linalg.norm(y_b, axis=1, keepdims=True)
    x_b = np.cross(y_b, z_b)
    R = np.stack([x_b, y_b, z_b], axis=2)  # columns
    T = params.mass_kg * tn
    safe_T = np.maximum(T, 1e-6)
    p_rate = np.where(T > 1e-6, params.mass_kg * (y_b * j).sum(1) / safe_T, 0.0)
    q_rate = np.where(T > 1e-6, -params.mass_kg * (x_b * j).sum(1) / safe_T, 0.0)
    r_rate = yaw_rate * z_b[:, 2]
    q = rot_to_quat_batch(R)
    return np.concatenate([p, v, q, np.stack([p_rate, q_rate, r_rate], axis=1)], axis=1), T


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _lookup_kernel(t, dt, X, U, x, u):  # pragma: no cover - compiled
    """:meth:`ReferenceTable.lookup` into ``x`` (n, 13) and ``u`` (n, 4), bit for bit the numpy
    formulation ``(1 - w) * X[i0] + w * X[i0 + 1]``, quaternion columns 6:10 divided by their norm."""
    last = X.shape[0] - 1.0
    for j in range(t.shape[0]):
        f = min(max(t[j] / dt, 0.0), last)
        i0 = min(int(f), X.shape[0] - 2)
        w = f - i0
        a = 1 - w
        for k in range(X.shape[1]):
            x[j, k] = a * X[i0, k] + w * X[i0 + 1, k]
        s = 0.0
        for k in range(6, 10):
            s += x[j, k] * x[j, k]
        n = np.sqrt(s)
        for k in range(6, 10):
            x[j, k] /= n
        for k in range(U.shape[1]):
            u[j, k] = a * U[i0, k] + w * U[i0 + 1, k]


def warmup_kernels() -> None:
    """Compile (or load) the reference table's kernel now: a table is built when offboard
    flight begins, after arming, where a compilation would stall the control path."""
    _lookup_kernel(np.zeros(1), 0.01, np.ones((2, 13)), np.ones((2, 4)), np.empty((1, 13)), np.empty((1, 4)))


class ReferenceTable:
    """The trajectory's desired states and motor thrusts, tabulated for cheap lookups.

    The control loop needs 2N reference samples every step; the table is built once,
    vectorised, at ``dt_s`` spacing and read by linear interpolation (quaternions
    renormalised). Angular accelerations, for the feed-forward torques, are central
    differences of the flatness rates on the table grid.

    Parameters
    ----------
    traj : the trajectory.
    params : the controller's vehicle model (mass, inertia, allocation).
    dt_s : table spacing, s.
    """

    def __init__(self, traj: MinJerkTrajectory, params: QuadParams, dt_s: float = 0.01) -> None:
        self.traj = traj
        self.dt_s = dt_s
        n = math.ceil(traj.duration_s / dt_s) + 2
        self.t_s: FloatArray = np.arange(n, dtype=float) * dt_s
        p, v, a, j = traj.derivatives(self.t_s, 3)
        inside = (self.t_s > 0.0) & (self.t_s < traj.duration_s)
        v, a, j = (np.where(inside[:, None], d, 0.0) for d in (v, a, j))
        yaw, yaw_rate = traj.yaw_batch(self.t_s)
        self.x, T = flat_states(p, v, a, j, yaw, yaw_rate, params)
        self.a: FloatArray = np.asarray(a, dtype=float)
        # Keep consecutive quaternions on the same hemisphere so interpolation is smooth:
        # sign[i] flips wherever q[i] . q[i - 1] < 0 (the product of those flips so far).
        q = self.x[:, 6:10]
        flips = np.where(np.einsum("ij,ij->i", q[1:], q[:-1]) < 0, -1.0, 1.0)
        sign = np.concatenate([[1.0], np.cumprod(flips)])
        self.x[:, 6:10] *= sign[:, None]
        w = self.x[:, 10:13]
        wdot = np.gradient(w, dt_s, axis=0)
        J = np.asarray(params.inertia_kg_m2)
        tau = J * wdot + np.cross(w, J * w)
        wrench = np.concatenate([T[:, None], tau], axis=1)
        u = np.clip(np.linalg.solve(allocation_matrix(params), wrench.T).T, 0.0, params.motor_thrust_max_N)
        self.u: FloatArray = np.ascontiguousarray(u)  # row-major, as the lookup's kernel was compiled
        self._v_rows: list[list[float]] = self.x[:, 3:6].tolist()  # for speed_at, as Python floats

    @property
    def duration_s(self) -> float:
        return self.traj.duration_s

    def _at(self, t_s: float) -> tuple[int, float]:
        """(row, weight of the next row) of one time ``t_s`` for linear interpolation, held at the ends."""
        f = min(max(t_s / self.dt_s, 0.0), len(self.t_s) - 1.0)
        i0 = min(int(f), len(self.t_s) - 2)
        return i0, f - i0

    def accel(self, t_s: float) -> FloatArray:
        """Desired acceleration (3,), NED, at ``t_s`` (linear interpolation, held at the ends)."""
        i0, w = self._at(t_s)
        return (1 - w) * self.a[i0] + w * self.a[i0 + 1]

    def speed_at(self, t_s: float) -> float:
        """The norm of :meth:`lookup`'s velocity at ``t_s``, m/s, in Python floats (called node
        by node in the control step, where a lookup of one time cost 20 us of array work)."""
        i0, w = self._at(t_s)
        a, b = self._v_rows[i0], self._v_rows[i0 + 1]
        return math.sqrt(sum(((1.0 - w) * a[k] + w * b[k]) ** 2 for k in range(3)))

    def lookup(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Desired states (n, 13) and motor thrusts (n, 4) at times ``t_s`` (n,), held at the ends
        (linear interpolation, the quaternion renormalised; compiled: the control step asks
        three times a step)."""
        t = np.ascontiguousarray(t_s, dtype=float).reshape(-1)
        x = np.empty((len(t), self.x.shape[1]))
        u = np.empty((len(t), self.u.shape[1]))
        _lookup_kernel(t, self.dt_s, self.x, self.u, x, u)
        return x, u


def progress_times(
    table: ReferenceTable,
    tau_s: float,
    p_world_m: FloatArray,
    v_world_m_s: FloatArray,
    horizon_steps: int,
    dt_s: float,
    accel_m_s2: float,
    window_s: float = 2.0,
) -> tuple[float, FloatArray, FloatArray]:
    """Where the vehicle is along the reference, and the horizon's times from there.

    The reference is followed as a path, not chased as a clock: its time ``tau`` is the
    point of the path nearest the vehicle (searched in ``[tau_s, tau_s + window_s]``: it
    never runs backwards and never runs away), so a vehicle held back by an obstacle is
    not pulled on by a reference that ran ahead of it, and one that is ahead is never held
    back. From there the horizon re-accelerates from the vehicle's own speed along the path
    to the reference's at ``accel_m_s2``, so after an avoidance manoeuvre the vehicle is not
    asked to catch up at full tilt (a camera pitched 45 deg down does not see the next tree).

    Parameters
    ----------
    table : the tabulated reference.
    tau_s : the previous step's reference time, s.
    p_world_m, v_world_m_s : (3,) the vehicle's position (m) and velocity (m/s), NED.
    horizon_steps, dt_s : N nodes at dt_s spacing (nodes 1..N).
    accel_m_s2 : re-acceleration along the path, m/s^2.

    Returns
    -------
    (tau, times (N,), speed_scale (N,)): the new reference time, the reference times of
    nodes 1..N, and the factor to scale the table's velocity by at each node (the planned
    speed over the table's; 1 where the table is slower than 0.3 m/s: its own ramps).
    """
    n_tab = len(table.t_s)
    i0 = min(max(math.floor(tau_s / table.dt_s), 0), n_tab - 1)
    i1 = min(n_tab, i0 + int(window_s / table.dt_s) + 1)
    d = table.x[i0:i1, 0:3] - p_world_m
    k = int(np.argmin((d * d).sum(axis=1)))
    tau = max(tau_s, float(table.t_s[i0 + k]))
    x_now, _ = table.lookup(np.array([tau]))
    v_tab = x_now[0, 3:6]
    s_tab = float(np.linalg.norm(v_tab))
    v_along = float(v_world_m_s @ v_tab) / s_tab if s_tab > 0.3 else s_tab
    want = max(v_along, 0.0) + accel_m_s2 * dt_s * np.arange(1, horizon_steps + 1)
    times = np.empty(horizon_steps)
    s_nodes = np.empty(horizon_steps)  # the table's speed at each node
    t, s_here = tau, s_tab
    for j in range(horizon_steps):
        t += dt_s * (min(1.0, float(want[j]) / s_here) if s_here > 0.3 else 1.0)
        times[j] = t
        s_here = s_nodes[j] = table.speed_at(t)
    scale = np.where(s_nodes > 0.3, np.minimum(1.0, want / np.maximum(s_nodes, 0.3)), 1.0)
    return tau, times, scale
