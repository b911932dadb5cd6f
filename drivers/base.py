"""The contracts every driver meets: a flight controller and an RGB-D camera.

The real drivers (:mod:`drivers.mavsdk_fc`, :mod:`drivers.realsense`) and their mocks
(:mod:`drivers.mock`) implement the same Protocols; tests/contract runs one suite against
both. All times are on the runtime's clock (``loop.time()``).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from app.core.types import CameraIntrinsics, FcStatus, RgbdFrame, Setpoint, VehicleState


class FlightControllerError(RuntimeError):
    """A flight-controller action failed.

    Attributes
    ----------
    action : what was attempted ("arm", "takeoff", "start_offboard"...).
    result : the autopilot's or library's result code, as text.
    detail : anything else worth knowing.
    """

    def __init__(self, action: str, result: str, detail: str = "") -> None:
        msg = f"{action} failed: {result}" + (f" ({detail})" if detail else "")
        super().__init__(msg)
        self.action, self.result, self.detail = action, result, detail


class CameraError(RuntimeError):
    """The camera could not be opened or stopped delivering.

    Attributes: ``action`` attempted, ``detail`` the library's message.
    """

    def __init__(self, action: str, detail: str) -> None:
        super().__init__(f"camera {action} failed: {detail}")
        self.action, self.detail = action, detail


@runtime_checkable
class FlightController(Protocol):
    """An autopilot reached through some link (MAVSDK, or the in-process simulator)."""

    async def connect(self, timeout_s: float) -> None:
        """Find the autopilot and start telemetry; raises FlightControllerError on timeout."""

    def state(self) -> VehicleState | None:
        """The newest state estimate (its ``t_s`` is when it was received), or None yet.

        Position in the mission frame: NED with its origin where the vehicle last armed (not
        the autopilot's own local origin), so waypoints, worlds, the geofence and the
        take-off check are relative to the take-off point."""

    def status(self) -> FcStatus:
        """Armed flag, flight mode, in-air, battery, link."""

    async def arm(self) -> None: ...

    async def disarm(self) -> None: ...

    async def takeoff(self, altitude_m: float) -> None:
        """Climb to ``altitude_m`` above the take-off point and hold (autopilot mode)."""

    async def land(self) -> None: ...

    async def hold(self) -> None: ...

    async def send(self, setpoint: Setpoint) -> None:
        """Send one offboard setpoint (the runtime streams them at a fixed rate)."""

    async def start_offboard(self) -> None:
        """Switch to offboard after setpoints have streamed; confirmed from the reported mode."""

    async def stop_offboard(self) -> None:
        """Leave offboard for hold; a no-op when not in offboard."""

    async def get_param(self, name: str) -> float:
        """The autopilot parameter ``name`` (PX4's, e.g. ``COM_OF_LOSS_T``; an integer one as a
        float); raises FlightControllerError (action ``get_param``) when it cannot be read."""

    async def set_param(self, name: str, value: float) -> None:
        """Write a float parameter; raises FlightControllerError (``set_param``) when refused."""

    async def close(self) -> None: ...


@runtime_checkable
class RgbdCamera(Protocol):
    """An aligned RGB-D camera delivering the newest frame only (no queue)."""

    @property
    def intrinsics(self) -> CameraIntrinsics: ...

    async def start(self) -> None: ...

    async def stop(self) -> None: ...

    def latest(self) -> RgbdFrame | None:
        """The newest frame, or None before the first."""

    async def wait_frame(self, after_seq: int, timeout_s: float) -> RgbdFrame | None:
        """The newest frame with ``seq > after_seq``, waiting up to ``timeout_s``; None on timeout."""
