"""Time to collision, min-pooling, the size filter, top-K and back-projection.

T(i, j) = D(i, j) / (v . r(i, j)) with D the completed (optical-axis) depth and r the unit
ray through the pixel, both in the camera frame; a pixel the vehicle does not approach
(v . r <= 0) has T = inf. Below a minimum speed the selector takes the vehicle to move
along the optical axis at that speed, so a hovering vehicle keeps what is in front of it
as risk points (the paper's T, and :func:`ttc_map`, are inf everywhere at rest).

Pooling: the TTC map is cut into P x P cells; partial cells at the right and bottom
borders are kept (padded with inf), so no border pixel is ignored. In each cell the
pixel of smallest TTC is kept.

Size filter: a pooled pixel (u, v) is kept if it lies in the vehicle's projected footprint
at its depth: |u - u_c| <= (Qx/2 + m) fx / D and |v - v_c| <= (Qy/2 + m) fy / D, with
(u_c, v_c) the principal point (the paper) or the image of the velocity direction (the
footprint the vehicle actually sweeps), and m a margin.

Ground (optional): points less than ``ground_ignore_m`` above the take-off ground (world
down > -ground_ignore_m) are dropped before the top-K; the NMPC's altitude floor keeps the
vehicle off the ground.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from app.core.geometry import cam_to_world, pixel_rays
from app.core.perception.cells import CellTable
from app.core.perception.kernels import rank_static, static_offsets, ttc_pool
from app.core.perception.tracks import PointTracker
from app.core.perception.tracks import warmup_kernels as warmup_tracker_kernels
from app.core.types import CameraExtrinsics, CameraIntrinsics, FloatArray, RiskPoint


@dataclass(frozen=True)
class SelectorConfig:
    """The risk-point selector's configuration; no defaults: rnav derives every field from its
    settings (``perception`` and ``vehicle``, :meth:`app.settings.Settings.perception_config`).

    pool_size_px : min-pooling cell size P, px.  max_points : K, points kept per frame.
    size_m : (Qx, Qy) vehicle size with propellers, m.  footprint_margin_m : added to the half
    size in the size filter, m.  footprint_center : the filter's centre (principal point or the
    velocity's image).  min_speed_m_s : the slowest closing speed assumed, m/s.  max_ttc_s : larger
    TTCs are no threat, s.  ground_ignore_m : points less than this above the take-off ground are
    dropped, m (None: none are).  watch_points : at most this many pooled points across and
    beside the size filter (one per pooling column, in the slab of the vehicle's height +- WATCH_SLAB_M,
    within ``watch_range_m``, m, where the sensor measured the depth, or anywhere when
    ``watch_completed``) are returned too, flagged ``watch``, for the object tracker (0: none).
    border_extension_m : (top and bottom, left and right): a surface the sensor measured in
    the image's border pooling cells is continued this far past that border (m, at the same
    optical depth) as inferred points (0: not): close to a wall the camera sees +-0.4 m of it
    at 1 m, and the vehicle must not climb, sink or slide into the part it has not seen.
    watch_completed : watch on the completed depth too, not only where the sensor measured.
    """

    pool_size_px: int
    max_points: int
    size_m: tuple[float, float]
    footprint_margin_m: float
    footprint_center: Literal["principal_point", "velocity"]
    min_speed_m_s: float
    max_ttc_s: float
    ground_ignore_m: float | None
    watch_points: int
    watch_range_m: float
    watch_completed: bool
    border_extension_m: tuple[float, float]


def ttc_map(depth_m: np.ndarray, rays: np.ndarray, v_cam_m_s: FloatArray, min_speed_m_s: float) -> np.ndarray:
    """TTC (H, W) float32, s: ``depth / (v . ray)``, inf where not approaching.

    Parameters
    ----------
    depth_m : (H, W) optical-axis depth, m (inf or 0 where unknown: both give inf).
    rays : (H, W, 3) unit rays, camera frame.
    v_cam_m_s : (3,) velocity in the camera frame, m/s.
    """
    H, W = depth_m.shape
    out = np.full((H, W), np.inf, dtype=np.float32)
    if float(np.linalg.norm(v_cam_m_s)) < min_speed_m_s:
        return out
    v = np.asarray(v_cam_m_s, dtype=np.float32)
    closing = rays[..., 0] * v[0]
    closing += rays[..., 1] * v[1]
    closing += rays[..., 2] * v[2]
    # Guard the division: a closing speed under 1 mm/s is "not approaching".
    ok = (closing > 1e-3) & (depth_m > 0)
    np.divide(depth_m, closing, out=out, where=ok)
    return out


def min_pool(ttc: np.ndarray, P: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per P x P cell, the smallest TTC and its pixel; partial border cells included.

    Returns (ttc_min (Hc, Wc), u (Hc, Wc) columns, v (Hc, Wc) rows).
    """
    H, W = ttc.shape
    Hc, Wc = -(-H // P), -(-W // P)
    if Hc * P != H or Wc * P != W:
        padded = np.full((Hc * P, Wc * P), np.inf, dtype=ttc.dtype)
        padded[:H, :W] = ttc
    else:
        padded = ttc
    cells = padded.reshape(Hc, P, Wc, P).transpose(0, 2, 1, 3).reshape(Hc, Wc, P * P)
    k = np.argmin(cells, axis=2)
    tmin = np.take_along_axis(cells, k[..., None], axis=2)[..., 0]
    rows = np.arange(Hc)[:, None] * P + k // P
    cols = np.arange(Wc)[None, :] * P + k % P
    return tmin, cols, rows


#: The height of the slab watched beside the size filter: the vehicle's own, this much more
#: above and below, m.
WATCH_SLAB_M = 0.5


class RiskSelector:
    """Selects the K highest-risk points of a frame (rays precomputed once per intrinsics).

    Parameters
    ----------
    intr, extr : the camera.
    cfg : pooling, size filter and top-K settings.
    """

    def __init__(self, intr: CameraIntrinsics, extr: CameraExtrinsics, cfg: SelectorConfig) -> None:
        self.intr, self.extr, self.cfg = intr, extr, cfg
        self.rays = pixel_rays(intr)
        self._rays_planar = np.ascontiguousarray(np.moveaxis(self.rays, -1, 0), dtype=np.float32)
        P = cfg.pool_size_px
        Hc, Wc = -(-intr.height // P), -(-intr.width // P)
        self._ttc = np.empty((intr.height, intr.width), dtype=np.float32)
        self._cell_t = np.empty((Hc, Wc), dtype=np.float32)
        self._cell_u = np.empty((Hc, Wc), dtype=np.int64)
        self._cell_v = np.empty((Hc, Wc), dtype=np.int64)

    def footprint_center(self, v_cam: FloatArray) -> tuple[float, float]:
        """(u_c, v_c): the velocity's image when moving forward enough, else the principal point."""
        i = self.intr
        if self.cfg.footprint_center == "velocity":
            n = float(np.linalg.norm(v_cam))
            if n > 1e-6 and v_cam[2] > 0.3 * n:  # within ~72 deg of the optical axis
                return i.fx * v_cam[0] / v_cam[2] + i.cx, i.fy * v_cam[1] / v_cam[2] + i.cy
        return i.cx, i.cy

    def _cut_off(self, uk: np.ndarray, vk: np.ndarray, dk: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """(n,) bool: the pooled pixel (column ``uk``, row ``vk``, depth ``dk`` m, each (n,)) is in a
        pooling cell at the image's left or right border and its surface reaches that border:
        some pixel of the border column in the cell's rows is no farther than ``dk`` + 0.3 m +
        15 % (a cylinder's flank a radius behind its nearest point). An object whose outline
        ends inside the border cell, with the background behind it there, is wholly in view
        (flagging it cut off kept a person walking in beside the path untracked, measured)."""
        i, P = self.intr, self.cfg.pool_size_px
        out = np.zeros(len(uk), dtype=bool)
        n = np.flatnonzero((uk < P) | (uk >= i.width - P))
        if len(n):
            col = np.where(uk[n] < P, 0, i.width - 1)
            rows = (vk[n].astype(np.int64) // P * P)[:, None] + np.arange(P)  # the cell's rows
            inside = rows < i.height
            border = depth_m[np.minimum(rows, i.height - 1), col[:, None]]
            out[n] = ((border <= (dk[n] * 1.15 + 0.3)[:, None]) & inside).any(axis=1)
        return out

    def _footprint(
        self,
        uk: np.ndarray,
        vk: np.ndarray,
        dk: np.ndarray,
        v_cam: FloatArray,
        measured: np.ndarray,
        depth_m: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The size filter on pooled pixels (columns ``uk``, rows ``vk``, depths ``dk`` m, the
        sensor ``measured`` them, each (n,)): (inside (n,) bool; watched (n,) bool: in
        the slab of the vehicle's height +- WATCH_SLAB_M, within ``watch_range_m``, measured (or
        not, with ``watch_completed``), when ``watch_points``; at the edge (n,) bool: cut off by
        the image's left or right border (:meth:`_cut_off`, on ``depth_m`` (H, W) m) or, unless
        watched points continue the object there, the footprint's, where an object is partly cut
        off and its points' centre slides as more of it comes in)."""
        cfg, i = self.cfg, self.intr
        uc, vc = self.footprint_center(v_cam)
        half_x = (cfg.size_m[0] / 2 + cfg.footprint_margin_m) * i.fx / dk
        half_y = (cfg.size_m[1] / 2 + cfg.footprint_margin_m) * i.fy / dk
        inside = (np.abs(uk - uc) <= half_x) & (np.abs(vk - vc) <= half_y)
        P = cfg.pool_size_px
        watched = np.zeros_like(inside)
        edge = self._cut_off(uk, vk, dk, depth_m)
        if cfg.watch_points > 0:
            # On the completed depth only when asked: its range error changes frame to frame by
            # tenths of a metre at 5-8 m, and trunks watched there were tracked as moving (up to
            # 5 m/s: development seeds of the static forests) until its tracker kept only the
            # motion across the line of sight, over a longer window.
            near = dk <= cfg.watch_range_m
            if not cfg.watch_completed:
                near &= measured
            # Beside the path, in the slab the vehicle flies through (its own height, half a
            # metre more): the completion's far field puts phantoms just above the ground and
            # in the sky, not at the vehicle's height in front of a nearer object.
            slab = np.abs(vk - vc) <= (cfg.size_m[1] / 2 + WATCH_SLAB_M) * i.fy / dk
            # Inside the size filter too: the tracker then sees an object's whole profile, one
            # point a pooling column, as it walks into the filter (watched only beside it, the
            # columns it showed changed as it entered and its centroid jumped: 0.2 m/s off on a
            # person walking in beside the path, measured).
            watched = slab & near
            edge |= (np.abs(uk - uc) > half_x - P) & ~near
        else:
            edge |= np.abs(uk - uc) > half_x - P
        return inside, watched, edge

    def select(
        self,
        depth_m: np.ndarray,
        v_cam_m_s: FloatArray,
        R_world_body: FloatArray,
        p_world_m: FloatArray,
        measured: np.ndarray | None = None,
    ) -> tuple[list[RiskPoint], np.ndarray]:
        """Risk points (lowest TTC first, at most K; then the watched ones) and the TTC map (a
        buffer reused by the next call).

        Parameters
        ----------
        depth_m : (H, W) completed depth, m.
        v_cam_m_s : (3,) vehicle velocity in the camera frame.
        R_world_body, p_world_m : the vehicle's attitude (3, 3) and position (3,) at the frame's time.
        measured : (H, W) bool, where the sensor measured the depth (within its trusted range),
            not the completion (:attr:`RiskPoint.sensed`; only such points are watched); None: all.
        """
        cfg = self.cfg
        ttc = self._ttc
        v = np.asarray(v_cam_m_s, dtype=float)
        if float(np.linalg.norm(v)) < cfg.min_speed_m_s:
            # Hovering or creeping: what lies ahead of the camera still counts as approaching
            # at min_speed (else a vehicle stopped in front of a pole sees no risk point at
            # all, its memory drains and nothing keeps it off the pole).
            v = np.array([0.0, 0.0, cfg.min_speed_m_s])
        depth = np.ascontiguousarray(depth_m, dtype=np.float32)
        ttc_pool(
            depth,
            self._rays_planar,
            float(v[0]),
            float(v[1]),
            float(v[2]),
            cfg.pool_size_px,
            ttc,
            self._cell_t,
            self._cell_u,
            self._cell_v,
        )
        if cfg.max_points == 0:
            return [], ttc
        tmin, us, vs = self._cell_t, self._cell_u, self._cell_v
        keep = np.isfinite(tmin) & (tmin <= cfg.max_ttc_s)
        if not keep.any():
            return [], ttc
        tk, uk, vk = tmin[keep], us[keep], vs[keep]
        dk = depth_m[vk, uk].astype(np.float64)
        mk = np.ones(len(dk), dtype=bool) if measured is None else measured[vk, uk]
        inside, watched, edge = self._footprint(uk, vk, dk, v, mk, depth_m)
        inferred = np.zeros(len(dk), dtype=bool)
        if any(e > 0.0 for e in cfg.border_extension_m):
            src, tb, ub, vb = self._past_the_border(uk, vk, dk, mk, v)
            # A continuation counts where the surface it continues is in the size filter: the
            # vehicle's velocity may turn towards it before the next frame.
            ix = np.concatenate([np.arange(len(uk)), src])
            tk, uk, vk = np.concatenate([tk, tb]), np.concatenate([uk, ub]), np.concatenate([vk, vb])
            dk, inside, edge, watched = dk[ix], inside[ix], edge[ix], watched[ix]
            inferred = np.arange(len(ix)) >= len(mk)
            mk = mk[ix] & ~inferred
            watched &= ~inferred
        flags = (edge, mk, inferred)
        pts = self._points(inside, tk, uk, vk, dk, flags, R_world_body, p_world_m, cfg.max_points, False)
        if watched.any():
            # One point per pooling column, its lowest TTC: every bearing beside the path is
            # watched (the K lowest TTCs would all be on the nearest thing).
            col = uk // cfg.pool_size_px
            idx = np.flatnonzero(watched)
            idx = idx[np.lexsort((tk[idx], col[idx]))]
            first = np.ones(len(idx), dtype=bool)
            first[1:] = col[idx][1:] != col[idx][:-1]
            one = np.zeros_like(watched)
            one[idx[first]] = True
            pts += self._points(one, tk, uk, vk, dk, flags, R_world_body, p_world_m, cfg.watch_points, True)
        return pts, ttc

    def _past_the_border(
        self, uk: np.ndarray, vk: np.ndarray, dk: np.ndarray, mk: np.ndarray, v_cam: FloatArray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Of the pooled pixels (column, row, depth m, measured, each (n,)), those of the border
        pooling cells the sensor measured, continued past their border at the same optical depth
        (``border_extension_m``: top and bottom, left and right): (their indices (m,), TTC (m,) s
        along their own ray at ``v_cam`` (3,) m/s, columns (m,) and rows (m,), outside the
        image), those within ``max_ttc_s``. A corner cell is continued both ways.

        A wall, a trunk or a person crossing the border goes on beyond it as far as the camera
        knows: assuming it does is the conservative reading (the ground's continuation lies
        below the ground and is dropped with it)."""
        cfg, i, P = self.cfg, self.intr, self.cfg.pool_size_px
        ext_y, ext_x = cfg.border_extension_m
        src, us, vs = [], [], []
        if ext_y > 0.0:
            top, bottom = vk < P, vk >= i.height - P
            n = np.flatnonzero((top | bottom) & mk)
            src.append(n)
            us.append(uk[n].astype(float))
            vs.append(vk[n] + np.where(top[n], -ext_y, ext_y) * i.fy / dk[n])
        if ext_x > 0.0:
            left, right = uk < P, uk >= i.width - P
            n = np.flatnonzero((left | right) & mk)
            src.append(n)
            us.append(uk[n] + np.where(left[n], -ext_x, ext_x) * i.fx / dk[n])
            vs.append(vk[n].astype(float))
        if not src:
            e = np.zeros(0, dtype=np.int64)
            return e, np.zeros(0), e, e
        ix, ub, vb = np.concatenate(src), np.round(np.concatenate(us)), np.round(np.concatenate(vs))
        ray = np.stack([(ub - i.cx) / i.fx, (vb - i.cy) / i.fy, np.ones(len(ub))], axis=1)
        closing = (ray / np.linalg.norm(ray, axis=1, keepdims=True)) @ v_cam
        tb = np.where(closing > 1e-3, dk[ix] / np.maximum(closing, 1e-3), np.inf)
        ok = tb <= cfg.max_ttc_s
        return ix[ok], tb[ok], ub[ok].astype(uk.dtype), vb[ok].astype(vk.dtype)

    def _points(
        self,
        sel: np.ndarray,
        tk: np.ndarray,
        uk: np.ndarray,
        vk: np.ndarray,
        dk: np.ndarray,
        flags: tuple[np.ndarray, np.ndarray, np.ndarray],
        R_world_body: FloatArray,
        p_world_m: FloatArray,
        k: int,
        watch: bool,
    ) -> list[RiskPoint]:
        """The ``k`` lowest-TTC pooled pixels of ``sel`` (n,) bool (their TTC s, column, row, depth m,
        and ``flags``: at the edge, measured, inferred; each (n,)), back-projected with the
        vehicle's pose, the ground's dropped."""
        cfg, i = self.cfg, self.intr
        if not sel.any():
            return []
        tk, uk, vk, dk = tk[sel], uk[sel], vk[sel], dk[sel]
        edge, mk, inf = (f[sel] for f in flags)
        s_cam = np.stack([(uk - i.cx) * dk / i.fx, (vk - i.cy) * dk / i.fy, dk], axis=1)
        s_world = cam_to_world(s_cam, self.extr, R_world_body, p_world_m)
        if cfg.ground_ignore_m is not None:
            # The ground near the take-off altitude is the altitude floor's job; its cells
            # would otherwise take the K slots whenever the camera pitches down.
            above = s_world[:, 2] < -cfg.ground_ignore_m
            tk, uk, vk, dk, s_world = tk[above], uk[above], vk[above], dk[above], s_world[above]
            edge, mk, inf = edge[above], mk[above], inf[above]
        order = np.argsort(tk, kind="stable")[:k]
        cols = zip(
            order.tolist(), tk[order].tolist(), uk[order].tolist(), vk[order].tolist(), dk[order].tolist(),
            edge[order].tolist(), mk[order].tolist(), inf[order].tolist(), strict=True,
        )  # fmt: skip
        return [
            RiskPoint(s_world[n], t, (int(u), int(v)), d, at_edge=e, sensed=m, watch=watch, inferred=f)
            for n, t, u, v, d, e, m, f in cols
        ]


def closing_ttc(d: FloatArray, dist: FloatArray, v_world_m_s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Closing speed (n,) m/s and time to collision (n,) s (inf when not closing) of points at
    offsets ``d`` (n, 3) m and distances ``dist`` (n,) m from a vehicle moving at ``v_world_m_s`` (3,),
    or at ``v_world_m_s`` (n, 3) relative to each point."""
    dv = d @ v_world_m_s if v_world_m_s.ndim == 1 else (d * v_world_m_s).sum(axis=1)
    closing = dv / np.maximum(dist, 1e-6)
    return closing, np.where(closing > 1e-3, dist / np.maximum(closing, 1e-3), np.inf)


def _track(
    tracker: PointTracker | None,
    source: str,
    t_s: float,
    allp: list[RiskPoint],
    P: FloatArray,
    viewpoint_m: FloatArray | None,
) -> tuple[list[tuple[str, int] | None], np.ndarray, dict[tuple[str, int], FloatArray]]:
    """A frame's points ``allp`` (at ``P`` (n, 3) NED m, seen at ``t_s`` s by ``source``) through
    its ``tracker``: (each point's track (source, id) or None (n,), moving (n,) bool: its track
    has a velocity, each track's velocity (3,) m/s). No tracker: no tracks, nothing moves."""
    tracks: list[tuple[str, int] | None] = [None] * len(P)
    if tracker is None:
        return tracks, np.zeros(len(P), dtype=bool), {}
    # Inferred points (a surface continued past the image's border) are no observation of
    # where an object is: static, untracked.
    obs = np.flatnonzero([not p.inferred for p in allp])
    moved_ev = np.array([allp[j].moved for j in obs], dtype=int)
    edge = np.array([allp[j].at_edge for j in obs], dtype=bool)
    profile = np.array([allp[j].watch for j in obs], dtype=bool)
    ids = tracker.update(t_s, P[obs], moved_ev, edge, viewpoint_m, profile)
    for j, i in zip(obs, ids, strict=True):
        tracks[j] = (source, int(i))
    seen = {tid: tracker.velocity(tid[1]) for tid in set(tracks) if tid is not None}
    moving = np.array([k is not None and bool(seen[k].any()) for k in tracks], dtype=bool)
    return tracks, moving, seen


class RiskMemory:
    """Keeps recent frames' risk points for ``memory_s`` and chooses the K to constrain now.

    A point the camera no longer sees (the vehicle swerved, or is passing beside it) still
    constrains the NMPC for a while: the size filter only keeps what lies ahead along the
    velocity, so without memory a pole drops out of the constraints exactly when the
    vehicle is beside it and the reference pulls it back.

    Moving points (with ``trackers``, one :class:`~app.core.perception.tracks.PointTracker`
    per perception source): every point carries its object's velocity (zero for a static
    one), every point of an object the one its track has now, so the trail an object left
    before its motion was known moves with it. A moving point is constrained where it is at
    the time asked, ``p + v (t - t_seen)``, and forgotten after ``moving_memory_s``. Without
    trackers (the ``rnav_static`` ablation) every point is static.

    Ranking: by the time until the safety margin would be reached at the current closing
    speed (relative to the point's own velocity), but at least ``v_floor_m_s``:
    ``(dist - r_safe) / max(closing, v_floor)``. A point straight ahead at 5 m and 3 m/s
    scores 1.5 s; a pole 0.6 m beside the vehicle 0.2 s; a receding point 2 m behind 3 s.
    Near-duplicates (same ``merge_m`` grid cell where seen) are merged, the newest staying.
    The TTC reported (for the adaptive weights) is the true one, distance over closing
    speed, of the chosen points.
    """

    def __init__(
        self,
        memory_s: float,
        max_points: int,
        r_safe_m: float = 0.5,
        merge_m: float = 0.15,
        v_floor_m_s: float = 0.5,
        keep_near_m: float = 0.0,
        trackers: dict[str, PointTracker] | None = None,
        moving_memory_s: float = 1.0,
    ) -> None:
        self.memory_s, self.max_points, self.r_safe_m = memory_s, max_points, r_safe_m
        self.merge_m, self.v_floor_m_s, self.keep_near_m = merge_m, v_floor_m_s, keep_near_m
        self.trackers = trackers
        self.moving_memory_s = min(moving_memory_s, memory_s)
        # One point per merge_m grid cell, the newest: bounded by space, not by frame count;
        # with its track, the track's velocity (kept after the tracker drops the track: its
        # points go on moving until forgotten) and whether it has moved: such points stay
        # transient (forgotten after moving_memory_s, never kept for being near) even when the
        # object stops: where a person stood is no wall to keep beside the vehicle (a hover
        # next to such points ended a dev flight "no progress").
        self._cells = CellTable()
        #: After :meth:`current`: which of the points it returned the sensor measured, (n,) bool.
        self.sensed = np.zeros(0, dtype=bool)
        # The last memory_s of frames' static points as they were seen, a frame's time (s) and
        # its points (n, 3) at the same index, sorted by time (both loops add, the completed
        # one's frames older): the evidence behind a cell (how many frames saw something there).
        self._frame_t: list[float] = []
        self._frames: list[FloatArray] = []

    def clear(self) -> None:
        self._cells.clear()
        self._frame_t.clear()
        self._frames.clear()
        for tr in (self.trackers or {}).values():
            tr.clear()

    def __len__(self) -> int:
        return len(self._cells)

    def warmup(self) -> None:
        """Compile (or load) the memory's and its trackers' kernels now (a point of no tracker's
        source added, asked for and forgotten): numba compiles on first use, which must not be
        in flight. Call it before flying: it clears the memory."""
        self.add(0.0, [RiskPoint(np.array([1.0, 0.0, 0.0]), 1.0, (0, 0), 1.0)], source="warmup")
        self.current(0.0, np.zeros(3), np.array([1.0, 0.0, 0.0]))
        self.clear()
        if self.trackers is not None:
            warmup_tracker_kernels()

    def add(
        self,
        t_s: float,
        points: list[RiskPoint] | tuple[RiskPoint, ...],
        source: str = "raw",
        viewpoint_m: FloatArray | None = None,
        watch: list[RiskPoint] | tuple[RiskPoint, ...] = (),
    ) -> None:
        """Add a frame's points (seen at ``t_s``, s, by perception ``source`` from the vehicle at
        ``viewpoint_m`` (3,) NED m); a point replaces the older one of its grid cell. ``watch``:
        the frame's watched points (:attr:`RiskPoint.watch`): tracked with the others (an
        object's centroid is its watched points' where it has any), kept only while their
        object moves (a static one beside the path is no threat; a person walking towards it
        is)."""
        tracker = None if self.trackers is None else self.trackers.get(source)
        if tracker is None:
            watch = ()
        allp = [*points, *watch]
        if allp:
            P = np.array([p.p_world_m for p in allp], dtype=float).reshape(-1, 3)
            tracks, moving, seen = _track(tracker, source, t_s, allp, P, viewpoint_m)
            keep = np.array([not p.watch for p in allp], dtype=bool) | moving
            measured = np.array([p.sensed for p in allp], dtype=bool)
            m = self.merge_m
            cells = self._cells
            for p, tk, kept, sn in zip(P, tracks, keep.tolist(), measured.tolist(), strict=True):
                if kept:
                    cells.put((math.floor(p[0] / m), math.floor(p[1] / m), math.floor(p[2] / m)), t_s, p, sn, tk)
            # After the cells: a track emptied above may be this frame's.
            for tk_seen, v in seen.items():
                if cells.has_track(tk_seen):
                    cells.set_track(tk_seen, v, bool(v.any()))
            # The evidence of a surface (frames_seeing): static points the sensor measured.
            if (sensed := measured & ~moving & keep).any():
                i = bisect.bisect_right(self._frame_t, t_s)
                self._frame_t.insert(i, t_s)
                self._frames.insert(i, P[sensed])
        # Both perception loops add, the completed one's frames older: prune by time, not order.
        if self._frame_t:
            k = bisect.bisect_left(self._frame_t, self._frame_t[-1] - self.memory_s)
            if k:
                del self._frame_t[:k], self._frames[:k]

    def frames_seeing(self, q_m: FloatArray, radius_m: float, t_s: float) -> int:
        """How many frames of the last ``memory_s`` before ``t_s`` (s) put a static, sensed point
        (:attr:`RiskPoint.sensed`) within ``radius_m`` (m) of ``q_m`` (3,) NED m: the completed
        far field is off by metres, the same way frame after frame (in an empty world it puts
        surfaces in the sky and just above the ground, measured), so only what the sensor
        measured is evidence; a moving object passing by is not either."""
        r2 = radius_m * radius_m
        lo = bisect.bisect_left(self._frame_t, t_s - self.memory_s)
        hi = bisect.bisect_right(self._frame_t, t_s)
        return sum(1 for pts in self._frames[lo:hi] if float(np.min(np.sum((pts - q_m) ** 2, axis=1))) < r2)

    def positions(self) -> FloatArray:
        """(n, 3) every remembered point where it was seen, NED, m (a copy)."""
        return self._cells.arrays()[1].copy()

    def current(
        self, t_s: float, p_world_m: FloatArray, v_world_m_s: FloatArray
    ) -> tuple[FloatArray, FloatArray, float]:
        """Points (n, 3) NED m to constrain now (where they are at ``t_s``), their velocities
        (n, 3) m/s (zero for static ones) and their smallest current TTC (inf if none).

        A static point older than ``memory_s`` is forgotten unless it is within ``keep_near_m``
        of the vehicle: beside the vehicle it is out of the camera's view and cannot be seen
        again, and forgetting it is what lets a vehicle hovering next to a pole drift into it.
        A point of an object that has moved is forgotten after ``moving_memory_s``, near or not,
        even if the object has stopped since (seen again, it is added again).
        """
        none = np.zeros((0, 3))
        self.sensed = np.zeros(0, dtype=bool)
        if not len(self._cells):
            return none, none, math.inf
        cells = self._cells
        T, P, V, moving, S = cells.arrays()
        if not (cells.any_velocity or cells.any_transient):
            return self._current_static(t_s, p_world_m, v_world_m_s, T, P, S)
        age = t_s - T
        any_v = cells.any_velocity
        if any_v:
            P = P + V * age[:, None]
        d = P - p_world_m
        # Column by column: bit for bit the row sums of d * d, at a fifth of their cost.
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        dist = np.sqrt(dx * dx + dy * dy + dz * dz)
        keep = (age <= self.memory_s) | (dist <= self.keep_near_m)
        if cells.any_transient:
            keep = np.where(moving, age <= self.moving_memory_s, keep)
        if not keep.all():
            P, V, d, dist, S = P[keep], V[keep], d[keep], dist[keep], S[keep]  # copies, before the
            cells.keep(keep)  # rows (whose views P and S were) are compacted
            any_v = any_v and bool(V.any())
        if not len(P) or self.max_points == 0:
            return none, none, math.inf
        closing, ttc = closing_ttc(d, dist, v_world_m_s - V if any_v else v_world_m_s)
        score = (dist - self.r_safe_m) / np.maximum(closing, self.v_floor_m_s)
        chosen = np.argsort(score, kind="stable")[: self.max_points]
        self.sensed = S[chosen]
        return P[chosen], V[chosen], float(ttc[chosen].min())

    def _current_static(
        self, t_s: float, p_world_m: FloatArray, v_world_m_s: FloatArray, T: FloatArray, P: FloatArray, S: np.ndarray
    ) -> tuple[FloatArray, FloatArray, float]:
        """:meth:`current` where no point moves (the cells' times ``T``, points ``P`` and sensed
        flags ``S``): the same result from two compiled passes (the closing speeds' products
        stay numpy's ``d @ v``, whose bits BLAS decides)."""
        cells = self._cells
        n = len(T)
        d, dist, keep = np.empty((n, 3)), np.empty(n), np.empty(n, dtype=bool)
        p = np.ascontiguousarray(p_world_m, dtype=float)
        if not static_offsets(T, P, p, t_s, self.memory_s, self.keep_near_m, d, dist, keep):
            P, d, dist, S = P[keep], d[keep], dist[keep], S[keep]  # copies, before the rows are compacted
            cells.keep(keep)
        none = np.zeros((0, 3))
        if not len(P) or self.max_points == 0:
            return none, none, math.inf
        dv = d @ v_world_m_s
        k = self.max_points
        chosen, ttc = np.empty(min(k, len(P)), dtype=np.int64), np.empty(min(k, len(P)))
        rank_static(dv, dist, self.r_safe_m, self.v_floor_m_s, len(chosen), chosen, ttc)
        self.sensed = S[chosen]
        return P[chosen], np.zeros((len(chosen), 3)), float(ttc.min())
