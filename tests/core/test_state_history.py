"""The state history: where the vehicle was when a frame was exposed (interpolated, clamped)."""

from __future__ import annotations

import numpy as np

from app.core.geometry import euler_to_quat
from app.core.state_history import StateHistory
from app.core.types import VehicleState


def _at(t: float, north: float, yaw: float) -> VehicleState:
    s = VehicleState.hover(t)
    s.p_world_m[:] = [north, 0.0, -1.5]
    s.q_wxyz[:] = euler_to_quat(0.0, 0.0, yaw)
    return s


def test_interpolates_between_estimates_and_clamps_outside() -> None:
    h = StateHistory(1.0)
    assert h.at(0.0) is None
    h.add(_at(0.0, 0.0, 0.0))
    h.add(_at(0.1, 1.0, 0.2))
    mid = h.at(0.05)
    assert mid is not None and abs(mid.p_world_m[0] - 0.5) < 1e-9 and mid.t_s == 0.05
    assert abs(np.linalg.norm(mid.q_wxyz) - 1.0) < 1e-12  # the blended attitude is a unit quaternion
    assert h.at(-1.0).p_world_m[0] == 0.0 and h.at(5.0).p_world_m[0] == 1.0  # clamped


def test_keeps_only_its_horizon_and_ignores_estimates_out_of_order() -> None:
    h = StateHistory(0.5)
    for k in range(11):
        h.add(_at(0.1 * k, float(k), 0.0))
    h.add(_at(0.3, -99.0, 0.0))  # older than the newest: ignored
    assert h.latest().p_world_m[0] == 10.0
    assert h.at(0.0).t_s >= 1.0 - 0.5 - 1e-9  # the oldest kept is within the horizon


def test_attitude_blend_takes_the_short_way_round() -> None:
    """q and -q are the same attitude: the blend must not pass through a flipped one."""
    h = StateHistory(1.0)
    a, b = _at(0.0, 0.0, 0.0), _at(0.1, 0.0, 0.1)
    b.q_wxyz[:] = -b.q_wxyz
    h.add(a)
    h.add(b)
    q = h.at(0.05).q_wxyz
    assert abs(abs(q[0]) - np.cos(0.025)) < 1e-3  # half of the 0.1 rad turn
