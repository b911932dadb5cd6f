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

import pytest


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


async def takeoff_ends_short(address: str, altitude_m: float = 2.0) -> dict[str, Any]:
    """Take off to ``altitude_m``: the altitude acceptance (NAV_MC_ALT_RAD), the height above
    home (the autopilot's own estimate) when TAKEOFF turns to HOLD and 2 s later; then land.

    PX4 calls the take-off complete once within NAV_MC_ALT_RAD of the altitude and holds where
    it is: rnav asks for its altitude plus that margin (app/flight/preflight.py).
    """
    out: dict[str, Any] = {}
    async with link(address) as lk:
        out["acceptance_m"] = float(await lk.param.get_param_float("NAV_MC_ALT_RAD"))
        heights: list[tuple[float, float]] = []

        async def watch() -> None:
            async for p in lk.telemetry.subscribe_position():
                heights.append((time.monotonic(), float(p.relative_altitude_m)))

        task = asyncio.ensure_future(watch())
        try:
            await lk.action.set_takeoff_altitude(altitude_m)
            await lk.action.arm()
            await lk.action.takeoff()
            seen = await _first(lk.telemetry.subscribe_flight_mode(), lambda v: v.name == "TAKEOFF", 5.0)
            held = await _first(lk.telemetry.subscribe_flight_mode(), lambda v: v.name == "HOLD", 30.0)
            t_hold = time.monotonic()
            out["took_off"], out["held"] = seen is not None, held is not None
            await asyncio.sleep(2.0)
            out["height_at_hold_m"] = next((h for t, h in heights if t >= t_hold), None)
            out["height_2s_later_m"] = heights[-1][1] if heights else None
        finally:
            task.cancel()
            await lk.action.land()
            out["disarmed"] = await _first(lk.telemetry.subscribe_armed(), lambda v: not v, 40.0) is not None
    return out


def check_takeoff_ends_short(seen: dict[str, Any], altitude_m: float) -> None:
    """The row's assertions on what :func:`takeoff_ends_short` saw (mock and PX4 alike)."""
    assert seen["took_off"] and seen["held"] and seen["disarmed"], seen
    acc = seen["acceptance_m"]
    assert acc == pytest.approx(0.8), seen  # PX4's default NAV_MC_ALT_RAD
    # Complete within the acceptance below the altitude (its estimate scatters a little) ...
    assert altitude_m - acc - 0.25 < seen["height_at_hold_m"] < altitude_m - 0.3, seen
    # ... and held there: no further climb to the asked altitude.
    assert seen["height_2s_later_m"] < seen["height_at_hold_m"] + 0.35, seen
