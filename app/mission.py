"""Mission files and the mission state machine.

A mission (config/missions/*.yaml) is what the drone flies, simulated or real: climb to
the take-off altitude above the take-off point, fly the waypoints (local NED, metres,
origin at the take-off point) at the cruise speed, then land or hold. An optional
geofence bounds every waypoint; a mission that leaves it is rejected before anything moves.
"""

from __future__ import annotations

import enum
import math
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from app.core.types import FloatArray
from app.core.yamlio import parse_yaml_text, read_yaml_file, validate_document

MISSIONS_DIR = Path(__file__).resolve().parent.parent / "config" / "missions"
MAX_WAYPOINTS = 500


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Waypoint(_Strict):
    north_m: float = Field(ge=-10_000, le=10_000)
    east_m: float = Field(ge=-10_000, le=10_000)
    down_m: float = Field(ge=-500, le=10, description="NED down, m: altitude above the take-off point is -down_m")
    yaw_deg: float | None = Field(None, ge=-360, le=360, description="heading on arrival; null faces along the leg")


class Geofence(_Strict):
    max_distance_m: float = Field(100.0, gt=0, le=10_000, description="horizontal distance from take-off, m")
    max_altitude_m: float = Field(10.0, gt=0, le=500, description="altitude above take-off, m")
    min_altitude_m: float = Field(0.3, ge=0, description="lowest waypoint altitude allowed, m")


class Mission(_Strict):
    """A mission file."""

    name: str = Field("mission", min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.\- ]+$")
    takeoff_altitude_m: float = Field(1.5, ge=0.5, le=100, description="climb to this above the take-off point, m")
    cruise_speed_m_s: float = Field(3.0, gt=0, le=15, description="cruise speed along the path, m/s")
    accel_max_m_s2: float = Field(4.0, gt=0, le=20, description="reference acceleration limit, m/s^2")
    waypoints: list[Waypoint] = Field(min_length=1, max_length=MAX_WAYPOINTS)
    end: Literal["land", "hold"] = Field("land", description="what to do at the last waypoint")
    goal_radius_m: float = Field(1.0, gt=0, le=20, description="the goal is reached within this distance, m")
    time_limit_s: float | None = Field(None, gt=0, le=3600, description="abort (hold, then land) after this, s")
    geofence: Geofence | None = None

    @model_validator(mode="after")
    def _inside_geofence(self) -> Mission:
        fence = self.geofence
        if fence is None:
            return self
        bad = []
        for i, w in enumerate(self.waypoints):
            alt = -w.down_m
            if math.hypot(w.north_m, w.east_m) > fence.max_distance_m:
                bad.append(f"waypoints.{i} is {math.hypot(w.north_m, w.east_m):.1f} m from take-off")
            if alt > fence.max_altitude_m or alt < fence.min_altitude_m:
                bad.append(f"waypoints.{i} altitude {alt:.1f} m is outside the geofence")
        if self.takeoff_altitude_m > fence.max_altitude_m:
            bad.append("takeoff_altitude_m is above the geofence")
        if bad:
            raise ValueError("outside the geofence: " + "; ".join(bad))
        return self

    def path_m(self) -> FloatArray:
        """(n+1, 3) NED path: the point above take-off, then the waypoints."""
        pts = [[0.0, 0.0, -self.takeoff_altitude_m]]
        pts += [[w.north_m, w.east_m, w.down_m] for w in self.waypoints]
        return np.array(pts, dtype=float)

    def yaw_rad(self) -> FloatArray | None:
        """Per-point yaw (n+1,), rad, if every waypoint gives one; None faces along the legs."""
        if any(w.yaw_deg is None for w in self.waypoints):
            return None
        yaws = [math.radians(w.yaw_deg) for w in self.waypoints if w.yaw_deg is not None]
        return np.radians([0.0]) if not yaws else np.array([yaws[0], *yaws])

    def with_speed(self, cruise_m_s: float) -> Mission:
        return self.model_copy(update={"cruise_speed_m_s": cruise_m_s})


def resolve_mission(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    return MISSIONS_DIR / f"{name_or_path}.yaml"


def load_mission(name_or_path: str | Path) -> Mission:
    """Load and validate a mission file; raises :class:`app.core.yamlio.InputError`."""
    path = resolve_mission(name_or_path)
    mission: Mission = validate_document(Mission, read_yaml_file(path, "mission"), str(path), "mission")
    return mission


def parse_mission(data: bytes | str, source: str = "upload") -> Mission:
    """Validate a mission document given as bytes (e.g. an HTTP upload)."""
    mission: Mission = validate_document(Mission, parse_yaml_text(data, source, "mission"), source, "mission")
    return mission


class MissionState(str, enum.Enum):
    """States of a mission, in order; ABORTED and FAILED are terminal alternatives to DONE."""

    IDLE = "idle"
    CONNECTING = "connecting"
    ARMING = "arming"
    TAKING_OFF = "taking_off"
    STARTING_OFFBOARD = "starting_offboard"
    FLYING = "flying"
    HOLDING = "holding"
    BRAKING = "braking"
    LANDING = "landing"
    DONE = "done"
    ABORTED = "aborted"
    FAILED = "failed"

    @property
    def terminal(self) -> bool:
        return self in (MissionState.DONE, MissionState.ABORTED, MissionState.FAILED)
