"""Min-jerk reference and differential flatness."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.control.quad_model import QuadParams, rk4_numpy
from app.core.control.trajectory import (
    MinJerkTrajectory,
    ReferenceTable,
    TrajectoryError,
    flat_to_reference,
    progress_times,
)

P = QuadParams()


@pytest.mark.parametrize("cruise", [1.0, 3.0, 5.0, 7.0])
def test_straight_leg_cruises_and_respects_the_acceleration(cruise: float) -> None:
    tr = MinJerkTrajectory(np.array([[0, 0, -1.5], [40, 0, -1.5]]), cruise, accel_max_m_s2=4.0)
    t = np.linspace(0, tr.duration_s, 3000)
    p, v, a = tr.derivatives(t, 2)
    speed = np.linalg.norm(v, axis=1)
    assert speed.max() == pytest.approx(cruise, rel=0.03)
    assert np.linalg.norm(a, axis=1).max() <= 4.0 * 1.05
    np.testing.assert_allclose(p[0], [0, 0, -1.5], atol=1e-9)
    np.testing.assert_allclose(p[-1], [40, 0, -1.5], atol=1e-6)
    np.testing.assert_allclose(v[[0, -1]], 0.0, atol=1e-6)
    np.testing.assert_allclose(a[[0, -1]], 0.0, atol=1e-6)
    assert np.all(np.abs(p[:, 1]) < 1e-6)


def test_short_leg_lowers_the_speed() -> None:
    tr = MinJerkTrajectory(np.array([[0, 0, -1], [3, 0, -1]]), 10.0, accel_max_m_s2=4.0)
    v = tr.derivatives(np.linspace(0, tr.duration_s, 500), 1)[1]
    assert np.linalg.norm(v, axis=1).max() < 4.0


def test_passes_near_every_waypoint_and_faces_each_leg() -> None:
    wps = np.array([[0, 0, -1.5], [10, 0, -1.5], [10, 10, -2.5], [0, 10, -1.5]])
    tr = MinJerkTrajectory(wps, 2.0, 3.0)
    t = np.linspace(0, tr.duration_s, 4000)
    p = tr.derivatives(t, 0)[0]
    for w in wps:
        assert np.linalg.norm(p - w, axis=1).min() < 1.0
    assert tr.sample(tr.duration_s * 0.02).yaw == pytest.approx(0.0, abs=1e-9)
    assert tr.sample(tr.duration_s * 0.98).yaw == pytest.approx(np.pi, abs=1e-6)


def test_rejects_degenerate_input() -> None:
    with pytest.raises(TrajectoryError):
        MinJerkTrajectory(np.array([[1, 2, -1], [1, 2, -1]]), 3.0)
    with pytest.raises(TrajectoryError):
        MinJerkTrajectory(np.array([[0, 0, -1], [5, 0, -1]]), 0.0)


def test_hover_reference_is_level_with_hover_thrust() -> None:
    tr = MinJerkTrajectory(np.array([[0, 0, -1.5], [10, 0, -1.5]]), 3.0)
    x, u = flat_to_reference(tr, -1.0, P)  # before the start: held at rest
    np.testing.assert_allclose(x[6:10], [1, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(u, P.mass_kg * 9.81 / 4, rtol=1e-6)


def test_flat_outputs_fed_back_through_the_model_reproduce_the_trajectory() -> None:
    """Open-loop: integrate the model with the flatness inputs from the flat initial state."""
    tr = MinJerkTrajectory(np.array([[0, 0, -1.5], [10, 5, -3.0], [20, 0, -1.5]]), 3.0, 4.0)
    x, _ = flat_to_reference(tr, 0.0, P)
    dt = 0.001
    worst = 0.0
    for k in range(1500):  # 1.5 s: the model is open-loop unstable, errors grow slowly
        t = k * dt
        _, u = flat_to_reference(tr, t + dt / 2, P)
        x = rk4_numpy(x, u, dt, P)
        xr, _ = flat_to_reference(tr, t + dt, P)
        worst = max(worst, float(np.linalg.norm(x[0:3] - xr[0:3])))
        qdot = abs(float(x[6:10] @ xr[6:10]))
        assert qdot > 0.999  # attitude tracks too
    assert worst < 0.01


def test_reference_table_matches_direct_evaluation() -> None:
    tr = MinJerkTrajectory(np.array([[0, 0, -1.5], [10, 5, -3.0], [20, 0, -1.5]]), 3.0, 4.0)
    tab = ReferenceTable(tr, P, dt_s=0.01)
    ts = np.linspace(0.05, tr.duration_s - 0.05, 40)
    xs, us = tab.lookup(ts)
    for t, x1, u1 in zip(ts, xs, us, strict=True):
        x2, u2 = flat_to_reference(tr, float(t), P)
        if x2[6:10] @ x1[6:10] < 0:
            x2[6:10] *= -1
        np.testing.assert_allclose(x1[0:6], x2[0:6], atol=2e-3)
        np.testing.assert_allclose(x1[6:10], x2[6:10], atol=2e-3)
        np.testing.assert_allclose(u1, u2, atol=0.05)


def test_leg_at_follows_the_waypoints() -> None:
    wps = np.array([[0.0, 0.0, -1.5], [10.0, 0.0, -1.5], [10.0, 10.0, -1.5]])
    traj = MinJerkTrajectory(wps, 3.0)
    assert traj.leg_at(0.0) == 0 and traj.leg_at(-1.0) == 0
    assert traj.leg_at(traj.duration_s) == 1 and traj.leg_at(traj.duration_s + 5.0) == 1
    legs = [traj.leg_at(t) for t in np.linspace(0.0, traj.duration_s, 50)]
    assert legs == sorted(legs) and set(legs) == {0, 1}


def _cruise_table(cruise: float = 5.0) -> ReferenceTable:
    return ReferenceTable(MinJerkTrajectory(np.array([[0, 0, -1.5], [40, 0, -1.5]]), cruise, 4.0), P)


def _ref_p(table: ReferenceTable, tau: float) -> np.ndarray:
    return table.lookup(np.array([tau]))[0][0, 0:3]


def test_progress_follows_the_vehicle_along_the_path() -> None:
    """The reference time is the path point nearest the vehicle: on track it keeps the
    table's own timing, and a vehicle pushed aside is followed where it is along the path."""
    tab = _cruise_table()
    tau0 = 4.0  # cruising at 5 m/s
    p = _ref_p(tab, tau0)
    tau, ts, scale = progress_times(tab, tau0, p, np.array([5.0, 0, 0]), 10, 0.1, 4.0)
    assert tau == pytest.approx(tau0, abs=0.011)
    np.testing.assert_allclose(np.diff(np.concatenate([[tau], ts])), 0.1, atol=1e-9)
    np.testing.assert_allclose(scale, 1.0)
    # Pushed 2 m to the side, 1.5 m further on: the reference comes along, it is not left behind.
    tau2, _, _ = progress_times(tab, tau0, p + np.array([1.5, 2.0, 0.0]), np.array([5.0, 0, 0]), 10, 0.1, 4.0)
    assert _ref_p(tab, tau2)[0] == pytest.approx(p[0] + 1.5, abs=0.06)


def test_progress_never_runs_backwards_nor_away() -> None:
    """Behind the reference (held up by an obstacle) the reference waits where it is; far
    ahead of it the search window bounds the jump per step."""
    tab = _cruise_table()
    p = _ref_p(tab, 4.0)
    tau, _, _ = progress_times(tab, 4.0, p - np.array([3.0, 0, 0]), np.zeros(3), 10, 0.1, 4.0)
    assert tau == 4.0
    tau, _, _ = progress_times(tab, 4.0, p + np.array([30.0, 0, 0]), np.array([5.0, 0, 0]), 10, 0.1, 4.0, window_s=2.0)
    assert tau == pytest.approx(6.0, abs=0.011)


def test_progress_reaccelerates_from_the_vehicles_speed() -> None:
    """Slowed to 1 m/s by an obstacle mid-cruise, the horizon asks for 1 m/s + 4 m/s^2 t (capped
    at the cruise speed), not for the table's 5 m/s at once: its nodes are closer together."""
    tab = _cruise_table()
    p = _ref_p(tab, 4.0)
    tau, ts, scale = progress_times(tab, 4.0, p, np.array([1.0, 0, 0]), 10, 0.1, 4.0)
    want = np.minimum(1.0 + 4.0 * 0.1 * np.arange(1, 11), 5.0) / 5.0
    np.testing.assert_allclose(scale, want, atol=0.02)
    dist = np.diff(np.concatenate([[_ref_p(tab, tau)[0]], [_ref_p(tab, t)[0] for t in ts]]))
    np.testing.assert_allclose(dist, 5.0 * 0.1 * want, atol=0.01)  # each interval flown at its node's speed
    # At rest at the start the table's own ramp is kept (it starts from rest anyway).
    tau, ts, scale = progress_times(tab, 0.0, np.array([0, 0, -1.5]), np.zeros(3), 10, 0.1, 4.0)
    assert tau == pytest.approx(0.0, abs=0.05)
    assert ts[0] == pytest.approx(tau + 0.1, abs=1e-9)
