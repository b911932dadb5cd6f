"""Preflight: what rnav requires of the autopilot before it arms.

The one requirement today is the autopilot's offboard-loss timeout (PX4's ``COM_OF_LOSS_T``).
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

from app.settings import AutopilotSettings
from drivers.base import FlightController, FlightControllerError

OFFBOARD_LOSS_PARAM = "COM_OF_LOSS_T"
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


async def ensure_autopilot(
    fc: FlightController, cfg: AutopilotSettings, note: Callable[[str], None] | None = None
) -> ParamVerdict:
    """Check (and with ``params: set`` fix) the autopilot's offboard-loss timeout.

    Raises FlightControllerError (action ``preflight``) when rnav must not fly: the value is
    out of bounds and may not be set, or setting it failed or did not read back.
    ``note`` receives one line per finding.
    """
    try:
        value: float | None = await fc.get_param(OFFBOARD_LOSS_PARAM)
    except FlightControllerError as e:
        value = None
        if note is not None:
            note(f"{OFFBOARD_LOSS_PARAM} could not be read ({e})")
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
