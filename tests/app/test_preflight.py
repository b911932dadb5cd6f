"""Preflight: the autopilot's offboard-loss timeout is checked (and set) before rnav arms, and
the hover thrust that maps setpoints is the autopilot's MPC_THR_HOVER unless pinned."""

from __future__ import annotations

import asyncio
import math

import pytest

from app.flight.preflight import (
    OFFBOARD_LOSS_PARAM,
    TAKEOFF_ACCEPT_PARAM,
    ensure_autopilot,
    hover_thrust_check,
    offboard_loss_check,
    read_takeoff_acceptance,
    takeoff_request_m,
)
from app.records.events import EventKind
from app.settings import AutopilotSettings, Settings, VehicleSettings
from app.simulate import fly_simulated
from drivers.base import FlightControllerError
from sitl.world import load_world
from tests.missions import straight_north


@pytest.mark.parametrize(
    ("value", "mode", "action", "target"),
    [
        (1.0, "set", "set", 0.3),  # PX4's default: too long
        (0.25, "set", "ok", None),
        (0.3, "require", "ok", None),
        (0.05, "set", "set", 0.3),  # short enough to trip on one late packet
        (math.nan, "set", "set", 0.3),
        (None, "set", "set", 0.3),  # unreadable
        (1.0, "require", "refuse", None),
        (None, "require", "refuse", None),
        (1.0, "ignore", "accept", None),
    ],
)
def test_offboard_loss_verdict(value: float | None, mode: str, action: str, target: float | None) -> None:
    v = offboard_loss_check(value, AutopilotSettings(params=mode, offboard_loss_timeout_s=0.3))  # type: ignore[arg-type]
    assert (v.action, v.target) == (action, target)
    assert OFFBOARD_LOSS_PARAM in v.reason


class ParamFc:
    """Only the parameter half of the FlightController contract."""

    def __init__(self, value: float | None, obeys: bool = True) -> None:
        self.value, self.obeys = value, obeys
        self.writes: list[tuple[str, float]] = []

    async def get_param(self, name: str) -> float:
        if self.value is None:
            raise FlightControllerError("get_param", "TIMEOUT", name)
        return self.value

    async def set_param(self, name: str, value: float) -> None:
        self.writes.append((name, value))
        if self.obeys:
            self.value = value


def _ensure(fc: ParamFc, mode: str) -> list[str]:
    notes: list[str] = []
    asyncio.run(ensure_autopilot(fc, AutopilotSettings(params=mode), notes.append))  # type: ignore[arg-type]
    return notes


def test_set_writes_and_reads_back() -> None:
    fc = ParamFc(1.0)
    notes = _ensure(fc, "set")
    assert fc.writes == [("COM_OF_LOSS_T", 0.3)] and fc.value == 0.3
    assert any("was 1 s" in n for n in notes)
    fc = ParamFc(None)  # unreadable at first: written, then it reads back
    notes = _ensure(fc, "set")
    assert fc.value == 0.3 and any("could not be read" in n for n in notes)
    assert any("was unreadable" in n for n in notes)


def test_an_autopilot_that_ignores_the_write_is_not_flown() -> None:
    fc = ParamFc(1.0, obeys=False)
    with pytest.raises(FlightControllerError, match="reads back as 1 s"):
        _ensure(fc, "set")


def test_require_refuses_and_ignore_flies_without_writing() -> None:
    with pytest.raises(FlightControllerError, match=r"COM_OF_LOSS_T is 1 s.*require"):
        _ensure(ParamFc(1.0), "require")
    fc = ParamFc(1.0)
    notes = _ensure(fc, "ignore")
    assert fc.writes == [] and any("flying anyway" in n for n in notes)


MISSION = straight_north(6.0)


def test_require_stops_the_mission_before_anything_moves(sim_settings: Settings) -> None:
    s = sim_settings.with_overrides({"autopilot": {"params": "require"}, "sim": {"offboard_loss_timeout_s": 1.0}})
    res = fly_simulated(s, MISSION, load_world("empty"), seed=0)
    ap = res.sim.autopilot
    assert res.summary.mission_state == "failed"
    assert "COM_OF_LOSS_T is 1 s" in res.summary.mission_reason
    assert not ap.armed and ap.setpoints_received == 0 and ap.plant.on_ground
    assert [e for e in ap.events if e.kind == "mode"] == []  # never left its initial hold
    assert any(e.kind == EventKind.PREFLIGHT for e in res.recorder.events)


def test_set_flies_with_the_short_timeout(sim_settings: Settings) -> None:
    s = sim_settings.with_overrides({"sim": {"offboard_loss_timeout_s": 1.0}})
    res = fly_simulated(s, MISSION, load_world("empty"), seed=0)
    assert res.summary.reached_goal
    assert res.sim.autopilot.param("COM_OF_LOSS_T") == pytest.approx(0.3)
    kinds = [e.kind for e in res.sim.autopilot.events]
    assert kinds.index("param") < kinds.index("armed")  # set before arming


@pytest.mark.parametrize(
    ("value", "pinned", "used", "source", "mismatch"),
    [
        (0.5, None, 0.5, "autopilot", False),  # SIH: read and used
        (0.25, None, 0.25, "autopilot", False),
        (0.5, 0.25, 0.25, "settings", True),  # pinned against the autopilot: reported
        (0.51, 0.5, 0.5, "settings", False),
        (None, 0.4, 0.4, "settings", False),  # unreadable: the pinned value
        (math.nan, 0.4, 0.4, "settings", False),
    ],
)
def test_hover_thrust_verdict(
    value: float | None, pinned: float | None, used: float, source: str, mismatch: bool
) -> None:
    v = hover_thrust_check(value, VehicleSettings(hover_thrust=pinned))
    assert (v.hover_thrust, v.source, v.mismatch) == (used, source, mismatch)
    assert ("MISMATCH" in v.reason) == mismatch


@pytest.mark.parametrize("value", [None, math.nan, 0.0, 1.0])
def test_no_usable_hover_thrust_refuses_to_fly(value: float | None) -> None:
    with pytest.raises(FlightControllerError, match="cannot map thrust"):
        hover_thrust_check(value, VehicleSettings())


def test_the_flight_maps_thrust_through_the_autopilots_hover_thrust(sim_settings: Settings) -> None:
    """The in-process plant hovers at m g / (4 T_max) = 0.25: read from the autopilot, used, no fault."""
    res = fly_simulated(sim_settings, MISSION, load_world("empty"), seed=0)
    ev = res.recorder.events
    assert [e.detail for e in ev if e.kind == EventKind.HOVER_THRUST] == ["0.25"]
    assert "hover_thrust_mismatch" not in res.summary.faults and res.summary.reached_goal
    assert not [e for e in ev if e.kind == EventKind.THRUST_TO_WEIGHT]  # 1 / 0.25 = the configured 4: kept
    pinned = sim_settings.with_overrides({"vehicle": {"hover_thrust": 0.3}})
    res = fly_simulated(pinned, MISSION, load_world("empty"), seed=0)
    assert "hover_thrust_mismatch" in res.summary.faults


@pytest.mark.parametrize(
    ("alt", "acc", "ceiling", "want"),
    [
        (1.5, 0.8, 6.0, 2.3),  # PX4's NAV_MC_ALT_RAD 0.8: "complete" at 1.5 m
        (1.5, 0.0, None, 1.5),  # unknown acceptance: as asked
        (1.5, 0.8, 1.8, 1.8),  # never above the geofence ceiling ...
        (1.5, 0.8, 1.0, 1.5),  # ... nor below the mission's altitude
        (1.5, -0.3, None, 1.5),
    ],
)
def test_takeoff_request(alt: float, acc: float, ceiling: float | None, want: float) -> None:
    assert takeoff_request_m(alt, acc, ceiling) == pytest.approx(want)


@pytest.mark.parametrize(("value", "want"), [(0.8, 0.8), (None, 0.0), (math.nan, 0.0), (-1.0, 0.0), (50.0, 0.0)])
def test_takeoff_acceptance_read_or_zero(value: float | None, want: float) -> None:
    notes: list[str] = []
    assert asyncio.run(read_takeoff_acceptance(ParamFc(value), notes.append)) == want  # type: ignore[arg-type]
    assert notes and TAKEOFF_ACCEPT_PARAM in notes[0]


def test_rnav_takes_over_at_the_missions_altitude_not_px4s_acceptance_short(
    sim_settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The mock completes a take-off NAV_MC_ALT_RAD (0.8 m) short, as PX4: asked for the altitude
    plus it, the control loop starts at the mission's 1.5 m (its first row, true height)."""
    alt = MISSION.takeoff_altitude_m
    res = fly_simulated(sim_settings, MISSION, load_world("empty"), seed=0)
    h0 = -res.recorder.column("down_m")[0]
    assert alt - 0.15 < h0 < alt + 0.3, h0

    async def unknown(*_a: object, **_k: object) -> float:
        return 0.0  # an autopilot whose NAV_MC_ALT_RAD cannot be read

    monkeypatch.setattr("app.flight.runtime.read_takeoff_acceptance", unknown)
    res = fly_simulated(sim_settings, MISSION, load_world("empty"), seed=0)
    assert -res.recorder.column("down_m")[0] < alt - 0.6  # taken over where the autopilot stopped
    assert res.summary.reached_goal
