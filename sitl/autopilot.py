"""A PX4-like autopilot on the simulated plant, shared by the in-process mock drone and the
MAVLink mock autopilot (``rnav mock-px4``).

What it reproduces of PX4 (the parts rnav depends on; see ../shared/METHOD.md):
- modes HOLD (position hold), TAKEOFF (climb, then HOLD), LAND (descend, disarm on the
  ground), OFFBOARD, and what a pilot can switch to (POSITION);
- offboard accepts body rates + thrust, attitude + thrust, position, and motor commands;
  switching to OFFBOARD is refused unless a setpoint is fresh (PX4 accepts right after the
  first one); when they stop for longer than ``offboard_loss_timeout_s`` (COM_OF_LOSS_T) it
  takes ``offboard_loss_action``: HOLD then LAND after ``failsafe_hold_s`` (the default), or
  as PX4 without RC (NAV_RCL_ACT 2): RETURN (climb to ``rtl_alt_m``, fly home, LAND);
- normalised thrust maps linearly to motor thrust (``thrust * 4 * T_max``, hover at
  ``m g / (4 T_max)``), or through a hover thrust of its own (``hover_thrust_norm``: SIH's
  0.5, full thrust then ``m g / hover``), which it reports as MPC_THR_HOVER;
- LAND disarms ``auto_disarm_s`` after touchdown (PX4's landing detection takes seconds);
  after that disarm the mode goes to HOLD, or back to the one before the landing
  (``mode_after_disarm: previous``: PX4 went back to OFFBOARD, disarmed);
- cascaded position (50 Hz) -> attitude (250 Hz) -> body-rate (physics rate) control.
Every mode change is logged in :attr:`SimAutopilot.events`.
"""

from __future__ import annotations

import collections
import enum
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.core.control.quad_model import GRAVITY_M_S2
from app.core.geometry import quat_mul, quat_to_euler, rot_to_quat
from app.core.types import FlightMode, FloatArray, VehicleState
from sitl.physics import MODE_MOTORS, MODE_RATES, Plant


class CommandResult(enum.Enum):
    """MAV_RESULT-like outcome of a command."""

    ACCEPTED = "accepted"
    TEMPORARILY_REJECTED = "temporarily_rejected"
    DENIED = "denied"
    UNSUPPORTED = "unsupported"
    FAILED = "failed"


@dataclass
class AutopilotConfig:
    offboard_loss_timeout_s: float = 1.0
    #: from an offboard setpoint's arrival to the rate controller acting on it, s (PX4 SIH:
    #: 40-45 ms of dead time before its body rates respond; the loss timeout counts arrivals)
    setpoint_delay_s: float = 0.0
    failsafe_hold_s: float = 2.0
    offboard_stream_min_s: float = 0.0
    offboard_loss_action: str = "hold_land"  # hold_land | hold | land | rtl
    rtl_alt_m: float = 5.0
    rtl_speed_m_s: float = 5.0
    hover_thrust_norm: float | None = None  # None: m g / (4 T_max)
    #: the motors' true thrust per offboard command / the nominal (what MPC_THR_HOVER implies),
    #: and its fall per minute armed (battery sag); the autopilot's own modes compensate (PX4's
    #: hover-thrust estimator), offboard thrust commands do not
    thrust_scale: float = 1.0
    battery_sag_per_min: float = 0.0
    mode_after_disarm: str = "hold"  # hold | previous
    takeoff_speed_m_s: float = 1.5
    #: PX4's NAV_MC_ALT_RAD: a take-off is complete this far below its altitude; PX4 then
    #: holds at the altitude it has (HOLD from the current position), it climbs no further
    takeoff_alt_acceptance_m: float = 0.8
    takeoff_slow_1_s: float = 0.6  # climb speed per metre still to climb (capped at takeoff_speed_m_s)
    land_speed_m_s: float = 0.7
    tilt_max_deg: float = 35.0
    pos_gain_1_s: float = 1.2
    vel_gain_1_s: float = 3.0
    att_gain_1_s: tuple[float, float, float] = (6.5, 6.5, 2.8)
    auto_disarm_s: float = 1.0
    outer_period_s: float = 0.004
    position_period_s: float = 0.02


@dataclass
class Event:
    """One entry of the autopilot's log: ``kind`` mode / param / armed / disarmed /
    offboard_rejected / failsafe; ``mode``: the new flight mode of a ``mode`` entry."""

    t_s: float
    kind: str
    detail: str = ""
    mode: str | None = None


@dataclass
class _Offboard:
    kind: str = "none"  # rates | attitude | position | motors
    rates: FloatArray = field(default_factory=lambda: np.zeros(3))
    thrust_norm: float = 0.0
    q_wxyz: FloatArray = field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    position: FloatArray = field(default_factory=lambda: np.zeros(3))
    yaw_rad: float = 0.0
    motors_norm: FloatArray = field(default_factory=lambda: np.zeros(4))
    last_t: float = -math.inf
    stream_start_t: float = -math.inf
    count: int = 0
    released: bool = False  # a setpoint of this stream has reached the controllers (after the delay)


class SimAutopilot:
    """A PX4-like autopilot driving :class:`~sitl.physics.Plant`.

    All methods take the current simulated time ``t_s`` and first advance the plant to it,
    so commands and setpoints take effect in time order.
    """

    def __init__(self, plant: Plant, cfg: AutopilotConfig | None = None, t0_s: float = 0.0) -> None:
        self.plant = plant
        self.cfg = cfg or AutopilotConfig()
        self.t_s = t0_s
        self.plant.t_s = t0_s
        self.mode = FlightMode.HOLD
        self.armed = False
        self._armed_t = 0.0
        self.events: list[Event] = []
        self.off = _Offboard()
        self._hold_pos = plant.x[0:3].copy()
        self._hold_yaw = 0.0
        self._target = plant.x[0:3].copy()
        self._takeoff_alt = 2.5
        self._failsafe_t: float | None = None
        self._ground_since: float | None = None
        self._next_pos_t = t0_s
        self._q_sp = np.array([1.0, 0.0, 0.0, 0.0])
        self._thrust_sp_N = 0.0
        self.setpoints_received = 0
        self._home = plant.x[0:3].copy()
        self._rtl_z = 0.0
        self._mode_before_land = FlightMode.HOLD
        # Offboard setpoints that arrived but act only after cfg.setpoint_delay_s: (t, field, value)
        self._pending: collections.deque[tuple[float, tuple[tuple[str, Any], ...]]] = collections.deque()

    # ------------------------------------------------------------------ parameters
    def param(self, name: str) -> float | None:
        """A PX4 parameter this autopilot models (None: not one of them)."""
        if name == "COM_OF_LOSS_T":
            return self.cfg.offboard_loss_timeout_s
        if name == "MPC_THR_HOVER":
            return self.hover_thrust_norm
        if name == "NAV_MC_ALT_RAD":
            return self.cfg.takeoff_alt_acceptance_m
        return None

    def set_param(self, name: str, value: float) -> bool:
        """Set a writable parameter within PX4's range (COM_OF_LOSS_T: 0-60 s, NAV_MC_ALT_RAD:
        0.05-200 m); False if refused."""
        if not math.isfinite(value):
            return False
        if name == "COM_OF_LOSS_T" and 0.0 <= value <= 60.0:
            self.cfg.offboard_loss_timeout_s = float(value)
        elif name == "NAV_MC_ALT_RAD" and 0.05 <= value <= 200.0:
            self.cfg.takeoff_alt_acceptance_m = float(value)
        else:
            return False
        self.events.append(Event(self.t_s, "param", f"{name}={value:g}"))
        return True

    # ------------------------------------------------------------------ state
    @property
    def hover_thrust_norm(self) -> float:
        if self.cfg.hover_thrust_norm is not None:
            return self.cfg.hover_thrust_norm
        p = self.plant.params
        return p.mass_kg * GRAVITY_M_S2 / (4.0 * p.motor_thrust_max_N)

    @property
    def thrust_scale(self) -> float:
        """The offboard thrust's true scale now (:attr:`AutopilotConfig.thrust_scale`, less the sag)."""
        minutes = (self.t_s - self._armed_t) / 60.0 if self.armed else 0.0
        return self.cfg.thrust_scale * max(1.0 - self.cfg.battery_sag_per_min * minutes, 0.5)

    def _thrust_N(self, thrust_norm: float) -> float:
        """Collective thrust (N) for a normalised offboard thrust: linear through the hover point,
        times the true thrust scale."""
        t_max = 4.0 * self.plant.params.motor_thrust_max_N
        if self.cfg.hover_thrust_norm is None:
            return min(thrust_norm * t_max * self.thrust_scale, t_max)
        return min(thrust_norm / self.cfg.hover_thrust_norm * self._weight * self.thrust_scale, t_max)

    def state(self) -> VehicleState:
        return VehicleState.from_vector(self.t_s, self.plant.x)

    @property
    def in_air(self) -> bool:
        return self.armed and not (self.plant.on_ground and self._thrust_sp_N < 0.9 * self._weight)

    @property
    def _weight(self) -> float:
        return self.plant.params.mass_kg * GRAVITY_M_S2

    def _set_mode(self, mode: FlightMode, why: str = "") -> None:
        if mode != self.mode:
            self.events.append(Event(self.t_s, "mode", f"{self.mode.value}->{mode.value} {why}".strip(), mode.value))
            if mode == FlightMode.HOLD:
                self._hold_pos = self.plant.x[0:3].copy()
                self._hold_yaw = quat_to_euler(self.plant.x[6:10])[2]
            self.mode = mode

    # ------------------------------------------------------------------ commands
    def start_clock(self, t_s: float) -> None:
        """Move the time origin to ``t_s`` if nothing has run yet (no integration of the gap)."""
        if self.t_s == 0.0 and not self.events and t_s > 0.0:
            self.t_s = self.plant.t_s = t_s
            self._next_pos_t = t_s

    def arm(self, t_s: float) -> CommandResult:
        self.advance_to(t_s)
        if self.armed:
            return CommandResult.ACCEPTED
        if not self.plant.on_ground:
            return CommandResult.DENIED
        self.armed = True
        self.plant.armed = True
        self._armed_t = t_s
        self._home = self.plant.x[0:3].copy()
        self._ground_since = None
        self._set_mode(FlightMode.HOLD)
        self.events.append(Event(t_s, "armed"))
        return CommandResult.ACCEPTED

    def disarm(self, t_s: float, force: bool = False) -> CommandResult:
        self.advance_to(t_s)
        if not self.armed:
            return CommandResult.ACCEPTED
        if self.in_air and not force:
            return CommandResult.DENIED
        self._disarm("commanded")
        return CommandResult.ACCEPTED

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.plant.armed = False
        self.plant.mode = MODE_RATES
        self._thrust_sp_N = 0.0
        self.events.append(Event(self.t_s, "disarmed", why))

    def takeoff(self, t_s: float, altitude_m: float) -> CommandResult:
        self.advance_to(t_s)
        if not self.armed:
            return CommandResult.DENIED
        self._takeoff_alt = altitude_m
        self._target = self.plant.x[0:3].copy()
        self._hold_yaw = quat_to_euler(self.plant.x[6:10])[2]
        self._set_mode(FlightMode.TAKEOFF)
        return CommandResult.ACCEPTED

    def land(self, t_s: float) -> CommandResult:
        self.advance_to(t_s)
        if not self.armed:
            return CommandResult.DENIED
        self._target = self.plant.x[0:3].copy()
        self._hold_yaw = quat_to_euler(self.plant.x[6:10])[2]
        if self.mode not in (FlightMode.LAND, FlightMode.RETURN):
            self._mode_before_land = self.mode
        self._set_mode(FlightMode.LAND)
        return CommandResult.ACCEPTED

    def return_home(self, t_s: float) -> CommandResult:
        """RETURN (PX4's RTL): climb to ``rtl_alt_m`` (or stay higher), fly home, land."""
        self.advance_to(t_s)
        if not self.armed:
            return CommandResult.DENIED
        self._target = self.plant.x[0:3].copy()
        self._rtl_z = min(float(self.plant.x[2]), self._home[2] - self.cfg.rtl_alt_m)
        self._hold_yaw = quat_to_euler(self.plant.x[6:10])[2]
        if self.mode not in (FlightMode.LAND, FlightMode.RETURN):
            self._mode_before_land = self.mode
        self._set_mode(FlightMode.RETURN)
        return CommandResult.ACCEPTED

    def hold(self, t_s: float) -> CommandResult:
        self.advance_to(t_s)
        self._set_mode(FlightMode.HOLD, "commanded")
        return CommandResult.ACCEPTED

    def set_offboard(self, t_s: float) -> CommandResult:
        """Request OFFBOARD: refused unless setpoints are streaming (as PX4)."""
        self.advance_to(t_s)
        o = self.off
        fresh = t_s - o.last_t < 0.5 * self.cfg.offboard_loss_timeout_s
        streamed = t_s - o.stream_start_t >= self.cfg.offboard_stream_min_s
        if not (fresh and streamed) or o.kind == "none":
            self.events.append(Event(t_s, "offboard_rejected", "no setpoint stream"))
            return CommandResult.TEMPORARILY_REJECTED
        if not self.armed:
            return CommandResult.DENIED
        self._failsafe_t = None
        self._set_mode(FlightMode.OFFBOARD)
        return CommandResult.ACCEPTED

    def pilot_switch(self, t_s: float, mode: FlightMode = FlightMode.POSITION) -> None:
        """A pilot (RC) takes over: the mode changes under rnav's feet."""
        self.advance_to(t_s)
        self._set_mode(mode, "pilot")
        if mode == FlightMode.POSITION:
            self._hold_pos = self.plant.x[0:3].copy()

    # ------------------------------------------------------------------ offboard setpoints
    def _note_setpoint(self, t_s: float, kind: str) -> None:
        o = self.off
        if t_s - o.last_t > 0.5 * self.cfg.offboard_loss_timeout_s or kind != o.kind:
            o.stream_start_t = t_s
            o.released = self.cfg.setpoint_delay_s <= 0.0
        o.kind = kind
        o.last_t = t_s
        o.count += 1
        self.setpoints_received += 1

    def _apply(self, t_s: float, values: tuple[tuple[str, Any], ...]) -> None:
        """Set offboard setpoint fields now, or queue them for ``cfg.setpoint_delay_s``."""
        if self.cfg.setpoint_delay_s <= 0.0:
            for name, v in values:
                setattr(self.off, name, v)
        else:
            self._pending.append((t_s + self.cfg.setpoint_delay_s, values))

    def _release_pending(self) -> None:
        while self._pending and self._pending[0][0] <= self.t_s + 1e-9:
            for name, v in self._pending.popleft()[1]:
                setattr(self.off, name, v)
            self.off.released = True

    def set_rates(self, t_s: float, rates_rad_s: FloatArray, thrust_norm: float) -> None:
        self.advance_to(t_s)
        self._note_setpoint(t_s, "rates")
        rates = np.clip(np.nan_to_num(np.asarray(rates_rad_s, float)), -20.0, 20.0)
        self._apply(t_s, (("rates", rates), ("thrust_norm", float(np.clip(np.nan_to_num(thrust_norm), 0.0, 1.0)))))

    def set_attitude(self, t_s: float, q_wxyz: FloatArray, thrust_norm: float) -> None:
        self.advance_to(t_s)
        q = np.nan_to_num(np.asarray(q_wxyz, float))
        n = float(np.linalg.norm(q))
        self._note_setpoint(t_s, "attitude")
        q = q / n if n > 1e-6 else np.array([1.0, 0, 0, 0])
        self._apply(t_s, (("q_wxyz", q), ("thrust_norm", float(np.clip(np.nan_to_num(thrust_norm), 0.0, 1.0)))))

    def set_position(self, t_s: float, p_ned_m: FloatArray, yaw_rad: float) -> None:
        self.advance_to(t_s)
        self._note_setpoint(t_s, "position")
        self.off.position = np.clip(np.nan_to_num(np.asarray(p_ned_m, float)), -1e4, 1e4)
        self.off.yaw_rad = float(np.nan_to_num(yaw_rad))

    def set_motors(self, t_s: float, motors_norm: FloatArray) -> None:
        self.advance_to(t_s)
        self._note_setpoint(t_s, "motors")
        self._apply(t_s, (("motors_norm", np.clip(np.nan_to_num(np.asarray(motors_norm, float)), 0.0, 1.0)),))

    # ------------------------------------------------------------------ simulation
    def advance_to(self, t_s: float) -> None:
        """Run the controllers and the plant up to ``t_s``."""
        period = self.cfg.outer_period_s
        while self.t_s + 1e-9 < t_s:
            dt = min(period, t_s - self.t_s)
            if dt < self.plant.dt_s * 0.5:
                break
            self._control_step()
            self.plant.advance(dt)
            self.t_s = self.plant.t_s

    def _control_step(self) -> None:
        t = self.t_s
        cfg = self.cfg
        x = self.plant.x
        self._release_pending()
        if not self.armed:
            return
        if self.mode == FlightMode.OFFBOARD and t - self.off.last_t > cfg.offboard_loss_timeout_s:
            self.events.append(Event(t, "failsafe", "offboard setpoints lost"))
            if cfg.offboard_loss_action == "rtl":
                self.return_home(t)
            elif cfg.offboard_loss_action == "land":
                self.land(t)
            else:
                self._set_mode(FlightMode.HOLD, "offboard loss")
                self._failsafe_t = t if cfg.offboard_loss_action == "hold_land" else None
        if self._failsafe_t is not None and self.mode == FlightMode.HOLD and t - self._failsafe_t > cfg.failsafe_hold_s:
            self._failsafe_t = None
            self.land(t)
        on_ground = self.plant.on_ground
        if self.mode == FlightMode.LAND and on_ground:
            self._ground_since = t if self._ground_since is None else self._ground_since
            if t - self._ground_since > cfg.auto_disarm_s:
                self._disarm("landed")
                after = self._mode_before_land if cfg.mode_after_disarm == "previous" else FlightMode.HOLD
                if after == FlightMode.TAKEOFF:  # PX4 after a landing from its take-off: hold
                    after = FlightMode.HOLD
                self._set_mode(after, "landed")
                return
        else:
            self._ground_since = None

        # Until the stream's first setpoint has come through the delay, the controllers go on
        # with what they had (a delay line in the setpoint path), holding position.
        offboard = self.mode == FlightMode.OFFBOARD and self.off.released
        if offboard and self.off.kind == "rates":
            self.plant.mode = MODE_RATES
            self.plant.rate_sp[:] = self.off.rates
            self._thrust_sp_N = self._thrust_N(self.off.thrust_norm)
            self.plant.thrust_sp_N = self._thrust_sp_N
            return
        if offboard and self.off.kind == "motors":
            self.plant.mode = MODE_MOTORS
            self.plant.motor_cmd_N[:] = self.off.motors_norm * self.plant.params.motor_thrust_max_N * self.thrust_scale
            self._thrust_sp_N = float(self.plant.motor_cmd_N.sum())
            return
        if offboard and self.off.kind == "attitude":
            self._q_sp = self.off.q_wxyz
            self._thrust_sp_N = self._thrust_N(self.off.thrust_norm)
        elif t + 1e-9 >= self._next_pos_t:
            self._next_pos_t = t + cfg.position_period_s
            self._position_control(x)
        self._attitude_control(x)

    def _position_control(self, x: FloatArray) -> None:
        cfg = self.cfg
        dt = cfg.position_period_s
        yaw = self._hold_yaw
        vel_ff = np.zeros(3)
        if self.mode == FlightMode.TAKEOFF:
            goal = -self._takeoff_alt
            # The climb slows towards the altitude, as PX4's take-off trajectory does (SIH:
            # about 0.4 m/s when it is called complete, 0.8 m short), so HOLD barely overshoots.
            v_up = float(np.clip(cfg.takeoff_slow_1_s * (self._target[2] - goal), 0.3, cfg.takeoff_speed_m_s))
            self._target[2] = max(self._target[2] - v_up * dt, goal)
            if self._target[2] > goal:
                vel_ff[2] = -v_up
            target = self._target
            if x[2] - goal < cfg.takeoff_alt_acceptance_m:
                # PX4: complete within NAV_MC_ALT_RAD below the altitude; HOLD then loiters at
                # the current position (braked horizontally only), not at the asked altitude
                self._set_mode(FlightMode.HOLD, "takeoff complete")
                self._hold_pos = np.array([target[0], target[1], x[2]])
        elif self.mode == FlightMode.LAND:
            self._target[2] = min(self._target[2] + cfg.land_speed_m_s * dt, 0.5)
            vel_ff[2] = cfg.land_speed_m_s
            target = self._target
        elif self.mode == FlightMode.RETURN:
            target = self._target
            if target[2] > self._rtl_z + 1e-3:  # climb first
                target[2] = max(target[2] - cfg.takeoff_speed_m_s * dt, self._rtl_z)
                vel_ff[2] = -cfg.takeoff_speed_m_s
            else:  # then home, at the return altitude
                d = self._home[0:2] - target[0:2]
                n = float(np.linalg.norm(d))
                step = cfg.rtl_speed_m_s * dt
                target[0:2] = self._home[0:2] if n <= step else target[0:2] + d / n * step
                if n <= step and float(np.linalg.norm(self._home[0:2] - x[0:2])) < 0.5:
                    self.land(self.t_s)
        elif self.mode == FlightMode.OFFBOARD and self.off.kind == "position":
            target, yaw = self.off.position, self.off.yaw_rad
        else:  # HOLD, POSITION and anything else: hold where we were
            target = self._hold_pos
        acc = cfg.pos_gain_1_s * cfg.vel_gain_1_s * (target - x[0:3]) + cfg.vel_gain_1_s * (vel_ff - x[3:6])
        acc_h = np.hypot(acc[0], acc[1])
        max_h = GRAVITY_M_S2 * math.tan(math.radians(cfg.tilt_max_deg))
        if acc_h > max_h:
            acc[0:2] *= max_h / acc_h
        acc[2] = float(np.clip(acc[2], -6.0, 4.0))
        f = self.plant.params.mass_kg * (acc - np.array([0.0, 0.0, GRAVITY_M_S2]))
        T = float(np.linalg.norm(f))
        z_b = -f / max(T, 1e-6)
        x_c = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        y_b = np.cross(z_b, x_c)
        y_b /= np.linalg.norm(y_b)
        x_b = np.cross(y_b, z_b)
        self._q_sp = rot_to_quat(np.column_stack([x_b, y_b, z_b]))
        self._thrust_sp_N = T * float(z_b @ _body_z(x[6:10]))  # project on the current body axis

    def _attitude_control(self, x: FloatArray) -> None:
        q = x[6:10]
        q_inv = np.array([q[0], -q[1], -q[2], -q[3]])
        qe = quat_mul(q_inv, self._q_sp)
        if qe[0] < 0:
            qe = -qe
        rates = 2.0 * np.asarray(self.cfg.att_gain_1_s) * qe[1:4]
        self.plant.mode = MODE_RATES
        self.plant.rate_sp[:] = np.clip(rates, -6.0, 6.0)
        self.plant.thrust_sp_N = float(np.clip(self._thrust_sp_N, 0.0, 4.0 * self.plant.params.motor_thrust_max_N))


def _body_z(q: FloatArray) -> FloatArray:
    w, x, y, z = q
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
