"""Breaking the CBF deadlock: a sideways shift of the reference when an obstacle stops the vehicle.

A point constraint straight across the path and a reference through it balance exactly: the
vehicle stops in front of the obstacle and stays (a known property of CBF-based controllers,
whichever solves them). When the vehicle has stood still along the path for ``stall_s`` with
a risk point near, the reference is shifted sideways, to the side away from the nearby
points, by ``offset_m``; once the vehicle has gone ``clear_m`` past the nearest of them (along
the path) the shift fades out again. Still stalled long after a shift, it tries the other side.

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
    clear_m : progress along the path past the nearest blocking point (where it stood when
        the shift began) after which the shift fades out, m.
    near_m : points within this distance of the vehicle count as blocking, m.
    retry_s : still stalled this long after a shift: the other side, s.
    hold_clear_m : while detouring, the reference stays this far short of the points its
        shifted line runs into (:func:`hold_short_of_points`), m; 0 = never held.
    max_offset_m : with ``hold_clear_m``, the shift grows past ``offset_m`` to the first gap
        of ``2 hold_clear_m`` between the points ahead on its side (the end of a wall as the
        camera uncovers it), up to this, m; below ``offset_m``: never grows.
    """

    stall_speed_m_s: float = 0.3
    stall_s: float = 1.0
    offset_m: float = 1.2
    rate_m_s: float = 1.0
    clear_m: float = 2.0
    near_m: float = 2.0
    retry_s: float = 3.0
    hold_clear_m: float = 0.0
    max_offset_m: float = 0.0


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
        self._grown = self.cfg.offset_m  # the shift's size on this side, grown to a gap, m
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
        self,
        t_s: float,
        p_world_m: FloatArray,
        v_world_m_s: FloatArray,
        path_dir: FloatArray,
        points: FloatArray,
        p_ref_m: FloatArray | None = None,
        wall_points: FloatArray | None = None,
    ) -> FloatArray:
        """The reference's shift now, (3,) NED m (zero unless detouring).

        Parameters
        ----------
        t_s : time, s.
        p_world_m, v_world_m_s : (3,) the vehicle's position and velocity, NED.
        path_dir : (3,) the path's direction here (any length; horizontal part used).
        points : (n, 3) the risk points constrained now, NED m.
        p_ref_m : (3,) the unshifted reference's first node, NED m: the line the shift is
            measured from when it grows to a gap (``max_offset_m``); None: it does not grow.
        wall_points : (m, 3) NED m, the points it grows past (default ``points``; the caller
            passes the measured ones).
        """
        cfg = self.cfg
        dt = 0.0 if self._t_last is None else max(0.0, t_s - self._t_last)
        self._t_last = t_s
        frame = _path_frame(path_dir)
        if frame is None:
            return np.zeros(3)
        th, lateral = frame
        s_now = float(p_world_m @ th)
        d = points - p_world_m if len(points) else np.zeros((0, 3))
        dist = np.sqrt((d * d).sum(axis=1))
        near = dist <= cfg.near_m
        waited = self._stalled_for(t_s, v_world_m_s, th, bool(near.any()))
        if not self._active and waited >= cfg.stall_s:
            self._begin(t_s, s_now, d[near], dist[near], th, lateral)
        elif self._active and waited >= cfg.retry_s:
            self._side, self._stalled_since = -self._side, t_s
            self._s_start = max(self._s_start, s_now)
            self._grown = cfg.offset_m
            self.shifts += 1
        if self._active and s_now - self._s_start >= cfg.clear_m:
            self._active = False
        target = 0.0
        if self._active:
            target = self._side * cfg.offset_m
            if p_ref_m is not None and cfg.hold_clear_m > 0.0 and cfg.max_offset_m > cfg.offset_m:
                # It only grows while on one side: a wall's face, once passed, is behind the
                # vehicle and must not pull the shift back into the wall's end.
                wall = points if wall_points is None else wall_points
                self._grown = self._gap(p_ref_m, p_world_m, th, lateral, wall)
                target = self._side * self._grown
        step = cfg.rate_m_s * dt
        self._off += float(np.clip(target - self._off, -step, step))
        return self._off * lateral

    def _begin(
        self, t_s: float, s_now: float, d: FloatArray, dist: FloatArray, th: FloatArray, lateral: FloatArray
    ) -> None:
        """A shift begins, away from the nearby points (``d`` (k, 3) from the vehicle, m, at
        ``dist`` (k,) m; nearer ones weigh more; right on a tie); it fades ``clear_m`` past the
        nearest of them along the path (``s_now``: the vehicle's progress, m)."""
        w = 1.0 / np.maximum(dist, 0.3)
        m = float((w * (d @ lateral)).sum() / w.sum())
        self._side = -1.0 if m > 0.05 else 1.0
        self._active, self._stalled_since = True, t_s
        self._s_start = s_now + max(0.0, float((d @ th).min()))
        self._grown = self.cfg.offset_m
        self.shifts += 1

    def _stalled_for(self, t_s: float, v_world_m_s: FloatArray, th: FloatArray, blocked: bool) -> float:
        """How long the vehicle has been stalled (s): slower than ``stall_speed_m_s`` along the
        path with a point near (``blocked``); while a shift is on, moving at all (sliding
        along the obstacle towards the shift) is not stalled."""
        cfg = self.cfg
        if float(v_world_m_s @ th) < cfg.stall_speed_m_s and blocked:
            if self._stalled_since is None:
                self._stalled_since = t_s
        else:
            self._stalled_since = None
        if self._active and float(np.hypot(v_world_m_s[0], v_world_m_s[1])) >= cfg.stall_speed_m_s:
            self._stalled_since = t_s
        return 0.0 if self._stalled_since is None else t_s - self._stalled_since

    def _gap(
        self, p_ref_m: FloatArray, p_world_m: FloatArray, th: FloatArray, lateral: FloatArray, points: FloatArray
    ) -> float:
        """The smallest shift (m, from the shift so far, <= max_offset_m) on the current side whose line
        passes ``hold_clear_m`` from every point ahead of the vehicle or beside it (from
        ``hold_clear_m`` behind to ``near_m`` plus that ahead, along the path) at the
        reference's height."""
        cfg = self.cfg
        c = cfg.hold_clear_m
        if len(points) == 0:
            return self._grown
        d = points - p_ref_m
        ahead = d @ th - float((p_world_m - p_ref_m) @ th)
        near = (ahead > -c) & (ahead < cfg.near_m + c) & (np.abs(d[:, 2]) < c)
        y = np.sort(self._side * (d[near] @ lateral))  # across the path, towards the side, m
        off = self._grown  # the memory holds K points, not the whole wall: never back into a "gap" between them
        for yk in y:  # outwards: past each point that the line would pass within c of
            if yk - c >= off:
                break
            if yk + c > off:
                off = yk + c
        return float(min(off, cfg.max_offset_m))


def _path_frame(path_dir: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    """(along (3,), right-hand lateral (3,)): the path's horizontal unit direction and the one
    to its right (east when flying north), NED; None for a vertical or zero ``path_dir``."""
    th = np.array([path_dir[0], path_dir[1], 0.0])
    n = float(np.linalg.norm(th))
    if n < 1e-6:
        return None
    th /= n
    return th, np.array([-th[1], th[0], 0.0])


def hold_short_of_points(
    xr: FloatArray, path_dir: FloatArray, points: FloatArray, clear_m: float, p_world_m: FloatArray
) -> bool:
    """Keep a detour's reference short of the obstacle it runs into; ``xr`` (N, 13) in place.

    A shifted reference whose line runs through measured risk points (a wall wider than the
    shift) pulls the vehicle into them once the NMPC's barrier is softened; ahead of the
    vehicle, the reference's nodes are held ``clear_m`` short (along the path) of the nearest
    point within ``clear_m`` of the shifted line (across it and in height), but not behind
    the vehicle, their velocity zeroed there. Points behind the vehicle do not hold it.

    Parameters
    ----------
    xr : (N, 13) the reference's states, NED (positions 0:3 m, velocities 3:6 m/s).
    path_dir : (3,) the path's direction (horizontal part used).
    points : (n, 3) the risk points constrained now, NED m.
    clear_m : how far short of a point the reference stays, m (r_safe plus a margin).
    p_world_m : (3,) the vehicle's position, NED m.

    Returns whether any node was held.
    """
    frame = _path_frame(path_dir)
    if len(points) == 0 or frame is None:
        return False
    th, lateral = frame
    line = xr[0, 0:3]
    d = points - line
    s_pt = d @ th
    across = np.abs(d @ lateral)
    up = np.abs(d[:, 2])
    s_vehicle = float((p_world_m - line) @ th)
    blocking = (across < clear_m) & (up < clear_m) & (s_pt > s_vehicle)
    if not blocking.any():
        return False
    # Never behind the vehicle: one already closer is not pulled on, and not yanked back by
    # a point beside it (the barrier keeps it off either).
    s_stop = max(float(s_pt[blocking].min()) - clear_m, s_vehicle)
    s_nodes = (xr[:, 0:3] - line) @ th
    past = s_nodes > s_stop
    if not past.any():
        return False
    xr[past, 0:3] -= np.outer(s_nodes[past] - s_stop, th)
    xr[past, 3:6] = 0.0
    return True
