"""A mock PX4 autopilot speaking MAVLink 2 over UDP (``rnav mock-px4``).

It runs the simulator's plant and PX4-like autopilot (:mod:`sitl.autopilot`) in wall-clock
time and talks to an offboard computer the way PX4 SITL does: it sends to
``127.0.0.1:14540`` (any MAVSDK client listening on ``udpin://0.0.0.0:14540`` finds it) and
answers on the same socket. What it implements of PX4's MAVLink interface:

- sends HEARTBEAT (1 Hz, quadrotor, PX4, armed flag, PX4 custom modes), ATTITUDE_QUATERNION,
  ATTITUDE, LOCAL_POSITION_NED, ODOMETRY (100 Hz by default; MAV_CMD_SET_MESSAGE_INTERVAL is
  honoured), GLOBAL_POSITION_INT, HOME_POSITION, EXTENDED_SYS_STATE, SYS_STATUS and
  BATTERY_STATUS; AUTOPILOT_VERSION and any of these on MAV_CMD_REQUEST_MESSAGE;
- answers every COMMAND_LONG / COMMAND_INT with a COMMAND_ACK: ARM_DISARM, NAV_TAKEOFF,
  NAV_LAND, DO_SET_MODE (PX4 custom modes: hold, offboard, land, position...),
  SET_MESSAGE_INTERVAL, REQUEST_MESSAGE are accepted (or refused with the reason PX4
  would give); anything else is MAV_RESULT_UNSUPPORTED;
- serves PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET for a few parameters
  (MIS_TAKEOFF_ALT, COM_OF_LOSS_T, MPC_THR_HOVER, ...);
- applies SET_ATTITUDE_TARGET (body rates + thrust, or attitude + thrust),
  SET_POSITION_TARGET_LOCAL_NED (position) and SET_ACTUATOR_CONTROL_TARGET (controls 0..3 as
  normalised motor commands, which real PX4 >= 1.14 ignores: ``--px4-actuator-control
  ignore`` reproduces that);
- accepts offboard right after the first setpoint, and on offboard loss (no setpoint for
  COM_OF_LOSS_T) does what NAV_RCL_ACT says, as PX4 without RC does (2, the default:
  RETURN: climb to 5 m, fly home, land).

What else it does as PX4 SITL + SIH did (../shared/METHOD.md, measured in tests/px4/):
- hover thrust 0.5 of its own (SIH's MPC_THR_HOVER; full thrust is then twice the weight);
- a height estimate that is not the truth: LOCAL_POSITION_NED, ODOMETRY and
  GLOBAL_POSITION_INT report the height offset by ``height_offset_m`` (0.55 m up, the baro
  offset seen in SIH) plus a random walk and white noise; its own controllers and the truth
  log use the truth;
- landing detection that takes seconds (``land_detect_s``, 4 s) before the disarm;
- body rates that follow the setpoint as late as SIH's (``sim.setpoint_delay_s`` 35 ms of
  dead time, then ``sim.rate_bandwidth_1_s`` 25 1/s roll and pitch; the in-process plant's too);
- after that disarm the mode goes back to the one before the landing (PX4: OFFBOARD, disarmed).

Malformed or out-of-range input is counted and ignored, never fatal. The ground truth
(collisions, clearance, the setpoints received, the mode changes) goes to ``--truth-log``
(JSON, rewritten atomically every second and on exit), which ``rnav sim --autopilot
mavlink`` and the tests read.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import signal
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink import mavutil

from app.core.geometry import quat_to_euler
from app.core.types import FlightMode
from sitl.autopilot import CommandResult
from sitl.settings import SimSpec
from sitl.sim import Simulation
from sitl.world import World

log = logging.getLogger(__name__)
mav = mavutil.mavlink

# PX4 custom modes (pymavlink's px4_map: base mode, main mode, sub mode); main mode in bits
# 16-23 of custom_mode, sub mode in bits 24-31.
MODE_TO_PX4: dict[FlightMode, tuple[int, int]] = {
    mode: mavutil.px4_map[name][1:]
    for mode, name in (
        (FlightMode.MANUAL, "MANUAL"),
        (FlightMode.ALTITUDE, "ALTCTL"),
        (FlightMode.POSITION, "POSCTL"),
        (FlightMode.HOLD, "LOITER"),
        (FlightMode.TAKEOFF, "TAKEOFF"),
        (FlightMode.LAND, "LAND"),
        (FlightMode.RETURN, "RTL"),
        (FlightMode.OFFBOARD, "OFFBOARD"),
        (FlightMode.STABILIZED, "STABILIZED"),
    )
}
MAV_RESULT = {
    CommandResult.ACCEPTED: mav.MAV_RESULT_ACCEPTED,
    CommandResult.TEMPORARILY_REJECTED: mav.MAV_RESULT_TEMPORARILY_REJECTED,
    CommandResult.DENIED: mav.MAV_RESULT_DENIED,
    CommandResult.UNSUPPORTED: mav.MAV_RESULT_UNSUPPORTED,
    CommandResult.FAILED: mav.MAV_RESULT_FAILED,
}
#: Body-rate loop bandwidth (roll, pitch, yaw), 1/s, and setpoint dead time, s, that make the
#: simulated autopilot's step response as late as PX4 SIH's: its true rates followed its own
#: rates setpoints 40-45 ms late, then with a time constant of 50-60 ms (tests/px4 measures it).
SIH_RATE_BANDWIDTH_1_S = (25.0, 25.0, 8.0)
SIH_SETPOINT_DELAY_S = 0.035
#: PX4's NAV_RCL_ACT (the offboard-loss action without RC, as PX4 main applies it) -> the model's.
RCL_ACTION = {1: "hold", 2: "rtl", 3: "land"}

# A take-off point for the geodetic messages (the local frame is what matters here).
HOME_LAT, HOME_LON, HOME_ALT_M = 47.397742, 8.545594, 488.0


#: Spherical earth for NED -> lat/lon around the home point, m.
EARTH_RADIUS_M = 6_371_000.0


def _lla(x: np.ndarray) -> tuple[int, int, int]:
    """(lat degE7, lon degE7, alt mm AMSL) of the NED position ``x[0:3]`` (m from home)."""
    lat = HOME_LAT + math.degrees(x[0] / EARTH_RADIUS_M)
    lon = HOME_LON + math.degrees(x[1] / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT))))
    return round(float(lat) * 1e7), round(float(lon) * 1e7), round((HOME_ALT_M - float(x[2])) * 1e3)


def custom_mode(mode: FlightMode) -> int:
    main, sub = MODE_TO_PX4.get(mode, (4, 3))
    return (main << 16) | (sub << 24)


def mode_from_custom(main: int, sub: int) -> FlightMode | None:
    for m, (mm, ss) in MODE_TO_PX4.items():
        if mm == main and (ss == sub or (main != 4 and ss == 0)):
            return m
    return None


#: Parameters the autopilot model itself runs on (read from and written to it, not stored here).
AUTOPILOT_PARAMS = ("COM_OF_LOSS_T", "MPC_THR_HOVER", "NAV_MC_ALT_RAD")


@dataclass
class TruthLog:
    """What the mock saw, for tests and flight summaries."""

    world: str
    started_unix_s: float
    collided: bool = False
    first_collision_t_s: float | None = None
    min_clearance_m: float = math.inf
    ground_impact_m_s: float = 0.0
    setpoint_t_s: list[float] = field(default_factory=list)
    setpoint_kinds: dict[str, int] = field(default_factory=dict)
    modes: list[tuple[float, str]] = field(default_factory=list)
    commands: list[tuple[float, int, int]] = field(default_factory=list)
    malformed: int = 0
    trajectory: list[list[float]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> str:
        d = dict(self.__dict__)
        d["min_clearance_m"] = None if not math.isfinite(self.min_clearance_m) else self.min_clearance_m
        return json.dumps(d)


class MockPx4:
    """The MAVLink side around a :class:`sitl.sim.Simulation`.

    Parameters
    ----------
    spec, world, seed : the simulation (``Settings.sim_spec()``).
    target : where to send, ``host:port`` (PX4 SITL's onboard link: 127.0.0.1:14540).
    listen_port : local UDP port (PX4 SITL uses 14580); 0 = any.
    actuator_control : "apply" or "ignore" SET_ACTUATOR_CONTROL_TARGET (PX4 >= 1.14 ignores it).
    truth_log : where the ground truth is written.
    """

    def __init__(
        self,
        spec: SimSpec,
        world: World,
        seed: int = 0,
        target: str = "127.0.0.1:14540",
        listen_port: int = 14580,
        actuator_control: str = "apply",
        truth_log: Path | None = None,
        sysid: int = 1,
        hover_thrust: float | None = 0.5,
        height_offset_m: float = 0.55,
        height_walk_m_sqrt_s: float = 0.01,
        height_noise_m: float = 0.02,
        land_detect_s: float = 4.0,
        rate_bandwidth_1_s: tuple[float, float, float] | None = None,
    ) -> None:
        os.environ.setdefault("MAVLINK20", "1")  # read when the connection picks its dialect
        self.mavutil = mavutil
        self.sim = Simulation(spec, world, seed)
        self.ap = self.sim.autopilot
        cfg = self.ap.cfg
        cfg.hover_thrust_norm = hover_thrust
        cfg.auto_disarm_s = land_detect_s
        cfg.mode_after_disarm = "previous"
        cfg.offboard_loss_action = RCL_ACTION[2]
        # PX4 SIH's body rates followed the offboard setpoints 84-96 ms late (best-lag fit
        # over a forest flight). The settings' defaults (sim.setpoint_delay_s,
        # sim.rate_bandwidth_1_s) are that already; an override of the bandwidth wins.
        if rate_bandwidth_1_s is not None:
            self.sim.plant.k_rate = np.asarray(rate_bandwidth_1_s, dtype=float)
        self._rng = np.random.default_rng(seed + 1_000_003)
        self._height_offset_m = height_offset_m
        self._height_walk = (height_walk_m_sqrt_s, 0.0, 0.0)  # (sigma, value m, last t s)
        self._home_down_m = 0.0  # the estimate's down where it last armed: PX4's home (relative_alt)
        self._height_noise_m = height_noise_m
        host, port = target.rsplit(":", 1)
        self.conn = mavutil.mavlink_connection(
            f"udpout:{host}:{port}", source_system=sysid, source_component=1, dialect="common", input=False
        )
        if listen_port >= 0:  # 0: an ephemeral port, bound now so that it is known
            try:
                self.conn.port.bind(("0.0.0.0", listen_port))
            except OSError as e:
                log.warning("could not bind UDP %d (%s); using an ephemeral port", listen_port, e)
        self.mav = self.conn.mav
        self.actuator_control = actuator_control
        self.truth_log = truth_log
        self.truth = TruthLog(world.name, time.time())
        self.t0 = time.monotonic()
        self.params: dict[str, float] = {
            "MIS_TAKEOFF_ALT": 2.5,
            "COM_OF_LOSS_T": math.nan,  # AUTOPILOT_PARAMS: the value lives in the autopilot model
            "MPC_THR_HOVER": math.nan,  # AUTOPILOT_PARAMS
            "NAV_MC_ALT_RAD": math.nan,  # AUTOPILOT_PARAMS
            "NAV_RCL_ACT": 2.0,
            "COM_RCL_EXCEPT": 4.0,
            "COM_OBL_RC_ACT": 0.0,
            "NAV_DLL_ACT": 0.0,
        }
        self.intervals_s: dict[int, float] = {
            0: 1.0,  # HEARTBEAT
            31: 0.01,  # ATTITUDE_QUATERNION
            30: 0.02,  # ATTITUDE
            32: 0.01,  # LOCAL_POSITION_NED
            331: 0.01,  # ODOMETRY
            33: 0.1,  # GLOBAL_POSITION_INT
            242: 1.0,  # HOME_POSITION
            245: 0.2,  # EXTENDED_SYS_STATE
            1: 0.5,  # SYS_STATUS
            147: 1.0,  # BATTERY_STATUS
            115: 0.0,  # HIL_STATE_QUATERNION (the truth): off until asked for, as PX4 SITL
        }
        self._next_send = dict.fromkeys(self.intervals_s, 0.0)
        self._last_mode = self.ap.mode
        self._running = True
        self._last_truth_write = 0.0

    # ------------------------------------------------------------------ helpers
    def now(self) -> float:
        return time.monotonic() - self.t0

    def _boot_ms(self) -> int:
        return int(self.now() * 1e3) & 0xFFFFFFFF

    def _landed_state(self) -> int:
        if not self.ap.armed or (self.sim.plant.on_ground and self.ap.mode != FlightMode.TAKEOFF):
            return 1  # MAV_LANDED_STATE_ON_GROUND
        if self.ap.mode == FlightMode.TAKEOFF:
            return 3
        if self.ap.mode == FlightMode.LAND:
            return 4
        return 2

    # ------------------------------------------------------------------ sending
    def estimate(self) -> np.ndarray:
        """The state as this autopilot reports it (13,): the simulation's estimate (``sim.estimate``,
        the truth when ideal) with PX4's height error (offset + random walk + white noise, NED down, m)."""
        now = self.now()
        x = self.sim.estimator.estimate(now, self.sim.plant.x.copy())
        sigma, walk, t_last = self._height_walk
        walk += sigma * math.sqrt(max(now - t_last, 0.0)) * float(self._rng.standard_normal())
        self._height_walk = (sigma, walk, now)
        x[2] += -self._height_offset_m + walk + self._height_noise_m * float(self._rng.standard_normal())
        return x

    def send(self, msg_id: int) -> None:
        x = self.estimate() if msg_id in (32, 331, 33) else self.sim.plant.x
        t_ms = self._boot_ms()
        m = self.mav
        if msg_id == 0:
            base = 1 | (128 if self.ap.armed else 0) | 16 | 8  # custom mode, armed, stabilize, guided
            status = 4 if self.ap.armed else 3  # MAV_STATE_ACTIVE / STANDBY
            m.heartbeat_send(2, 12, base, custom_mode(self.ap.mode), status)
        elif msg_id == 31:
            m.attitude_quaternion_send(t_ms, *map(float, x[6:10]), *map(float, x[10:13]), [0.0, 0.0, 0.0, 0.0])
        elif msg_id == 30:
            r, p, y = quat_to_euler(x[6:10])
            m.attitude_send(t_ms, r, p, y, *map(float, x[10:13]))
        elif msg_id == 32:
            m.local_position_ned_send(t_ms, *map(float, x[0:3]), *map(float, x[3:6]))
        elif msg_id == 331:
            nan21 = [float("nan")] * 21
            m.odometry_send(
                int(self.now() * 1e6),
                1,
                2,
                *map(float, x[0:3]),
                [float(v) for v in x[6:10]],
                *map(float, x[3:6]),
                *map(float, x[10:13]),
                nan21,
                nan21,
                0,
                0,
                100,
            )
        elif msg_id == 33:
            lat, lon, alt = _lla(x)
            hdg = int((math.degrees(quat_to_euler(x[6:10])[2]) % 360) * 100)
            rel_mm = int(-(x[2] - self._home_down_m) * 1e3)  # relative_alt: above home (set at arming), as PX4
            vn, ve, vd = (int(v * 100) for v in x[3:6])
            m.global_position_int_send(t_ms, lat, lon, alt, rel_mm, vn, ve, vd, hdg)
        elif msg_id == 242:
            m.home_position_send(
                int(HOME_LAT * 1e7),
                int(HOME_LON * 1e7),
                int(HOME_ALT_M * 1e3),
                0.0,
                0.0,
                0.0,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                int(self.now() * 1e6),
            )
        elif msg_id == 245:
            m.extended_sys_state_send(0, self._landed_state())
        elif msg_id == 1:
            sensors = 0x3FFFFFFF
            m.sys_status_send(sensors, sensors, sensors, 100, 16000, -1, 90, 0, 0, 0, 0, 0, 0)
        elif msg_id == 147:
            m.battery_status_send(0, 1, 1, 2500, [4000, 4000, 4000, 4000] + [65535] * 6, -1, -1, -1, 90)
        elif msg_id == 115:
            lat, lon, alt = _lla(x)
            m.hil_state_quaternion_send(
                int(self.now() * 1e6),
                [float(v) for v in x[6:10]],
                *map(float, x[10:13]),
                lat,
                lon,
                alt,
                *(round(float(v) * 100) for v in x[3:6]),
                0,
                0,
                0,
                0,
                0,
            )
        elif msg_id == 148:
            caps = 0
            for name in (
                "MAVLINK2",
                "SET_ATTITUDE_TARGET",
                "SET_POSITION_TARGET_LOCAL_NED",
                "COMMAND_INT",
                "PARAM_FLOAT",
                "MISSION_INT",
            ):
                caps |= getattr(self.mavutil.mavlink, f"MAV_PROTOCOL_CAPABILITY_{name}", 0)
            m.autopilot_version_send(caps, (1 << 24) | (15 << 16), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1)

    def _send_due(self, now: float) -> None:
        for mid, interval in self.intervals_s.items():
            if interval > 0 and now >= self._next_send[mid]:
                self._next_send[mid] = max(self._next_send[mid] + interval, now)
                self.send(mid)

    # ------------------------------------------------------------------ receiving
    def _ack(self, command: int, result: int, target_sys: int, target_comp: int) -> None:
        self.mav.command_ack_send(command, result, 0, 0, target_sys, target_comp)

    def handle(self, msg: Any) -> None:
        """Apply one received message; bad content is counted and ignored."""
        try:
            self._handle(msg)
        except (ValueError, TypeError, OverflowError, KeyError, AttributeError, IndexError, struct.error) as e:
            self.truth.malformed += 1
            log.debug("ignored malformed %s: %s", msg.get_type(), e)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        now = self.now()
        if kind == "BAD_DATA":
            self.truth.malformed += 1
            return
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg, now)
        elif kind == "SET_ATTITUDE_TARGET":
            self._setpoint(now, "attitude_target")
            rates_only = bool(msg.type_mask & 128)  # ATTITUDE_IGNORE
            thrust = float(msg.thrust)
            if not math.isfinite(thrust):
                raise ValueError("thrust not finite")
            if rates_only:
                self.ap.set_rates(now, np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate]), thrust)
            else:
                self.ap.set_attitude(now, np.array(msg.q, dtype=float), thrust)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(now, "position_target")
            self.ap.set_position(now, np.array([msg.x, msg.y, msg.z]), float(msg.yaw))
        elif kind == "SET_ACTUATOR_CONTROL_TARGET":
            self._setpoint(now, "actuator_control")
            if self.actuator_control == "apply":
                self.ap.set_motors(now, np.array(msg.controls[0:4], dtype=float))
        elif kind == "PARAM_REQUEST_LIST":
            for name in self.params:
                self._send_param(name)
        elif kind == "PARAM_REQUEST_READ":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            name = name.rstrip("\x00")
            if name in self.params:
                self._send_param(name)
        elif kind == "PARAM_SET":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            name = name.rstrip("\x00")
            value = float(msg.param_value)
            ok = name in self.params and math.isfinite(value)
            if ok and name in AUTOPILOT_PARAMS:
                ok = self.ap.set_param(name, value)
            elif ok and name == "NAV_RCL_ACT":
                ok = int(value) in RCL_ACTION
                if ok:
                    self.params[name] = float(int(value))
                    self.ap.cfg.offboard_loss_action = RCL_ACTION[int(value)]
            elif ok:
                self.params[name] = value
            if ok:
                self._send_param(name)

    def _send_param(self, name: str) -> None:
        """PARAM_VALUE for ``name``; the autopilot model's own parameters are read from it."""
        value = self.ap.param(name) if name in AUTOPILOT_PARAMS else self.params[name]
        assert value is not None
        self.mav.param_value_send(name.encode(), value, 9, len(self.params), list(self.params).index(name))

    def _setpoint(self, now: float, kind: str) -> None:
        self.truth.setpoint_t_s.append(round(now, 4))
        self.truth.setpoint_kinds[kind] = self.truth.setpoint_kinds.get(kind, 0) + 1

    def _command(self, msg: Any, now: float) -> None:
        cmd = int(msg.command)
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        self.truth.commands.append((round(now, 4), cmd, int(msg.param1) if math.isfinite(msg.param1) else -1))
        ap = self.ap
        result = CommandResult.UNSUPPORTED
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            was_armed = ap.armed
            result = ap.arm(now) if msg.param1 >= 0.5 else ap.disarm(now, force=int(msg.param2) == 21196)
            if ap.armed and not was_armed:
                self._home_down_m = float(self.estimate()[2])
        elif cmd == mav.MAV_CMD_NAV_TAKEOFF:
            alt = self.params["MIS_TAKEOFF_ALT"]
            if math.isfinite(msg.param7) and msg.param7 > HOME_ALT_M:  # AMSL, as PX4 reads it
                alt = float(msg.param7) - HOME_ALT_M
            result = ap.takeoff(now, alt) if 0.2 <= alt <= 100 else CommandResult.DENIED
        elif cmd == mav.MAV_CMD_NAV_LAND:
            result = ap.land(now)
        elif cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = ap.return_home(now)
        elif cmd in (mav.MAV_CMD_NAV_LOITER_UNLIM, mav.MAV_CMD_DO_REPOSITION):
            result = ap.hold(now)
        elif cmd == mav.MAV_CMD_DO_SET_MODE:
            mode = mode_from_custom(int(msg.param2), int(msg.param3))
            if mode == FlightMode.OFFBOARD:
                result = ap.set_offboard(now)
            elif mode == FlightMode.HOLD:
                result = ap.hold(now)
            elif mode == FlightMode.LAND:
                result = ap.land(now)
            elif mode == FlightMode.RETURN:
                result = ap.return_home(now)
            elif mode in (FlightMode.POSITION, FlightMode.ALTITUDE):
                ap.pilot_switch(now, mode)
                result = CommandResult.ACCEPTED
            else:
                result = CommandResult.DENIED
        elif cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, us = int(msg.param1), float(msg.param2)
            if mid in self.intervals_s:
                self.intervals_s[mid] = 0.0 if us < 0 else (self.intervals_s[mid] if us == 0 else max(us / 1e6, 0.002))
                result = CommandResult.ACCEPTED
            else:
                result = CommandResult.DENIED
        elif cmd in (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            mid = 148 if cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES else int(msg.param1)
            if mid in self.intervals_s or mid == 148:
                self._ack(cmd, mav.MAV_RESULT_ACCEPTED, src_sys, src_comp)
                self.send(mid)
                return
            result = CommandResult.DENIED
        self._ack(cmd, MAV_RESULT[result], src_sys, src_comp)

    # ------------------------------------------------------------------ main loop
    def _truth_update(self, now: float) -> None:
        c = self.sim.collisions
        self.truth.collided = c.collided
        self.truth.first_collision_t_s = c.first_collision_t_s
        self.truth.min_clearance_m = c.min_clearance_m
        self.truth.ground_impact_m_s = c.ground_impact_m_s
        if self.ap.mode != self._last_mode:
            self.truth.modes.append((round(now, 4), self.ap.mode.value))
            self._last_mode = self.ap.mode
        x = self.sim.plant.x
        if not self.truth.trajectory or now - self.truth.trajectory[-1][0] >= 0.02:
            self.truth.trajectory.append([round(now, 3), *(round(float(v), 4) for v in x[0:6])])

    def write_truth(self) -> None:
        if self.truth_log is None:
            return
        self.truth.events = [dataclasses.asdict(e) for e in self.ap.events]
        tmp = self.truth_log.with_name(self.truth_log.name + ".tmp")
        tmp.write_text(self.truth.to_json())
        os.replace(tmp, self.truth_log)

    def stop(self, *_: Any) -> None:
        self._running = False

    @property
    def listen_port(self) -> int:
        """The local UDP port this mock receives on."""
        return int(self.conn.port.getsockname()[1])

    def step(self) -> None:
        """One tick: take every pending datagram, advance the simulation, send what is due."""
        while True:
            try:
                msg = self.conn.recv_match(blocking=False)
            except Exception as e:  # a broken datagram (pymavlink raises its own MAVError too)
                self.truth.malformed += 1
                log.debug("receive error: %s", e)
                continue
            if msg is None:
                break
            self.handle(msg)
        self.sim.advance_to(self.now())
        now = self.now()
        self._truth_update(now)
        self._send_due(now)
        if now - self._last_truth_write > 1.0:
            self._last_truth_write = now
            self.write_truth()

    def run(self, duration_s: float | None = None, tick_s: float = 0.002) -> None:
        """Serve until stopped (SIGTERM/SIGINT or :meth:`stop`) or ``duration_s`` elapses."""
        self.truth.modes.append((0.0, self.ap.mode.value))
        while self._running:
            if duration_s is not None and self.now() > duration_s:
                break
            self.step()
            time.sleep(tick_s)
        self.write_truth()
        self.conn.close()


def serve(
    spec: SimSpec,
    world: World,
    seed: int,
    target: str,
    listen_port: int,
    truth_log: Path | None,
    duration_s: float | None,
    actuator_control: str,
) -> None:
    """Entry point of ``rnav mock-px4``: serve until SIGTERM/SIGINT."""
    px4 = MockPx4(spec, world, seed, target, listen_port, actuator_control, truth_log)
    signal.signal(signal.SIGTERM, px4.stop)
    signal.signal(signal.SIGINT, px4.stop)
    log.info("mock PX4 sending to %s (world %s)", target, world.name)
    px4.run(duration_s)
