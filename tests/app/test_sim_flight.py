"""End-to-end simulated flights through the same runtime the drone runs."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import pytest

from app.__main__ import main
from app.records.events import EventKind
from app.records.record import COLUMNS
from app.settings import Settings
from app.simulate import fly_simulated, save
from sitl.world import WorldFile, build_world
from tests.missions import straight_north

REQUIRED_SUMMARY = {
    "reached_goal",
    "collided",
    "min_clearance_m",
    "min_cbf",
    "flight_time_s",
    "max_speed_m_s",
    "mean_speed_m_s",
    "path_length_m",
    "nmpc_ms",
    "perception_ms",
    "sim_time_s",
    "wall_time_s",
    "world",
    "mission",
    "seed",
    "rnav_version",
}


def test_short_flight_past_a_pole(sim_settings: Settings, tmp_path: Path) -> None:
    world = build_world(
        WorldFile.model_validate(
            {
                "name": "one_pole",
                "obstacles": [{"type": "cylinder", "north_m": 6.0, "east_m": 0.1, "radius_m": 0.25, "height_m": 5}],
            }
        )
    )
    mission = straight_north(12.0)
    res = fly_simulated(sim_settings, mission, world, seed=3)
    s = res.summary
    assert set(s.model_dump()) >= REQUIRED_SUMMARY
    assert s.reached_goal and not s.collided
    assert s.min_clearance_m > 0.1
    assert s.min_cbf >= 0.0
    assert s.mission_state == "done"
    assert 2.5 < s.max_speed_m_s < 5.0
    assert s.nmpc_ms.median > 0
    assert s.nmpc_failed_steps == 0
    folder = save(res, tmp_path / "run", report=True)
    for f in ("summary.json", "flight.csv", "record.json", "report.png"):
        assert (folder / f).stat().st_size > 0
    with open(folder / "flight.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert set(COLUMNS) <= set(rows[0])
    assert len(rows) > 200 * 6  # 200 Hz control for the whole flight
    json.loads((folder / "summary.json").read_text())


@pytest.mark.parametrize("detour", [True, False])
def test_a_wall_across_the_path_is_gone_round_not_stared_at(sim_settings: Settings, detour: bool) -> None:
    """A 2 m wide wall straight across the path: the CBFs stop the vehicle in front of it
    and, the reference pulling straight through, it may stay there (the CBF deadlock). The
    detour steps the reference sideways and the vehicle goes round; without it the vehicle
    hovers, safe but stuck, or slides round the wall's edge (this flight since the take-off
    ends at the mission's altitude): never a detour, never a contact."""
    world = build_world(
        WorldFile.model_validate(
            {
                "name": "wall",
                "obstacles": [
                    {"type": "box", "north_m": 8.0, "east_m": 0.0, "down_m": -3.0, "size_m": [0.3, 2.0, 6.0]}
                ],
            }
        )
    )
    mission = straight_north(16.0, 2.0, "through-the-wall", end="hold", time_limit_s=25.0)
    s = sim_settings if detour else sim_settings.with_overrides({"runtime": {"detour_offset_m": 0.0}})
    res = fly_simulated(s, mission, world, seed=0)
    detours = [e for e in res.recorder.events if e.kind == EventKind.DETOUR]
    assert not res.summary.collided
    if detour:
        assert res.summary.reached_goal and detours
    else:
        assert not detours
        assert res.summary.min_clearance_m > 0.25


@pytest.mark.slow
def test_default_mission_from_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`rnav sim` with no arguments: the default forest flight reaches the goal safely."""
    rc = main(["sim", "--out", str(tmp_path), "--run-name", "default", "-q"])
    out = capsys.readouterr().out
    assert "reached the goal" in out
    assert rc == 0
    s = json.loads((tmp_path / "default" / "summary.json").read_text())
    assert s["world"] == "forest" and s["mission"] == "default" and s["cruise_speed_m_s"] == 3.0
    assert s["realism"] == "realistic"  # rnav sim's default: the estimate, the camera link, the plant's errors
    assert s["reached_goal"] and not s["collided"]
    assert s["min_clearance_m"] >= 0.3  # the truth: real surfaces (0.52 m measured on 8ee04b6)
    # The barrier on the risk points holds to the realistic plant's errors: on 8ee04b6 the
    # vehicle, holding at the goal, came 0.49 m (h = -0.009 m^2) from a completion phantom it
    # was kept clear of in the plan (slack 0); 2.5 cm inside r_safe is the bound.
    assert s["min_cbf"] >= -0.025
    assert (tmp_path / "default" / "report.png").exists()
    assert (tmp_path / "latest").resolve() == (tmp_path / "default").resolve()


def test_rnav_sim_is_realistic_unless_told(tmp_path: Path) -> None:
    from app.settings import load_settings
    from app.simulate import with_realism

    assert with_realism(load_settings("sim"), ideal=False).sim.realism == "realistic"
    assert with_realism(load_settings("sim"), ideal=True).sim.realism == "ideal"
    f = tmp_path / "mine.yaml"
    f.write_text("sim: {realism: ideal}\n")
    assert with_realism(load_settings(f), ideal=False).sim.realism == "ideal"  # the file decides


def test_cli_help_and_bad_input(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as ei:
        main(["--help"])
    assert ei.value.code == 0
    assert "sim" in capsys.readouterr().out
    bad = tmp_path / "bad.yaml"
    bad.write_text("waypoints: []\n")
    assert main(["sim", "--mission", str(bad), "-q", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "waypoints" in err
    assert not any(tmp_path.glob("*/summary.json"))  # nothing flew


@pytest.mark.parametrize("controller", ["nmpc", "cbf_qp"])
def test_an_aborted_mission_brakes_where_it_is(sim_settings: Settings, controller: str) -> None:
    """Time limit mid-cruise: brake to the stop point ahead and land there, for the NMPC and
    for the benchmark's baselines alike (a baseline once flew back to the take-off point's
    hold at 14 m/s: its hold point was the one from before the flight)."""
    world = build_world(WorldFile.model_validate({"name": "open", "obstacles": []}))
    mission = straight_north(40.0, name="cut-short", time_limit_s=5.0)
    s = sim_settings.with_overrides({"runtime": {"controller": controller}})
    res = fly_simulated(s, mission, world, seed=0)
    assert res.summary.mission_state == "aborted" and "time_limit" in res.summary.faults
    t_abort = next(e.t_s for e in res.recorder.events if e.fault == "time_limit")
    it, i_n = COLUMNS.index("t_s"), COLUMNS.index("north_m")
    north = [r[i_n] for r in res.recorder.rows if r[it] >= t_abort]
    assert north[-1] >= north[0] - 0.1  # it did not turn back
    assert max(north) - north[0] < 3.0  # 3 m/s stops within ~1 m (5 m/s^2 brake)
    assert not res.sim.autopilot.armed and res.sim.autopilot.plant.on_ground


def _wall_flight(settings: Settings, width_m: float, seed: int) -> Any:
    """16 m north at 2 m/s through a 0.3 m thick, 6 m tall wall ``width_m`` wide across the path at 8 m."""
    wall = {"type": "box", "north_m": 8.0, "east_m": 0.0, "down_m": -3.0, "size_m": [0.3, width_m, 6.0]}
    world = build_world(WorldFile.model_validate({"name": "wide-wall", "obstacles": [wall]}))
    mission = straight_north(16.0, 2.0, "through-the-wall", end="hold", time_limit_s=25.0)
    return fly_simulated(settings, mission, world, seed=seed)


def test_a_wide_wall_across_the_path_is_never_flown_into(sim_settings: Settings) -> None:
    """A 6 m wide, 6 m tall wall across the path. Stopped in front of it, the detour steps the
    reference aside; a 1.2 m step is not past the wall's end, and the shifted reference ran on
    into the wall: with the camera's whole 69 deg view the NMPC, its barrier softened, followed
    it in (-0.34 m). Held short of the wall's measured points (``runtime.detour_hold_margin_m``),
    the step grows along it to its end (``runtime.detour_max_offset_m``) and the vehicle flies
    round it to the goal. Without the hold it does not get round: it flew into the wall until
    each point had its own slack in the softened QP (commit 16ad8ee); since then the barrier
    keeps it off the wall, it stalls there and the no-progress rule lands it."""
    res = _wall_flight(sim_settings, 6.0, 0)
    assert not res.summary.collided, res.summary.min_clearance_m
    assert res.summary.reached_goal
    unheld = sim_settings.with_overrides({"runtime": {"detour_hold_margin_m": None}})
    without = _wall_flight(unheld, 6.0, 0).summary
    assert not without.reached_goal
    assert without.collided or without.mission_reason == "no progress"


def test_the_detour_finds_the_end_of_a_wall_and_passes_it(sim_settings: Settings) -> None:
    """A 3 m wall: the 1.2 m step is short of its end plus r_safe. Once the step switched sides
    (2.4 m across the wall's face, nu near 1) the vehicle dashed along the wall into it (-0.35 m,
    320x240 camera, before the hold). Now the reference is held short of the wall, the step
    grows to the wall's end plus r_safe + 0.3 m as the camera uncovers it, the side does not flip
    while the vehicle is still sliding along, and it passes the end to the goal (clearance 0.30 m
    with one slack per node in the softened QP, 0.23 m with one per point, commit 16ad8ee)."""
    res = _wall_flight(sim_settings, 3.0, 0)
    assert not res.summary.collided, res.summary.min_clearance_m
    assert res.summary.reached_goal
    assert res.summary.min_clearance_m > 0.2
