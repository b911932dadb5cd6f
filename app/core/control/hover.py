"""Online hover-thrust estimation, in the spirit of PX4's ``mc_hover_thrust_estimator``.

The normalised thrust that holds the vehicle (the *hover thrust* ``h``) maps the NMPC's thrust
in newtons to the autopilot's 0..1 command (:func:`app.core.control.output.thrust_to_norm`).
The autopilot's MPC_THR_HOVER is a starting value; a thrust-scale error, a mass error or the
battery's sag make it wrong, and a wrong ``h`` is a vertical force error that the NMPC's model
does not have (the vehicle flies low or high). With a linear thrust curve the vertical
acceleration (up, m/s^2) a thrust command ``u`` (its vertical part ``u cos(tilt)``) makes is

    a_up = g * u_z / h - g

so one scalar Kalman filter on ``h`` fuses measured accelerations: predict ``P += q dt``;
update with ``H = -g u_z / h^2``, innovation ``a_meas - a_pred``, gated at ``gate_sigma``.
Pure and synchronous: the flight feeds it windowed averages (see :class:`HoverFeed`).

The estimate corrects MPC_THR_HOVER within ``max_change``, and a step beyond its gate is never
fused: a vehicle that lost half its thrust in the air (a damaged propeller, a failing motor or
battery) keeps an estimate near the old value and sinks. :class:`ThrustWatch` sees that from
the same measurements, fused or not: the hover thrust they need over the last second, as a
multiple of MPC_THR_HOVER (the flight lands beyond ``runtime.thrust_loss_ratio``).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np

from app.core.control.quad_model import GRAVITY_M_S2


@dataclass(frozen=True)
class HoverEstimatorConfig:
    """How the estimate moves (no defaults: rnav's ``vehicle.hover_estimate`` settings give them).

    Attributes
    ----------
    process_noise_1_s : standard deviation of the hover thrust's drift, per sqrt(s).
    initial_std : standard deviation of the starting value (the autopilot's MPC_THR_HOVER).
    gate_sigma : innovations larger than this many standard deviations are not fused.
    bounds : the estimate stays within (low, high).
    max_change : and within this fraction of the starting value either way (a wrong estimate
        scales every thrust command: it may correct MPC_THR_HOVER, not replace it).
    """

    process_noise_1_s: float
    initial_std: float
    gate_sigma: float
    bounds: tuple[float, float]
    max_change: float


class HoverThrustEstimator:
    """The hover thrust ``h`` (normalised, 0..1) and its variance."""

    def __init__(self, hover_thrust: float, cfg: HoverEstimatorConfig) -> None:
        self.cfg = cfg
        self.hover = float(np.clip(hover_thrust, *cfg.bounds))
        self.limits = (
            max(cfg.bounds[0], self.hover * (1.0 - cfg.max_change)),
            min(cfg.bounds[1], self.hover * (1.0 + cfg.max_change)),
        )
        self.var = cfg.initial_std**2
        self.fused = 0
        self.rejected = 0

    def predict(self, dt_s: float) -> None:
        """The hover thrust may have drifted during ``dt_s`` seconds."""
        self.var += self.cfg.process_noise_1_s**2 * max(dt_s, 0.0)

    def update(self, thrust_z: float, accel_up_m_s2: float, accel_var: float) -> bool:
        """Fuse one measurement: the mean vertical thrust command ``thrust_z`` (``u cos(tilt)``,
        normalised) and the mean upward acceleration it made, m/s^2, of variance ``accel_var``
        (m/s^2)^2. Returns whether it was fused (not gated out)."""
        if not (math.isfinite(thrust_z) and math.isfinite(accel_up_m_s2)) or thrust_z <= 0.05:
            return False
        g, h = GRAVITY_M_S2, self.hover
        predicted = g * thrust_z / h - g
        H = -g * thrust_z / h**2
        S = H * self.var * H + accel_var
        innovation = accel_up_m_s2 - predicted
        if innovation**2 > self.cfg.gate_sigma**2 * S:
            self.rejected += 1
            return False
        K = self.var * H / S
        self.hover = float(np.clip(h + K * innovation, *self.limits))
        self.var = max((1.0 - K * H) * self.var, 1e-8)
        self.fused += 1
        return True


class HoverFeed:
    """Windowed measurements for :class:`HoverThrustEstimator` from what the flight has: the
    thrust commands sent and the state estimates received.

    Every ``window_s`` it pairs the upward acceleration over the window, from the velocity
    estimates at its ends, with the mean vertical thrust command over the same window
    ``delay_s`` earlier (the command's path to the motors). ``vel_noise_m_s``: the velocity
    estimate's noise, which sets the measurement's variance.
    """

    def __init__(self, window_s: float, delay_s: float, vel_noise_m_s: float) -> None:
        self.window_s, self.delay_s, self.vel_noise_m_s = window_s, delay_s, vel_noise_m_s
        self._cmd: collections.deque[tuple[float, float]] = collections.deque(maxlen=2048)
        self._start: tuple[float, float] | None = None  # (t, v_up) at the window's start

    def command(self, t_s: float, thrust_z: float) -> None:
        """A thrust command was sent at ``t_s`` (its vertical part, normalised)."""
        self._cmd.append((t_s, thrust_z))

    def reset(self) -> None:
        """Forget the commands and the window begun."""
        self._cmd.clear()
        self._start = None

    def state(self, t_s: float, v_up_m_s: float) -> tuple[float, float, float] | None:
        """A velocity estimate (up, m/s) at ``t_s``; at a window's end returns (mean vertical
        thrust command, upward acceleration m/s^2, its variance), else None."""
        if self._start is None:
            self._start = (t_s, v_up_m_s)
            return None
        t0, v0 = self._start
        if t_s - t0 < self.window_s - 1e-9:
            return None
        self._start = (t_s, v_up_m_s)
        a, b = t0 - self.delay_s, t_s - self.delay_s
        window = [(t, u) for t, u in self._cmd if a - self.window_s <= t < b]
        ts = [t for t, _ in window]
        cmds = [u for t, u in window if t >= a]
        if len(cmds) < 3 or not ts or ts[0] > a or max(np.diff([*ts, b])) > 0.25 * self.window_s:
            return None  # the window is not covered by commands (the autopilot flew, or a gap)
        dt = t_s - t0
        accel = (v_up_m_s - v0) / dt
        var = 2.0 * (self.vel_noise_m_s / dt) ** 2 + 0.05**2  # the velocity noise at both ends, the model's
        return float(np.mean(cmds)), accel, var


class ThrustWatch:
    """The hover thrust the measurements need, as a multiple of a reference (MPC_THR_HOVER).

    Keeps every measurement of the last ``window_s`` seconds (the mean vertical thrust command
    ``u_z``, normalised, and the upward acceleration ``a`` it made, m/s^2) and answers
    ``g sum(u_z) / sum(a + g)`` over them, the thrust that would have held the vehicle, over
    ``reference_hover``. Sums, not a mean of ratios: a window in free fall (``a`` near ``-g``)
    does not blow up; all of them there answer inf. Fewer than ``min_measurements`` in the
    window (a hard manoeuvre, not commanding): NaN.

    Its own ``feed`` (a :class:`HoverFeed`; :meth:`command`, :meth:`state`) is fed more widely
    than the estimate's: every command in near-level flight, rates or not (the vertical part
    of a command sent within 20 degrees of level is off by 6 % at most when the tilt changes
    before it acts; the estimate, which is fused, wants better), and at any height (a vehicle
    held on the ground at twice its hover thrust has lost it as surely as one that sinks).
    """

    def __init__(
        self, reference_hover: float, window_s: float, min_measurements: int, feed: HoverFeed | None = None
    ) -> None:
        if not (0.0 < reference_hover < 1.0) or window_s <= 0 or min_measurements < 1:
            raise ValueError(f"ThrustWatch({reference_hover}, {window_s}, {min_measurements})")
        self.reference_hover, self.window_s, self.min_measurements = reference_hover, window_s, min_measurements
        self.feed = feed
        self._m: collections.deque[tuple[float, float, float]] = collections.deque()

    def command(self, t_s: float, thrust_z: float) -> None:
        """A thrust command was sent at ``t_s`` (its vertical part, normalised) to the feed."""
        if self.feed is not None:
            self.feed.command(t_s, thrust_z)

    def state(self, t_s: float, v_up_m_s: float) -> None:
        """A velocity estimate (up, m/s) at ``t_s`` to the feed; a finished window is kept."""
        m = self.feed.state(t_s, v_up_m_s) if self.feed is not None else None
        if m is not None:
            self.add(t_s, m[0], m[1])

    def add(self, t_s: float, thrust_z: float, accel_up_m_s2: float) -> None:
        """One measurement at ``t_s`` (non-finite ones and near-zero thrust are not kept)."""
        if math.isfinite(thrust_z) and math.isfinite(accel_up_m_s2) and thrust_z > 0.05:
            self._m.append((t_s, thrust_z, accel_up_m_s2))

    def ratio(self, now_s: float) -> float:
        """The needed hover thrust over ``reference_hover`` at ``now_s`` (NaN: too few measurements)."""
        while self._m and self._m[0][0] <= now_s - self.window_s:
            self._m.popleft()
        if len(self._m) < self.min_measurements:
            return math.nan
        u = sum(m[1] for m in self._m)
        lift = sum(m[2] + GRAVITY_M_S2 for m in self._m)
        return math.inf if lift <= 1e-6 else GRAVITY_M_S2 * u / lift / self.reference_hover

    def reset(self) -> None:
        """Forget the measurements and the feed's window (the flight stopped commanding)."""
        self._m.clear()
        if self.feed is not None:
            self.feed.reset()


class OnlineHoverThrust:
    """The estimate and its feed as a flight uses them: :meth:`command` for each thrust command
    sent, :meth:`state` for each velocity estimate, which returns the new hover thrust when a
    window's measurement was fused (None otherwise)."""

    def __init__(self, estimator: HoverThrustEstimator, feed: HoverFeed) -> None:
        self.estimator, self.feed = estimator, feed
        self._t_s: float | None = None  # the last measurement's time

    def command(self, t_s: float, thrust_z: float) -> None:
        self.feed.command(t_s, thrust_z)

    def state(self, t_s: float, v_up_m_s: float) -> float | None:
        m = self.feed.state(t_s, v_up_m_s)
        if m is None:
            return None
        self.estimator.predict(0.0 if self._t_s is None else t_s - self._t_s)
        self._t_s = t_s
        return self.estimator.hover if self.estimator.update(*m) else None
