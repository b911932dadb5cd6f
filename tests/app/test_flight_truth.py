"""The ground truth's verdicts on a flight: cruise speed, risk-point precision, false aborts,
ground contact, and the benchmark's failure causes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.__main__ import parse_seeds
from app.records import truth as ft
from app.records.record import FlightRecorder, _ground_time, summarize
from app.records.summary import FlightSummary
from app.verify.bench import flights as B
from sitl.world import WorldFile, build_world


def _world(*obstacles: dict) -> object:
    return build_world(WorldFile.model_validate({"obstacles": list(obstacles)}))


def test_cruise_speed_leaves_out_the_acceleration_and_the_braking() -> None:
    """A min-jerk-like course: 2 m/s for the first and last v^2/a_max = 4 m, 4 m/s in between."""
    v, a, L = 4.0, 4.0, 40.0
    d = v * v / a
    s = np.concatenate([np.arange(0.0, d, 0.02), np.arange(d, L - d, 0.04), np.arange(L - d, L, 0.02)])
    t = np.arange(len(s)) * 0.01
    p = np.stack([s, np.zeros_like(s), np.full_like(s, -1.5)], axis=1)
    fly = np.ones(len(s), dtype=bool)
    got = ft.cruise_speed(t, p, fly, np.array([0.0, 0.0, -1.5]), np.array([L, 0.0, -1.5]), v, a)
    assert got == pytest.approx(4.0, rel=0.01)
    fly[:] = False
    assert math.isnan(ft.cruise_speed(t, p, fly, p[0], np.array([L, 0.0, -1.5]), v, a))


def test_risk_point_precision_counts_points_on_surfaces() -> None:
    w = _world({"type": "cylinder", "north_m": 5.0, "east_m": 0.0, "radius_m": 0.5, "height_m": 4.0})
    on = [[4.5, 0.0, -1.5], [5.0, 0.6, -1.0], [5.0, -0.45, -2.0]]  # within 0.3 m of the trunk
    off = [[12.0, 0.0, -1.5]]  # open space: a phantom
    frac, n = ft.risk_point_precision(w, [(0.0, on, "raw"), (0.1, off, "completed"), (0.2, [], "raw")])
    assert n == 4 and frac == pytest.approx(0.75)
    assert math.isnan(ft.risk_point_precision(w, [])[0])


def test_false_abort_is_judged_by_the_truth() -> None:
    pole = {"type": "cylinder", "north_m": 10.0, "east_m": 0.0, "radius_m": 0.3, "height_m": 4.0}
    w = _world(pole)
    goal_in_pole = np.array([10.0, 0.3, -1.5])
    free_goal = np.array([14.0, 0.0, -1.5])
    assert not ft.false_abort(w, ["goal_blocked"], None, goal_in_pole, 0.5)
    assert ft.false_abort(w, ["goal_blocked"], None, free_goal, 0.5)
    assert ft.false_abort(w, ["no_progress"], np.array([5.0, 0.0, 0.0]), free_goal, 0.5)
    assert not ft.false_abort(w, ["depth_empty"], np.array([5.0, 0.0, 0.0]), free_goal, 0.5)


def test_ground_time_counts_only_rows_in_control() -> None:
    t = np.arange(10) * 0.1
    down = np.array([-1.5, -1.0, 0.0, 0.0, -0.5, -1.0, -1.5, 0.0, 0.0, 0.0])
    mask = np.array([True] * 7 + [False] * 3)  # the last rows: the autopilot's landing
    assert _ground_time(t, down, mask) == pytest.approx(0.2)


def _summary(**kw: object) -> FlightSummary:
    """A flight's summary that reached its goal safely, changed by ``kw``."""
    outcome: dict[str, object] = {
        "reached_goal": True,
        "mission_state": "done",
        "mission_reason": "",
        "faults": [],
        "sim_time_s": 10.0,
        "time_to_goal_s": 10.0,
        "wall_time_s": 1.0,
        "world": "forest",
        "mission": "m",
        "cruise_speed_m_s": 3.0,
        "seed": 0,
        "lockstep": True,
        "rnav_version": "test",
        "ground_impact": False,
        "obstacle_collision": False,
        "collided": False,
        "false_abort": False,
    }
    return summarize(FlightRecorder(), {**outcome, **kw})


def test_each_failed_flight_has_one_cause() -> None:
    assert B.failure_cause(_summary()) == "none"
    # Touching the ground fails a flight that reached the goal; it comes before an obstacle.
    assert B.failure_cause(_summary(ground_contact_s=0.05)) == "ground"
    assert B.failure_cause(_summary(ground_impact=True, collided=True, obstacle_collision=True)) == "ground"
    assert B.failure_cause(_summary(obstacle_collision=True, collided=True, reached_goal=False)) == "obstacle"
    aborted = {"reached_goal": False, "mission_state": "aborted"}
    assert B.failure_cause(_summary(**aborted, false_abort=True, faults=["no_progress"])) == "false_abort"
    assert B.failure_cause(_summary(**aborted, faults=["goal_blocked"])) == "abort"
    assert B.failure_cause(_summary(**aborted, faults=["time_limit"])) == "timeout"
    assert B.failure_cause(_summary(reached_goal=False, mission_state="flying")) == "timeout"


def test_seed_ranges() -> None:
    assert parse_seeds("3") == (0, 1, 2)
    assert parse_seeds("1000-1003") == (1000, 1001, 1002, 1003)
    for bad in ("0", "5-2", "a-b", "-3"):
        with pytest.raises(Exception, match="--seeds"):
            parse_seeds(bad)


def test_courses_grow_with_speed_in_the_generated_worlds() -> None:
    for wt in ("forest_medium", "poles"):
        base = B.goal_distance_m(wt, 7)
        assert B.goal_distance_m(wt, 7, 3.0) == base
        assert B.goal_distance_m(wt, 7, 10.0) == pytest.approx(2.0 * base)
        w, g = B.scenario(wt, 7, 10.0)
        assert 60.0 <= g[0] <= 80.0
        assert w.distance(g) > 1.0
    assert B.goal_distance_m("indoor", 7, 10.0) == B.goal_distance_m("indoor", 7)
