"""What PX4 does that rnav is built around, as probes any MAVLink autopilot can be put through.

Each probe talks to the autopilot at a MAVSDK address with its own MAVSDK client (not rnav's
driver: an independent client, as a user's own script would be) and returns what it saw.
tests/contract runs them against ``rnav mock-px4``; tests/px4 against PX4 SITL (SIH), with
the same assertions: where the two disagree, PX4 is right and the mock changes.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Any


@dataclass
class Link:
    system: Any
    action: Any
    offboard: Any
    telemetry: Any
    param: Any


@asynccontextmanager
async def link(address: str, timeout_s: float = 20.0) -> AsyncIterator[Link]:
    """An independent MAVSDK client on ``address``, torn down on exit."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    m = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
    await m.add_any_connection(address)
    system = await m.first_autopilot(timeout_s=timeout_s)
    assert system is not None, f"no autopilot on {address}"
    lk = Link(system, ActionAsync(system), OffboardAsync(system), TelemetryAsync(system), ParamAsync(system))
    try:
        yield lk
    finally:
        for p in (lk.action, lk.offboard, lk.telemetry, lk.param):
            p.destroy()
        m.destroy()


async def _first(gen: Any, cond: Any, timeout_s: float) -> Any:
    """The first value of the async generator ``gen`` meeting ``cond`` within ``timeout_s``; None if none."""

    async def scan() -> Any:
        async for v in gen:
            if cond(v):
                return v
        return None

    try:
        return await asyncio.wait_for(scan(), timeout_s)
    except asyncio.TimeoutError:
        return None
    finally:
        await gen.aclose()


async def offboard_after_one_setpoint(address: str) -> dict[str, Any]:
    """Arm, send ONE body-rates + thrust setpoint, start offboard: is OFFBOARD the mode (s after start)?

    Thrust 0.1 keeps the vehicle on the ground; the probe lands it afterwards (the
    autopilot disarms once its landing detection agrees).
    """
    from mavsdk.asyncio.plugins.offboard import AttitudeRate

    out: dict[str, Any] = {}
    async with link(address) as lk:
        await lk.action.arm()
        await lk.offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.1))
        t0 = time.monotonic()
        try:
            await lk.offboard.start()
            out["start_result"] = "SUCCESS"
        except Exception as e:  # the result is what is being probed
            out["start_result"] = getattr(getattr(e, "result", None), "name", type(e).__name__)
        mode = await _first(lk.telemetry.subscribe_flight_mode(), lambda v: v.name == "OFFBOARD", 2.0)
        out["offboard_after_s"] = None if mode is None else time.monotonic() - t0
        await lk.action.land()
        out["disarmed"] = await _first(lk.telemetry.subscribe_armed(), lambda v: not v, 20.0) is not None
    return out


async def hover_thrust(address: str) -> float:
    """The autopilot's MPC_THR_HOVER."""
    async with link(address) as lk:
        return float(await lk.param.get_param_float("MPC_THR_HOVER"))
