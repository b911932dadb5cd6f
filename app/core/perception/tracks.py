"""Velocities of risk points: objects tracked frame to frame in the world frame.

A frame's risk points (world frame, NED: the vehicle's own motion is already removed by
the back-projection with the pose at the frame's time) are grouped into objects by single
linkage (points closer than ``cluster_m`` belong together). Each object's centroid is
associated with the track whose prediction (last centroid + velocity x elapsed time) lies
nearest, within ``gate_m``; an unmatched object starts a track. A track's velocity is the
least-squares slope of its centroids over the last ``window_s``, with the slope's standard
error as its uncertainty.

Why centroids of clustered risk points, not scene flow on the depth maps: the points are
what the controller constrains (a handful per frame, so tracking costs microseconds, on the
control computer's CPU, next to a network that already takes the accelerator), and an
object's centroid averages the per-point jitter of the min-pooling (which pixel of a cell
wins changes frame to frame).

Which points moved is not read off the centroids: risk points are a surface's points nearest
the vehicle, so on every static trunk they slide along the surface as the vehicle climbs or
passes (a centroid at 1-4 m/s in a static forest, measured). Each point is tested against
the depth the camera saw ``lag_s`` earlier (:class:`FreeSpaceEvidence`): projected into that
frame, a static point lies on what was seen there, a moving one where that frame saw
through to something farther (free space then, occupied now: it came there). Sliding along
a static surface passes the test, and so does an object standing still.

A track counts as **moving** only when all of these hold, else its points are static
(velocity exactly zero, as before this module existed):
- it spans at least ``min_span_s`` with ``min_frames`` frames;
- of its points with evidence over the window, at least ``min_moved`` and a fraction
  ``moved_fraction`` came into free space;
- its speed is at least ``min_speed_m_s`` and ``sigma_ratio`` standard errors, and at most
  ``max_speed_m_s`` (faster: an association error);
- its object is compact: no wider than ``max_extent_m`` in any frame of the window. A wall,
  a dense stand of trunks or the ground, clipped by the size filter's window, has a centroid
  that slides with the vehicle's velocity; a person, a ball or another drone does not
  exceed it.

The velocity is horizontal only: risk points are the slice of an object nearest the camera,
and on a tall one (a trunk, a person) that slice rides up and down with the vehicle's height
(-0.3 m/s on a person walking on level ground, measured), so a vertical velocity would be
the vehicle's own. Objects moving up or down are constrained where they are seen.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from app.core.geometry import world_to_cam
from app.core.perception.kernels import free_space_test, single_linkage
from app.core.types import CameraExtrinsics, CameraIntrinsics, FloatArray


@dataclass(frozen=True)
class TrackerConfig:
    """Tracking parameters (see the module docstring); lengths in m, times in s, speeds in m/s.
    ``radial``: False keeps only the motion across the line of sight (for completed depth,
    whose bearing is right and whose range is off by up to 10 %, differently frame to frame:
    an object 25 m ahead "moved" away at 3.6 m/s in a static forest, measured)."""

    cluster_m: float = 0.6
    gate_m: float = 0.8
    window_s: float = 0.4
    min_span_s: float = 0.12
    min_frames: int = 4
    min_speed_m_s: float = 0.5
    sigma_ratio: float = 3.0
    max_speed_m_s: float = 8.0
    max_extent_m: float = 1.2
    timeout_s: float = 0.4
    hold_s: float = 0.5
    min_moved: int = 3
    moved_fraction: float = 0.25
    radial: bool = True


@dataclass
class Track:
    """One object's centroids ``(t_s, (3,) NED m, horizontal extent m, vertical extent m)`` and
    its fitted motion."""

    id: int
    history: deque[tuple[float, FloatArray, float, float]] = field(default_factory=deque)
    evidence: deque[tuple[float, int, int]] = field(default_factory=deque)  # per frame: (t, moved, known)
    velocity_m_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    sigma_m_s: float = math.inf
    moving: bool = False
    seen_t: float = -math.inf  # the last frame associated, s
    last_c: FloatArray | None = None  # the last centroid associated (fitted or not), NED m
    fitted_t: float = -math.inf  # the last frame whose centroid was fitted, s
    viewpoint_m: FloatArray | None = None  # where the vehicle saw it from last, NED m

    @property
    def last_t(self) -> float:
        return self.seen_t

    def forget_before(self, t_s: float) -> None:
        """Drop the centroids and the evidence of frames before ``t_s`` (s)."""
        while self.history and self.history[0][0] < t_s:
            self.history.popleft()
        while self.evidence and self.evidence[0][0] < t_s:
            self.evidence.popleft()

    def predict(self, t_s: float) -> FloatArray:
        """The centroid expected at ``t_s`` (NED m): the last one moved by the velocity if moving."""
        c = self.last_c
        assert c is not None
        return c + self.velocity_m_s * (t_s - self.seen_t) if self.moving else c


def clusters(points_m: FloatArray, link_m: float) -> np.ndarray:
    """Single-linkage labels (n,) int, 0..m-1 in the order of each cluster's first point, of
    points ``points_m`` (n, 3) m: two points closer than ``link_m`` (m) are in one cluster."""
    labels = np.zeros(len(points_m), dtype=np.int64)
    if len(points_m) > 1:
        single_linkage(np.ascontiguousarray(points_m, dtype=float), link_m * link_m, labels)
    return labels


def warmup_kernels() -> None:
    """Compile (or load) the tracker's kernel now, not in the first frames of a flight."""
    clusters(np.zeros((2, 3)), 0.5)


def fit_velocity(ts: FloatArray, cs: FloatArray) -> tuple[FloatArray, float]:
    """Least-squares velocity (d,) m/s of centroids ``cs`` (n, d) at times ``ts`` (n,) s, and its
    standard error (the norm over the axes; inf with fewer than 3 samples or no span)."""
    n = len(ts)
    t = ts - ts.mean()
    stt = float(t @ t)
    if n < 3 or stt <= 1e-12:
        return np.zeros(cs.shape[1]), math.inf
    c = cs - cs.mean(axis=0)
    v = (t @ c) / stt
    resid = c - np.outer(t, v)
    s2 = float((resid * resid).sum()) / (n - 2)  # summed over the axes
    return v, math.sqrt(s2 / stt)


class PointTracker:
    """Tracks a stream of frames' risk points (one source: frame times must not decrease)."""

    def __init__(self, cfg: TrackerConfig | None = None) -> None:
        self.cfg = cfg or TrackerConfig()
        self.tracks: dict[int, Track] = {}
        self._next_id = 1

    def clear(self) -> None:
        self.tracks.clear()

    def update(
        self,
        t_s: float,
        points_m: FloatArray,
        moved: np.ndarray | None = None,
        at_edge: np.ndarray | None = None,
        viewpoint_m: FloatArray | None = None,
        profile: np.ndarray | None = None,
    ) -> np.ndarray:
        """Associate one frame's points (n, 3) NED m at ``t_s`` (s); returns their track ids (n,).

        ``moved`` (n,) int: 1 a point came into free space, 0 it lies on what was seen
        before, -1 unknown (:class:`FreeSpaceEvidence`); None: all unknown (no track moves).
        ``at_edge`` (n,) bool: a point at the border of the view or the size filter: its
        object's centroid this frame is not fitted (a partly cut-off object's centroid
        slides as more of it comes in: 0.8 m/s towards the camera, measured, for a person
        walking in from the side). ``viewpoint_m`` (3,) NED m: where the vehicle was (the
        line of sight, for ``radial`` False). ``profile`` (n,) bool: the points that sample the
        objects' outlines once a pooling column (the watched ones): an object's centroid is
        theirs where it has any (the size filter's K points pile up in a column or two, and
        which columns changes as the filter's border crosses the object), else all its points'."""
        cfg = self.cfg
        for k in [k for k, tr in self.tracks.items() if t_s - tr.last_t > cfg.timeout_s]:
            del self.tracks[k]
        n = len(points_m)
        ids = np.zeros(n, dtype=int)
        if n == 0:
            return ids
        labels = clusters(points_m, cfg.cluster_m)
        m = int(labels.max()) + 1
        # Each cluster's point indices, ascending (as a mask of labels == c would take them).
        members = np.split(np.argsort(labels, kind="stable"), np.cumsum(np.bincount(labels, minlength=m))[:-1])
        prof = np.zeros(n, dtype=bool) if profile is None else np.asarray(profile, dtype=bool)
        cents = np.array([_centroid(points_m[ix], prof[ix]) for ix in members])
        extents = [_extent(points_m[ix]) for ix in members]
        owner = self._associate(t_s, cents)
        for c, mine in enumerate(members):
            tr = self.tracks[owner[c]] if owner[c] >= 0 else self._new_track()
            mv = np.full(len(mine), -1) if moved is None else moved[mine]
            tr.evidence.append((t_s, int((mv == 1).sum()), int((mv >= 0).sum())))
            tr.seen_t = t_s
            tr.last_c = cents[c]
            if viewpoint_m is not None:
                tr.viewpoint_m = np.asarray(viewpoint_m, dtype=float)
            fitted = at_edge is None or not at_edge[mine].any()
            if fitted:
                tr.history.append((t_s, cents[c], *extents[c]))
                tr.fitted_t = t_s
            tr.forget_before(t_s - cfg.window_s)
            # At the border a moving object keeps its velocity for hold_s (it walks out of the
            # view or the vehicle turns away from it: dropped to zero there, a person walking
            # into the vehicle's side was constrained where it was last fitted, measured).
            if fitted or not (tr.moving and t_s - tr.fitted_t <= cfg.hold_s):
                self._fit(tr)
            ids[mine] = tr.id
        return ids

    def _new_track(self) -> Track:
        tr = Track(self._next_id)
        self._next_id += 1
        self.tracks[tr.id] = tr
        return tr

    def _associate(self, t_s: float, cents: FloatArray) -> list[int]:
        """Each centroid's (m, 3) track id, nearest prediction first within ``gate_m``; -1: new."""
        live = [tr for tr in self.tracks.values() if tr.last_t < t_s]
        pairs: list[tuple[float, int, int]] = []
        if live:
            d = cents[None, :, :] - np.array([tr.predict(t_s) for tr in live])[:, None, :]
            dist = np.sqrt((d * d).sum(axis=2))  # (live, m): each row np.linalg.norm(..., axis=1)'s bits
            near_t, near_c = np.nonzero(dist <= self.cfg.gate_m)
            pairs = list(zip(dist[near_t, near_c].tolist(), near_t.tolist(), near_c.tolist(), strict=True))
        taken: set[int] = set()
        owner = [-1] * len(cents)
        for _d, ti, c in sorted(pairs):
            if ti not in taken and owner[c] < 0:
                taken.add(ti)
                owner[c] = live[ti].id
        return owner

    def _fit(self, tr: Track) -> None:
        cfg = self.cfg
        h = tr.history
        span = h[-1][0] - h[0][0] if h else 0.0
        if len(h) < cfg.min_frames or span < cfg.min_span_s:
            tr.velocity_m_s, tr.sigma_m_s, tr.moving = np.zeros(3), math.inf, False
            return
        ts = np.array([e[0] for e in h])
        cs = np.array([e[1] for e in h])
        v, sigma = fit_velocity(ts, cs[:, :2])  # horizontal only (see the module docstring)
        if not cfg.radial:
            if tr.viewpoint_m is None or tr.last_c is None:
                v = np.zeros(2)
            else:
                los = tr.last_c[:2] - tr.viewpoint_m[:2]
                n = float(np.hypot(los[0], los[1]))
                if n > 1e-6:
                    los /= n
                    v = v - (v @ los) * los
        v = np.append(v, 0.0)
        speed = float(np.linalg.norm(v))
        compact = max(e[2] for e in h) <= cfg.max_extent_m
        n_moved = sum(e[1] for e in tr.evidence)
        n_known = sum(e[2] for e in tr.evidence)
        came = n_moved >= cfg.min_moved and n_moved >= cfg.moved_fraction * n_known
        tr.velocity_m_s, tr.sigma_m_s = v, sigma
        tr.moving = (
            came and compact and cfg.min_speed_m_s <= speed <= cfg.max_speed_m_s and speed >= cfg.sigma_ratio * sigma
        )

    def velocity(self, track_id: int) -> FloatArray:
        """(3,) NED m/s of a track's points: its fitted velocity if it is moving, else zero
        (also for a track no longer kept)."""
        tr = self.tracks.get(track_id)
        return tr.velocity_m_s.copy() if tr is not None and tr.moving else np.zeros(3)


def _centroid(points_m: FloatArray, profile: np.ndarray) -> FloatArray:
    """(3,) NED m: the mean of an object's ``profile`` points (n,) bool of ``points_m`` (n, 3) m,
    or of all of them where none is."""
    return (points_m[profile] if profile.any() else points_m).mean(axis=0)


def _extent(points_m: FloatArray) -> tuple[float, float]:
    """The horizontal (north-east diagonal) and vertical spreads of points (n, 3), m."""
    if len(points_m) < 2:
        return 0.0, 0.0
    span = points_m.max(axis=0) - points_m.min(axis=0)
    return float(np.hypot(span[0], span[1])), float(span[2])


@dataclass(frozen=True)
class EvidenceConfig:
    """The free-space test: against the frame ``lag_s`` (s) older; a point lies on what was seen
    there when some pixel within ``window_px`` of its projection was within ``tol_m`` +
    ``tol_rel`` x depth of it (m); it came into free space when every finite depth there was
    farther than that (pixels without depth say nothing)."""

    lag_s: float = 0.25
    window_px: int = 2
    tol_m: float = 0.12
    tol_rel: float = 0.03
    keep_s: float = 0.5


class FreeSpaceEvidence:
    """Whether each of a frame's risk points came into space an earlier frame saw free.

    Keeps the last ``keep_s`` of frames' depth maps (optical-axis depth (H, W) m, inf where
    none) with the camera's pose, and projects each new point into the newest one at least
    ``lag_s`` older. Pure: frames are handed in, nothing is read from a clock.
    """

    def __init__(self, intr: CameraIntrinsics, extr: CameraExtrinsics, cfg: EvidenceConfig | None = None) -> None:
        self.intr, self.extr, self.cfg = intr, extr, cfg or EvidenceConfig()
        self._frames: deque[tuple[float, np.ndarray, FloatArray, FloatArray]] = deque()

    def clear(self) -> None:
        self._frames.clear()

    def warmup(self) -> None:
        """Compile (or load) the patch test's kernel now (a point behind a blank frame)."""
        i, cfg = self.intr, self.cfg
        D = np.zeros((i.height, i.width), dtype=np.float32)
        out = np.full(1, -1, dtype=int)
        free_space_test(np.zeros((1, 3)), D, i.fx, i.fy, i.cx, i.cy, cfg.window_px, cfg.tol_m, cfg.tol_rel, out)

    def test(
        self, t_s: float, points_m: FloatArray, depth_m: np.ndarray, R_world_body: FloatArray, p_world_m: FloatArray
    ) -> np.ndarray:
        """(n,) int per point (n, 3) NED m of the frame at ``t_s`` (s): 1 came into free space, 0 on
        what was seen, -1 unknown (no frame old enough, out of its view, occluded there, no
        depth there); then remembers this frame's ``depth_m`` (H, W) m and pose."""
        cfg = self.cfg
        out = np.full(len(points_m), -1, dtype=int)
        old = None
        for f in reversed(self._frames):
            if f[0] <= t_s - cfg.lag_s:
                old = f
                break
        if old is not None and len(points_m):
            _t, D, R, p = old
            i = self.intr
            s = world_to_cam(np.asarray(points_m, dtype=float), self.extr, R, p)
            free_space_test(
                np.ascontiguousarray(s), D, i.fx, i.fy, i.cx, i.cy, cfg.window_px, cfg.tol_m, cfg.tol_rel, out
            )
        self._frames.append(
            (t_s, np.array(depth_m, dtype=np.float32, copy=True), R_world_body.copy(), p_world_m.copy())
        )
        while self._frames and self._frames[0][0] < t_s - cfg.keep_s:
            self._frames.popleft()
        return out
