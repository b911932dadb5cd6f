"""How an obstacle of a world file moves (``motion:``), as a position offset over time.

Time ``t_s`` is the simulation's, from its start (s). An obstacle's reference point is its
declared position: a cylinder's foot (north, east, 0), a box's or a sphere's centre. Each
model gives the offset (3,) NED m of that point from the declared position, and its rate
(the obstacle's velocity, m/s); the obstacle translates (it does not turn).

- ``{type: linear, velocity_m_s: [n, e, d], start_s, stop_s}``: at rest until ``start_s``,
  then at constant velocity until ``stop_s`` (default: forever);
- ``{type: waypoints, points_m: [[n, e, d], ...], speed_m_s, start_s, loop}``: from the first
  point (which must be the declared position) through the others at ``speed_m_s``; with
  ``loop`` back to the first and round again, else it stays at the last;
- ``{type: pendulum, pivot_m: [n, e, d], length_m, amplitude_deg, period_s, axis_deg,
  phase_deg}``: hanging ``length_m`` below the pivot (the declared position must be there),
  swinging in the vertical plane of heading ``axis_deg`` (90: east-west), the angle from the
  vertical ``amplitude_deg * sin(2 pi t / period_s + phase)``; boxes and spheres only.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from app.core.types import FloatArray

Vec3 = tuple[float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class LinearMotion(_Strict):
    type: Literal["linear"]
    velocity_m_s: Vec3
    start_s: float = Field(0.0, ge=0, le=3600)
    stop_s: float | None = Field(None, ge=0, le=3600)

    @model_validator(mode="after")
    def _check(self) -> LinearMotion:
        if max(abs(v) for v in self.velocity_m_s) > 50:
            raise ValueError("velocity_m_s entries must be within +-50 m/s")
        if self.stop_s is not None and self.stop_s < self.start_s:
            raise ValueError("stop_s must not be before start_s")
        return self

    def offset(self, t_s: float) -> FloatArray:
        end = math.inf if self.stop_s is None else self.stop_s
        moving = min(max(t_s, self.start_s), end) - self.start_s
        return np.asarray(self.velocity_m_s, dtype=float) * moving

    def velocity(self, t_s: float) -> FloatArray:
        end = math.inf if self.stop_s is None else self.stop_s
        return np.asarray(self.velocity_m_s, dtype=float) * float(self.start_s <= t_s < end)


class WaypointsMotion(_Strict):
    type: Literal["waypoints"]
    points_m: list[Vec3] = Field(min_length=2, max_length=100)
    speed_m_s: float = Field(gt=0, le=50)
    start_s: float = Field(0.0, ge=0, le=3600)
    loop: bool = False

    @model_validator(mode="after")
    def _check(self) -> WaypointsMotion:
        if max(abs(c) for p in self.points_m for c in p) > 1e4:
            raise ValueError("points_m coordinates must be within +-1e4 m")
        if self._length() <= 0:
            raise ValueError("points_m must not all be the same point")
        return self

    def _path(self) -> FloatArray:
        pts = np.asarray(self.points_m, dtype=float)
        return np.vstack([pts, pts[:1]]) if self.loop else pts

    def _length(self) -> float:
        return float(np.linalg.norm(np.diff(self._path(), axis=0), axis=1).sum())

    def _along(self, t_s: float) -> tuple[FloatArray, FloatArray]:
        """Position (3,) on the path and the unit direction there (zero when stopped)."""
        path = self._path()
        seg = np.diff(path, axis=0)
        lens = np.linalg.norm(seg, axis=1)
        total = float(lens.sum())
        s = max(t_s - self.start_s, 0.0) * self.speed_m_s
        if self.loop:
            s = s % total
        elif s >= total:
            return path[-1], np.zeros(3)
        moving = t_s >= self.start_s
        for a, d, ln in zip(path[:-1], seg, lens, strict=True):
            if ln > 0 and s <= ln:
                return a + d * (s / ln), (d / ln) * float(moving)
            s -= ln
        return path[-1], np.zeros(3)

    def offset(self, t_s: float) -> FloatArray:
        return self._along(t_s)[0] - np.asarray(self.points_m[0], dtype=float)

    def velocity(self, t_s: float) -> FloatArray:
        return self._along(t_s)[1] * self.speed_m_s


class PendulumMotion(_Strict):
    type: Literal["pendulum"]
    pivot_m: Vec3
    length_m: float = Field(gt=0, le=100)
    amplitude_deg: float = Field(gt=0, le=90)
    period_s: float = Field(gt=0, le=600)
    axis_deg: float = Field(90.0, ge=-360, le=360)
    phase_deg: float = Field(0.0, ge=-360, le=360)

    def _angle(self, t_s: float) -> tuple[float, float]:
        """The angle from the vertical (rad) and its rate (rad/s)."""
        w = 2 * math.pi / self.period_s
        a, ph = math.radians(self.amplitude_deg), math.radians(self.phase_deg)
        return a * math.sin(w * t_s + ph), a * w * math.cos(w * t_s + ph)

    def _axis(self) -> FloatArray:
        y = math.radians(self.axis_deg)
        return np.array([math.cos(y), math.sin(y), 0.0])

    def rest(self) -> FloatArray:
        """Where the obstacle hangs at rest (3,) NED m: its declared position."""
        return np.asarray(self.pivot_m, dtype=float) + np.array([0.0, 0.0, self.length_m])

    def position(self, t_s: float) -> FloatArray:
        th, _ = self._angle(t_s)
        return np.asarray(self.pivot_m, dtype=float) + self.length_m * (
            math.sin(th) * self._axis() + np.array([0.0, 0.0, math.cos(th)])
        )

    def offset(self, t_s: float) -> FloatArray:
        return self.position(t_s) - self.rest()

    def velocity(self, t_s: float) -> FloatArray:
        th, dth = self._angle(t_s)
        return self.length_m * dth * (math.cos(th) * self._axis() + np.array([0.0, 0.0, -math.sin(th)]))


Motion = Annotated[LinearMotion | WaypointsMotion | PendulumMotion, Field(discriminator="type")]


def check_start(motion: Motion, position_m: FloatArray, kind: str) -> None:
    """Raises ValueError when ``motion`` does not start at the obstacle's declared
    ``position_m`` (3,), or a pendulum is given to a cylinder (``kind``)."""
    if isinstance(motion, WaypointsMotion):
        if np.linalg.norm(np.asarray(motion.points_m[0]) - position_m) > 0.01:
            raise ValueError(
                f"motion.points_m[0] {list(motion.points_m[0])} must be the obstacle's position "
                f"{[round(float(x), 3) for x in position_m]} (where it starts)"
            )
    elif isinstance(motion, PendulumMotion):
        if kind == "cylinder":
            raise ValueError("a pendulum motion is for a box or a sphere, not a cylinder standing on the ground")
        if np.linalg.norm(motion.rest() - position_m) > 0.01:
            raise ValueError(
                f"the obstacle must be declared where it hangs at rest, length_m below pivot_m: "
                f"{[round(float(x), 3) for x in motion.rest()]}"
            )
