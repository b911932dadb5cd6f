"""The flight's typed events and summary: what the record writes is what a reader gets back."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pydantic
import pytest

from app.records.events import Event, EventKind
from app.records.record import FlightRecorder, summarize
from app.records.summary import FlightSummary, json_safe, stats

OUTCOME: dict[str, object] = {
    "reached_goal": True,
    "mission_state": "done",
    "mission_reason": "",
    "faults": [],
    "sim_time_s": 10.0,
    "time_to_goal_s": 9.5,
    "wall_time_s": 4.0,
    "world": "forest",
    "mission": "default",
    "cruise_speed_m_s": 3.0,
    "seed": 1,
    "lockstep": True,
    "rnav_version": "test",
}


def test_events_carry_their_fields_and_survive_the_record(tmp_path: Path) -> None:
    rec = FlightRecorder()
    rec.event(1.23456, EventKind.ACTION, "normal->brake", action="brake", reasons=["risk_points_stale"])
    rec.event(2.0, EventKind.FAULT, "camera stopped", fault="perception_stale")
    rec.event(3.0, EventKind.MISSION, "flying->done", state="done")
    with pytest.raises(ValueError):
        rec.event(4.0, "no_such_kind")  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        rec.event(4.0, EventKind.FAULT, "x", severity="high")  # a field no event has
    assert [e.kind for e in rec.events if e.kind == EventKind.ACTION] == [EventKind.ACTION]
    assert rec.events[0].reasons == ("risk_points_stale",)
    rec.save(tmp_path, summarize(rec, OUTCOME))
    saved = json.loads((tmp_path / "record.json").read_text())["events"]
    assert saved[0] == {
        "t_s": 1.2346,
        "kind": "action",
        "detail": "normal->brake",
        "action": "brake",
        "reasons": ["risk_points_stale"],
    }
    back = [Event.from_json(d) for d in saved]
    assert back[1:] == rec.events[1:] and back[0].action == "brake" and back[0].t_s == 1.2346


def test_the_summary_is_one_schema_and_round_trips(tmp_path: Path) -> None:
    rec = FlightRecorder()
    s = summarize(rec, {**OUTCOME, "collided": False, "min_clearance_m": math.inf})
    assert isinstance(s, FlightSummary) and s.safe_success and s.control_steps == 0
    assert s.nmpc_ms.median is None  # no step: no figure, not a made-up 0
    rec.save(tmp_path, s)
    text = (tmp_path / "summary.json").read_text()
    assert '"min_clearance_m": null' in text  # inf is not JSON
    back = FlightSummary.load(tmp_path / "summary.json")
    assert json_safe(back.model_dump()) == json_safe(s.model_dump())  # non-finite figures read back as None
    assert back.min_cbf is None and s.min_cbf == math.inf
    # A real flight has no truth: collided is unknown (None), which is not a safe success claim.
    real = summarize(FlightRecorder(), OUTCOME)
    assert real.collided is None and real.min_clearance_m is None and real.safe_success


def test_the_summary_rejects_what_it_does_not_know() -> None:
    with pytest.raises(pydantic.ValidationError, match="min_clearence_m"):
        summarize(FlightRecorder(), {**OUTCOME, "min_clearence_m": 0.3})
    bad = {**OUTCOME}
    del bad["mission_state"]
    with pytest.raises(pydantic.ValidationError, match="mission_state"):
        summarize(FlightRecorder(), bad)


def test_stats_ignore_non_finite_samples() -> None:
    st = stats([1.0, 2.0, math.nan, math.inf, 3.0])
    assert (st.median, st.max) == (2.0, 3.0) and st.p95 == pytest.approx(np.percentile([1, 2, 3], 95))
    assert stats([]).median is None


def test_the_verdict_names_the_worst_that_happened() -> None:
    def v(**kw: object) -> str:
        return summarize(FlightRecorder(), {**OUTCOME, **kw}).verdict()

    assert v(collided=False) == "reached the goal"
    assert v(reached_goal=False, collided=False) == "did NOT reach the goal"
    assert v(collided=True, min_clearance_m=-0.1) == "COLLIDED"
    assert v(collided=True, min_clearance_m=0.4, ground_impact_m_s=3.0) == "CRASHED into the ground at 3.0 m/s"


def test_flight_csv_keeps_a_real_time_clock_to_the_control_step() -> None:
    """A real-time flight's clock reads ~1e5 s (monotonic): its rows stay 5 ms apart in
    flight.csv (six digits gave ten rows one 0.1 s stamp); lock-step times read as before."""
    rec = FlightRecorder()
    for t in (90684.600, 90684.605, 90684.610, 12.345, 0.005):
        rec.row(t_s=t, north_m=1.0 / 3.0)
    lines = rec.csv_text().splitlines()[1:]
    assert [ln.split(",")[0] for ln in lines] == ["90684.6", "90684.605", "90684.61", "12.345", "0.005"]
    assert lines[0].split(",")[1] == "0.333333"  # other values keep six digits


def test_the_path_and_mean_speed_do_not_count_an_estimates_noise() -> None:
    """10 s north at 2 m/s, rows at 200 Hz whose positions scatter by 5 cm (a real-time flight
    records the autopilot's estimate): 20 m and 2 m/s, not the noise's ~60 m (differences summed)."""
    rng = np.random.default_rng(0)
    rec = FlightRecorder()
    for k in range(2001):
        t = 0.005 * k
        p = np.array([2.0 * t, 0.0, -1.5]) + rng.normal(0.0, 0.05, 3)
        v = np.array([2.0, 0.0, 0.0]) + rng.normal(0.0, 0.02, 3)
        rec.row(
            t_s=t,
            north_m=p[0],
            east_m=p[1],
            down_m=p[2],
            vn_m_s=v[0],
            ve_m_s=v[1],
            vd_m_s=v[2],
            mission_state="flying",
            action="normal",
        )
    s = summarize(rec, OUTCOME)
    assert s.path_length_m == pytest.approx(20.0, rel=0.01)
    assert s.mean_speed_m_s == pytest.approx(2.0, rel=0.01)
