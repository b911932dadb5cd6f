"""Condensing of the RTI subproblem into a dense QP, compiled with numba.

The states are eliminated with the sensitivities ``G[j] = d x_{j+1} / d u`` (block lower
triangular); the result is the QP

    min 0.5 dz^T H dz + g^T dz   s.t.  bl_z <= dz <= bu_z,  bl_A <= A dz <= bu_A

in the input increments ``dz`` (4N). Loops skip the structurally zero blocks of ``G``.
Written as explicit loops and compiled by numba (cached on disk), one call costs tens of
microseconds, where the same work as numpy calls costs hundreds (call overhead on small
arrays) and as CasADi-generated C about as much (its generic sparse products).

Array conventions: the linearisation's outputs arrive as CasADi wrote them (column-major):
``X`` (13, N+1), ``A`` (13, 13N), ``B`` (13, 4N), ``acc`` (3, N), ``dax`` (3, 13N),
``dau`` (3, 4N). Rows of the constraint matrix (m = 7N + KN):
[tilt_1..N, rate_x/y/z per node (3N), speed_1..N, ground psi1_1..N, ground HOCBF_1..N, CBF
node-major (N x K)], and with the first-order option the psi1 rows (N x K) after them; with
the field of view (``fov[0] > 0``), 4 rows a node after the ground's (m = 11N + ...).

The ground (and an optional ceiling) is a second-order barrier on the height like the
points': with h = down_floor - down (>= 0 above the floor), psi1 = -v_d + lam_g h >= 0 (a
descent-speed limit that shrinks to zero at the floor) and -a_d - 2 lam_g v_d + lam_g^2 h >= 0.
Both are affine in (down, v_d, a_d), so one row each carries the floor as its upper bound and
the ceiling (h_c = down - down_ceiling) as its lower bound.
"""

from __future__ import annotations

import numba as nb
import numpy as np

NX, NU = 13, 4
BIG = 1e30


# The control path's kernels keep the GIL (nogil=False): a step that handed it over
# to perception's Python threads at every kernel waited for it back each time, and over
# a handful of kernels that was most of a 4 ms budget on 2 loaded cores.
@nb.njit(cache=True, nogil=False)
def condense(
    X,
    A,
    B,
    acc,
    dax,
    dau,
    xref,
    uref,
    u_guess,
    W,
    nu_scale,
    r_diag,
    pts,
    vel,
    dt,
    n_pts,
    lam,
    r2,
    cos_tilt,
    rmax,
    vmax2,
    down_max,
    down_min,
    lam_g,
    fov,
    u_lo,
    u_hi,
    G,
    H,
    g,
    Amat,
    bl,
    bu,
):  # pragma: no cover - compiled
    """Fill ``G`` (N, 13, nz), ``H`` (nz, nz), ``g`` (nz), ``Amat`` (m, nz), ``bl``/``bu`` (nz + m).

    ``xref`` (N, 13), ``uref`` (N*4,), ``W`` (N, 13) diagonal weights, ``nu_scale`` (13,) the
    adaptive factor applied to each state's weight, ``r_diag`` (2, 4) the input weights per
    input component (row 0 on the Hessian's diagonal, with the regularisation; row 1 on the
    gradient), ``u_lo``/``u_hi`` (4,) the input bounds, ``pts`` (K, 3) NED m with
    the first ``n_pts`` rows in use (where they are at node 0), ``vel`` (K, 3) their velocities,
    NED m/s (zero: static), ``dt`` the node spacing, s, ``rmax`` (3,); ``down_max`` the floor and ``down_min`` the
    ceiling (NED down, m; -BIG: none), ``lam_g`` the ground barrier's lambda (1/s). Returns
    nothing; outputs in place.
    """
    N = X.shape[1] - 1
    nz = NU * N
    K = pts.shape[0]
    nf = 4 * N if fov[0] > 0.0 else 0
    first_order = Amat.shape[0] == 7 * N + nf + 2 * K * N

    # --- sensitivities
    for j in range(N):
        lim = NU * j
        for r in range(NX):
            for c in range(nz):
                G[j, r, c] = 0.0
        if j > 0:
            for r in range(NX):
                for s in range(NX):
                    a = A[r, NX * j + s]
                    if a != 0.0:
                        for c in range(lim):
                            G[j, r, c] += a * G[j - 1, s, c]
        for r in range(NX):
            for c in range(NU):
                G[j, r, lim + c] = B[r, NU * j + c]

    # --- cost: H = G^T (nu W) G + r I, g = G^T (nu W) err + r (u - u_ref)
    for a in range(nz):
        for b in range(nz):
            H[a, b] = 0.0
        g[a] = 0.0
    err = np.empty(NX)
    for j in range(N):
        lim = NU * (j + 1)
        dot = 0.0
        for s in range(6, 10):
            dot += X[s, j + 1] * xref[j, s]
        sign = -1.0 if dot < 0.0 else 1.0  # q and -q are the same attitude
        for s in range(NX):
            ref = xref[j, s] * sign if 6 <= s < 10 else xref[j, s]
            err[s] = X[s, j + 1] - ref
        for s in range(NX):
            w = W[j, s] * nu_scale[s]
            if w == 0.0:
                continue
            for a in range(lim):
                ga = w * G[j, s, a]
                if ga == 0.0:
                    continue
                g[a] += ga * err[s]
                for b in range(a + 1):
                    H[a, b] += ga * G[j, s, b]
    for a in range(nz):
        H[a, a] += r_diag[0, a % NU]
        g[a] += r_diag[1, a % NU] * (u_guess[a] - uref[a])
        for b in range(a):
            H[b, a] = H[a, b]

    # --- simple bounds on dz: u_lo <= u + dz <= u_hi
    for a in range(nz):
        bl[a] = u_lo[a % NU] - u_guess[a]
        bu[a] = u_hi[a % NU] - u_guess[a]

    # --- state bounds (rows 0 .. 6N-1)
    for j in range(N):
        qx, qy = X[7, j + 1], X[8, j + 1]
        row = j
        for c in range(nz):
            Amat[row, c] = -4.0 * qx * G[j, 7, c] - 4.0 * qy * G[j, 8, c]
        bl[nz + row] = cos_tilt - (1.0 - 2.0 * (qx * qx + qy * qy))
        bu[nz + row] = BIG
        for ax in range(3):
            row = N + 3 * j + ax
            for c in range(nz):
                Amat[row, c] = G[j, 10 + ax, c]
            w = X[10 + ax, j + 1]
            bl[nz + row] = -rmax[ax] - w
            bu[nz + row] = rmax[ax] - w
        row = 4 * N + j
        v2 = 0.0
        for ax in range(3):
            v2 += X[3 + ax, j + 1] ** 2
        for c in range(nz):
            acc_c = 0.0
            for ax in range(3):
                acc_c += 2.0 * X[3 + ax, j + 1] * G[j, 3 + ax, c]
            Amat[row, c] = acc_c
        bl[nz + row] = -BIG
        bu[nz + row] = vmax2 - v2
        # Ground (and ceiling) barrier: g1 = v_d + lam_g down <= lam_g down_max (psi1 >= 0),
        # g2 = a_d + 2 lam_g v_d + lam_g^2 down <= lam_g^2 down_max (the second-order condition).
        row = 5 * N + j
        for c in range(nz):
            Amat[row, c] = G[j, 5, c] + lam_g * G[j, 2, c]
        g1 = X[5, j + 1] + lam_g * X[2, j + 1]
        bu[nz + row] = lam_g * down_max - g1
        bl[nz + row] = lam_g * down_min - g1 if down_min > -BIG else -BIG
        row = 6 * N + j
        ju = min(j + 1, N - 1)
        lim = NU * (j + 1)
        for c in range(nz):
            Amat[row, c] = 0.0
        for c in range(lim):
            ma = 0.0
            for s in range(NX):
                ma += dax[2, NX * j + s] * G[j, s, c]
            Amat[row, c] = ma + 2.0 * lam_g * G[j, 5, c] + lam_g * lam_g * G[j, 2, c]
        for c in range(NU):
            Amat[row, NU * ju + c] += dau[2, NU * j + c]
        g2 = acc[2, j] + 2.0 * lam_g * X[5, j + 1] + lam_g * lam_g * X[2, j + 1]
        bu[nz + row] = lam_g * lam_g * down_max - g2
        bl[nz + row] = lam_g * lam_g * down_min - g2 if down_min > -BIG else -BIG

    # --- field of view (rows 7N .. 11N-1): in the heading frame of the node's yaw,
    # |v_lat| <= tan_h v_fwd + v_free and -(tan_down v_fwd + v_free) <= v_up <= tan_up v_fwd + v_free:
    # the velocity inside the cone a level camera sees, less a margin. Linearised in the velocity
    # and the yaw, so the QP may turn the camera as well as the velocity.
    if nf:
        tan_h, tan_up, tan_down, v_free = fov[0], fov[1], fov[2], fov[3]
        for j in range(N):
            qw, qx, qy, qz = X[6, j + 1], X[7, j + 1], X[8, j + 1], X[9, j + 1]
            ya = 2.0 * (qw * qz + qx * qy)
            yb = 1.0 - 2.0 * (qy * qy + qz * qz)
            yaw = np.arctan2(ya, yb)
            cy, sy = np.cos(yaw), np.sin(yaw)
            # d yaw / d q (w, x, y, z): the QP may turn the camera as well as the velocity
            yn = ya * ya + yb * yb
            dq0 = yb * 2.0 * qz / yn
            dq1 = yb * 2.0 * qy / yn
            dq2 = (yb * 2.0 * qx + ya * 4.0 * qy) / yn
            dq3 = (yb * 2.0 * qw + ya * 4.0 * qz) / yn
            vn, ve = X[3, j + 1], X[4, j + 1]
            v_fwd = cy * vn + sy * ve
            v_lat = -sy * vn + cy * ve
            # (north, east, down) coefficients of v_fwd, v_lat, v_up
            fw0, fw1, fw2 = cy, sy, 0.0
            for i in range(4):
                if i < 2:
                    o0, o1, o2, t = -sy, cy, 0.0, tan_h
                    tl = t
                else:
                    o0, o1, o2 = 0.0, 0.0, -1.0
                    t = tan_up
                    tl = tan_down
                row = 7 * N + 4 * j + i
                # d fwd / d yaw = lat, d lat / d yaw = -fwd, d up / d yaw = 0
                d_off = -v_fwd if i < 2 else 0.0
                if i % 2 == 0:  # upper bound: off - t fwd <= v_free
                    k0, k1, k2 = o0 - t * fw0, o1 - t * fw1, o2 - t * fw2
                    ky = d_off - t * v_lat
                else:  # lower bound: off + t fwd >= -v_free
                    k0, k1, k2 = o0 + tl * fw0, o1 + tl * fw1, o2 + tl * fw2
                    ky = d_off + tl * v_lat
                val = k0 * X[3, j + 1] + k1 * X[4, j + 1] + k2 * X[5, j + 1]
                for c in range(nz):
                    dyaw = dq0 * G[j, 6, c] + dq1 * G[j, 7, c] + dq2 * G[j, 8, c] + dq3 * G[j, 9, c]
                    Amat[row, c] = k0 * G[j, 3, c] + k1 * G[j, 4, c] + k2 * G[j, 5, c] + ky * dyaw
                if i % 2 == 0:
                    bl[nz + row] = -BIG
                    bu[nz + row] = v_free - val
                else:
                    bl[nz + row] = -v_free - val
                    bu[nz + row] = BIG

    # --- CBF rows: dc/du = (2a + 4 lam v)^T Gp + 4 v^T Gv + d_k^T (-2 lam^2 Gp - 4 lam Gv - 2 Ma)
    base = 7 * N + nf
    common = np.empty(nz)
    T = np.empty((3, nz))
    for j in range(N):
        lim = NU * (j + 1)
        ju = min(j + 1, N - 1)
        for ax in range(3):
            for c in range(nz):
                T[ax, c] = 0.0
        for c in range(nz):
            common[c] = 0.0
        if n_pts > 0:
            for ax in range(3):
                aj = acc[ax, j]
                vj = X[3 + ax, j + 1]
                for c in range(lim):
                    ma = 0.0
                    for s in range(NX):
                        ma += dax[ax, NX * j + s] * G[j, s, c]
                    T[ax, c] = -2.0 * lam * lam * G[j, ax, c] - 4.0 * lam * G[j, 3 + ax, c] - 2.0 * ma
                    common[c] += (2.0 * aj + 4.0 * lam * vj) * G[j, ax, c] + 4.0 * vj * G[j, 3 + ax, c]
                for c in range(NU):
                    cc = NU * ju + c
                    T[ax, cc] += -2.0 * dau[ax, NU * j + c]
        v2 = 0.0
        for ax in range(3):
            v2 += X[3 + ax, j + 1] ** 2
        for k in range(K):
            row = base + j * K + k
            if k >= n_pts:
                for c in range(nz):
                    Amat[row, c] = 0.0
                bl[nz + row] = -BIG
                bu[nz + row] = BIG
                if first_order:
                    row1 = base + K * N + j * K + k
                    for c in range(nz):
                        Amat[row1, c] = 0.0
                    bl[nz + row1] = -BIG
                    bu[nz + row1] = BIG
                continue
            vk0, vk1, vk2 = vel[k, 0], vel[k, 1], vel[k, 2]
            moving = vk0 != 0.0 or vk1 != 0.0 or vk2 != 0.0
            # The relative velocity w = v - v_k (v for a static point, bit for bit).
            w0, w1, w2 = X[3, j + 1], X[4, j + 1], X[5, j + 1]
            d0 = pts[k, 0] - X[0, j + 1]
            d1 = pts[k, 1] - X[1, j + 1]
            d2 = pts[k, 2] - X[2, j + 1]
            ww = v2
            if moving:
                # The time-varying barrier: the point where it is at node j + 1, p_k + v_k tau;
                # dc/du gains -(4 lam v_k)^T Gp - 4 v_k^T Gv (w in place of v in the common part).
                tau = (j + 1) * dt
                d0 += vk0 * tau
                d1 += vk1 * tau
                d2 += vk2 * tau
                w0 -= vk0
                w1 -= vk1
                w2 -= vk2
                ww = w0 * w0 + w1 * w1 + w2 * w2
                for c in range(nz):
                    Amat[row, c] = (
                        common[c]
                        + d0 * T[0, c]
                        + d1 * T[1, c]
                        + d2 * T[2, c]
                        - 4.0 * (vk0 * (lam * G[j, 0, c] + G[j, 3, c]))
                        - 4.0 * (vk1 * (lam * G[j, 1, c] + G[j, 4, c]))
                        - 4.0 * (vk2 * (lam * G[j, 2, c] + G[j, 5, c]))
                    )
            else:
                for c in range(nz):
                    Amat[row, c] = common[c] + d0 * T[0, c] + d1 * T[1, c] + d2 * T[2, c]
            h = d0 * d0 + d1 * d1 + d2 * d2 - r2
            hd = -2.0 * (d0 * w0 + d1 * w1 + d2 * w2)
            hdd = 2.0 * ww - 2.0 * (d0 * acc[0, j] + d1 * acc[1, j] + d2 * acc[2, j])
            bl[nz + row] = -(hdd + 2.0 * lam * hd + lam * lam * h)
            bu[nz + row] = BIG
            if first_order:
                # psi1 = hd + lam h >= 0: the HOCBF's safe set, as a state constraint.
                row1 = base + K * N + j * K + k
                for c in range(nz):
                    acc_c = 0.0
                    acc_c += (2.0 * w0 - 2.0 * lam * d0) * G[j, 0, c] - 2.0 * d0 * G[j, 3, c]
                    acc_c += (2.0 * w1 - 2.0 * lam * d1) * G[j, 1, c] - 2.0 * d1 * G[j, 4, c]
                    acc_c += (2.0 * w2 - 2.0 * lam * d2) * G[j, 2, c] - 2.0 * d2 * G[j, 5, c]
                    Amat[row1, c] = acc_c
                bl[nz + row1] = -(hd + lam * h)
                bu[nz + row1] = BIG


@nb.njit(cache=True, nogil=False)
def expand(X, G, dz, u_guess, u_lo, u_hi, pts, vel, dt, n_pts, r2, Amat, bl, bu, x_pred, u_new):  # pragma: no cover
    """After the QP: ``u_new = clip(u + dz, u_lo, u_hi)``, ``x_pred`` (N+1, 13) = rollout + G dz.

    Returns (largest constraint violation over the soft rows, smallest h over the
    prediction and the points, each where it is at the node (``pts`` + ``vel`` j ``dt``);
    inf without points).
    """
    N = X.shape[1] - 1
    nz = dz.shape[0]
    for a in range(nz):
        u = u_guess[a] + dz[a]
        u_new[a] = min(max(u, u_lo[a % NU]), u_hi[a % NU])
    for s in range(NX):
        x_pred[0, s] = X[s, 0]
    for j in range(N):
        for s in range(NX):
            acc_v = X[s, j + 1]
            for c in range(NU * (j + 1)):
                acc_v += G[j, s, c] * dz[c]
            x_pred[j + 1, s] = acc_v
    viol = 0.0
    for r in range(Amat.shape[0]):
        az = 0.0
        for c in range(nz):
            az += Amat[r, c] * dz[c]
        viol = max(viol, bl[nz + r] - az, az - bu[nz + r])
    min_h = np.inf
    for j in range(N + 1):
        for k in range(n_pts):
            d2 = 0.0
            for ax in range(3):
                d2 += (x_pred[j, ax] - (pts[k, ax] + vel[k, ax] * (j * dt))) ** 2
            min_h = min(min_h, d2 - r2)
    return viol, min_h
