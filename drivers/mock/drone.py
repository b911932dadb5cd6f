"""The mock drone: the in-process simulated autopilot behind the FlightController contract.

It behaves like MAVSDK over PX4 where rnav can tell the difference: telemetry arrives at
a fixed rate (each estimate stamped with its time), commands are acknowledged or refused
with a result, offboard needs a setpoint first (MAVSDK's NO_SETPOINT_SET) and is confirmed
from the reported mode, and the autopilot's own offboard-loss failsafe applies.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable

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
from sitl.autopilot import CommandResult
from sitl.sim import Simulation

log = logging.getLogger(__name__)


class MockDrone:
    """FlightController over :class:`sitl.sim.Simulation`.

    Parameters
    ----------
    sim : the simulation (shared with the mock camera).
    clock : the runtime's clock.
    telemetry_rate_hz : rate of state estimates, Hz.
    """

    def __init__(self, sim: Simulation, clock: Clock, telemetry_rate_hz: float = 200.0) -> None:
        self.sim, self.clock = sim, clock
        self.period_s = 1.0 / telemetry_rate_hz
        self._state: VehicleState | None = None
        self._task: asyncio.Task[None] | None = None
        self._has_setpoint = False
        self.connected = False
        # Fault hooks (tests and `rnav bench faults` set these).
        self.telemetry_paused = False
        self.link_lost = False
        self.state_transform: Callable[[VehicleState], VehicleState] | None = None  # corrupted estimates

    @property
    def autopilot(self):
        return self.sim.autopilot

    async def connect(self, timeout_s: float) -> None:
        if self._task is None:
            self.sim.start_clock(self.clock.now())
            self._task = asyncio.create_task(self._telemetry(), name="mock-telemetry")
        t_end = self.clock.now() + timeout_s
        while self._state is None:
            if self.clock.now() > t_end:
                raise FlightControllerError("connect", "timeout", f"no telemetry within {timeout_s} s")
            await self.clock.sleep(self.period_s)
        self.connected = True

    async def _telemetry(self) -> None:
        t_next = self.clock.now()
        while True:
            t_next += self.period_s
            await self.clock.sleep_until(t_next)
            now = self.clock.now()
            self.sim.advance_to(now)
            if not (self.telemetry_paused or self.link_lost):
                est = self.sim.estimate(now)
                self._state = est if self.state_transform is None else self.state_transform(est)

    def state(self) -> VehicleState | None:
        return self._state

    def status(self) -> FcStatus:
        ap = self.sim.autopilot
        return FcStatus(t_s=ap.t_s, armed=ap.armed, mode=ap.mode, in_air=ap.in_air, connected=not self.link_lost)

    def _check(self, action: str, result: CommandResult) -> None:
        if self.link_lost:
            raise FlightControllerError(action, "connection_error", "link lost")
        if result != CommandResult.ACCEPTED:
            raise FlightControllerError(action, result.value)

    async def arm(self) -> None:
        self._check("arm", self.sim.autopilot.arm(self.clock.now()))

    async def disarm(self) -> None:
        self._check("disarm", self.sim.autopilot.disarm(self.clock.now()))

    async def takeoff(self, altitude_m: float) -> None:
        self._check("takeoff", self.sim.autopilot.takeoff(self.clock.now(), altitude_m))

    async def land(self) -> None:
        self._check("land", self.sim.autopilot.land(self.clock.now()))

    async def hold(self) -> None:
        self._check("hold", self.sim.autopilot.hold(self.clock.now()))

    async def send(self, setpoint: Setpoint) -> None:
        if self.link_lost:
            return
        ap, now = self.sim.autopilot, self.clock.now()
        if isinstance(setpoint, RateThrustSetpoint):
            rates = (setpoint.roll_rate_rad_s, setpoint.pitch_rate_rad_s, setpoint.yaw_rate_rad_s)
            ap.set_rates(now, rates, setpoint.thrust_norm)  # type: ignore[arg-type]
        elif isinstance(setpoint, AttitudeThrustSetpoint):
            ap.set_attitude(now, setpoint.q_wxyz, setpoint.thrust_norm)
        elif isinstance(setpoint, MotorSetpoint):
            ap.set_motors(now, setpoint.motors_norm)
        else:
            raise TypeError(f"unsupported setpoint {type(setpoint).__name__}")
        self._has_setpoint = True

    async def start_offboard(self) -> None:
        if not self._has_setpoint:
            raise FlightControllerError("start_offboard", "no_setpoint_set", "send a setpoint before starting")
        self._check("start_offboard", self.sim.autopilot.set_offboard(self.clock.now()))
        # Confirm from the reported mode, never from the call's result (see METHOD.md).
        if self.sim.autopilot.mode != FlightMode.OFFBOARD:
            raise FlightControllerError("start_offboard", "mode_not_offboard", self.sim.autopilot.mode.value)

    async def stop_offboard(self) -> None:
        if self.sim.autopilot.mode == FlightMode.OFFBOARD and not self.link_lost:
            self.sim.autopilot.hold(self.clock.now())
        self._has_setpoint = False

    async def get_param(self, name: str) -> float:
        if self.link_lost:
            raise FlightControllerError("get_param", "connection_error", "link lost")
        value = self.sim.autopilot.param(name)
        if value is None:
            raise FlightControllerError("get_param", "timeout", f"{name}: no such parameter")
        return value

    async def set_param(self, name: str, value: float) -> None:
        if self.link_lost:
            raise FlightControllerError("set_param", "connection_error", "link lost")
        if not self.sim.autopilot.set_param(name, value):
            raise FlightControllerError("set_param", "timeout", f"{name} = {value!r} not accepted")

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
