"""Every fault of the control path, injected into a simulated flight: the defined response, in time.

The flight: the shipped ``poles`` world, 14 m north at 3 m/s; the fault 2 s into offboard
flight (about 4 m in, poles ahead). Each test checks no collision, the defined safe response
(its first marker in the flight record) within the fault's reaction limit, the mission's end
state, and a line in the flight record; some check more (nothing commanded after a stop,
never fighting the pilot, landed and disarmed after a land).
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from app.records.events import Event, EventKind
from app.settings import Settings, load_settings
from app.simulate import SimResult, fly_simulated
from app.verify.faults import FAULTS, Fault, injector, markers, reaction_s, thrust_times
from sitl.autopilot import Event as AutopilotEvent
from sitl.world import load_world
from tests.missions import straight_north

SHORT = straight_north(14.0, end="hold")


def _fly(fault: Fault, settings: Settings | None = None) -> SimResult:
    s = settings or load_settings("sim")
    return fly_simulated(s, SHORT, load_world("poles"), seed=1, faults=injector(fault), realtime=fault.realtime)


def _ap_events(res: SimResult) -> list[AutopilotEvent]:
    return res.sim.autopilot.events


def _modes_from(res: SimResult, t_s: float) -> list[str]:
    """The autopilot's mode changes ("a->b") at or after ``t_s`` (the autopilot's clock: float sums)."""
    return [e.detail for e in _ap_events(res) if e.kind == "mode" and e.t_s >= t_s - 1e-6]


def _back_in_offboard(modes: list[str]) -> bool:
    return any(m.split("->")[1].startswith("offboard") for m in modes)


def _speed_at(res: SimResult, t_s: float) -> float:
    """Ground-truth speed in the flight record at ``t_s``, m/s."""
    from app.records.record import COLUMNS

    i_t, i_v = COLUMNS.index("t_s"), [COLUMNS.index(c) for c in ("vn_m_s", "ve_m_s", "vd_m_s")]
    row = min(res.recorder.rows, key=lambda r: abs(r[i_t] - t_s))
    return math.sqrt(sum(row[i] ** 2 for i in i_v))


LOCKSTEP = [n for n, f in FAULTS.items() if not f.realtime]


@pytest.mark.parametrize("name", LOCKSTEP)
def test_fault_gets_its_defined_response(name: str) -> None:
    fault = FAULTS[name]
    # The hover-thrust estimate learns near hover only: at the goal, 3 s of it (1 s is the
    # default hold) are what thrust_sag's check below needs, whatever the avoidance flew before.
    hold = {"runtime": {"hold_before_land_s": 3.0}} if name == "thrust_sag" else None
    res = _fly(fault, load_settings("sim").with_overrides(hold) if hold else None)
    s = res.summary
    ev = res.recorder.events
    assert not s.collided, (name, s.min_clearance_m)
    assert s.mission_state in fault.outcomes, (name, s.mission_state, s.mission_reason)
    assert any(e.kind == EventKind.INJECT for e in ev)
    t_inj = next(e.t_s for e in ev if e.kind == EventKind.INJECT)
    if fault.safe:
        react = reaction_s(fault, ev, _ap_events(res))
        assert math.isfinite(react), (name, markers(ev, _ap_events(res)))
        assert react <= fault.max_reaction_s, (name, react)
        after = [e for e in ev if e.t_s >= t_inj and e.kind in (EventKind.FAULT, EventKind.ACTION)]
        assert after, "the flight record says nothing about the fault"
    if "done" in fault.outcomes:
        assert s.reached_goal
        if any(m in ("action:brake", "action:bridge") for m in fault.safe) and any(
            e.kind == EventKind.ACTION and e.detail.startswith("brake") and e.action == "normal" for e in ev
        ):
            # Resumed from a brake: a fresh reference from where the vehicle stopped.
            assert any(e.kind == EventKind.REPLAN for e in ev), name
    if "action:stop" in fault.safe:
        # rnav stopped commanding at once and never took control back.
        modes_after = _modes_from(res, t_inj)
        assert modes_after and not _back_in_offboard(modes_after), modes_after
    if name == "rc_takeover":
        assert res.sim.autopilot.mode.value == "position"  # the pilot keeps the vehicle
    if name == "thrust_loss":
        # Landed because the thrust watch saw the thrust lost, not for anything else, and disarmed.
        assert any(e.kind == EventKind.FAULT and "thrust lost" in e.detail for e in ev), after
        assert not res.sim.autopilot.armed and res.sim.autopilot.plant.on_ground
    if name == "thrust_sag":  # under the thrust watch's ratio: no landing, the estimate at its limit
        assert not any(e.kind == EventKind.FAULT and "thrust lost" in e.detail for e in ev)
        assert s.mission_state == "done"
        h = res.recorder.column("hover_thrust")  # pinned at MPC_THR_HOVER 0.25 + 30 %: it flies a little low
        assert np.nanmax(h) == pytest.approx(0.25 * 1.3)
    if name in ("camera_stop", "depth_blind"):
        assert not res.sim.autopilot.armed and res.sim.autopilot.plant.on_ground  # braked, then landed
        # Braking means stopping: 1.5 s after the brake (from 3 m/s) the vehicle is nearly at rest.
        t_brake = next(e.t_s for e in ev if e.kind == EventKind.ACTION and e.action == "brake")
        assert _speed_at(res, t_brake + 1.5) < 0.3, _speed_at(res, t_brake + 1.5)


def test_without_the_thrust_watch_the_ground_watch_lands_a_thrust_loss() -> None:
    """The second line: with runtime.thrust_loss_ratio out of reach a deeper loss (0.35 of the
    thrust: hovering needs 2.9 x MPC_THR_HOVER, full thrust lifts 1.4 x the weight) sinks the
    vehicle to the ground, where it is held while rnav commands a climb; the ground watch lands
    it. (At thrust_loss's 0.42 the NMPC's ground barrier may catch the vehicle 0.1 m up and fly
    it on low, off the ground: the first line's case.)"""
    s = load_settings("sim").with_overrides({"runtime": {"thrust_loss_ratio": 10.0}})
    res = _fly(dataclasses.replace(FAULTS["thrust_loss"], apply=thrust_times(0.35)), s)
    ev = res.recorder.events
    assert not res.summary.collided and res.summary.mission_state == "aborted"
    assert not any(e.kind == EventKind.FAULT and "thrust lost" in e.detail for e in ev)
    assert any(e.kind == EventKind.FAULT and "on the ground" in e.detail for e in ev), [e.detail for e in ev]
    assert not res.sim.autopilot.armed and res.sim.autopilot.plant.on_ground


@pytest.mark.slow
def test_a_step_over_budget_but_not_late_is_flown() -> None:
    """nmpc.late_ms, not budget_ms, decides what is flown: steps of 8 ms (twice the 4 ms
    budget, charged to the simulated clock) are flown as they come, never bridged or failed."""
    import dataclasses

    from app.verify.faults import _controller

    d = Settings().nmpc
    assert d.budget_ms < 8.0 < d.late_ms
    fault = dataclasses.replace(FAULTS["nmpc_slow"], apply=_controller("slow", slow_ms=8.0), safe=())
    res = _fly(fault)
    actions = [e.detail for e in res.recorder.events if e.kind == EventKind.ACTION]
    assert not any("bridge" in a for a in actions), actions
    assert "nmpc_failed" not in res.summary.faults, res.summary.faults
    assert res.summary.mission_state == "done" and res.summary.reached_goal


@pytest.mark.realtime
def test_nmpc_over_budget_in_real_time_is_bridged() -> None:
    """The same fault on the wall clock: the steps really take 10 ms (time.sleep) and the
    budget is checked against the measured solve time.

    The simulator shares the 2 cores in real time. A machine that stalls the control loop past
    runtime.setpoint_max_age_s (CI once held it 369 ms, before or at the injection) trips the
    stale-setpoint guard instead, a different fault: that flight must end the guard's way (rnav
    stops commanding, the vehicle lands, no collision) and says nothing about the bridge, so it
    is flown again, at most 3 times in all. The supervisor may also abort a flight (once in a
    fresh clone's test run): landing is accepted too; a collision or a late reaction never is."""
    import dataclasses

    fault = dataclasses.replace(FAULTS["nmpc_slow"], realtime=True)
    starved: list[str] = []
    for _ in range(3):
        res = _fly(fault)
        s = res.summary
        ev = res.recorder.events
        ap = res.sim.autopilot
        assert not s.collided
        if "setpoint_stale" not in s.faults:
            break
        # The guard's end: commanding stopped, the vehicle landing or landed, never back in offboard.
        t_stale = next(e.t_s for e in ev if e.kind == EventKind.FAULT and e.fault == "setpoint_stale")
        modes = _modes_from(res, t_stale)
        assert not _back_in_offboard(modes), modes
        assert ap.mode.value == "land" or (not ap.armed and ap.plant.on_ground), ap.mode.value
        starved.append(f"stale at {t_stale - ev[0].t_s:.2f} s: {s.faults}")
    else:
        pytest.fail(f"the machine starved the control loop in every flight: {starved}")
    react = reaction_s(fault, ev, _ap_events(res))
    seen = [(round(t - ev[0].t_s, 3), m) for t, m in markers(ev, [])] + [
        (round(e.t_s - ev[0].t_s, 3), e.kind.value) for e in ev if e.kind in (EventKind.INJECT, EventKind.INJECT_END)
    ]
    assert react <= fault.max_reaction_s, (react, sorted(seen), starved)
    if s.mission_state == "aborted":
        assert s.mission_reason or s.faults, s
        assert ap.mode.value == "land" or (not ap.armed and ap.plant.on_ground), (ap.mode.value, s.mission_reason)
    else:
        assert s.mission_state in fault.outcomes and s.reached_goal, (s.mission_state, s.mission_reason)


def test_no_fault_no_response() -> None:
    """The same flight without a fault: no fault line, no fallback action (no false alarms)."""
    res = fly_simulated(load_settings("sim"), SHORT, load_world("poles"), seed=1)
    assert res.summary.reached_goal and not res.summary.collided
    assert res.summary.faults == []
    actions = [e.detail for e in res.recorder.events if e.kind == EventKind.ACTION]
    assert actions == [], actions


@pytest.mark.parametrize("then", ["land", "hold"])
def test_goal_inside_an_obstacle_holds_then_the_configured_action(sim_settings: Settings, then: str) -> None:
    """An unsafe mission: the goal is inside a pole. Seen blocked: brake, hold, then land or hold."""
    wp = SHORT.waypoints[0].model_copy(update={"north_m": 6.0})
    m = SHORT.model_copy(update={"waypoints": [wp], "goal_radius_m": 0.3})  # unreachable without contact
    s = sim_settings.with_overrides({"runtime": {"unsafe_mission_action": then}})
    res = fly_simulated(s, m, load_world("poles"), seed=1)  # a pole stands at (6, 0)
    ev = res.recorder.events
    assert not res.summary.collided and res.summary.min_clearance_m > 0.2
    assert res.summary.mission_state == "aborted" and res.summary.faults == ["goal_blocked"]
    t_fault = next(e.t_s for e in ev if e.kind == EventKind.FAULT)
    assert any(e.kind == EventKind.ACTION and e.detail == "normal->brake" and 0 <= e.t_s - t_fault < 0.02 for e in ev)
    assert _speed_at(res, t_fault + 1.9) < 0.3  # held still before the action
    ap = res.sim.autopilot
    if then == "land":
        assert not ap.armed and ap.plant.on_ground
    else:
        assert ap.armed and ap.mode.value == "hold" and not ap.plant.on_ground


def test_no_progress_holds_then_lands(sim_settings: Settings) -> None:
    """A wall across the path with no way round (detour off): no progress for no_progress_s."""
    from sitl.world import WorldFile, build_world

    wall = {"type": "box", "north_m": 6.0, "east_m": 0.0, "down_m": -3.0, "size_m": [0.3, 30.0, 6.0]}
    world = build_world(WorldFile.model_validate({"name": "wall", "obstacles": [wall]}))
    s = sim_settings.with_overrides({"runtime": {"no_progress_s": 4.0, "detour_offset_m": 0.0}})
    res = fly_simulated(s, SHORT, world, seed=1)
    assert not res.summary.collided
    assert res.summary.mission_state == "aborted" and res.summary.faults == ["no_progress"]
    assert not res.sim.autopilot.armed and res.sim.autopilot.plant.on_ground


def test_empty_depth_brakes_and_lands_when_configured() -> None:
    """perception.empty_depth_blind_s set: a sensor that reads nothing for good is blind.

    Flown between two walls that are always within the sensor's 3 m (at 1.5 m the open poles
    world reads nothing at all: with this setting that alone is blind, as it should be)."""
    import dataclasses

    from sitl.world import WorldFile, build_world

    walls = [
        {"type": "box", "north_m": 10.0, "east_m": e, "down_m": -2.0, "size_m": [40.0, 0.2, 4.0]} for e in (-1.6, 1.6)
    ]
    world = build_world(WorldFile.model_validate({"name": "corridor", "obstacles": walls}))
    s = load_settings("sim").with_overrides({"perception": {"empty_depth_blind_s": 0.5}})
    fault = dataclasses.replace(FAULTS["depth_empty"], duration_s=None, revert=None)
    res = fly_simulated(s, SHORT, world, seed=1, faults=injector(fault))
    ev = res.recorder.events
    assert not res.summary.collided
    assert "depth_empty" in res.summary.faults
    assert next(e.t_s for e in ev if e.kind == EventKind.FAULT) > next(e.t_s for e in ev if e.kind == EventKind.INJECT)
    t_inj = next(e.t_s for e in ev if e.kind == EventKind.INJECT)
    brakes = [e.t_s - t_inj for e in ev if e.kind == EventKind.ACTION and e.action == "brake"]
    assert any(0.5 < dt < 0.5 + 0.25 + 0.1 for dt in brakes), brakes  # empty 0.5 s, then stale 0.25 s
    assert res.summary.mission_state == "aborted"
    assert not res.sim.autopilot.armed and res.sim.autopilot.plant.on_ground


def test_bench_counts_only_the_collisions_a_fault_causes() -> None:
    from app.verify.bench.faults import _summarise

    reference = {0: {"seed": 0, "collided": True}, 1: {"seed": 1, "collided": False}}
    rows = [
        {"fault": "x", "seed": 0, "collided": True, "reaction_ms": 10.0},
        {"fault": "x", "seed": 1, "collided": True, "reaction_ms": 30.0},
        {"fault": "x", "seed": 2, "collided": False, "reaction_ms": None},
    ]
    d = _summarise(rows, reference)
    assert d["flights"] == 3 and d["collisions"] == 2 and d["collisions_caused"] == 1
    assert d["reaction_ms_median"] == 20.0 and d["reaction_ms_max"] == 30.0


def test_reaction_is_zero_when_the_response_is_already_in_force() -> None:
    """Actions are recorded on change: bridging before the injection is the response at once."""
    fault = FAULTS["nmpc_slow"]
    ev = [
        Event(1.995, EventKind.ACTION, "normal->bridge", action="bridge"),
        Event(2.0, EventKind.INJECT, "nmpc_slow", fault="nmpc_slow"),
        Event(2.06, EventKind.ACTION, "bridge->brake_fallback", action="brake_fallback"),
        Event(2.61, EventKind.ACTION, "normal->bridge", action="bridge"),
    ]
    assert reaction_s(fault, ev, []) == 0.0
    ev[0] = Event(1.995, EventKind.ACTION, "bridge->normal", action="normal")
    assert reaction_s(fault, ev, []) == pytest.approx(0.61)
    assert reaction_s(fault, ev[1:2], []) == math.inf


def test_the_bench_puts_the_unsafe_goal_inside_a_trunk_on_the_path() -> None:
    from app.verify.bench.faults import WORLD, goal_in_a_trunk
    from app.verify.bench.flights import scenario

    for seed in range(3):
        world, goal = scenario(WORLD, seed)
        g = goal_in_a_trunk(world, goal)
        assert world.distance(g) < 0  # inside
        assert 0.3 * goal[0] < g[0] < 0.7 * goal[0] and g[2] == goal[2]


@pytest.mark.parametrize("controller", ["cbf_qp", "tracking"])
def test_the_baselines_obey_the_supervisor(controller: str) -> None:
    """Stale perception brakes a baseline as it brakes the NMPC: the same decision, recorded, and
    the vehicle slows to a hover before the land that follows (before this, the baselines
    skipped the supervisor and flew on blind)."""
    fault = FAULTS["camera_stop"]
    s = load_settings("sim").with_overrides({"runtime": {"controller": controller}})
    res = _fly(fault, s)
    ev = res.recorder.events
    t_inj = next(e.t_s for e in ev if e.kind == EventKind.INJECT)
    brakes = [e for e in ev if e.kind == EventKind.ACTION and e.action == "brake" and e.t_s >= t_inj]
    assert brakes, [e for e in ev if e.kind == EventKind.ACTION]
    assert brakes[0].t_s - t_inj <= fault.max_reaction_s
    assert _speed_at(res, brakes[0].t_s + 1.5) < 0.5
    assert any(e.kind == EventKind.FAULT and e.fault == "land" for e in ev)


def test_the_fault_bench_flies_the_control_path_faults_in_the_moving_worlds(tmp_path) -> None:
    """The reference set holds the moving-obstacle worlds: every control-path fault and the
    reference flown there too (the mission and process faults in the forest only), each row
    naming its world, resumed per (fault, seed, world); a camera stall while people cross the
    path is braked through without a collision."""
    from app.verify.bench.faults import WORLD, WORLDS, _fly_all, _jobs

    jobs, _ = _jobs(False, 1, None, True)
    assert {w for _n, _s, w in jobs} == set(WORLDS) and "dynamic_crossing" in WORLDS
    for w in WORLDS:
        assert {n for n, _s, ww in jobs if ww == w} >= {"none", *LOCKSTEP}
    assert {w for n, _s, w in jobs if n in ("goal_in_obstacle", "sigkill", "sigterm")} == {WORLD}
    with pytest.raises(ValueError, match="unknown world 'forest'"):
        _jobs(False, 1, None, True, ["forest"])

    log = tmp_path / "faults.jsonl"
    log.write_text(json.dumps({"fault": "none", "seed": 0, "world": "dynamic_crossing", "collided": False}) + "\n")
    rows = _fly_all([("none", 0, "dynamic_crossing"), ("camera_stall", 0, "dynamic_crossing")], log)
    assert rows[("none", "dynamic_crossing")][0] == {
        "fault": "none",
        "seed": 0,
        "world": "dynamic_crossing",
        "collided": False,
    }
    (r,) = rows[("camera_stall", "dynamic_crossing")]
    assert r["world"] == "dynamic_crossing" and not r["crashed"]
    assert not r["collided"] and r["safe_response"] and r["outcome_as_defined"], r
    assert len(log.read_text().splitlines()) == 2
