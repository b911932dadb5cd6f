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


def takeoff_truth(modes: list[tuple[float, str]], t_s: Any, height_m: Any) -> dict[str, float]:
    """The true heights of a take-off: at the switch from TAKEOFF to HOLD (``at_hold_m``) and
    the highest until the next mode (``peak_in_hold_m``, the row's LAND); ``modes`` the mode
    changes ``[(t s, name)]``, ``t_s``/``height_m`` (n,) the truth's times and heights above the
    ground, m, on the same clock (PX4's ULog, or the mock autopilot's truth log)."""
    import numpy as np

    t, h = np.asarray(t_s, dtype=float), np.asarray(height_m, dtype=float)
    names = [m for _t, m in modes]
    k = next(i for i in range(1, len(names)) if names[i - 1] == "takeoff" and names[i] == "hold")
    t_hold = modes[k][0]
    t_next = modes[k + 1][0] if k + 1 < len(modes) else float(t[-1])
    in_hold = (t >= t_hold) & (t <= t_next)
    peak = float(h[in_hold].max())
    return {"at_hold_m": float(np.interp(t_hold, t, h)), "peak_in_hold_m": peak, "hold_s": t_next - t_hold}


def check_takeoff_ends_short(seen: dict[str, Any], truth: dict[str, float], altitude_m: float) -> None:
    """The row's assertions (mock and PX4 alike) on what :func:`takeoff_ends_short` saw and on
    the truth (:func:`takeoff_truth`). Judged by the true height: PX4 judges the take-off by
    its own estimate, and in SIH that rose 0.05-0.53 m above the truth during the take-off,
    differently each run (nine runs, 2026-12-18), so the height above home read through
    MAVSDK at the switch scattered 1.8-2.15 m where the truth was 1.16-1.35 m."""
    assert seen["took_off"] and seen["held"] and seen["disarmed"], seen
    acc = seen["acceptance_m"]
    assert acc == pytest.approx(0.8), seen  # PX4's default NAV_MC_ALT_RAD
    # Complete about the acceptance below the altitude (less the estimate's offset) ...
    assert altitude_m - acc - 0.5 < truth["at_hold_m"] < altitude_m - 0.3, (seen, truth)
    # ... and HOLD brakes the climb where it is: it does not go on past the asked altitude
    # (PX4 SIH: switched at 0.56-0.74 m/s up, it climbed on 0.4-0.67 m in 2.3-2.9 s; the mock
    # 0.14 m: a difference noted in sitl/README, not modelled yet).
    assert truth["peak_in_hold_m"] < altitude_m + 0.1, (seen, truth)
