"""What the simulator's ground truth says about a flight, beyond contact and clearance.

Used by ``rnav sim`` and the benchmarks (the real drone has no such truth):

- :func:`cruise_speed` — the speed really flown while cruising, to set beside the commanded one;
- :func:`risk_point_precision` — how many risk points lie on a real surface (phantoms cost
  missions: a goal declared blocked, a path bent for nothing);
- :func:`false_abort` — whether a "goal blocked" or "no progress" abort had a free way in truth.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from sitl.world import World

#: A risk point within this distance (m) of an obstacle surface is on a real surface.
PRECISION_TOLERANCE_M = 0.3
#: Aborts that say the mission cannot be flown; the truth can prove them wrong.
UNSAFE_ABORTS = ("goal_blocked", "no_progress")


def cruise_speed(
    t_s: np.ndarray,
    p_world_m: np.ndarray,
    flying: np.ndarray,
    start_m: np.ndarray,
    goal_m: np.ndarray,
    cruise_m_s: float,
    accel_max_m_s2: float,
) -> float:
    """Mean ground speed (m/s) over the cruise part of the course, NaN if it was never flown.

    The cruise part is where the along-track progress from ``start_m`` towards ``goal_m``
    (horizontal) lies between d and L - d, with d = v^2 / a_max the distance a min-jerk
    reference needs to reach the cruise speed v (and to stop from it). ``t_s`` (n,),
    ``p_world_m`` (n, 3) NED, ``flying`` (n,) bool: rows where rnav flies the mission.
    """
    u = np.asarray(goal_m, float)[:2] - np.asarray(start_m, float)[:2]
    L = float(np.linalg.norm(u))
    if L <= 0 or len(t_s) < 2:
        return math.nan
    u /= L
    d = min(cruise_m_s**2 / accel_max_m_s2, 0.45 * L)
    s = (p_world_m[:, :2] - np.asarray(start_m, float)[:2]) @ u
    rows = flying & (s >= d) & (s <= L - d)
    if rows.sum() < 2:
        return math.nan
    dt = np.diff(t_s, append=t_s[-1])
    v = np.diff(p_world_m, axis=0, append=p_world_m[-1:]) / np.maximum(dt, 1e-9)[:, None]
    w = dt[rows]
    return float((np.linalg.norm(v[rows], axis=1) * w).sum() / max(w.sum(), 1e-9))


def risk_point_precision(
    world: World,
    risk_points: Sequence[tuple[float, Any, str]],
    tolerance_m: float = PRECISION_TOLERANCE_M,
    world_t0_s: float = 0.0,
) -> tuple[float, int]:
    """(fraction of risk points within ``tolerance_m`` of an obstacle surface, number of points).

    ``risk_points``: the recorder's ``(t_s, [[n, e, d], ...], source)`` per frame. NaN without
    points. The ground is not a surface here: rnav keeps points near the ground out of its
    risk points (``perception.ground_ignore_m``), so a point that remains is not meant to be it.
    Moving obstacles are where they were at each frame's time (``t_s - world_t0_s`` on the
    world's clock, :meth:`World.at`).
    """
    frames = [(t, np.asarray(p, float).reshape(-1, 3)) for t, p, _ in risk_points if len(p)]
    if not frames:
        return math.nan, 0
    if world.moving:
        near = np.concatenate([world.at(t - world_t0_s).distances(P) <= tolerance_m for t, P in frames])
        return float(near.mean()), len(near)
    P = np.concatenate([P for _, P in frames])
    return float((world.distances(P) <= tolerance_m).mean()), len(P)


def false_abort(
    world: World, faults: Sequence[str], stop_m: np.ndarray | None, goal_m: np.ndarray, r_safe_m: float
) -> bool:
    """Whether the mission was aborted as unsafe while the truth shows it was not.

    "goal blocked": the goal is farther than ``r_safe_m`` from every obstacle; "no progress":
    a way with ``r_safe_m`` of clearance joins where the vehicle stopped (``stop_m``) to the goal.
    """
    goal = np.asarray(goal_m, float)
    if "goal_blocked" in faults and world.distance(goal) > r_safe_m:
        return True
    return "no_progress" in faults and stop_m is not None and world.free_way(stop_m, goal, r_safe_m)
