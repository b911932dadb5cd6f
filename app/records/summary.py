"""The flight's summary (``summary.json``): one typed schema for every mode that flies.

``rnav sim``, ``rnav fly``, ``rnav serve`` and the benchmarks all produce a
:class:`FlightSummary`: the outcome (every mode), the record's figures (every mode), and the
fields only some modes know, ``None`` where a mode cannot know them (a real flight has no
ground truth: ``collided`` and ``min_clearance_m`` are ``None`` there, not ``False``).
Non-finite figures are written as JSON ``null`` and read back as ``None``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict


class _Schema(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Stats(_Schema):
    """Median, 95th percentile and largest of a per-step or per-frame figure (ms); ``None``:
    no sample."""

    median: float | None = None
    p95: float | None = None
    max: float | None = None


class RealTime(_Schema):
    """How the loops kept time in a wall-clock flight (``rnav fly``): setpoints sent, their gaps
    (ms: ``p50``, ``p99``, ``p99.9``, ``max``), NMPC steps and the fractions over budget / late,
    and the sends that bridged a late step."""

    setpoints_sent: int
    setpoint_gap_ms: dict[str, float | None]
    nmpc_steps: int
    nmpc_over_budget: float | None
    nmpc_late: float | None
    nmpc_ms_p99: float | None
    bridged_sends: int


class MockPx4Log(_Schema):
    """What ``rnav mock-px4`` saw of a flight over MAVLink (its truth log)."""

    setpoints_received: int
    modes: list[Any]
    malformed: int
    events: list[dict[str, Any]]
    setpoint_t_s: list[float]


class FlightSummary(_Schema):
    """The figures of one flight. Units in the names; times on the flight's clock."""

    # The outcome (every mode).
    reached_goal: bool
    mission_state: str
    mission_reason: str
    faults: list[str]
    sim_time_s: float
    time_to_goal_s: float | None
    wall_time_s: float
    world: str
    mission: str
    cruise_speed_m_s: float
    seed: int | None
    lockstep: bool
    rnav_version: str
    # The record's figures (every mode; rows where rnav commands the vehicle).
    min_cbf: float | None
    flight_time_s: float
    max_speed_m_s: float
    mean_speed_m_s: float
    path_length_m: float
    nmpc_ms: Stats
    perception_ms: Stats
    network_ms: Stats
    cbf_negative_fraction: float
    min_height_m: float | None
    ground_contact_s: float
    nmpc_failed_steps: int
    nmpc_softened_steps: int
    control_steps: int
    events: int
    moving_point_steps: int = 0  # control steps with a moving risk point constrained
    # The truth: a simulator's (or the mock autopilot's); None on a real flight.
    collided: bool | None = None
    min_clearance_m: float | None = None
    first_collision_t_s: float | None = None
    ground_impact_m_s: float | None = None
    obstacle_collision: bool | None = None
    ground_impact: bool | None = None
    achieved_speed_m_s: float | None = None
    risk_point_precision: float | None = None
    risk_points_total: int | None = None
    false_abort: bool | None = None
    # The mode's own.
    realism: str | None = None  # the simulator's: ideal or realistic (sim.realism)
    wall_over_sim: float | None = None
    render_ms: Stats | None = None
    realtime: RealTime | None = None
    autopilot: str | None = None
    mock_px4: MockPx4Log | None = None
    mission_id: str | None = None
    flight_id: str | None = None

    def verdict(self) -> str:
        """The flight in a few words: crashed into the ground, collided, touched the ground,
        reached the goal or not (the CLI's summary line and the report's title)."""
        if self.collided:
            hit_ground = not ((self.min_clearance_m if self.min_clearance_m is not None else -1.0) < 0)
            return f"CRASHED into the ground at {self.ground_impact_m_s or 0.0:.1f} m/s" if hit_ground else "COLLIDED"
        if self.ground_contact_s > 0:
            return f"TOUCHED the ground ({self.ground_contact_s:.2f} s)"
        return "reached the goal" if self.reached_goal else "did NOT reach the goal"

    @property
    def safe_success(self) -> bool:
        """Reached the goal without a contact (a flight with no truth: the goal alone)."""
        return self.reached_goal and not self.collided

    def to_json(self) -> str:
        """``summary.json``'s text (non-finite numbers as ``null``)."""
        return json.dumps(json_safe(self.model_dump(mode="python")), indent=2)

    @classmethod
    def load(cls, path: Path) -> FlightSummary:
        """A saved ``summary.json`` (raises ``pydantic.ValidationError`` naming the field)."""
        return cls.model_validate_json(Path(path).read_text())


def json_safe(x: Any) -> Any:
    """``x`` with numpy scalars and arrays as Python values and non-finite floats as ``None``."""
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    return x


def stats(xs: Any) -> Stats:
    """:class:`Stats` of the finite values of ``xs``."""
    a = np.asarray([x for x in xs if math.isfinite(x)], dtype=float)
    if a.size == 0:
        return Stats()
    return Stats(median=float(np.median(a)), p95=float(np.percentile(a, 95)), max=float(a.max()))
