"""Per-pixel and per-point passes of the perception pipeline, compiled with numba (cached on disk).

Each function is one pass over the image where the numpy formulation needs ten to twenty
(masks, temporaries, divisions, pads, transposes). The loops are written so that LLVM
vectorises them: ``error_model="numpy"`` (no Python zero-division check in the loop),
float32 arithmetic, planar (3, H, W) rays, branch-free selects, and no fast-math, so
the results are bit-identical to the numpy formulation in :mod:`app.core.perception.ttc`
(the tests check the kernels against it).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

_jit = nb.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def sanitize_depth(d_in, d_out, max_m):  # pragma: no cover - compiled
    """Copy sensed depth, marking NaN, inf, negative and > max_m as invalid (0).

    Returns (pixels fixed, pixels valid afterwards).
    """
    H, W = d_in.shape
    bad = 0
    valid = 0
    zero = np.float32(0.0)
    for v in range(H):
        src = d_in[v]
        dst = d_out[v]
        for u in range(W):
            x = src[u]
            ok = (x >= 0.0) & (x <= max_m)
            dst[u] = x if ok else zero
            bad += (not ok) & (x != 0.0)
            valid += ok & (x > 0.0)
    return bad, valid


@_jit
def measured_depth(depth, max_m, measured, raw):  # pragma: no cover - compiled
    """Where the sensor measured the depth within its trusted range, in one pass: ``measured``
    = ``(depth > 0) & (depth <= max_m)`` (``max_m`` float32: numpy compares a float32 image
    with a Python float in float32), ``raw`` = the depth there, inf elsewhere (float32).
    Returns the pixels measured."""
    H, W = depth.shape
    inf = np.float32(np.inf)
    n = 0
    for v in range(H):
        for u in range(W):
            x = depth[v, u]
            m = (x > 0.0) & (x <= max_m)
            measured[v, u] = m
            raw[v, u] = x if m else inf
            n += m
    return n


@_jit
def gather_valid(depth, rel, max_n, x_out, y_out):  # pragma: no cover - compiled
    """Samples for the fit: every k-th pixel with valid depth and a finite relative depth.

    ``k = n_valid // max_n + 1``, so at most ``max_n`` samples spread over the image.
    Returns (valid pixels, samples written, finite relative-depth pixels).
    """
    H, W = depth.shape
    n_valid = 0
    n_rel = 0
    for v in range(H):
        drow = depth[v]
        rrow = rel[v]
        for u in range(W):
            fin = math.isfinite(rrow[u])
            n_rel += fin
            n_valid += fin & (drow[u] > 0.0)
    if n_valid == 0:
        return 0, 0, n_rel
    k = n_valid // max_n + 1
    skip = 0
    n = 0
    for v in range(H):
        drow = depth[v]
        rrow = rel[v]
        for u in range(W):
            r = rrow[u]
            if drow[u] > 0.0 and math.isfinite(r):
                if skip == 0 and n < max_n:
                    x_out[n] = r
                    y_out[n] = drow[u]
                    n += 1
                skip += 1
                if skip == k:
                    skip = 0
    return n_valid, n, n_rel


@_jit
def normal_equations(x, y, disparity, order, A, b):  # pragma: no cover - compiled
    """Least-squares normal equations of ``t ~ sum_k c_k xs^k`` on standardised ``xs = (x - mu) / sd``.

    ``t`` is ``y`` (depth space) or ``1 / y`` (disparity space). Fills ``A`` (order+1, order+1)
    and ``b`` (order+1,) in float64; returns (mu, sd).
    """
    n = x.shape[0]
    s = 0.0
    for i in range(n):
        s += x[i]
    mu = s / n
    s = 0.0
    for i in range(n):
        d = x[i] - mu
        s += d * d
    sd = math.sqrt(s / n)
    if sd == 0.0:
        sd = 1.0
    m = order + 1
    # Power sums S_j = sum xs^j (j <= 2 order) and T_k = sum xs^k t.
    S = np.zeros(2 * m - 1)
    T = np.zeros(m)
    for i in range(n):
        xs = (x[i] - mu) / sd
        t = 1.0 / y[i] if disparity else float(y[i])
        p = 1.0
        for j in range(2 * m - 1):
            S[j] += p
            if j < m:
                T[j] += p * t
            p *= xs
    for i in range(m):
        b[i] = T[i]
        for j in range(m):
            A[i, j] = S[i + j]
    return mu, sd


@_jit
def fit_rmse(x, y, coeffs, disparity):  # pragma: no cover - compiled
    """Root-mean-square residual of the fit on the samples, in the fit's space."""
    n = x.shape[0]
    m = coeffs.shape[0]
    s = 0.0
    for i in range(n):
        p = coeffs[m - 1]
        for k in range(m - 2, -1, -1):
            p = p * x[i] + coeffs[k]
        t = 1.0 / y[i] if disparity else float(y[i])
        s += (t - p) * (t - p)
    return math.sqrt(s / max(n, 1))


@_jit
def apply_completion(depth, rel, coeffs, disparity, dmin, dmax, keep_sensed, far_inf, out):  # pragma: no cover
    """Completed depth: the polynomial (order <= 3) of ``rel`` (inverted in disparity space),
    clamped to [dmin, dmax]; the sensed depth where it is valid when ``keep_sensed``.
    Non-finite relative depth -> dmax. With ``far_inf``, what the fit puts at or beyond dmax
    (and non-finite relative depth) is inf instead: no surface, not one at dmax."""
    H, W = depth.shape
    c = np.zeros(4, np.float32)
    for k in range(coeffs.shape[0]):
        c[k] = coeffs[k]
    c0, c1, c2, c3 = c[0], c[1], c[2], c[3]
    lo = np.float32(dmin)
    hi = np.float32(dmax)
    inv_far = np.float32(1.0) / hi
    one = np.float32(1.0)
    for v in range(H):
        drow = depth[v]
        rrow = rel[v]
        orow = out[v]
        for u in range(W):
            r = rrow[u]
            p = c0 + r * (c1 + r * (c2 + r * c3))
            if disparity:
                p = one / p if p > inv_far else hi
            p = min(max(p, lo), hi)  # NaN -> lo -> clamped
            p = p if math.isfinite(r) else hi
            if far_inf & (p >= hi):
                p = np.float32(np.inf)
            d = drow[u]
            orow[u] = d if (keep_sensed & (d > 0.0)) else p


@_jit
def ttc_pool(depth, rays, vx, vy, vz, P, ttc_out, cell_t, cell_u, cell_v):  # pragma: no cover - compiled
    """TTC map (depth / (v . ray), inf where not approaching) and its P x P cell minima.

    ``rays`` is planar (3, H, W) float32. Partial cells at the right and bottom borders are
    included. ``cell_*`` have shape (ceil(H/P), ceil(W/P)); a cell with no finite TTC keeps
    inf and pixel (-1, -1). Ties go to the first pixel in row-major order within the cell.
    """
    H, W = depth.shape
    Hc, Wc = cell_t.shape
    fx = np.float32(vx)
    fy = np.float32(vy)
    fz = np.float32(vz)
    inf = np.float32(np.inf)
    eps = np.float32(1e-3)
    colmin = np.empty(W, np.float32)
    for ci in range(Hc):
        v0 = ci * P
        v1 = min(v0 + P, H)
        for u in range(W):
            colmin[u] = inf
        for v in range(v0, v1):
            row = ttc_out[v]
            drow = depth[v]
            ax = rays[0, v]
            ay = rays[1, v]
            az = rays[2, v]
            for u in range(W):
                closing = ax[u] * fx
                closing += ay[u] * fy
                closing += az[u] * fz
                d = drow[u]
                t = d / closing
                t = t if (closing > eps) & (d > 0.0) else inf
                row[u] = t
                colmin[u] = min(colmin[u], t)
        for cj in range(Wc):
            u0 = cj * P
            u1 = min(u0 + P, W)
            m = inf
            for u in range(u0, u1):
                m = min(m, colmin[u])
            cell_t[ci, cj] = m
            bu = -1
            bv = v1
            if m < inf:
                for u in range(u0, u1):
                    if colmin[u] == m:
                        for v in range(v0, bv):
                            if ttc_out[v, u] == m:
                                bv = v
                                bu = u
                                break
            cell_u[ci, cj] = bu
            cell_v[ci, cj] = bv if bu >= 0 else -1


@_jit
def free_space_test(s, D, fx, fy, cx, cy, w, tol_m, tol_rel, out):  # pragma: no cover - compiled
    """:meth:`app.core.perception.tracks.FreeSpaceEvidence.test`'s per-point loop, bit for bit
    its numpy formulation: points ``s`` (n, 3) in the old frame's camera (m), projected into its
    depth ``D`` (H, W) float32 m (inf / 0: none); in the (2w + 1)^2 patch there, ``out[n]`` = 0
    when a depth lies within ``tol_m + tol_rel z`` of the point's, 1 when every one lies
    farther, left as it is (-1) when the patch is outside, empty or the point behind."""
    H, W = D.shape
    for n in range(s.shape[0]):
        z = s[n, 2]
        if z <= 0.05:
            continue
        u = round(fx * s[n, 0] / z + cx)
        v = round(fy * s[n, 1] / z + cy)
        if not (w <= u < W - w and w <= v < H - w):
            continue
        tol = tol_m + tol_rel * z
        seen, near, far = False, False, True
        for vv in range(v - w, v + w + 1):
            for uu in range(u - w, u + w + 1):
                d = D[vv, uu]
                if np.isfinite(d) and d > 0:
                    seen = True
                    if abs(d - z) <= tol:
                        near = True
                    if not d > z + tol:
                        far = False
        if not seen:
            continue
        if near:
            out[n] = 0
        elif far:
            out[n] = 1


@_jit
def single_linkage(P, link2, labels):  # pragma: no cover - compiled
    """:func:`app.core.perception.tracks.clusters`' labels into ``labels`` (n,) int64 for points
    ``P`` (n, 3) m linked below squared distance ``link2`` (m^2), as its numpy formulation
    gave them: squared distances summed x, y, z in that order (numpy's), pairs (i < j) in row
    order, union by the smaller root, components numbered by their smallest index."""
    n = P.shape[0]
    parent = np.arange(n)
    for i in range(n):
        for j in range(i + 1, n):
            dx = P[i, 0] - P[j, 0]
            dy = P[i, 1] - P[j, 1]
            dz = P[i, 2] - P[j, 2]
            if (dx * dx + dy * dy) + dz * dz < link2:
                ri = _root(parent, i)
                rj = _root(parent, j)
                if ri != rj:
                    parent[max(ri, rj)] = min(ri, rj)
    first = np.full(n, -1)
    m = 0
    for i in range(n):
        r = _root(parent, i)
        if first[r] < 0:
            first[r] = m
            m += 1
        labels[i] = first[r]


@_jit
def _root(parent, i):  # pragma: no cover - compiled
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@_jit
def static_offsets(T, P, p, t_s, memory_s, keep_near_m, d, dist, keep):  # pragma: no cover - compiled
    """For rows of static points (times ``T`` (n,) s, points ``P`` (n, 3) NED m) seen from
    ``p`` (3,): offsets ``d`` (n, 3) = P - p, distances ``dist`` (n,), ``keep`` (n,) = not
    older than ``memory_s`` or within ``keep_near_m``; returns whether every row is kept. Bit
    for bit :meth:`app.core.perception.ttc.RiskMemory.current`'s numpy formulation (squares
    summed x, y, z in order)."""
    every = True
    for i in range(T.shape[0]):
        dx = P[i, 0] - p[0]
        dy = P[i, 1] - p[1]
        dz = P[i, 2] - p[2]
        d[i, 0] = dx
        d[i, 1] = dy
        d[i, 2] = dz
        r = np.sqrt(dx * dx + dy * dy + dz * dz)
        dist[i] = r
        k = (t_s - T[i] <= memory_s) | (r <= keep_near_m)
        keep[i] = k
        every &= k
    return every


@_jit
def rank_static(dv, dist, r_safe_m, v_floor_m_s, k, chosen, ttc):  # pragma: no cover - compiled
    """The ``k`` lowest-scoring rows into ``chosen`` (k,) (returns how many), as a stable argsort
    of ``(dist - r_safe) / max(closing, v_floor)`` gives them (NaN last, ties by index); their
    TTC into ``ttc`` (k,): closing = ``dv`` (n,) / max(dist, 1e-6), TTC = dist / max(closing,
    1e-3) where closing > 1e-3, else inf (closing_ttc's formulation)."""
    n = dv.shape[0]
    score = np.empty(k)
    m = 0
    for i in range(n):
        closing = dv[i] / max(dist[i], 1e-6)
        s = (dist[i] - r_safe_m) / max(closing, v_floor_m_s)
        # Insert after every kept score not after s in the sort order (stable).
        j = m
        while j > 0 and (s < score[j - 1] or (score[j - 1] != score[j - 1] and s == s)):
            j -= 1
        if j >= k:
            continue
        last = min(m, k - 1)
        for q in range(last, j, -1):
            score[q] = score[q - 1]
            chosen[q] = chosen[q - 1]
            ttc[q] = ttc[q - 1]
        score[j] = s
        chosen[j] = i
        ttc[j] = dist[i] / max(closing, 1e-3) if closing > 1e-3 else np.inf
        m = min(m + 1, k)
    return m
