"""The CBF-NMPC: one real-time SQP iteration (RTI) per control step.

Formulation (../shared/METHOD.md, "CBF-NMPC"):

    min   sum_{j=1..N} nu ||x_j - x_ref_j||^2_Q  +  sum_{j=0..N-1} ||u_j - u_ref_j||^2_R
    s.t.  x_{j+1} = F(x_j, u_j)                       (RK4 of the 13-state model, dt = T/N)
          u_lo <= u_j <= u_hi                         (hard; motor thrusts in [0, T_max], or
                                                      collective thrust and rate command)
          tilt_j <= tilt_max, |omega_j| <= omega_max, ||v_j|| <= v_max
                                                      (hard; soft with an L1 penalty if infeasible)
          ground: h_g = -down - alt_min, psi1 = hd_g + lambda_g h_g >= 0 and
          hdd_g + 2 lambda_g hd_g + lambda_g^2 h_g >= 0 (and a ceiling alike)
                                                      (hard; soft only with a slack of its own
                                                      under a far heavier penalty)
          hdd_k + 2 lambda hd_k + lambda^2 h_k >= 0   for every point k, nodes 1..N (soft, L1)

Each step linearises about a forward rollout of the previous inputs (shifted by the
elapsed time) from the measured state, condenses the states out (decision variables:
the 4N input increments) and solves the dense QP with DAQP, whose native soft
constraints give an exact L1 penalty without extra variables. Linearisation and
condensing are one CasADi function, generated as C, compiled once and cached
(:mod:`app.core.control.codegen`); only numbers change between calls.

The solver never raises on a numerical failure: :meth:`Nmpc.step` returns an
:class:`~app.core.types.NmpcResult` whose status the caller maps to a fallback.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import daqp
import numpy as np

from app.core.control.codegen import CodegenError, CompiledFunction, InterpretedFunction, compile_function
from app.core.control.condensing import condense, expand
from app.core.control.disturbance import Disturbance
from app.core.control.quad_model import InputModel, QuadParams, export_casadi_model
from app.core.types import FloatArray, NmpcResult, NmpcStatus

log = logging.getLogger(__name__)

NX, NU = 13, 4
BIG = 1e30  # DAQP's "no bound"
_DAQP_ACTIVE, _DAQP_LOWER = 1, 2  # DAQP's constraint-sense flags
_TRANSFORM_ROWS = 600  # above this many rows the QP is handed to DAQP in Cholesky coordinates (measured)


def nu_mask(nu_scales: str) -> FloatArray:
    """(13,) 1 where nu scales the state weight, 0 where it does not (see ``NmpcConfig.nu_scales``)."""
    if nu_scales == "all":
        return np.ones(NX)
    if nu_scales == "pos_vel":
        return np.r_[np.ones(6), np.zeros(7)]
    if nu_scales == "horizontal":
        return np.r_[1.0, 1.0, 0.0, 1.0, 1.0, 0.0, np.zeros(7)]
    raise ValueError(f"nu_scales must be all, pos_vel or horizontal, got {nu_scales!r}")


@dataclass(frozen=True)
class NmpcConfig:
    """Shape and tuning of the OCP; no defaults: rnav derives every field from its settings
    (:meth:`app.settings.Settings.nmpc_config`).

    Attributes
    ----------
    horizon_steps : N shooting intervals.
    horizon_s : prediction horizon, s.
    max_points : K, the number of CBF slots compiled in; unused slots are switched off per call.
    rk4_substeps : RK4 steps per shooting interval.
    q_pos, q_vel, q_att, q_rate : diagonal state weights (position m^-2, velocity (m/s)^-2,
        quaternion components (w, x, y, z), body rates (rad/s)^-2).
    terminal_scale : multiplies Q at node N.
    r_thrust : input weight per motor, N^-2 (the ``rates`` model weighs its collective
        thrust by a quarter of it).
    r_rate : ``rates`` model only: weight on the body-rate command's deviation from the
        reference's body rates, (rad/s)^-2.
    rate_tau_s : None: the paper's motor-thrust inputs; else the ``rates`` input model with
        the autopilot's body-rate response time constants (roll, pitch, yaw), s (see
        :class:`~app.core.control.quad_model.InputModel`).
    cbf_lambda : lambda of the second-order CBF, 1/s.
    fov : None, or (tan_h, tan_up, tan_down, v_free m/s): at every node, in the heading frame
        of the node's yaw, the lateral speed at most tan_h times the forward speed plus v_free,
        the climb at most tan_up and the descent tan_down times it plus v_free: the vehicle
        flies inside the cone a level camera sees. Hard; where they make the QP infeasible they
        alone are relaxed, under ``fov_penalty`` (never softening the points' or bounds' rows).
    r_safe_m : safety radius around each point, m (max(Qx, Qy) + psi).
    tilt_max_deg, rate_max_rad_s (roll, pitch, yaw), speed_max_m_s : state bounds.
    min_altitude_m : the floor of the ground barrier, m above the take-off ground.
    max_altitude_m : the ceiling's barrier, m above the take-off ground (None: no ceiling).
    ground_lambda : lambda of the ground (and ceiling) barrier, 1/s: the vehicle descends at
        most ground_lambda * (height above the floor) m/s.
    ground_penalty : L1 weight on the ground barrier's own slack (per m/s and m/s^2), used
        only when no input keeps it: the points' slack never buys ground violation.
    cbf_penalty : L1 weight on CBF violation, per m^2/s^2.
    bound_penalty : L1 weight on state-bound violation (in each bound's unit).
    fov_penalty : L1 weight on the view rows' violation where no input keeps them, per m/s
        outside the view and node (used only with ``fov``).
    lm_regularisation : Levenberg-Marquardt term added to the Hessian diagonal.
    qp_iter_limit : DAQP iteration cap.
    nu_scales : "all" scales every state weight by nu (the paper); "pos_vel" only the position
        and velocity weights, so the attitude (the camera's heading) stays tracked while
        the tracking of the path relaxes; "horizontal" only the north/east position and
        velocity weights, so the altitude stays tracked too (avoidance goes sideways unless
        the CBFs demand otherwise).
    first_order_rows : also constrain psi1 = hd + lambda h >= 0 at every node and point (the
        HOCBF's safe set as a state constraint), so that a plan never leaves it.
    """

    horizon_steps: int
    horizon_s: float
    max_points: int
    rk4_substeps: int
    q_pos: tuple[float, float, float]
    q_vel: tuple[float, float, float]
    q_att: tuple[float, float, float, float]
    q_rate: tuple[float, float, float]
    terminal_scale: float
    r_thrust: float
    r_rate: float
    rate_tau_s: tuple[float, float, float] | None
    cbf_lambda: float
    fov: tuple[float, float, float, float] | None
    r_safe_m: float
    tilt_max_deg: float
    rate_max_rad_s: tuple[float, float, float]
    speed_max_m_s: float
    min_altitude_m: float
    max_altitude_m: float | None
    ground_lambda: float
    ground_penalty: float
    first_order_rows: bool
    nu_scales: str
    cbf_penalty: float
    bound_penalty: float
    fov_penalty: float
    lm_regularisation: float
    qp_iter_limit: int

    @property
    def dt_s(self) -> float:
        return self.horizon_s / self.horizon_steps

    @property
    def inputs(self) -> InputModel:
        return InputModel(self.rate_tau_s)


@dataclass
class NmpcReference:
    """Reference over the horizon.

    Attributes
    ----------
    x_ref : (N, 13) desired states at nodes 1..N.
    u_ref : (N, 4) desired inputs at nodes 0..N-1 (motor thrusts, N, or collective thrust, N,
        and body rates, rad/s: see ``NmpcConfig.inputs``).
    """

    x_ref: FloatArray
    u_ref: FloatArray


def build_linearisation(quad: QuadParams, cfg: NmpcConfig) -> ca.Function:
    """The CasADi function that rolls the model out and linearises it along the way.

    Inputs: ``x0`` (13), ``ubar`` (4N: the inputs to linearise about), ``d`` (4: what the model
    adds to its translational dynamics, ``f - c v``, constant over the horizon; see
    :meth:`Nmpc.set_disturbance`).
    Outputs (dense, column-major): ``X`` (13 x (N+1): the rollout, node 0 = x0),
    ``A`` (13 x 13N: d x_{j+1} / d x_j, blocks side by side), ``B`` (13 x 4N: d x_{j+1} / d u_j),
    ``acc`` (3 x N: the NED acceleration at nodes 1..N, node N under u_{N-1}),
    ``dacc_dx`` (3 x 13N) and ``dacc_du`` (3 x 4N) its Jacobians.
    """
    N = cfg.horizon_steps
    model = export_casadi_model(quad, cfg.dt_s, cfg.rk4_substeps, cfg.inputs, disturbance=True)
    xs = ca.SX.sym("x", NX)
    us = ca.SX.sym("u", NU)
    ds = ca.SX.sym("d", 4)
    xn = model.f_disc(xs, us, ds)
    step = ca.Function("step_jac", [xs, us, ds], [xn, ca.jacobian(xn, xs), ca.jacobian(xn, us)], {"cse": True})
    acc = model.accel(xs, us, ds)
    acc_fn = ca.Function("acc_jac", [xs, us, ds], [acc, ca.jacobian(acc, xs), ca.jacobian(acc, us)], {"cse": True})

    x0 = ca.MX.sym("x0", NX)
    ubar = ca.MX.sym("ubar", NU * N)
    d = ca.MX.sym("d", 4)
    X, As, Bs, accs, dax, dau = [x0], [], [], [], [], []
    for j in range(N):
        x_next, A, B = step(X[j], ubar[NU * j : NU * (j + 1)], d)
        X.append(x_next)
        As.append(A)
        Bs.append(B)
    for j in range(1, N + 1):
        ju = min(j, N - 1)
        a, da_dx, da_du = acc_fn(X[j], ubar[NU * ju : NU * (ju + 1)], d)
        accs.append(a)
        dax.append(da_dx)
        dau.append(da_du)
    outs = [
        ca.horzcat(*X),
        ca.horzcat(*As),
        ca.horzcat(*Bs),
        ca.horzcat(*accs),
        ca.horzcat(*dax),
        ca.horzcat(*dau),
    ]
    return ca.Function(
        "rnav_rti_lin",
        [x0, ubar, d],
        [ca.densify(o) for o in outs],
        ["x0", "ubar", "d"],
        ["X", "A", "B", "acc", "dacc_dx", "dacc_du"],
    )


def constraint_rows(cfg: NmpcConfig) -> tuple[int, int]:
    """(state-bound rows, CBF rows) of the QP: 7 per node (tilt, 3 rates, speed, 2 ground) and 4
    more with the field of view, then K per node (twice with the first-order rows)."""
    N, K = cfg.horizon_steps, cfg.max_points
    return (11 if cfg.fov is not None else 7) * N, K * N * (2 if cfg.first_order_rows else 1)


def fov_rows_input(fov: tuple[float, float, float, float] | None) -> FloatArray:
    """(4,) the condensing kernel's field-of-view input: (tan_h, tan_up, tan_down, v_free m/s);
    zeros: no such rows."""
    return np.zeros(4) if fov is None else np.asarray(fov, dtype=float)


def _linearisation_backend(
    fn: ca.Function, codegen: bool, cache_dir: Path | None
) -> tuple[CompiledFunction | InterpretedFunction, str]:
    """(the linearisation as it will be called, "compiled" or "interpreted"): compiled to C and
    cached when ``codegen`` and a compiler works, else CasADi's VM (with a warning if the
    compilation failed)."""
    if codegen:
        try:
            return CompiledFunction(compile_function(fn, cache_dir), fn), "compiled"
        except CodegenError as e:
            log.warning("falling back to CasADi's VM for the NMPC linearisation: %s", e)
    return InterpretedFunction(fn), "interpreted"


class Nmpc:
    """The CBF-NMPC solver: built once, then only numbers change.

    Parameters
    ----------
    quad : the controller's model of the vehicle (may differ from the plant).
    cfg : the OCP's shape and tuning.
    codegen : compile the linearisation to C (cached); False evaluates it in CasADi's VM.
    cache_dir : where compiled artefacts live (default: :func:`codegen.default_cache_dir`).
    """

    def __init__(self, quad: QuadParams, cfg: NmpcConfig, codegen: bool = True, cache_dir: Path | None = None) -> None:
        self.quad, self.cfg = quad, cfg
        N, K = cfg.horizon_steps, cfg.max_points
        self.N, self.K = N, K
        self.nz = nz = NU * N
        ns, nc = constraint_rows(cfg)
        self.m = ns + nc
        t0 = time.perf_counter()
        self._fn, self.backend = _linearisation_backend(build_linearisation(quad, cfg), codegen, cache_dir)
        self.build_s = time.perf_counter() - t0

        self._lin_out = self._fn.outputs  # X, A, B, acc, dax, dau (column-major, see build_linearisation)
        self._x0_in = self._fn.inputs[0][:, 0]
        self._u_in = self._fn.inputs[1][:, 0]
        self._d_in = self._fn.inputs[2][:, 0]  # the disturbance [f (3), c] (zero until set)

        # Condensing buffers (see condensing.condense).
        self._G = np.zeros((N, NX, nz))
        Qd = np.concatenate([cfg.q_pos, cfg.q_vel, cfg.q_att, cfg.q_rate]).astype(float)
        self._W = np.tile(Qd, (N, 1))
        self._W[-1] *= cfg.terminal_scale
        self._H = np.zeros((nz, nz))
        self._gvec = np.zeros(nz)
        self._Abuf = np.zeros((self.m, nz))
        self._At_y = np.zeros((nz + self.m, nz)) if self.m > _TRANSFORM_ROWS else np.zeros((0, nz))
        self._eye = np.eye(nz)
        self._bu = np.zeros(nz + self.m)
        self._bl = np.zeros(nz + self.m)
        self._pts = np.zeros((K, 3))
        self._vel = np.zeros((K, 3))
        self.inputs = cfg.inputs
        r = self.inputs.weights(cfg.r_thrust, cfg.r_rate)
        self._r_diag = np.vstack([r + cfg.lm_regularisation, r])
        self._rmax = np.asarray(cfg.rate_max_rad_s, dtype=float)
        self._u_lo, self._u_hi = self.inputs.bounds(quad, self._rmax)
        self._u_hover = self.inputs.hover(quad)
        self._cos_tilt = math.cos(math.radians(cfg.tilt_max_deg))
        self._fov = fov_rows_input(cfg.fov)
        self._ns = ns
        # The view rows' slacks (one a node, with fov): the columns and signs of rows 7N..11N-1,
        # 4 a node as the condensing builds them, upper bounds (rows 0 and 2) -s, lower +s.
        self._nv = N if cfg.fov is not None else 0
        self._view_node = np.repeat(np.arange(self._nv), 4)
        self._view_sign = np.tile([-1.0, 1.0, -1.0, 1.0], self._nv)
        self._x_pred = np.zeros((N + 1, NX))
        # Which state weights nu scales: all (the paper) or position and velocity only.
        self._nu_mask = nu_mask(cfg.nu_scales)
        self._Az = np.zeros(self.m)
        self._warm = np.zeros(nz + self.m, dtype=np.int32)  # last active set: the next QP's start
        self._u_guess = np.tile(self._u_hover, N)
        self._u_next = np.zeros(nz)
        self._last_t: float | None = None
        self._warmup()

    def _warmup(self) -> None:
        """One throw-away step (hard and slack QPs) so the first real step pays no JIT or load cost."""
        x0 = np.zeros(NX)
        x0[2], x0[3], x0[6] = -1.5, 3.0, 1.0
        xr = np.zeros((self.N, NX))
        xr[:, 6] = 1.0
        ref = NmpcReference(xr, np.tile(self._u_hover, (self.N, 1)))
        pts = np.array([[0.5, 0.0, -1.5]] * min(self.K, 1)).reshape(-1, 3)
        self.step(0.0, x0, ref, 1.0, pts)
        self.reset()

    # ------------------------------------------------------------------ warm start
    def hover_input(self) -> FloatArray:
        """(4,) the input that hovers, in this NMPC's input model."""
        return self._u_hover.copy()

    @property
    def disturbance(self) -> Disturbance:
        """What the model adds to its translational dynamics (zero unless set)."""
        return Disturbance(self._d_in[0:3].copy(), float(self._d_in[3]))

    def set_disturbance(self, d: Disturbance) -> None:
        """Plan with ``d`` (a constant external acceleration and a linear drag the model lacks:
        the online estimate of :mod:`app.core.control.disturbance`) over the whole horizon.
        ValueError for a non-finite value (the previous one stays)."""
        v = d.as_vector()
        if not np.isfinite(v).all():
            raise ValueError(f"disturbance must be finite, got {v}")
        self._d_in[:] = v

    def reset(self, u_guess: FloatArray | None = None) -> None:
        """Forget the previous solution (e.g. on entering offboard); default guess: hover."""
        u = self._u_hover if u_guess is None else u_guess
        self._u_guess = np.tile(u, self.N)
        self._last_t = None
        self._warm[:] = 0

    def _shift(self, t_s: float) -> None:
        """Move the input guess forward by the time elapsed since the last step (piecewise linear)."""
        if self._last_t is None:
            return
        alpha = (t_s - self._last_t) / self.cfg.dt_s
        if alpha <= 0.0:
            return
        u = self._u_guess
        if alpha < 1.0:  # the usual case: control period << node spacing
            nxt = self._u_next
            nxt[:-NU] = u[NU:]
            nxt[-NU:] = u[-NU:]
            u += alpha * (nxt - u)
            return
        U = u.reshape(self.N, NU)
        idx = np.arange(self.N) + alpha
        i0 = np.minimum(idx.astype(int), self.N - 1)
        i1 = np.minimum(i0 + 1, self.N - 1)
        f = (idx - np.floor(idx))[:, None]
        self._u_guess = ((1 - f) * U[i0] + f * U[i1]).reshape(-1)

    # ------------------------------------------------------------------ one step
    def step(
        self,
        t_s: float,
        x0: FloatArray,
        ref: NmpcReference,
        nu: float,
        points_world_m: FloatArray | None = None,
        points_v_m_s: FloatArray | None = None,
    ) -> NmpcResult:
        """One real-time iteration.

        Parameters
        ----------
        t_s : time of the state estimate, s (used to shift the warm start).
        x0 : (13,) measured state.
        ref : reference over the horizon.
        nu : tracking-weight scale in (0, 1].
        points_world_m : (n, 3) risk points, NED m, where they are at ``t_s``; n <= K, extra
            points are dropped.
        points_v_m_s : (n, 3) their velocities, NED m/s (None: static): each constrains the
            horizon where it will be at each node (the time-varying barrier).
        """
        t0 = time.perf_counter()
        cfg = self.cfg
        N, K, nz = self.N, self.K, self.nz
        self._shift(t_s)
        self._last_t = t_s
        if not math.isfinite(float(np.sum(x0)) + nu):
            return self._fail(NmpcStatus.NAN, t0, nu)
        self._x0_in[:] = x0
        self._u_in[:] = self._u_guess
        if self._fn() != 0:
            return self._fail(NmpcStatus.NAN, t0, nu)
        X, A, B, acc, dax, dau = self._lin_out
        if not math.isfinite(float(X.sum())):
            return self._fail(NmpcStatus.NAN, t0, nu)
        n_pts = 0
        if points_world_m is not None and K:
            n_pts = min(len(points_world_m), K)
            self._pts[:n_pts] = points_world_m[:n_pts]
        self._vel[:] = 0.0
        if points_v_m_s is not None and n_pts:
            self._vel[:n_pts] = points_v_m_s[:n_pts]
        condense(
            X,
            A,
            B,
            acc,
            dax,
            dau,
            ref.x_ref,
            ref.u_ref.reshape(-1),
            self._u_guess,
            self._W,
            self._nu_mask * nu + (1.0 - self._nu_mask),
            self._r_diag,
            self._pts,
            self._vel,
            cfg.dt_s,
            n_pts,
            cfg.cbf_lambda,
            cfg.r_safe_m**2,
            self._cos_tilt,
            self._rmax,
            cfg.speed_max_m_s**2,
            -cfg.min_altitude_m,
            -BIG if cfg.max_altitude_m is None else -cfg.max_altitude_m,
            cfg.ground_lambda,
            self._fov,
            self._u_lo,
            self._u_hi,
            self._G,
            self._H,
            self._gvec,
            self._Abuf,
            self._bl,
            self._bu,
        )
        dz, exitflag, iters, slack_used = self._solve_qp(self._H, self._gvec)
        if exitflag < 0 or not math.isfinite(float(np.sum(dz))):
            return self._fail(NmpcStatus.QP_FAILED, t0, nu, iters)
        u = np.empty(nz)
        x_pred = np.empty((N + 1, NX))
        _viol, min_h = expand(
            X,
            self._G,
            dz,
            self._u_guess,
            self._u_lo,
            self._u_hi,
            self._pts,
            self._vel,
            cfg.dt_s,
            n_pts,
            cfg.r_safe_m**2,
            self._Abuf,
            self._bl,
            self._bu,
            x_pred,
            u,
        )
        self._u_guess = u
        slack = 0.0 if slack_used is None else max(0.0, slack_used)
        return NmpcResult(
            status=NmpcStatus.OK if slack_used is None else NmpcStatus.SOFTENED,
            u0=u[:NU].copy(),
            x_pred=x_pred,
            u_pred=u.reshape(N, NU).copy(),
            slack=slack,
            min_cbf_pred=min_h,
            solve_ms=(time.perf_counter() - t0) * 1e3,
            qp_iter=iters,
            nu=nu,
        )

    def _solve_qp(self, H: FloatArray, g: FloatArray) -> tuple[FloatArray, int, int, float | None]:
        """Solve the condensed QP; returns (dz, DAQP exit flag, iterations, slack or None).

        First as a hard QP, warm-started from the previous active set (one or two
        iterations in steady flight). With the field-of-view rows (``fov``) and that QP
        infeasible, it is solved again with only the view soft (:meth:`_solve_soft_view`,
        ``fov_penalty`` per m/s outside it, one slack per node) and every other row hard:
        the view is a preference, the points, the ground and the bounds are safety, and a
        view out of reach (the vehicle drifting sideways faster than a node step can turn
        the camera) must not soften their rows. Only if that QP is infeasible too is it
        solved with slacks under an exact L1 penalty (:meth:`_solve_soft`: ``cbf_penalty``
        per unit of CBF violation, one slack per point; ``bound_penalty`` per unit of
        state-bound violation, one per node; no view rows): that QP always has a solution,
        and when the hard one is feasible the exact penalty returns the same point. (DAQP's
        built-in soft constraints were measured at hundreds to thousands of iterations on
        these QPs, 5 to 15 ms; explicit slacks take tens.)
        """
        dz, flag, iters = self._solve_hard(H, g)
        if dz is None:
            return np.full(self.nz, np.nan), flag, iters, None
        if flag >= 0:
            return dz, flag, iters, None
        self._warm[:] = 0
        if self._nv:
            z, flag, it2 = self._solve_soft_view(H, g)
            iters += it2
            if flag >= 0:
                return z[: self.nz], flag, iters, None
        z, flag, it2 = self._solve_soft(H, g)
        if flag < 0:
            return z, flag, iters + it2, None
        return z[: self.nz], flag, iters + it2, float(z[self.nz :].max(initial=0.0))

    def _solve_hard(self, H: FloatArray, g: FloatArray) -> tuple[FloatArray | None, int, int]:
        """The hard QP on the rows as they stand; returns (dz, DAQP exit flag, iterations) and,
        when it is solved, keeps its active set as the next warm start. dz is None where H
        has no Cholesky factor (the step fails: no QP is posed)."""
        nz = self.nz
        A, bl, bu = self._Abuf, self._bl, self._bu
        if self.m > _TRANSFORM_ROWS:
            # DAQP's setup forms A R^-1 with R the Cholesky factor of H: O(m nz^2) in plain C
            # loops, most of a solve at K = 100. Doing that product here with BLAS and handing
            # DAQP the problem in y = L^T dz (Hessian I) halves the time there; the box on dz
            # becomes the first nz general rows, so the warm-start flags keep their meaning.
            try:
                L = np.linalg.cholesky(H)
            except np.linalg.LinAlgError:
                return None, -1, 0
            LiT = np.linalg.inv(L).T
            At = self._At_y
            At[:nz] = LiT
            np.matmul(A, LiT, out=At[nz:])
            y, _f, flag, info = daqp.solve(
                self._eye, LiT.T @ g, At, bu, bl, self._warm.copy(), iter_limit=self.cfg.qp_iter_limit
            )
            dz = LiT @ y
        else:
            dz, _f, flag, info = daqp.solve(H, g, A, bu, bl, self._warm.copy(), iter_limit=self.cfg.qp_iter_limit)
        if flag >= 0:
            lam = info["lam"]
            warm = self._warm
            warm[:] = 0
            act = np.abs(lam) > 1e-12
            warm[act] = _DAQP_ACTIVE
            warm[act & (lam < 0)] |= _DAQP_LOWER
        return dz, flag, int(info["iterations"])

    def _solve_soft_view(self, H: FloatArray, g: FloatArray) -> tuple[FloatArray, int, int]:
        """The QP with only the view rows soft: variables [dz (4N), s_v (N)], one slack per
        node on its four view rows under ``fov_penalty`` per m/s; every other row as in
        the hard QP. Returns (z, DAQP exit flag, iterations)."""
        N, nz, ns = self.N, self.nz, self._ns
        n = nz + N
        Hs = np.zeros((n, n))
        Hs[:nz, :nz] = H
        Hs[nz:, nz:] = np.eye(N) * 1e-3
        gs = np.concatenate([g, np.full(N, self.cfg.fov_penalty)])
        m = self.m
        As = np.zeros((m, n))
        As[:, :nz] = self._Abuf
        As[np.arange(7 * N, ns), nz + self._view_node] = self._view_sign
        lo = np.concatenate([self._bl[:nz], np.zeros(N), self._bl[nz:]])
        hi = np.concatenate([self._bu[:nz], np.full(N, BIG), self._bu[nz:]])
        z, _f, flag, info = daqp.solve(
            Hs, gs, As, hi, lo, np.zeros(n + m, dtype=np.int32), iter_limit=max(self.cfg.qp_iter_limit, 1000)
        )
        return z, flag, int(info["iterations"])

    def _solve_soft(self, H: FloatArray, g: FloatArray) -> tuple[FloatArray, int, int]:
        """The slack QP: variables [dz (4N), s_b (N), s_g (N), s_p (K), s_v (N, with ``fov``)].

        Rows [tilt, rate lo, rate hi, speed, ground floor, ground ceiling, CBF, view]. ``s_b`` (one
        per node) softens that node's state-bound rows; the ground barrier's rows have their
        own ``s_g`` under ``ground_penalty``, so no amount of CBF violation makes ground
        violation cheaper; ``s_p`` (one per point, over all nodes) softens that point's CBF
        rows alone. A point that cannot be kept (noise placing it inside ``r_safe``, two
        trunks too close to pass between at this speed) relaxes its own rows, not those of
        the points around it: with one slack per node shared by all its points, the first
        softened plans near a wall (dev seed 0, 3 m/s) were free to slide into the rest of it.
        The view rows have their own ``s_v`` (one per node, ``fov_penalty`` per m/s), as in
        :meth:`_solve_soft_view`: a view out of reach relaxes no bound, and a softened plan
        still keeps out of where the camera has not looked where it can (read on dev seed 0,
        dense forest at 10 m/s: without them, softened plans climbed at 25-38 deg, above the
        view, into a trunk).
        """
        N, K, nz = self.N, self.K, self.nz
        ns = self._ns
        nc = self.m - ns
        kp = K if nc else 0
        nv = self._nv
        n = nz + 2 * N + kp + nv
        sc = self.cfg.bound_penalty / self.cfg.cbf_penalty
        Hs = np.zeros((n, n))
        Hs[:nz, :nz] = H
        Hs[nz:, nz:] = np.eye(n - nz) * 1e-3
        pen = self.cfg.cbf_penalty
        gs = np.concatenate([g, np.full(N, pen), np.full(N, self.cfg.ground_penalty), np.full(kp, pen)])
        gs = np.concatenate([gs, np.full(nv, self.cfg.fov_penalty)])
        m = 12 * N + nc + 4 * nv
        As = np.zeros((m, n))
        lo = np.full(n + m, -BIG)
        hi = np.full(n + m, BIG)
        lo[:nz], hi[:nz] = self._bl[:nz], self._bu[:nz]
        lo[nz:n] = 0.0
        A, bl, bu, o = self._Abuf, self._bl[nz:], self._bu[nz:], n
        nodes = np.arange(N)
        r = 0
        # tilt (lower bound): sc a dz + s >= sc lb
        As[r : r + N, :nz] = sc * A[0:N]
        As[r + nodes, nz + nodes] = 1.0
        lo[o + r : o + r + N] = sc * bl[0:N]
        r += N
        rate_node = np.repeat(nodes, 3)
        for side in (1.0, -1.0):  # rates: lower bound with +s, upper bound with -s
            As[r : r + 3 * N, :nz] = sc * A[N : 4 * N]
            As[r + np.arange(3 * N), nz + rate_node] = side
            if side > 0:
                lo[o + r : o + r + 3 * N] = sc * bl[N : 4 * N]
            else:
                hi[o + r : o + r + 3 * N] = sc * bu[N : 4 * N]
            r += 3 * N
        # speed (upper bound) with -s
        As[r : r + N, :nz] = sc * A[4 * N : 5 * N]
        As[r + nodes, nz + nodes] = -1.0
        hi[o + r : o + r + N] = sc * bu[4 * N : 5 * N]
        r += N
        # ground barrier rows (psi1, then second order): the floor with -s_g, the ceiling with +s_g
        for side in (-1.0, 1.0):
            As[r : r + 2 * N, :nz] = A[5 * N : 7 * N]
            As[r + np.arange(2 * N), nz + N + np.tile(nodes, 2)] = side
            if side < 0:
                hi[o + r : o + r + 2 * N] = bu[5 * N : 7 * N]
            else:
                lo[o + r : o + r + 2 * N] = bl[5 * N : 7 * N]
            r += 2 * N
        if nc:
            As[r : r + nc, :nz] = A[ns:]
            # CBF rows are node-major, K points a node, then the same again per row kind.
            As[r + np.arange(nc), nz + 2 * N + np.tile(np.arange(K), nc // K)] = 1.0
            lo[o + r : o + r + nc] = bl[ns:]
            r += nc
        if nv:
            # the view (4 a node, one-sided each): upper bounds with -s_v, lower with +s_v
            As[r : r + 4 * N, :nz] = A[7 * N : ns]
            As[r + np.arange(4 * N), nz + 2 * N + kp + self._view_node] = self._view_sign
            hi[o + r : o + r + 4 * N] = bu[7 * N : ns]
            lo[o + r : o + r + 4 * N] = bl[7 * N : ns]
        z, _f, flag, info = daqp.solve(
            Hs, gs, As, hi, lo, np.zeros(n + m, dtype=np.int32), iter_limit=max(self.cfg.qp_iter_limit, 1000)
        )
        return z, flag, int(info["iterations"])

    def _fail(self, status: NmpcStatus, t0: float, nu: float, iters: int = 0) -> NmpcResult:
        """A failed step. The next one linearises about hover from a cold active set: the
        failed linearisation point (the previous plan, shifted) is what failed, and steps
        that kept it after a failure were seen to fail for good (the vehicle hovering on the
        braking fallback at the floor for 15 s)."""
        N = self.N
        last_t = self._last_t
        self.reset()
        self._last_t = last_t
        return NmpcResult(
            status=status,
            u0=np.full(NU, np.nan),
            x_pred=np.full((N + 1, NX), np.nan),
            u_pred=np.full((N, NU), np.nan),
            slack=math.inf,
            min_cbf_pred=math.nan,
            solve_ms=(time.perf_counter() - t0) * 1e3,
            qp_iter=iters,
            nu=nu,
        )
