"""The deadlock breaker: when, which way and for how long the reference steps aside."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.control.detour import Detour, DetourConfig

NORTH = np.array([1.0, 0.0, 0.0])
HERE = np.array([10.0, 0.0, -1.5])


def _run(det: Detour, t0: float, t1: float, p: np.ndarray, v: np.ndarray, pts: np.ndarray) -> np.ndarray:
    off = np.zeros(3)
    for t in np.arange(t0, t1, 0.01):
        off = det.update(float(t), p, v, NORTH, pts)
    return off


def test_stopped_in_front_of_a_pole_the_reference_steps_away_from_it() -> None:
    det = Detour(DetourConfig(stall_s=1.0, offset_m=1.2, rate_m_s=1.0))
    pole_left = np.array([[10.6, -0.1, -1.5], [10.6, -0.2, -1.5]])  # ahead, slightly to the west
    assert np.allclose(_run(det, 0.0, 0.99, HERE, np.zeros(3), pole_left), 0.0)  # not yet: 1 s
    off = _run(det, 0.99, 1.5, HERE, np.zeros(3), pole_left)
    assert det.active and det.shifts == 1
    assert off[1] > 0.3 and off[0] == 0.0 and off[2] == 0.0  # east, away from the pole, growing
    off = _run(det, 1.5, 3.0, HERE, np.zeros(3), pole_left)
    assert off[1] == pytest.approx(1.2)  # full shift, no further
    # A pole dead ahead: no side is better, the right-hand one (east here) is taken.
    det2 = Detour(DetourConfig())
    assert _run(det2, 0.0, 2.0, HERE, np.zeros(3), np.array([[10.6, 0.0, -1.5]]))[1] > 0.0
    det3 = Detour(DetourConfig())
    assert _run(det3, 0.0, 2.0, HERE, np.zeros(3), np.array([[10.6, 0.3, -1.5]]))[1] < 0.0  # pole east: west


def test_no_detour_while_moving_or_with_nothing_near() -> None:
    det = Detour(DetourConfig())
    pole = np.array([[10.6, 0.0, -1.5]])
    assert np.allclose(_run(det, 0.0, 5.0, HERE, np.array([1.0, 0.0, 0.0]), pole), 0.0)  # progressing
    far = np.array([[14.0, 0.0, -1.5]])
    assert np.allclose(_run(det, 5.0, 10.0, HERE, np.zeros(3), far), 0.0)  # stopped, but nothing near
    assert np.allclose(_run(det, 10.0, 15.0, HERE, np.zeros(3), np.zeros((0, 3))), 0.0)  # stopped at a hold
    assert det.shifts == 0


def test_the_shift_fades_after_clear_m_and_flips_side_when_still_stuck() -> None:
    cfg = DetourConfig(stall_s=1.0, offset_m=1.0, rate_m_s=1.0, clear_m=2.0, retry_s=3.0)
    det = Detour(cfg)
    wall = np.array([[10.6, -0.5, -1.5], [10.6, 0.0, -1.5], [10.6, 0.4, -1.5]])
    _run(det, 0.0, 3.0, HERE, np.zeros(3), wall)
    first = det._side
    off = _run(det, 3.0, 4.5, HERE, np.zeros(3), wall)  # 3 s still stalled after the shift: other side
    assert det.shifts == 2 and det._side == -first
    assert abs(off[1]) < 1.0  # the shift moves over at rate_m_s, it does not jump
    # Past the obstacle by clear_m: the shift fades back to the path.
    past = HERE + np.array([2.5, 0.0, 0.0])
    off = _run(det, 4.5, 8.0, past, np.array([2.0, 0.0, 0.0]), np.zeros((0, 3)))
    assert not det.active and np.allclose(off, 0.0)
