"""``rnav bench nmpc``: time per control step for K = 0, 1, 10, 100 risk points, against IPOPT.

Scenario: the vehicle flies at 3 m/s along a straight reference towards a goal 16 m north;
a pole of radius 0.2 m stands 8 m ahead, 0.1 m off the line, and K points sit on the face of
it that the vehicle sees (as perception would give them; K = 0: no points, it flies
through). The loop is closed on the controller's own model (RK4 at 200 Hz, the control
rate), so the figures are the solver's and nothing else's.

Per K and on one pinned core: the time of the whole call from Python (parameter update,
one RTI iteration, result), its median, p95 and max, the QP iterations; then, in the same
run, the same OCP (same model, cost, nu, CBF and psi1 rows, bounds; the slacks one per point,
one per node for the bounds) solved to convergence by CasADi's IPOPT, warm-started from the
previous solution (primal and dual), in the same closed loop, and the ratio of the medians. Also the closed-loop
quality: min distance from the body centre to the pole's surface, whether the goal was
reached, and the failed steps.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Any

import casadi as ca
import numpy as np

from app.core.control.nmpc import Nmpc, NmpcConfig, NmpcReference, nu_mask
from app.core.control.quad_model import QuadParams, export_casadi_model, rk4_numpy
from app.core.control.weights import sigmoid_nu
from app.settings import Settings
from app.verify.bench.common import machine, pin_one_core, stats_ms, table, write_json

POLE = np.array([8.0, 0.1])
POLE_R = 0.2
GOAL_N = 16.0
SPEED = 3.0
ALT = 1.5


def pole_points(K: int) -> np.ndarray:
    """K points on the visible (south) half of the pole, spread in angle and height."""
    if K == 0:
        return np.zeros((0, 3))
    cols = max(1, math.ceil(math.sqrt(K)))
    rows = math.ceil(K / cols)
    ang = np.linspace(-0.45 * math.pi, 0.45 * math.pi, cols) + math.pi  # facing the vehicle (south)
    hz = np.linspace(-ALT - 0.8, -ALT + 0.8, rows)
    pts = [[POLE[0] + POLE_R * math.cos(a), POLE[1] + POLE_R * math.sin(a), z] for z in hz for a in ang]
    return np.array(pts[:K])


def reference(t: float, N: int, dt: float, hover: np.ndarray) -> NmpcReference:
    ts = t + dt * np.arange(1, N + 1)
    xr = np.zeros((N, 13))
    xr[:, 0] = np.minimum(SPEED * ts, GOAL_N)
    xr[:, 2] = -ALT
    xr[:, 3] = np.where(SPEED * ts < GOAL_N, SPEED, 0.0)
    xr[:, 6] = 1.0
    return NmpcReference(xr, np.tile(hover, (N, 1)))


def _ttc(x: np.ndarray, pts: np.ndarray) -> float:
    if len(pts) == 0:
        return math.inf
    d = pts - x[0:3]
    dist = np.linalg.norm(d, axis=1)
    closing = d @ x[3:6] / np.maximum(dist, 1e-6)
    ttc = np.where(closing > 1e-3, dist / np.maximum(closing, 1e-3), np.inf)
    return float(ttc.min())


class IpoptOcp:
    """The same OCP as :class:`Nmpc`, multiple shooting, solved by IPOPT (the Python user's baseline)."""

    def __init__(self, quad: QuadParams, cfg: NmpcConfig) -> None:
        self.quad, self.cfg = quad, cfg
        N, K = cfg.horizon_steps, cfg.max_points
        self.N, self.K = N, K
        model = export_casadi_model(quad, cfg.dt_s, cfg.rk4_substeps, cfg.inputs)
        X = ca.SX.sym("X", 13, N + 1)
        U = ca.SX.sym("U", 4, N)
        S = ca.SX.sym("S", N)
        Sg = ca.SX.sym("Sg", N)  # the ground barrier's own slack
        Sp = ca.SX.sym("Sp", K)  # each point's own slack (over the nodes), as in Nmpc._solve_soft
        Sv = ca.SX.sym("Sv", N if cfg.fov is not None else 0)  # the view's own slack, as there
        x0 = ca.SX.sym("x0", 13)
        xr = ca.SX.sym("xr", 13, N)
        ur = ca.SX.sym("ur", 4, N)
        nu = ca.SX.sym("nu")
        pts = ca.SX.sym("pts", 3, K)
        act = ca.SX.sym("act", K)
        Qd = np.concatenate([cfg.q_pos, cfg.q_vel, cfg.q_att, cfg.q_rate])
        rw = cfg.inputs.weights(cfg.r_thrust, cfg.r_rate)
        mask = nu_mask(cfg.nu_scales)
        J = cfg.cbf_penalty * ca.sum1(Sp) + 1e-3 * ca.sumsqr(Sp)
        g, lbg, ubg = [X[:, 0] - x0], [0.0] * 13, [0.0] * 13
        lam, r2 = cfg.cbf_lambda, cfg.r_safe_m**2
        cos_t = math.cos(math.radians(cfg.tilt_max_deg))
        for j in range(N):
            g.append(X[:, j + 1] - model.f_disc(X[:, j], U[:, j]))
            lbg += [0.0] * 13
            ubg += [0.0] * 13
            w = Qd * (cfg.terminal_scale if j == N - 1 else 1.0)
            e = X[:, j + 1] - xr[:, j]
            J += ca.sum1((nu * mask + (1 - mask)) * w * e**2) + ca.sum1(ca.DM(rw) * (U[:, j] - ur[:, j]) ** 2)
            J += cfg.cbf_penalty * S[j] + 1e-3 * S[j] ** 2 + cfg.ground_penalty * Sg[j] + 1e-3 * Sg[j] ** 2
            xj = X[:, j + 1]
            qx, qy = xj[7], xj[8]
            sc = cfg.bound_penalty / cfg.cbf_penalty
            g += [sc * ((1 - 2 * (qx**2 + qy**2)) - cos_t) + S[j]]
            lbg += [0.0]
            ubg += [ca.inf]
            for a in range(3):
                g += [
                    sc * (cfg.rate_max_rad_s[a] - xj[10 + a]) + S[j],
                    sc * (cfg.rate_max_rad_s[a] + xj[10 + a]) + S[j],
                ]
                lbg += [0.0, 0.0]
                ubg += [ca.inf, ca.inf]
            g += [sc * (cfg.speed_max_m_s**2 - ca.sumsqr(xj[3:6])) + S[j]]
            lbg += [0.0]
            ubg += [ca.inf]
            ju = min(j + 1, N - 1)
            a_j = model.accel(xj, U[:, ju])
            lg, hg = cfg.ground_lambda, -cfg.min_altitude_m - xj[2]  # ground barrier (no ceiling here)
            g += [-xj[5] + lg * hg + Sg[j], -a_j[2] - 2 * lg * xj[5] + lg**2 * hg + Sg[j]]
            lbg += [0.0, 0.0]
            ubg += [ca.inf, ca.inf]
            if cfg.fov is not None:  # the field of view in the node's heading frame, its own slack
                J += cfg.fov_penalty * Sv[j] + 1e-3 * Sv[j] ** 2
                t_h, t_up, t_dn, v_free = cfg.fov
                yaw = ca.atan2(2 * (xj[6] * xj[9] + xj[7] * xj[8]), 1 - 2 * (xj[8] ** 2 + xj[9] ** 2))
                fwd = ca.cos(yaw) * xj[3] + ca.sin(yaw) * xj[4]
                lat = -ca.sin(yaw) * xj[3] + ca.cos(yaw) * xj[4]
                up = -xj[5]
                g += [
                    t_h * fwd + v_free - lat + Sv[j],
                    t_h * fwd + v_free + lat + Sv[j],
                    t_up * fwd + v_free - up + Sv[j],
                    t_dn * fwd + v_free + up + Sv[j],
                ]
                lbg += [0.0] * 4
                ubg += [ca.inf] * 4
            for k in range(K):
                d = pts[:, k] - xj[0:3]
                h = ca.sumsqr(d) - r2
                hd = -2 * ca.dot(d, xj[3:6])
                hdd = 2 * ca.sumsqr(xj[3:6]) - 2 * ca.dot(d, a_j)
                off = (1 - act[k]) * 1e6  # an inactive slot is always satisfied
                g += [hdd + 2 * lam * hd + lam**2 * h + Sp[k] + off]
                lbg += [0.0]
                ubg += [ca.inf]
                if cfg.first_order_rows:
                    g += [hd + lam * h + Sp[k] + off]
                    lbg += [0.0]
                    ubg += [ca.inf]
        z = ca.vertcat(ca.vec(X), ca.vec(U), S, Sg, Sp, Sv)
        p = ca.vertcat(x0, ca.vec(xr), ca.vec(ur), nu, ca.vec(pts), act)
        self.nz = z.shape[0]
        self.solver = ca.nlpsol(
            "ipopt_ocp",
            "ipopt",
            {"x": z, "p": p, "f": J, "g": ca.vertcat(*g)},
            {
                "print_time": False,
                "ipopt": {
                    "print_level": 0,
                    "sb": "yes",
                    "warm_start_init_point": "yes",
                    "mu_init": 1e-3,
                    "tol": 1e-5,
                    "max_iter": 200,
                },
            },
        )
        lbz = np.full(self.nz, -np.inf)
        ubz = np.full(self.nz, np.inf)
        nX = 13 * (N + 1)
        u_lo, u_hi = cfg.inputs.bounds(quad, np.asarray(cfg.rate_max_rad_s))
        lbz[nX : nX + 4 * N] = np.tile(u_lo, N)
        ubz[nX : nX + 4 * N] = np.tile(u_hi, N)
        lbz[nX + 4 * N :] = 0.0
        self.lbz, self.ubz, self.lbg, self.ubg = lbz, ubz, np.array(lbg, float), np.array(ubg, float)
        self._z: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None

    def step(self, x0: np.ndarray, ref: NmpcReference, nu: float, P: np.ndarray) -> tuple[np.ndarray, bool, float]:
        N, K = self.N, self.K
        pts = np.zeros((3, K))
        act = np.zeros(K)
        n = min(len(P), K)
        if n:
            pts[:, :n] = P[:n].T
            act[:n] = 1.0
        p = np.concatenate(
            [x0, ref.x_ref.T.ravel(order="F"), ref.u_ref.T.ravel(order="F"), [nu], pts.ravel(order="F"), act]
        )
        if self._z is None:
            X0 = np.tile(x0, (N + 1, 1)).T
            U0 = np.tile(self.cfg.inputs.hover(self.quad), (N, 1)).T
            self._z = np.concatenate([X0.ravel(order="F"), U0.ravel(order="F"), np.zeros(self.nz - X0.size - U0.size)])
        args: dict[str, Any] = {
            "x0": self._z,
            "p": p,
            "lbx": self.lbz,
            "ubx": self.ubz,
            "lbg": self.lbg,
            "ubg": self.ubg,
        }
        if self._lam_g is not None:
            args["lam_g0"] = self._lam_g
            args["lam_x0"] = self._lam_x
        t0 = time.perf_counter()
        sol = self.solver(**args)
        dt = time.perf_counter() - t0
        ok = bool(self.solver.stats()["success"])
        z = np.array(sol["x"]).ravel()
        self._z, self._lam_g, self._lam_x = z, np.array(sol["lam_g"]).ravel(), np.array(sol["lam_x"]).ravel()
        nX = 13 * (N + 1)
        u0 = z[nX : nX + 4]
        return u0, ok, dt


def closed_loop(K: int, quad: QuadParams, cfg: NmpcConfig, steps: int, solver: str) -> dict[str, Any]:
    ctrl_dt = 0.005
    pts = pole_points(K)
    x = np.zeros(13)
    x[2], x[3], x[6] = -ALT, SPEED, 1.0
    nmpc = Nmpc(quad, cfg) if solver == "rnav" else None
    ipopt = IpoptOcp(quad, cfg) if solver == "ipopt" else None
    times, iters, failed = [], [], 0
    min_clear = math.inf
    reached = False
    for k in range(steps):
        t = k * ctrl_dt
        hover = cfg.inputs.hover(quad)
        ref = reference(t, cfg.horizon_steps, cfg.dt_s, hover)
        nu = sigmoid_nu(_ttc(x, pts), 3.0, 1.0, 0.05)
        if nmpc is not None:
            t0 = time.perf_counter()
            r = nmpc.step(t, x, ref, nu, pts)
            times.append(time.perf_counter() - t0)
            iters.append(r.qp_iter)
            u = r.u0 if r.ok else hover
            failed += 0 if r.ok else 1
        else:
            assert ipopt is not None
            u, ok, dt = ipopt.step(x, ref, nu, pts)
            times.append(dt)
            failed += 0 if ok else 1
        x = rk4_numpy(x, u, ctrl_dt, quad, inputs=cfg.inputs)
        min_clear = min(min_clear, math.hypot(x[0] - POLE[0], x[1] - POLE[1]) - POLE_R)
        reached = reached or (abs(x[0] - GOAL_N) < 1.0 and np.linalg.norm(x[1:3] - [0, -ALT]) < 1.0)
    out: dict[str, Any] = stats_ms(times)
    out.update(
        qp_iter_mean=float(np.mean(iters)) if iters else None,
        failed_steps=failed,
        min_distance_to_pole_m=min_clear,
        reached_goal=bool(reached),
        steps=steps,
    )
    return out


def run(json_path: str | None, quick: bool = False, ks: tuple[int, ...] = (0, 1, 10, 100)) -> dict[str, Any]:
    core = pin_one_core()
    s = Settings()
    quad = s.controller_quad()
    base = s.nmpc_config()
    res: dict[str, Any] = {
        "machine": machine(),
        "pinned_core": core,
        "scenario": {
            "speed_m_s": SPEED,
            "pole_ned_m": POLE.tolist(),
            "pole_radius_m": POLE_R,
            "goal_north_m": GOAL_N,
            "control_rate_hz": 200,
            "horizon": f"N={base.horizon_steps} over {base.horizon_s} s",
        },
        "K": {},
    }
    steps = 500 if quick else 1400  # 1400 steps = 7 s: past the pole to the goal
    rows = []
    for K in ks:
        cfg = replace(base, max_points=K)
        rn = closed_loop(K, quad, cfg, steps, "rnav")
        ip_steps = (
            {0: 60, 1: 60, 10: 40, 100: 15}.get(K, 20) if quick else {0: 300, 1: 300, 10: 200, 100: 60}.get(K, 100)
        )
        ip = closed_loop(K, quad, cfg, ip_steps, "ipopt")
        entry = {
            "median_ms": rn["median_ms"],
            "p95_ms": rn["p95_ms"],
            "max_ms": rn["max_ms"],
            "qp_iter_mean": rn["qp_iter_mean"],
            "ipopt_median_ms": ip["median_ms"],
            "ipopt_p95_ms": ip["p95_ms"],
            "ratio_ipopt_over_rnav": ip["median_ms"] / rn["median_ms"],
            "failed_steps": rn["failed_steps"],
            "min_distance_to_pole_m": rn["min_distance_to_pole_m"],
            "reached_goal": rn["reached_goal"],
            "steps": rn["steps"],
            "ipopt_steps": ip["steps"],
            "ipopt_failed_steps": ip["failed_steps"],
        }
        res["K"][str(K)] = entry
        rows.append(
            [
                K,
                entry["median_ms"],
                entry["p95_ms"],
                entry["max_ms"],
                entry["qp_iter_mean"],
                entry["ipopt_median_ms"],
                entry["ratio_ipopt_over_rnav"],
                entry["min_distance_to_pole_m"],
                entry["reached_goal"],
                entry["failed_steps"],
            ]
        )
    print(f"NMPC step (whole call from Python), closed loop at 3 m/s past a pole, one core ({res['machine']['cpu']})")
    print(
        table(
            rows,
            [
                "K",
                "median ms",
                "p95 ms",
                "max ms",
                "QP iter",
                "IPOPT median ms",
                "IPOPT/rnav",
                "min dist pole m",
                "goal",
                "failed",
            ],
        )
    )
    print(
        "  anchors: paper (Jetson Orin NX, acados) 1.8 / 2.0 / 7.0 ms at K = 1 / 10 / 100; acados v0.6 "
        "on this kind of machine (full condensing + DAQP, as measured for issue #4) 0.15 / 0.20 / 0.68 ms"
    )
    res["replan"] = replan_ms(quad, 5 if quick else 30)
    print(
        "Replan after a brake (min-jerk trajectory + reference table, inside the control step), ms: "
        + "; ".join(f"{k} median {v['median_ms']:.1f} max {v['max_ms']:.1f}" for k, v in res["replan"].items())
    )
    write_json(json_path, res)
    return res


def replan_ms(quad: QuadParams, repeats: int) -> dict[str, dict[str, float]]:
    """Wall time of what :meth:`app.flight.reference.Reference.replan` builds, ms: the default
    mission's path from its start, and a 30 m leg at 1 m/s (the longest table of the tests)."""
    from app.core.control.trajectory import MinJerkTrajectory, ReferenceTable
    from app.mission import load_mission

    m = load_mission("default")
    cases = {
        "default mission": (m.path_m(), m.cruise_speed_m_s, m.accel_max_m_s2),
        "30 m at 1 m/s": (np.array([[0.0, 0.0, -1.5], [30.0, 0.0, -1.5]]), 1.0, m.accel_max_m_s2),
    }
    out = {}
    for name, (path, v, acc) in cases.items():
        ms = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            ReferenceTable(MinJerkTrajectory(path, v, acc, None), quad)
            ms.append((time.perf_counter() - t0) * 1e3)
        out[name] = {"median_ms": float(np.median(ms)), "max_ms": float(np.max(ms))}
    return out
