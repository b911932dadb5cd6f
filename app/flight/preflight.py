"""Preflight: what rnav requires of the autopilot before it arms, and what it reads from it.

Read: the thrust that hovers (PX4's ``MPC_THR_HOVER``), which the setpoint mapping runs
through (``thrust_norm = hover * T / (m g)``, a linear curve, ``THR_MDL_FAC`` 0): a companion
that maps with another value flies low or high by the difference (0.25 against SIH's 0.5
dropped 0.55 m at the switch to offboard). :func:`hover_thrust_check` (pure) picks the
value: the autopilot's unless ``vehicle.hover_thrust`` pins one (a mismatch is reported).

Read: how far below its take-off altitude the autopilot calls a take-off complete (PX4's
``NAV_MC_ALT_RAD``, 0.8 m by default): PX4 then holds where it is, so a take-off asked for
1.5 m ends at 0.7 m and rnav took over there (0.24 m above SIH's true ground in a campaign
flight whose height estimate had drifted up 0.45 m on the ground). :func:`takeoff_request_m`
(pure) asks for the mission's altitude plus that margin, so "complete" is at the mission's.

Required: the autopilot's offboard-loss timeout (PX4's ``COM_OF_LOSS_T``).
When rnav itself dies (SIGKILL, a crash of the interpreter, the companion computer losing
power), no code of rnav's can act: the autopilot keeps flying the last setpoint until that
timeout, then its failsafe holds or lands. A held body-rate setpoint keeps the vehicle
rotating; PX4's default of 1 s is long enough to roll a quadrotor into the ground (seen in
``rnav bench faults``). :func:`offboard_loss_check` (pure) says what to do with the value the
autopilot reports; :func:`ensure_autopilot` reads, writes and reads back through the
FlightController contract.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from app.settings import AutopilotSettings, VehicleSettings
from drivers.base import FlightController, FlightControllerError

OFFBOARD_LOSS_PARAM = "COM_OF_LOSS_T"
HOVER_THRUST_PARAM = "MPC_THR_HOVER"
TAKEOFF_ACCEPT_PARAM = "NAV_MC_ALT_RAD"
#: A pinned hover thrust this far from the autopilot's is reported (normalised thrust).
HOVER_MISMATCH = 0.02
#: Below this a single late packet could trip the failsafe: MAVSDK resends at about 20 Hz.
MIN_OFFBOARD_LOSS_S = 0.1


@dataclass(frozen=True)
class ParamVerdict:
    """What to do about one autopilot parameter.

    Attributes
    ----------
    action : ``ok`` (fly), ``set`` (write ``target`` first), ``refuse`` (do not arm),
        ``accept`` (out of bounds but ``params: ignore``: fly, and say so).
    value : what the autopilot reported (None: it could not be read).
    target : the value to write (``set``), else None.
    reason : one line for the log and the flight record.
    """

    action: Literal["ok", "set", "refuse", "accept"]
    value: float | None
    target: float | None
    reason: str


def offboard_loss_check(value: float | None, cfg: AutopilotSettings) -> ParamVerdict:
    """The verdict on ``COM_OF_LOSS_T = value`` (s; None when it could not be read)."""
    hi = cfg.offboard_loss_timeout_s
    name = OFFBOARD_LOSS_PARAM
    if value is not None and math.isfinite(value) and MIN_OFFBOARD_LOSS_S <= value <= hi + 1e-6:
        return ParamVerdict("ok", value, None, f"{name} = {value:g} s")
    shown = "unreadable" if value is None else f"{value:g} s"
    why = f"{name} is {shown}; rnav flies with {MIN_OFFBOARD_LOSS_S:g}-{hi:g} s"
    if cfg.params == "set":
        return ParamVerdict("set", value, hi, f"{why}: setting {hi:g} s")
    if cfg.params == "require":
        return ParamVerdict(
            "refuse",
            value,
            None,
            f"{why} (autopilot.params: require): set it on the autopilot, or let rnav set it (autopilot.params: set)",
        )
    return ParamVerdict("accept", value, None, f"{why}; flying anyway (autopilot.params: ignore)")


async def _read_param(fc: FlightController, name: str, note: Callable[[str], None] | None) -> float | None:
    """The parameter's value, or None (said to ``note``) when it cannot be read."""
    try:
        return await fc.get_param(name)
    except FlightControllerError as e:
        if note is not None:
            note(f"{name} could not be read ({e})")
        return None


async def ensure_autopilot(
    fc: FlightController, cfg: AutopilotSettings, note: Callable[[str], None] | None = None
) -> ParamVerdict:
    """Check (and with ``params: set`` fix) the autopilot's offboard-loss timeout.

    Raises FlightControllerError (action ``preflight``) when rnav must not fly: the value is
    out of bounds and may not be set, or setting it failed or did not read back.
    ``note`` receives one line per finding.
    """
    value = await _read_param(fc, OFFBOARD_LOSS_PARAM, note)
    v = offboard_loss_check(value, cfg)
    if note is not None:
        note(v.reason)
    if v.action == "refuse":
        raise FlightControllerError("preflight", "autopilot_param", v.reason)
    if v.action == "set":
        assert v.target is not None
        try:
            await fc.set_param(OFFBOARD_LOSS_PARAM, v.target)
            back = await fc.get_param(OFFBOARD_LOSS_PARAM)
        except FlightControllerError as e:
            raise FlightControllerError("preflight", "autopilot_param", f"{v.reason}: {e}") from e
        if not abs(back - v.target) <= 1e-4:
            raise FlightControllerError("preflight", "autopilot_param", f"{v.reason}: it reads back as {back:g} s")
        if note is not None:
            note(f"{OFFBOARD_LOSS_PARAM} = {back:g} s (was {'unreadable' if value is None else f'{value:g} s'})")
    return v


@dataclass(frozen=True)
class HoverVerdict:
    """The hover thrust rnav maps setpoints with.

    Attributes
    ----------
    hover_thrust : the normalised thrust (0..1) used from now on.
    autopilot_value : what the autopilot reported (None: not readable).
    source : ``autopilot`` (read) or ``settings`` (pinned by ``vehicle.hover_thrust``).
    mismatch : a pinned value differs from the autopilot's by more than HOVER_MISMATCH.
    reason : one line for the log and the flight record.
    """

    hover_thrust: float
    autopilot_value: float | None
    source: Literal["autopilot", "settings"]
    mismatch: bool
    reason: str


def hover_thrust_check(value: float | None, vehicle: VehicleSettings) -> HoverVerdict:
    """The hover thrust to fly with, given ``MPC_THR_HOVER = value`` (None: unreadable).

    Raises FlightControllerError (``preflight``) when neither the autopilot nor the settings
    give a usable value (0 < hover < 1).
    """
    name = HOVER_THRUST_PARAM
    usable = value is not None and math.isfinite(value) and 0.0 < value < 1.0
    pinned = vehicle.hover_thrust
    if pinned is None:
        if not usable:
            shown = "unreadable" if value is None else f"{value:g}"
            raise FlightControllerError(
                "preflight",
                "hover_thrust",
                f"{name} is {shown} and vehicle.hover_thrust is not set: rnav cannot map thrust",
            )
        assert value is not None
        t_w = 1.0 / value
        return HoverVerdict(
            value, value, "autopilot", False, f"{name} = {value:g}: thrust mapped through it (thrust/weight {t_w:.1f})"
        )
    if not usable:
        return HoverVerdict(pinned, value, "settings", False, f"{name} unreadable; vehicle.hover_thrust = {pinned:g}")
    assert value is not None
    mismatch = abs(pinned - value) > HOVER_MISMATCH
    why = f"vehicle.hover_thrust = {pinned:g} pinned, {name} = {value:g}"
    return HoverVerdict(
        pinned, value, "settings", mismatch, why + (": MISMATCH, the vehicle will fly low or high" if mismatch else "")
    )


async def read_hover_thrust(
    fc: FlightController, vehicle: VehicleSettings, note: Callable[[str], None] | None = None
) -> HoverVerdict:
    """Read ``MPC_THR_HOVER`` and decide the hover thrust (see :func:`hover_thrust_check`)."""
    v = hover_thrust_check(await _read_param(fc, HOVER_THRUST_PARAM, note), vehicle)
    if note is not None:
        note(v.reason)
    return v


def takeoff_request_m(altitude_m: float, acceptance_m: float, ceiling_m: float | None = None) -> float:
    """The take-off altitude to ask the autopilot for (m above where it takes off), so that it
    calls the take-off complete at ``altitude_m`` (the mission's), not ``acceptance_m`` short.

    ``acceptance_m``: the autopilot's altitude acceptance (``NAV_MC_ALT_RAD``; 0 when unknown:
    ask for the altitude itself). ``ceiling_m``: never ask above it (the mission's geofence
    ceiling), nor below ``altitude_m``. PX4 stops the climb and holds once within the
    acceptance, so the vehicle ends near ``altitude_m``, not at the request.
    """
    want = altitude_m + max(0.0, acceptance_m)
    if ceiling_m is not None:
        want = min(want, max(altitude_m, ceiling_m))
    return want


async def read_takeoff_acceptance(fc: FlightController, note: Callable[[str], None] | None = None) -> float:
    """The autopilot's take-off altitude acceptance (``NAV_MC_ALT_RAD``, m); 0 when it cannot
    be read or is not a usable value (the take-off is then asked for as it is)."""
    name = TAKEOFF_ACCEPT_PARAM
    value = await _read_param(fc, name, note)
    if value is None or not math.isfinite(value) or not 0.0 <= value <= 10.0:
        if note is not None and value is not None:
            note(f"{name} = {value:g} m is not usable: the take-off is asked for at the mission's altitude")
        return 0.0
    if note is not None:
        note(f"{name} = {value:g} m: the autopilot calls a take-off complete that far below its altitude")
    return float(value)
