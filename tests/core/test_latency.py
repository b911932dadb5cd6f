"""Latency compensation: the state predicted to when a setpoint takes effect."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.control.latency import predict_state
from app.core.control.quad_model import MOTORS, InputModel, QuadParams, rk4_numpy

P = QuadParams()
RATES = InputModel((0.06, 0.06, 0.14))


def _hover_state() -> np.ndarray:
    x = np.zeros(13)
    x[2], x[6] = -1.5, 1.0
    return x


def test_hover_commands_predict_hover() -> None:
    x = _hover_state()
    u = RATES.hover(P)
    x1 = predict_state(x, 0.0, 0.05, np.array([-0.1, -0.05, 0.0]), np.tile(u, (3, 1)), 0.045, P, RATES)
    np.testing.assert_allclose(x1, x, atol=1e-9)


def test_the_command_acting_is_the_one_sent_a_dead_time_earlier() -> None:
    """Two commands: hover sent at -0.1 s, a roll-rate step sent at -0.01 s; with a 45 ms dead
    time the step acts from +0.035 s: the prediction to +0.06 s equals RK4 with hover to 0.035 s
    and the step after it, and differs from planning as if the step acted at once."""
    x0 = _hover_state()
    hover = RATES.hover(P)
    step = hover + np.array([0.0, 1.0, 0.0, 0.0])
    cmd_t, cmd_u = np.array([-0.1, -0.01]), np.vstack([hover, step])
    x1 = predict_state(x0, 0.0, 0.06, cmd_t, cmd_u, 0.045, P, RATES, max_step_s=0.001)
    ref = x0.copy()
    for k in range(60):
        ref = rk4_numpy(ref, hover if k < 35 else step, 0.001, P, inputs=RATES)
    np.testing.assert_allclose(x1, ref, atol=1e-6)
    assert x1[10] == pytest.approx(1 - np.exp(-0.025 / 0.06), rel=1e-3)  # 25 ms of the step
    at_once = predict_state(x0, 0.0, 0.06, cmd_t, cmd_u, 0.0, P, RATES)
    assert at_once[10] == pytest.approx(1 - np.exp(-1.0), rel=1e-3)  # 60 ms of it: 0.63 against 0.34


def test_nothing_to_predict_returns_the_estimate() -> None:
    x = _hover_state()
    x[3] = 2.0
    np.testing.assert_array_equal(predict_state(x, 0.0, 0.05, np.zeros(0), np.zeros((0, 4)), 0.045, P, RATES), x)
    with pytest.raises(ValueError, match="rates input model"):
        predict_state(x, 0.0, 0.05, np.zeros(1), np.zeros((1, 4)), 0.045, P, MOTORS)
