"""Baseline controllers for the closed-loop benchmark.

- ``tracking``: the reference-tracking controller of :mod:`app.core.control.fallback` and
  nothing else (the floor: no avoidance at all).
- ``cbf_qp``: the same tracking controller with a CBF-QP safety filter on its commanded
  acceleration, the "CBF as a filter" design the paper argues against: at the current
  state only (no horizon), minimise ||a - a_nom||^2 subject to, for every risk point,
  hdd + 2 lambda hd + lambda^2 h >= 0, which is affine in the acceleration a:
  -2 d^T a >= -2 v^T v + 4 lambda d^T v - lambda^2 h (d = q - p), and the same psi1-style
  guard the NMPC has is impossible without a model of the future. The acceleration is
  boxed; if the points conflict, an L1 slack (one for all points) keeps the QP feasible.
  A moving point (velocity v_k) enters through the relative velocity w = v - v_k in place of
  v: h's derivatives along the point's own motion (the time-varying barrier).
"""

from __future__ import annotations

import daqp
import numpy as np

from app.core.types import FloatArray


class CbfQpFilter:
    """Minimally modify a nominal acceleration (NED, m/s^2) so the CBF condition holds now.

    Parameters
    ----------
    r_safe_m, lam : the barrier's radius and lambda (as the NMPC's).
    accel_max_m_s2 : box on each acceleration component.
    slack_weight : L1 weight of the shared slack.
    """

    def __init__(self, r_safe_m: float, lam: float, accel_max_m_s2: float = 8.0, slack_weight: float = 1e4) -> None:
        self.r2, self.lam, self.amax, self.w = r_safe_m**2, lam, accel_max_m_s2, slack_weight
        self.last_slack = 0.0
        self.last_active = 0

    def filter(
        self, p: FloatArray, v: FloatArray, a_nom: FloatArray, pts: FloatArray, pts_v: FloatArray | None = None
    ) -> FloatArray:
        """The safe acceleration (3,) NED m/s^2 for position ``p`` (3,) m, velocity ``v`` (3,) m/s and
        points ``pts`` (n, 3) m moving at ``pts_v`` (n, 3) m/s (None: static)."""
        if len(pts) == 0:
            self.last_slack, self.last_active = 0.0, 0
            return np.asarray(a_nom, dtype=float)
        lam = self.lam
        d = pts - p
        h = (d * d).sum(1) - self.r2
        # -2 d^T a + s >= -2 w.w + 4 lam d.w - lam^2 h, w = v - v_k the relative velocity
        A = np.hstack([-2.0 * d, np.ones((len(d), 1))])
        if pts_v is None or not pts_v.any():
            lb = -2.0 * float(v @ v) + 4.0 * lam * (d @ v) - lam**2 * h
        else:
            w = v - pts_v
            lb = -2.0 * (w * w).sum(1) + 4.0 * lam * (d * w).sum(1) - lam**2 * h
        n = len(d)
        H = np.diag([2.0, 2.0, 2.0, 1e-4])
        f = np.concatenate([-2.0 * np.asarray(a_nom, dtype=float), [self.w]])
        bu = np.concatenate([[self.amax] * 3, [1e30], np.full(n, 1e30)])
        bl = np.concatenate([[-self.amax] * 3, [0.0], lb])
        x, _f, flag, info = daqp.solve(H, f, A, bu, bl, np.zeros(4 + n, dtype=np.int32), iter_limit=200)
        if flag < 0 or not np.all(np.isfinite(x)):
            self.last_slack, self.last_active = float("inf"), n
            return -np.clip(3.0 * v, -self.amax, self.amax)  # brake: the filter found nothing
        self.last_slack = float(x[3])
        self.last_active = int(np.sum(np.abs(info["lam"][4:]) > 1e-9))
        return x[:3]
