"""The deadlock breaker: when, which way and for how long the reference steps aside."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.control.detour import Detour, DetourConfig, hold_short_of_points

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
    # clear_m past the obstacle (where it stood when the shift began): the shift fades back.
    past = HERE + np.array([3.0, 0.0, 0.0])  # 2.4 m past the wall at 10.6 m
    off = _run(det, 4.5, 8.0, past, np.array([2.0, 0.0, 0.0]), np.zeros((0, 3)))
    assert not det.active and np.allclose(off, 0.0)


def _shifted_reference(east_m: float, n: int = 20) -> np.ndarray:
    """A reference north from 10 m at 2 m/s, 0.1 s apart, shifted ``east_m`` to the side, (n, 13)."""
    xr = np.zeros((n, 13))
    xr[:, 0] = 10.0 + 0.2 * np.arange(n)
    xr[:, 1] = east_m
    xr[:, 2] = -1.5
    xr[:, 3] = 2.0
    return xr


def test_a_detour_reference_is_held_short_of_the_wall_its_line_runs_into() -> None:
    """A wall across the path at 12 m, wider than the 1.2 m step: the shifted reference stops
    ``clear_m`` short of it (along the path), at rest there; the nodes before are untouched."""
    wall = np.array([[12.0, e, -1.5] for e in np.linspace(-2.0, 2.0, 21)])
    xr = _shifted_reference(1.2)
    before = xr.copy()
    assert hold_short_of_points(xr, NORTH, wall, 0.8, HERE)
    stop = 12.0 - 0.8
    held = before[:, 0] > stop
    assert held.any() and not held.all()
    np.testing.assert_allclose(xr[held, 0], stop)
    assert np.all(xr[held, 3:6] == 0.0)
    np.testing.assert_array_equal(xr[~held], before[~held])
    np.testing.assert_array_equal(xr[:, 1:3], before[:, 1:3])  # across and in height: as shifted
    # Already closer than clear_m: held where the vehicle is (along the path), not behind it.
    xr2 = _shifted_reference(1.2)
    assert hold_short_of_points(xr2, NORTH, wall - np.array([1.5, 0.0, 0.0]), 0.8, HERE)  # 0.5 m ahead
    np.testing.assert_allclose(xr2[:, 0], HERE[0])


def test_points_beside_above_or_behind_the_shifted_line_do_not_hold_it() -> None:
    xr = _shifted_reference(1.2)
    before = xr.copy()
    beside = np.array([[12.0, e, -1.5] for e in np.linspace(-1.5, 0.3, 10)])  # ends 0.9 m off the line
    above = np.array([[12.0, 1.2, -1.5 - 1.0]])  # 1 m above it
    behind = np.array([[9.5, 1.2, -1.5]])  # behind the vehicle
    for pts in (beside, above, behind, np.zeros((0, 3))):
        assert not hold_short_of_points(xr, NORTH, pts, 0.8, HERE)
    np.testing.assert_array_equal(xr, before)


def _run_ref(det: Detour, t0: float, t1: float, v: np.ndarray, pts: np.ndarray) -> np.ndarray:
    off = np.zeros(3)
    for t in np.arange(t0, t1, 0.01):
        off = det.update(float(t), HERE, v, NORTH, pts, HERE)
    return off


def test_held_short_of_a_wall_the_step_grows_to_its_end_and_no_further_than_max() -> None:
    """A wall 4 m wide, 0.6 m ahead: 1.2 m to the side is not past its end (2 m + clear_m),
    so the step grows to 2.8 m; a wall wider than max_offset_m: the step stops there."""
    cfg = DetourConfig(stall_s=1.0, offset_m=1.2, rate_m_s=2.0, hold_clear_m=0.8, max_offset_m=4.0)
    wall = np.array([[10.6, e, -1.5] for e in np.linspace(-2.0, 2.0, 21)])
    det = Detour(cfg)
    off = _run_ref(det, 0.0, 3.9, np.zeros(3), wall)  # stalled from 0 s, stepping aside from 1 s (not yet 4 s)
    assert det.shifts == 1 and off[1] == pytest.approx(2.8)  # east (a tie), the wall's end + 0.8
    # Points far ahead, above the path or behind the vehicle do not widen it.
    others = np.array([[14.0, 3.0, -1.5], [10.6, 3.0, -3.0], [9.0, 3.0, -1.5]])
    det2 = Detour(cfg)
    assert _run_ref(det2, 0.0, 3.9, np.zeros(3), np.vstack([wall, others]))[1] == pytest.approx(2.8)
    wide = np.array([[10.6, e, -1.5] for e in np.linspace(-5.0, 5.0, 51)])
    det3 = Detour(cfg)
    assert _run_ref(det3, 0.0, 3.9, np.zeros(3), wide)[1] == pytest.approx(4.0)
    # Without hold_clear_m (or max_offset_m) the step stays offset_m, as it always was.
    det4 = Detour(DetourConfig(stall_s=1.0, offset_m=1.2, rate_m_s=2.0))
    assert _run_ref(det4, 0.0, 3.9, np.zeros(3), wall)[1] == pytest.approx(1.2)


def test_sliding_along_the_obstacle_is_not_stuck_so_the_side_does_not_flip() -> None:
    cfg = DetourConfig(stall_s=1.0, offset_m=1.2, retry_s=3.0, hold_clear_m=0.8, max_offset_m=4.0)
    wall = np.array([[10.6, e, -1.5] for e in np.linspace(-2.0, 2.0, 21)])
    det = Detour(cfg)
    _run_ref(det, 0.0, 1.5, np.zeros(3), wall)
    assert det.shifts == 1
    _run_ref(det, 1.5, 6.0, np.array([0.0, 1.0, 0.0]), wall)  # moving east at 1 m/s, no progress north
    assert det.shifts == 1
    _run_ref(det, 6.0, 9.5, np.zeros(3), wall)  # stopped: after retry_s, the other side
    assert det.shifts == 2
