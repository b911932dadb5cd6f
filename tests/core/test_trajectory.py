"""Min-jerk reference and differential flatness."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.control.quad_model import QuadParams, rk4_numpy
from app.core.control.trajectory import MinJerkTrajectory, ReferenceTable, TrajectoryError, flat_to_reference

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
