"""A short history of state estimates, to know where the vehicle was when a frame was exposed."""

from __future__ import annotations

from collections import deque

import numpy as np

from app.core.types import VehicleState


class StateHistory:
    """Ring buffer of estimates; :meth:`at` interpolates (positions, velocities, rates
    linearly, attitude by normalised linear blend, fine over a few ms).

    Parameters
    ----------
    horizon_s : how far back to keep, s.
    """

    def __init__(self, horizon_s: float = 1.0) -> None:
        self.horizon_s = horizon_s
        self._buf: deque[VehicleState] = deque()

    def add(self, s: VehicleState) -> None:
        if self._buf and s.t_s <= self._buf[-1].t_s:
            return
        self._buf.append(s)
        while self._buf and self._buf[-1].t_s - self._buf[0].t_s > self.horizon_s:
            self._buf.popleft()

    def latest(self) -> VehicleState | None:
        return self._buf[-1] if self._buf else None

    def at(self, t_s: float) -> VehicleState | None:
        """The state at ``t_s``; clamped to the oldest/newest kept; None when empty."""
        if not self._buf:
            return None
        if t_s >= self._buf[-1].t_s:
            return self._buf[-1]
        if t_s <= self._buf[0].t_s:
            return self._buf[0]
        # Linear search from the newest: frames are recent.
        for i in range(len(self._buf) - 1, 0, -1):
            a, b = self._buf[i - 1], self._buf[i]
            if a.t_s <= t_s <= b.t_s:
                w = (t_s - a.t_s) / (b.t_s - a.t_s)
                x = (1 - w) * a.as_vector() + w * b.as_vector()
                qa, qb = a.q_wxyz, b.q_wxyz
                if qa @ qb < 0:
                    x[6:10] = (1 - w) * qa - w * qb
                x[6:10] /= np.linalg.norm(x[6:10])
                return VehicleState.from_vector(t_s, x)
        return self._buf[-1]
