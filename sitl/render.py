"""RGB-D rendering of a world by ray casting (numba, single thread, cached to disk).

For every pixel the ray through its centre is intersected with the ground plane
(down = 0) and every obstacle whose screen-space bounding box contains the pixel;
the nearest hit gives the optical-axis depth (z in the camera frame, metres), an object id
and a shaded colour. Culling by screen-space bounding boxes keeps the cost near one
intersection test per pixel per obstacle that actually covers it.

Frames: world NED; camera optical (x right, y down, z forward); ``R_world_cam`` maps camera
vectors to NED and ``p_world_cam_m`` is the camera centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from app.core.types import CameraIntrinsics, FloatArray
from sitl.world import World

SKY_ID = -1
GROUND_ID = 0


@dataclass(frozen=True, eq=False)
class Render:
    """One rendered view.

    Attributes
    ----------
    depth_m : (H, W) float32 optical-axis depth, inf where the ray hits nothing.
    rgb : (H, W, 3) uint8.
    object_id : (H, W) int32: -1 sky, 0 ground, 1 + index of the obstacle otherwise.
    """

    depth_m: np.ndarray
    rgb: np.ndarray
    object_id: np.ndarray


@nb.njit(cache=True, nogil=True)
def _project_bbox(lo, hi, o, Rcw, fx, fy, cx, cy, W, H):  # pragma: no cover - compiled
    """Pixel bounding box (u0, u1, v0, v1) of an axis-aligned world box; u0 > u1 when not visible."""
    umin, umax, vmin, vmax = 1e9, -1e9, 1e9, -1e9
    behind = 0
    for k in range(8):
        px = lo[0] if (k & 1) == 0 else hi[0]
        py = lo[1] if (k & 2) == 0 else hi[1]
        pz = lo[2] if (k & 4) == 0 else hi[2]
        rx, ry, rz = px - o[0], py - o[1], pz - o[2]
        xc = Rcw[0, 0] * rx + Rcw[0, 1] * ry + Rcw[0, 2] * rz
        yc = Rcw[1, 0] * rx + Rcw[1, 1] * ry + Rcw[1, 2] * rz
        zc = Rcw[2, 0] * rx + Rcw[2, 1] * ry + Rcw[2, 2] * rz
        if zc <= 1e-3:
            behind += 1
            continue
        u = fx * xc / zc + cx
        v = fy * yc / zc + cy
        umin, umax = min(umin, u), max(umax, u)
        vmin, vmax = min(vmin, v), max(vmax, v)
    if behind == 8:
        return 1, 0, 1, 0
    if behind > 0:  # straddles the image plane: be conservative
        return 0, W - 1, 0, H - 1
    u0 = max(int(np.floor(umin)) - 1, 0)
    u1 = min(int(np.ceil(umax)) + 1, W - 1)
    v0 = max(int(np.floor(vmin)) - 1, 0)
    v1 = min(int(np.ceil(vmax)) + 1, H - 1)
    return u0, u1, v0, v1


@nb.njit(cache=True, nogil=True)
def _render_kernel(o, Rwc, fx, fy, cx, cy, cyl, box, sph, max_range, tbuf, nbuf, oid, dz):  # pragma: no cover
    H, W = tbuf.shape
    Rcw = Rwc.T.copy()
    dirs = np.empty((H, W, 3))
    for v in range(H):
        for u in range(W):
            x = (u - cx) / fx
            y = (v - cy) / fy
            inv = 1.0 / np.sqrt(x * x + y * y + 1.0)
            dz[v, u] = inv
            for a in range(3):
                dirs[v, u, a] = (Rwc[a, 0] * x + Rwc[a, 1] * y + Rwc[a, 2]) * inv
            tbuf[v, u] = np.inf
            oid[v, u] = -1
            d2 = dirs[v, u, 2]
            if d2 > 1e-9 and o[2] < 0.0:  # ground plane down = 0, camera above it
                t = -o[2] / d2
                if t < max_range:
                    tbuf[v, u] = t
                    oid[v, u] = 0
                    nbuf[v, u, 0], nbuf[v, u, 1], nbuf[v, u, 2] = 0.0, 0.0, -1.0
    lo = np.empty(3)
    hi = np.empty(3)
    # Vertical cylinders, standing from down = bottom (0) up to down = top (< 0).
    for i in range(cyl.shape[0]):
        cn, ce, r, ztop, zbot = cyl[i, 0], cyl[i, 1], cyl[i, 2], cyl[i, 3], cyl[i, 4]
        if np.hypot(cn - o[0], ce - o[1]) - r > max_range:
            continue
        lo[0], lo[1], lo[2] = cn - r, ce - r, ztop
        hi[0], hi[1], hi[2] = cn + r, ce + r, zbot
        u0, u1, v0, v1 = _project_bbox(lo, hi, o, Rcw, fx, fy, cx, cy, W, H)
        ocn, oce = o[0] - cn, o[1] - ce
        cc = ocn * ocn + oce * oce - r * r
        for v in range(v0, v1 + 1):
            for u in range(u0, u1 + 1):
                dn, de, dd = dirs[v, u, 0], dirs[v, u, 1], dirs[v, u, 2]
                a = dn * dn + de * de
                best = tbuf[v, u]
                hit = False
                if a > 1e-12:
                    b = 2.0 * (ocn * dn + oce * de)
                    disc = b * b - 4.0 * a * cc
                    if disc >= 0.0:
                        t = (-b - np.sqrt(disc)) / (2.0 * a)
                        if 1e-4 < t < best:
                            z = o[2] + t * dd
                            if ztop <= z <= zbot:
                                best = t
                                hit = True
                                nn = (ocn + t * dn) / r
                                ne = (oce + t * de) / r
                                nbuf[v, u, 0], nbuf[v, u, 1], nbuf[v, u, 2] = nn, ne, 0.0
                if o[2] < ztop and dd > 1e-9:  # the top cap, seen from above
                    t = (ztop - o[2]) / dd
                    if 1e-4 < t < best:
                        pn, pe = ocn + t * dn, oce + t * de
                        if pn * pn + pe * pe <= r * r:
                            best = t
                            hit = True
                            nbuf[v, u, 0], nbuf[v, u, 1], nbuf[v, u, 2] = 0.0, 0.0, -1.0
                if hit:
                    tbuf[v, u] = best
                    oid[v, u] = 1 + i
    n_cyl = cyl.shape[0]
    # Boxes, rotated by yaw about the vertical: slab test in the box frame.
    for i in range(box.shape[0]):
        bn, be, bd = box[i, 0], box[i, 1], box[i, 2]
        hn, he, hd = box[i, 3], box[i, 4], box[i, 5]
        c, s = box[i, 6], box[i, 7]
        ext_n = abs(c) * hn + abs(s) * he
        ext_e = abs(s) * hn + abs(c) * he
        if np.hypot(bn - o[0], be - o[1]) - np.hypot(ext_n, ext_e) > max_range:
            continue
        lo[0], lo[1], lo[2] = bn - ext_n, be - ext_e, bd - hd
        hi[0], hi[1], hi[2] = bn + ext_n, be + ext_e, bd + hd
        u0, u1, v0, v1 = _project_bbox(lo, hi, o, Rcw, fx, fy, cx, cy, W, H)
        rn, re, rd = o[0] - bn, o[1] - be, o[2] - bd
        ol0 = c * rn + s * re
        ol1 = -s * rn + c * re
        ol2 = rd
        for v in range(v0, v1 + 1):
            for u in range(u0, u1 + 1):
                dn, de, dd = dirs[v, u, 0], dirs[v, u, 1], dirs[v, u, 2]
                dl0 = c * dn + s * de
                dl1 = -s * dn + c * de
                dl2 = dd
                tmin, tmax = -1e30, 1e30
                axis = -1
                sign = 1.0
                ok = True
                for ax in range(3):
                    oo = ol0 if ax == 0 else (ol1 if ax == 1 else ol2)
                    dd_ = dl0 if ax == 0 else (dl1 if ax == 1 else dl2)
                    hh = hn if ax == 0 else (he if ax == 1 else hd)
                    if abs(dd_) < 1e-12:
                        if abs(oo) > hh:
                            ok = False
                            break
                        continue
                    t1 = (-hh - oo) / dd_
                    t2 = (hh - oo) / dd_
                    sg = -1.0
                    if t1 > t2:
                        t1, t2 = t2, t1
                        sg = 1.0
                    if t1 > tmin:
                        tmin = t1
                        axis = ax
                        sign = sg
                    tmax = min(tmax, t2)
                if not ok or tmin > tmax or tmin <= 1e-4 or tmin >= tbuf[v, u]:
                    continue
                tbuf[v, u] = tmin
                oid[v, u] = 1 + n_cyl + i
                ln = sign if axis == 0 else 0.0
                le = sign if axis == 1 else 0.0
                nbuf[v, u, 0] = c * ln - s * le
                nbuf[v, u, 1] = s * ln + c * le
                nbuf[v, u, 2] = sign if axis == 2 else 0.0
    n_box = box.shape[0]
    for i in range(sph.shape[0]):
        sn, se, sd, r = sph[i, 0], sph[i, 1], sph[i, 2], sph[i, 3]
        rel0, rel1, rel2 = o[0] - sn, o[1] - se, o[2] - sd
        if np.sqrt(rel0 * rel0 + rel1 * rel1 + rel2 * rel2) - r > max_range:
            continue
        lo[0], lo[1], lo[2] = sn - r, se - r, sd - r
        hi[0], hi[1], hi[2] = sn + r, se + r, sd + r
        u0, u1, v0, v1 = _project_bbox(lo, hi, o, Rcw, fx, fy, cx, cy, W, H)
        cc = rel0 * rel0 + rel1 * rel1 + rel2 * rel2 - r * r
        for v in range(v0, v1 + 1):
            for u in range(u0, u1 + 1):
                dn, de, dd = dirs[v, u, 0], dirs[v, u, 1], dirs[v, u, 2]
                b = rel0 * dn + rel1 * de + rel2 * dd
                disc = b * b - cc
                if disc < 0:
                    continue
                t = -b - np.sqrt(disc)
                if 1e-4 < t < tbuf[v, u]:
                    tbuf[v, u] = t
                    oid[v, u] = 1 + n_cyl + n_box + i
                    nbuf[v, u, 0] = (rel0 + t * dn) / r
                    nbuf[v, u, 1] = (rel1 + t * de) / r
                    nbuf[v, u, 2] = (rel2 + t * dd) / r


@nb.njit(cache=True, nogil=True)
def _shade(o, tbuf, nbuf, oid, dz, dirs_unused, colors, depth, rgb, Rwc, fx, fy, cx, cy):  # pragma: no cover
    H, W = tbuf.shape
    # Sun from the south-east, above: direction towards the light in NED.
    ln, le, ld = -0.4, 0.3, -0.866
    for v in range(H):
        for u in range(W):
            t = tbuf[v, u]
            k = oid[v, u]
            if k < 0:
                depth[v, u] = np.inf
                x = (v - cy) / fy
                shade = min(max(0.75 - 0.3 * x, 0.4), 1.0)
                rgb[v, u, 0] = np.uint8(140 * shade)
                rgb[v, u, 1] = np.uint8(180 * shade)
                rgb[v, u, 2] = np.uint8(235 * shade)
                continue
            depth[v, u] = t * dz[v, u]
            lam = nbuf[v, u, 0] * ln + nbuf[v, u, 1] * le + nbuf[v, u, 2] * ld
            inten = 0.35 + 0.65 * max(lam, 0.0)
            atten = 1.0 / (1.0 + 0.01 * t)
            if k == 0:
                x = (u - cx) / fx
                y = (v - cy) / fy
                inv = 1.0 / np.sqrt(x * x + y * y + 1.0)
                pn = o[0] + t * (Rwc[0, 0] * x + Rwc[0, 1] * y + Rwc[0, 2]) * inv
                pe = o[1] + t * (Rwc[1, 0] * x + Rwc[1, 1] * y + Rwc[1, 2]) * inv
                checker = (int(np.floor(pn)) + int(np.floor(pe))) & 1
                base0, base1, base2 = (70, 120, 50) if checker else (90, 140, 60)
            else:
                base0, base1, base2 = colors[k - 1, 0], colors[k - 1, 1], colors[k - 1, 2]
            f = inten * atten + (1 - atten) * 0.8
            rgb[v, u, 0] = np.uint8(min(base0 * f, 255.0))
            rgb[v, u, 1] = np.uint8(min(base1 * f, 255.0))
            rgb[v, u, 2] = np.uint8(min(base2 * f, 255.0))


@nb.njit(cache=True, nogil=True)
def _depth_only(tbuf, oid, dz, depth):  # pragma: no cover - compiled
    """:func:`_shade`'s depth without its colours: optical-axis depth, inf where nothing was hit."""
    H, W = tbuf.shape
    for v in range(H):
        for u in range(W):
            depth[v, u] = np.inf if oid[v, u] < 0 else tbuf[v, u] * dz[v, u]


class Renderer:
    """Renders a :class:`~sitl.world.World` through a pinhole camera.

    Parameters
    ----------
    world : the geometry.
    intrinsics : the camera at its output resolution.
    max_range_m : rays are not traced further, m.
    """

    def __init__(self, world: World, intrinsics: CameraIntrinsics, max_range_m: float = 60.0) -> None:
        self.world, self.intr, self.max_range_m = world, intrinsics, max_range_m
        H, W = intrinsics.height, intrinsics.width
        self._t = np.empty((H, W))
        self._n = np.zeros((H, W, 3))
        self._dz = np.empty((H, W))
        self._colors = world.colors if len(world.colors) else np.zeros((1, 3), dtype=np.uint8)
        self._black = np.zeros((H, W, 3), dtype=np.uint8)
        self._black.flags.writeable = False

    def render(
        self, p_world_cam_m: FloatArray, R_world_cam: FloatArray, world_t_s: float = 0.0, rgb: bool = True
    ) -> Render:
        """Render from camera centre ``p_world_cam_m`` (3,) with orientation ``R_world_cam`` (3, 3),
        the obstacles where they are at ``world_t_s`` (s from the simulation's start).

        ``rgb`` False: the colour image is not shaded (a third of a frame's time): ``rgb`` is then
        one black, read-only image, for a flight where nothing looks at the pixels (the simulated
        network reads the true depth); the depth is the same."""
        i = self.intr
        world = self.world.at(world_t_s)
        o = np.ascontiguousarray(p_world_cam_m, dtype=np.float64)
        R = np.ascontiguousarray(R_world_cam, dtype=np.float64)
        oid = np.empty((i.height, i.width), dtype=np.int32)
        _render_kernel(
            o,
            R,
            i.fx,
            i.fy,
            i.cx,
            i.cy,
            world.cylinders,
            world.boxes,
            world.spheres,
            self.max_range_m,
            self._t,
            self._n,
            oid,
            self._dz,
        )
        depth = np.empty((i.height, i.width), dtype=np.float32)
        if not rgb:
            _depth_only(self._t, oid, self._dz, depth)
            return Render(depth, self._black, oid)
        image = np.empty((i.height, i.width, 3), dtype=np.uint8)
        _shade(o, self._t, self._n, oid, self._dz, None, self._colors, depth, image, R, i.fx, i.fy, i.cx, i.cy)
        return Render(depth, image, oid)
