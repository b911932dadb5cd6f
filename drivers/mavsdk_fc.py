"""The MAVSDK flight-controller driver: the only module that imports mavsdk (4.x, ctypes binding).

Connects (``udpin://0.0.0.0:14540`` by default, or ``serial:///dev/ttyTHS1:921600``), waits for
the autopilot, keeps the newest telemetry (position/velocity NED, attitude quaternion, body
rates, armed, flight mode, in-air, battery) with host time stamps, and converts between
rnav's types and MAVSDK's here only. Facts this driver is built on (see ../shared/METHOD.md
and the observations in docs of this module's tests):

- every MAVSDK call is awaited to completion (a call in flight when MAVSDK is destroyed
  hangs the process), and failures become :class:`FlightControllerError` with the
  attempted action and MAVSDK's result name;
- ``arm``, ``takeoff`` and offboard ``start`` return on the autopilot's COMMAND_ACK only: the
  driver confirms the new state from the heartbeat (armed flag, flight mode), and never
  from the call's result (PX4 can ACK a mode switch and then refuse it);
- a setpoint is set again right before every offboard ``start`` (MAVSDK forgets it after a
  failed start, and 3 s after the first one if the mode never turned OFFBOARD);
- MAVSDK resends the last setpoint at 20 Hz by itself, so the autopilot would never notice
  a stalled rnav: the driver's own guard stops offboard (hold) when no fresh setpoint came
  within ``setpoint_max_age_s``;
- positions are in the mission frame: PX4's local NED minus the estimate at the moment the
  heartbeat first shows armed (PX4's local origin is its estimator's; in SIH the height
  estimate at arming sat 0.5-0.7 m off it). Before the first arming: PX4's local frame;
- with ``ground_truth`` (simulation only) it asks for HIL_STATE_QUATERNION (PX4 SITL streams
  it on MAV_CMD_SET_MESSAGE_INTERVAL: its mavlink module has the stream, off unless HITL)
  through MAVSDK's MavlinkDirect plugin: :meth:`truth_state` is the simulator's true pose
  in the mission frame (origin: the truth where the vehicle armed), for a simulated camera
  to render what a real one would see. rnav still flies on the estimate.

Setpoints: body rates + collective thrust (``set_attitude_rate``; PX4 >= 1.14), attitude +
thrust (``set_attitude``), or per-motor commands as actuator controls (group 0, controls
0..3 = motors 1..4 normalised 0..1; only autopilots that still take SET_ACTUATOR_CONTROL_TARGET).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
from collections.abc import AsyncGenerator, Awaitable
from typing import Any, TypeVar

import numpy as np

from app.core.geometry import quat_to_euler
from app.core.types import (
    AttitudeThrustSetpoint,
    FcStatus,
    FlightMode,
    MotorSetpoint,
    RateThrustSetpoint,
    Setpoint,
    VehicleState,
)
from drivers.base import FlightControllerError
from drivers.clock import Clock

log = logging.getLogger(__name__)
T = TypeVar("T")
#: Spherical earth for the truth's lat/lon -> NED over a flight's few hundred metres, m.
EARTH_RADIUS_M = 6_371_000.0

_MODE_MAP = {
    "TAKEOFF": FlightMode.TAKEOFF,
    "HOLD": FlightMode.HOLD,
    "LAND": FlightMode.LAND,
    "OFFBOARD": FlightMode.OFFBOARD,
    "RETURN_TO_LAUNCH": FlightMode.RETURN,
    "POSCTL": FlightMode.POSITION,
    "ALTCTL": FlightMode.ALTITUDE,
    "MANUAL": FlightMode.MANUAL,
    "STABILIZED": FlightMode.STABILIZED,
    "ACRO": FlightMode.MANUAL,
    "READY": FlightMode.HOLD,
}


def _quiet_log(level: Any, message: str, file: Any, line: int) -> bool:
    import mavsdk

    if level >= mavsdk.LogLevel.WARN:
        log.warning("mavsdk: %s", message)
    else:
        log.debug("mavsdk: %s", message)
    return True


class MavsdkFlightController:
    """FlightController over MAVSDK.

    Parameters
    ----------
    address : MAVSDK connection URL.
    clock : the runtime's (wall) clock.
    setpoint_mode : "rates", "attitude" or "motors" (what :meth:`send` accepts).
    telemetry_rate_hz : rate asked of the attitude and position streams, Hz.
    setpoint_max_age_s : offboard is stopped (hold) when no fresh setpoint came this long, s.
    heartbeat_timeout_s : the link counts as lost after this long without a heartbeat, s.
    ground_truth : subscribe to the simulator's true pose (HIL_STATE_QUATERNION, 50 Hz).
    """

    def __init__(
        self,
        address: str,
        clock: Clock,
        setpoint_mode: str = "rates",
        telemetry_rate_hz: float = 100.0,
        setpoint_max_age_s: float = 0.1,
        heartbeat_timeout_s: float = 3.0,
        ground_truth: bool = False,
    ) -> None:
        self.address, self.clock = address, clock
        self.setpoint_mode = setpoint_mode
        self.telemetry_rate_hz = telemetry_rate_hz
        self.setpoint_max_age_s = setpoint_max_age_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self._mavsdk: Any = None
        self._system: Any = None
        self._action: Any = None
        self._tel: Any = None
        self._off: Any = None
        self._param: Any = None
        self._tasks: list[asyncio.Task[Any]] = []
        self._pos: tuple[float, np.ndarray, np.ndarray] | None = None
        self._att: tuple[float, np.ndarray] | None = None
        self._rates: tuple[float, np.ndarray] | None = None
        self._armed = False
        self._mode = FlightMode.UNKNOWN
        self._in_air = False
        self._battery = (math.nan, math.nan)
        self._last_heartbeat = -math.inf
        self._last_setpoint: Setpoint | None = None
        self._last_setpoint_t = -math.inf
        self._offboard_started = False
        self.stale_stops = 0
        self._mode_changed = asyncio.Event()
        self._origin_ned_m: np.ndarray | None = None
        self.ground_truth = ground_truth
        self._direct: Any = None
        self._truth: VehicleState | None = None
        self._truth_lla0: tuple[float, float, float] | None = None  # lat, lon (rad), alt (m) at arming
        self._truth_lla: tuple[float, float, float] | None = None

    @property
    def origin_ned_m(self) -> np.ndarray | None:
        """Where the vehicle armed, in PX4's local NED (m); None before the first arming."""
        return None if self._origin_ned_m is None else self._origin_ned_m.copy()

    # ------------------------------------------------------------------ plumbing
    async def _call(self, action: str, aw: Awaitable[T]) -> T:
        """Await a MAVSDK call; its errors become FlightControllerError(action, result name)."""
        from mavsdk.exceptions import MavsdkError

        try:
            return await aw
        except MavsdkError as e:
            result = getattr(getattr(e, "result", None), "name", type(e).__name__)
            raise FlightControllerError(action, str(result), str(e)) from e
        except RuntimeError as e:  # a destroyed plugin or system
            raise FlightControllerError(action, "runtime_error", str(e)) from e

    def _call_now(self, action: str, fn: Any, *args: Any) -> Any:
        """A quick, non-blocking MAVSDK call made on the event loop itself (a setpoint: the C++
        side stores it and queues one message), errors as in :meth:`_call`.

        MAVSDK's asyncio wrappers run every call in the loop's default executor, which the
        NMPC, perception and the pose camera (``asyncio.to_thread``) keep busy: a setpoint
        queued behind them is a gap in the stream."""
        from mavsdk.exceptions import MavsdkError

        try:
            return fn(*args)
        except MavsdkError as e:
            result = getattr(getattr(e, "result", None), "name", type(e).__name__)
            raise FlightControllerError(action, str(result), str(e)) from e
        except RuntimeError as e:
            raise FlightControllerError(action, "runtime_error", str(e)) from e

    async def _follow(self, name: str, gen: AsyncGenerator[Any, None]) -> None:
        try:
            async for v in gen:
                self._on(name, v)
        finally:
            with contextlib.suppress(Exception):
                await gen.aclose()

    def _on(self, name: str, v: Any) -> None:
        now = self.clock.now()
        if name == "position_velocity_ned":
            p, vel = v.position, v.velocity
            self._pos = (
                now,
                np.array([p.north_m, p.east_m, p.down_m]),
                np.array([vel.north_m_s, vel.east_m_s, vel.down_m_s]),
            )
        elif name == "attitude_quaternion":
            self._att = (now, np.array([v.w, v.x, v.y, v.z]))
        elif name == "attitude_angular_velocity_body":
            self._rates = (now, np.array([v.roll_rad_s, v.pitch_rad_s, v.yaw_rad_s]))
        elif name == "armed":
            if bool(v) and not self._armed:
                self._truth_lla0 = self._truth_lla
            if bool(v) and not self._armed and self._pos is not None:
                self._origin_ned_m = self._pos[1].copy()  # the mission frame starts here
                log.info("armed at %s m in PX4's local NED: the mission frame's origin", np.round(self._pos[1], 2))
            self._armed = bool(v)
            self._last_heartbeat = now
        elif name == "flight_mode":
            mode = _MODE_MAP.get(getattr(v, "name", str(v)), FlightMode.UNKNOWN)
            self._last_heartbeat = now
            if mode != self._mode:
                self._mode = mode
                self._mode_changed.set()
                self._mode_changed = asyncio.Event()
        elif name == "in_air":
            self._in_air = bool(v)
        elif name == "battery":
            self._battery = (float(v.voltage_v), float(v.remaining_percent) / 100.0)
        elif name == "truth":
            self._on_truth(now, v)

    def _on_truth(self, now: float, msg: Any) -> None:
        """HIL_STATE_QUATERNION (fields as JSON) -> the true state in the mission frame."""
        f = json.loads(msg.fields_json)
        lla = (math.radians(f["lat"] * 1e-7), math.radians(f["lon"] * 1e-7), f["alt"] * 1e-3)
        self._truth_lla = lla
        if self._truth_lla0 is None:  # before arming: the first truth (the vehicle has not moved)
            self._truth_lla0 = lla
        lat0, lon0, alt0 = self._truth_lla0
        p = np.array(
            [
                (lla[0] - lat0) * EARTH_RADIUS_M,
                (lla[1] - lon0) * EARTH_RADIUS_M * math.cos(lat0),
                -(lla[2] - alt0),
            ]
        )
        v = np.array([f["vx"], f["vy"], f["vz"]], float) * 1e-2
        q = np.array(f["attitude_quaternion"], float)
        w = np.array([f["rollspeed"], f["pitchspeed"], f["yawspeed"]], float)
        self._truth = VehicleState(now, p, v, q / max(float(np.linalg.norm(q)), 1e-9), w)

    def truth_state(self) -> VehicleState | None:
        """The simulator's true state in the mission frame (None: not asked for, or none yet)."""
        return self._truth

    # ------------------------------------------------------------------ contract
    async def connect(self, timeout_s: float) -> None:
        import mavsdk
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        mavsdk.log_subscribe(_quiet_log)
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        try:
            await self._mavsdk.add_any_connection(self.address)
        except MavsdkConnectionError as e:
            raise FlightControllerError("connect", "connection_error", f"{self.address}: {e}") from e
        system = await self._mavsdk.first_autopilot(timeout_s=timeout_s)
        if system is None:
            raise FlightControllerError(
                "connect", "timeout", f"no autopilot heartbeat on {self.address} in {timeout_s} s"
            )
        self._system = system
        self._action, self._tel, self._off = ActionAsync(system), TelemetryAsync(system), OffboardAsync(system)
        self._param = ParamAsync(system)
        for name in (
            "position_velocity_ned",
            "attitude_quaternion",
            "attitude_angular_velocity_body",
            "armed",
            "flight_mode",
            "in_air",
            "battery",
        ):
            gen = getattr(self._tel, f"subscribe_{name}")()
            self._tasks.append(asyncio.create_task(self._follow(name, gen), name=f"mavsdk-{name}"))
        for setter in ("set_rate_attitude_quaternion", "set_rate_position_velocity_ned"):
            try:
                await self._call(setter, getattr(self._tel, setter)(self.telemetry_rate_hz))
            except FlightControllerError as e:  # PX4 may cap rates on a link: not fatal, but said
                log.warning("%s", e)
        self._tasks.append(asyncio.create_task(self._setpoint_guard(), name="mavsdk-setpoint-guard"))
        if self.ground_truth:
            await self._subscribe_truth(system)
        t_end = self.clock.now() + timeout_s
        while self.state() is None:
            if self.clock.now() > t_end:
                raise FlightControllerError("connect", "no_telemetry", "no position/attitude telemetry")
            await asyncio.sleep(0.02)

    async def _subscribe_truth(self, system: Any) -> None:
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        self._direct = MavlinkDirectAsync(system)
        gen = self._direct.subscribe_message("HIL_STATE_QUATERNION")
        self._tasks.append(asyncio.create_task(self._follow("truth", gen), name="mavsdk-truth"))
        fields = {"target_system": 1, "target_component": 1, "command": 511, "confirmation": 0}
        # MAV_CMD_SET_MESSAGE_INTERVAL: HIL_STATE_QUATERNION (115) every 20 ms
        fields.update({f"param{i}": 0.0 for i in range(1, 8)}, param1=115.0, param2=20000.0)
        cmd = MavlinkMessage("COMMAND_LONG", 255, 190, 1, 1, json.dumps(fields))
        try:
            ack = await self._call("request_ground_truth", self._direct.send_command(cmd))
            result = json.loads(ack.fields_json).get("result") if ack.fields_json else None
            if result != 0:
                log.warning("ground truth (HIL_STATE_QUATERNION) refused: MAV_RESULT %s", result)
        except FlightControllerError as e:
            log.warning("ground truth (HIL_STATE_QUATERNION) not available: %s", e)

    def state(self) -> VehicleState | None:
        if self._pos is None or self._att is None:
            return None
        t_p, p, v = self._pos
        t_q, q = self._att
        w = self._rates[1] if self._rates is not None else np.zeros(3)
        if self._origin_ned_m is not None:
            p = p - self._origin_ned_m
        return VehicleState(min(t_p, t_q), p, v, q, w)

    def status(self) -> FcStatus:
        now = self.clock.now()
        return FcStatus(
            t_s=now,
            armed=self._armed,
            mode=self._mode,
            in_air=self._in_air,
            battery_v=self._battery[0],
            battery_remaining=self._battery[1],
            connected=now - self._last_heartbeat < self.heartbeat_timeout_s,
        )

    async def _wait_for(self, cond: Any, timeout_s: float) -> bool:
        t_end = self.clock.now() + timeout_s
        while not cond():
            if self.clock.now() > t_end:
                return False
            await asyncio.sleep(0.02)
        return True

    async def arm(self) -> None:
        await self._call("arm", self._action.arm())
        if not await self._wait_for(lambda: self._armed, 3.0):
            raise FlightControllerError("arm", "not_armed", "ACK received, but the heartbeat never showed armed")

    async def disarm(self) -> None:
        await self._call("disarm", self._action.disarm())

    async def takeoff(self, altitude_m: float) -> None:
        await self._call("set_takeoff_altitude", self._action.set_takeoff_altitude(float(altitude_m)))
        await self._call("takeoff", self._action.takeoff())

    async def land(self) -> None:
        self._offboard_started = False
        await self._call("land", self._action.land())

    async def hold(self) -> None:
        self._offboard_started = False
        await self._call("hold", self._action.hold())

    async def send(self, setpoint: Setpoint) -> None:
        from mavsdk.asyncio.plugins.offboard import ActuatorControl, ActuatorControlGroup, Attitude, AttitudeRate

        off = self._off._plugin  # the synchronous plugin under MAVSDK's asyncio wrapper (see _call_now)
        if isinstance(setpoint, RateThrustSetpoint):
            sp = AttitudeRate(
                math.degrees(setpoint.roll_rate_rad_s),
                math.degrees(setpoint.pitch_rate_rad_s),
                math.degrees(setpoint.yaw_rate_rad_s),
                float(setpoint.thrust_norm),
            )
            self._call_now("set_attitude_rate", off.set_attitude_rate, sp)
        elif isinstance(setpoint, AttitudeThrustSetpoint):
            r, p, y = quat_to_euler(setpoint.q_wxyz)
            sp = Attitude(math.degrees(r), math.degrees(p), math.degrees(y), float(setpoint.thrust_norm))
            self._call_now("set_attitude", off.set_attitude, sp)
        elif isinstance(setpoint, MotorSetpoint):
            controls = [float(c) for c in setpoint.motors_norm[:4]] + [math.nan] * 4
            self._call_now(
                "set_actuator_control", off.set_actuator_control, ActuatorControl([ActuatorControlGroup(controls)])
            )
        else:
            raise TypeError(f"unsupported setpoint {type(setpoint).__name__}")
        self._last_setpoint, self._last_setpoint_t = setpoint, self.clock.now()

    async def start_offboard(self) -> None:
        if self._last_setpoint is None:
            raise FlightControllerError("start_offboard", "no_setpoint_set", "send a setpoint before starting")
        await self.send(self._last_setpoint)  # again, right before start (see the module docstring)
        await self._call("start_offboard", self._off.start())
        if not await self._wait_for(lambda: self._mode == FlightMode.OFFBOARD, 2.5):
            raise FlightControllerError(
                "start_offboard", "mode_not_offboard", f"ACK received, but the flight mode stayed {self._mode.value}"
            )
        self._offboard_started = True

    async def stop_offboard(self) -> None:
        if self._off is None:
            return
        was = self._offboard_started
        self._offboard_started = False
        if was and self._mode == FlightMode.OFFBOARD:
            await self._call("stop_offboard", self._off.stop())

    async def _setpoint_guard(self) -> None:
        """Stop offboard (hold) when the control loop stopped feeding setpoints (MAVSDK would resend forever)."""
        while True:
            await asyncio.sleep(0.02)
            if self._offboard_started and self.clock.now() - self._last_setpoint_t > self.setpoint_max_age_s:
                self.stale_stops += 1
                log.warning(
                    "no setpoint for %.0f ms: stopping offboard (hold)",
                    1e3 * (self.clock.now() - self._last_setpoint_t),
                )
                with contextlib.suppress(FlightControllerError):
                    await self.stop_offboard()

    async def get_param(self, name: str) -> float:
        """PX4 keeps most parameters as float or int32; MAVSDK wants the right type: float
        first, then int on WRONG_TYPE."""
        if self._param is None:
            raise FlightControllerError("get_param", "not_connected", name)
        try:
            return float(await self._call("get_param", self._param.get_param_float(name)))
        except FlightControllerError as e:
            if e.result != "WRONG_TYPE":
                raise
        return float(await self._call("get_param", self._param.get_param_int(name)))

    async def set_param(self, name: str, value: float) -> None:
        if self._param is None:
            raise FlightControllerError("set_param", "not_connected", name)
        await self._call("set_param", self._param.set_param_float(name, float(value)))

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        for p in (self._action, self._tel, self._off, self._param, self._direct):
            with contextlib.suppress(Exception):
                if p is not None:
                    p.destroy()
        if self._mavsdk is not None:
            with contextlib.suppress(Exception):
                self._mavsdk.destroy()
            self._mavsdk = None
        with contextlib.suppress(Exception):
            import mavsdk

            mavsdk.log_unsubscribe()
