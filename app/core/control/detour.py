"""Breaking the CBF deadlock: a sideways shift of the reference when an obstacle stops the vehicle.

A point constraint straight across the path and a reference through it balance exactly: the
vehicle stops in front of the obstacle and stays (a known property of CBF-based controllers,
whichever solves them). When the vehicle has stood still along the path for ``stall_s`` with
a risk point near, the reference is shifted sideways, to the side away from the nearby
points, by ``offset_m``; once the vehicle has gone ``clear_m`` further along the path the
shift fades out again. Still stalled long after a shift, it tries the other side.

Pure and synchronous: the caller passes time, state and points; nothing here reads a clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.core.types import FloatArray


@dataclass(frozen=True)
class DetourConfig:
    """When and how far to step aside.

    Attributes
    ----------
    stall_speed_m_s : along-path speed below which the vehicle counts as stalled, m/s.
    stall_s : stalled this long with a point within ``near_m``: shift, s.
    offset_m : the sideways shift of the reference, m.
    rate_m_s : how fast the shift grows and fades, m/s.
    clear_m : progress along the path after which the shift fades out, m.
    near_m : points within this distance of the vehicle count as blocking, m.
    retry_s : still stalled this long after a shift: the other side, s.
    """

    stall_speed_m_s: float = 0.3
    stall_s: float = 1.0
    offset_m: float = 1.2
    rate_m_s: float = 1.0
    clear_m: float = 2.0
    near_m: float = 2.0
    retry_s: float = 3.0


class Detour:
    """The state of the deadlock breaker (one per mission; :meth:`reset` between them)."""

    def __init__(self, cfg: DetourConfig) -> None:
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self._stalled_since: float | None = None
        self._active = False
        self._side = 1.0
        self._s_start = 0.0
        self._off = 0.0  # signed shift along the path's right-hand lateral, m
        self._t_last: float | None = None
        self.shifts = 0  # detours begun (the flight record counts them)

    @property
    def active(self) -> bool:
        return self._active

    @property
    def side(self) -> str:
        """The side of the path the current (or last) shift goes to."""
        return "right" if self._side > 0 else "left"

    def update(
        self, t_s: float, p_world_m: FloatArray, v_world_m_s: FloatArray, path_dir: FloatArray, points: FloatArray
    ) -> FloatArray:
        """The reference's shift now, (3,) NED m (zero unless detouring).

        Parameters
        ----------
        t_s : time, s.
        p_world_m, v_world_m_s : (3,) the vehicle's position and velocity, NED.
        path_dir : (3,) the path's direction here (any length; horizontal part used).
        points : (n, 3) the risk points constrained now, NED m.
        """
        cfg = self.cfg
        dt = 0.0 if self._t_last is None else max(0.0, t_s - self._t_last)
        self._t_last = t_s
        th = np.array([path_dir[0], path_dir[1], 0.0])
        n = float(np.linalg.norm(th))
        if n < 1e-6:
            return np.zeros(3)
        th /= n
        lateral = np.array([-th[1], th[0], 0.0])  # to the right of the path (east when flying north)
        s_now = float(p_world_m @ th)
        d = points - p_world_m if len(points) else np.zeros((0, 3))
        dist = np.sqrt((d * d).sum(axis=1))
        near = dist <= cfg.near_m
        stalled = float(v_world_m_s @ th) < cfg.stall_speed_m_s and bool(near.any())
        if stalled:
            if self._stalled_since is None:
                self._stalled_since = t_s
        else:
            self._stalled_since = None
        waited = 0.0 if self._stalled_since is None else t_s - self._stalled_since
        if not self._active and waited >= cfg.stall_s:
            # Away from the nearby points' side (nearer points weigh more); right on a tie.
            w = 1.0 / np.maximum(dist[near], 0.3)
            m = float((w * (d[near] @ lateral)).sum() / w.sum())
            self._side = -1.0 if m > 0.05 else 1.0
            self._active, self._s_start, self._stalled_since = True, s_now, t_s
            self.shifts += 1
        elif self._active and waited >= cfg.retry_s:
            self._side, self._stalled_since = -self._side, t_s
            self._s_start = s_now
            self.shifts += 1
        if self._active and s_now - self._s_start >= cfg.clear_m:
            self._active = False
        target = self._side * cfg.offset_m if self._active else 0.0
        step = cfg.rate_m_s * dt
        self._off += float(np.clip(target - self._off, -step, step))
        return self._off * lateral
