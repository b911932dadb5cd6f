"""The adaptive-weight heuristic: tracking relaxes as the minimum time to collision shrinks."""

from __future__ import annotations

import math


def sigmoid_nu(min_ttc_s: float, a: float, b: float, nu_min: float = 0.0) -> float:
    """nu = 1 / (1 + exp(-a (T* - b))), bounded below by ``nu_min``.

    Parameters
    ----------
    min_ttc_s : T*, the smallest TTC over the selected points, s (inf: nothing ahead, nu = 1).
    a : slope, 1/s.
    b : the TTC at which nu = 0.5, s.
    nu_min : floor, so the tracking cost never vanishes entirely.
    """
    if math.isnan(min_ttc_s):
        return 1.0
    if math.isinf(min_ttc_s):
        return 1.0 if min_ttc_s > 0 else max(nu_min, 0.0)
    z = -a * (min_ttc_s - b)
    nu = 1.0 / (1.0 + math.exp(min(z, 700.0)))
    return max(nu, nu_min)
