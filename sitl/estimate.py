"""The autopilot's state estimate as an EKF behind MAVLink delivers it: late, noisy, biased.

:class:`EstimateModel` turns the plant's true state into what rnav receives: the truth of
``delay_s`` ago, with white noise on position, velocity, attitude and body rates, a slowly
drifting horizontal position bias (a random walk, held within ``bias_max_m``) and a constant
height bias drawn once per flight. Everything is seeded; all zero (the default) is the truth.
"""

from __future__ import annotations

import collections
import math

import numpy as np

from app.core.geometry import quat_mul
from app.core.types import FloatArray
from sitl.settings import EstimateSettings


class EstimateModel:
    """The estimate of the true state (13,) ``[p, v, q, omega]`` (NED, FRD), one call per sample.

    ``estimate(t_s, x_true)`` is called at the output rate (the mock autopilot's telemetry);
    it returns the state rnav receives at ``t_s``.
    """

    def __init__(self, cfg: EstimateSettings, rng: np.random.Generator) -> None:
        self.cfg, self.rng = cfg, rng
        self._past: collections.deque[tuple[float, FloatArray]] = collections.deque()
        self._t_last: float | None = None
        errors = (cfg.delay_s, cfg.pos_noise_m, cfg.vel_noise_m_s, cfg.att_noise_rad, cfg.rate_noise_rad_s)
        #: every error zero: the estimate is the truth (and no random number is drawn)
        self.ideal = not any((*errors, cfg.bias_walk_m_sqrt_s, cfg.height_bias_m))
        self.bias_m = np.zeros(3)
        if cfg.height_bias_m:
            self.bias_m[2] = -cfg.height_bias_m * (1.0 if rng.random() < 0.5 else -1.0)  # NED: down

    def estimate(self, t_s: float, x_true: FloatArray) -> FloatArray:
        """The estimate delivered at ``t_s`` of the truth ``x_true`` (13,) at ``t_s``."""
        if self.ideal:
            return np.asarray(x_true, float)
        c = self.cfg
        x = self._delayed(t_s, np.asarray(x_true, float))
        dt = 0.0 if self._t_last is None else max(t_s - self._t_last, 0.0)
        self._t_last = t_s
        walk = c.bias_walk_m_sqrt_s > 0 and dt > 0
        # One draw for the sample (the generator's sequence is that of one draw per error).
        z = self.rng.standard_normal((2 if walk else 0) + (12 if c.att_noise_rad > 0 else 9))
        if walk:
            self.bias_m[0:2] += c.bias_walk_m_sqrt_s * math.sqrt(dt) * z[0:2]
            z = z[2:]
            n = float(np.linalg.norm(self.bias_m[0:2]))
            if n > c.bias_max_m:
                self.bias_m[0:2] *= c.bias_max_m / n
        out = x.copy()
        out[0:3] += self.bias_m + c.pos_noise_m * z[0:3]
        out[3:6] += c.vel_noise_m_s * z[3:6]
        if c.att_noise_rad > 0:
            half = 0.5 * c.att_noise_rad * z[6:9]
            dq = np.array([1.0, *half])
            out[6:10] = quat_mul(out[6:10], dq / np.linalg.norm(dq))
            z = z[3:]
        out[10:13] += c.rate_noise_rad_s * z[6:9]
        return out

    def _delayed(self, t_s: float, x: FloatArray) -> FloatArray:
        """The truth of ``delay_s`` before ``t_s`` (the newest sample at least that old)."""
        if self.cfg.delay_s <= 0:
            return x
        self._past.append((t_s, x))
        while len(self._past) > 1 and self._past[1][0] <= t_s - self.cfg.delay_s:
            self._past.popleft()
        return self._past[0][1]
