"""Missions the tests fly: straight north from the take-off point, at 1.5 m."""

from __future__ import annotations

from typing import Any

from app.mission import Mission


def straight_north(north_m: float, speed_m_s: float = 3.0, name: str = "short", **extra: Any) -> Mission:
    """Take off to 1.5 m, fly ``north_m`` north at ``speed_m_s``; ``extra`` adds mission fields
    (``end``, ``time_limit_s``...)."""
    return Mission.model_validate(
        {
            "name": name,
            "takeoff_altitude_m": 1.5,
            "cruise_speed_m_s": speed_m_s,
            "waypoints": [{"north_m": north_m, "east_m": 0.0, "down_m": -1.5}],
            **extra,
        }
    )
