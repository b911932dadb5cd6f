"""Second-order control barrier functions for point obstacles.

For a world point ``q`` (NED, m) and the vehicle at position ``p`` with velocity ``v`` and
acceleration ``a`` (NED):

    h    = ||q - p||^2 - r_safe^2                      (m^2)
    hd   = dh/dt  = -2 (q - p)^T v                      (m^2/s)
    hdd  = d2h/dt2 = 2 v^T v - 2 (q - p)^T a            (m^2/s^2)
    c    = hdd + 2 lambda hd + lambda^2 h >= 0          (the constraint)

These are the true derivatives (the paper prints hd with the opposite sign).
The same expressions serve numpy arrays and CasADi symbols.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from app.core.types import FloatArray


def barrier(q: Any, p: Any, r_safe_m: float) -> Any:
    """h = ||q - p||^2 - r_safe^2 for points ``q`` (..., 3) and position ``p`` (3,)."""
    d = q - p
    return (d * d).sum(axis=-1) - r_safe_m**2


def barrier_terms(q: FloatArray, p: FloatArray, v: FloatArray, a: FloatArray, r_safe_m: float) -> tuple:
    """(h, hd, hdd) for points ``q`` (n, 3); numpy only."""
    d = q - p
    h = np.einsum("ij,ij->i", d, d) - r_safe_m**2
    hd = -2.0 * d @ v
    hdd = 2.0 * float(v @ v) - 2.0 * d @ a
    return h, hd, hdd


def cbf_value(q: FloatArray, p: FloatArray, v: FloatArray, a: FloatArray, r_safe_m: float, lam: float) -> FloatArray:
    """c = hdd + 2 lambda hd + lambda^2 h for points ``q`` (n, 3); shape (n,)."""
    h, hd, hdd = barrier_terms(q, p, v, a, r_safe_m)
    return hdd + 2.0 * lam * hd + lam**2 * h


def cbf_gradients(
    q: FloatArray, p: FloatArray, v: FloatArray, a: FloatArray, lam: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Partial derivatives of ``c`` with respect to p, v and a, each (n, 3).

    dc/dp = 2 a + 4 lambda v - 2 lambda^2 (q - p)... with the sign of d = q - p:
    dh/dp = -2 d, dhd/dp = 2 v, dhdd/dp = 2 a; dh/dv = 0, dhd/dv = -2 d, dhdd/dv = 4 v;
    dhdd/da = -2 d.
    """
    d = q - p
    dc_dp = 2.0 * a[None, :] + 4.0 * lam * v[None, :] - 2.0 * lam**2 * d
    dc_dv = 4.0 * v[None, :] - 4.0 * lam * d
    dc_da = -2.0 * d
    return dc_dp, dc_dv, dc_da
