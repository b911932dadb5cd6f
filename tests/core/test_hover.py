"""The online hover-thrust estimate against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core.control.hover import HoverEstimatorConfig, HoverFeed, HoverThrustEstimator
from app.core.control.quad_model import GRAVITY_M_S2 as G

CFG = HoverEstimatorConfig(process_noise_1_s=0.01, initial_std=0.1, gate_sigma=3.0, bounds=(0.1, 0.9), max_change=0.3)


def test_one_update_by_hand() -> None:
    """h = 0.5, P = 0.01; the vehicle hangs still (a = 0) on u = 0.6 with R = 0.25:
    predicted a = g 0.6 / 0.5 - g; H = -g 0.6 / 0.25; K = P H / (H P H + R)."""
    est = HoverThrustEstimator(0.5, CFG)
    assert est.update(0.6, 0.0, 0.25)
    H = -G * 0.6 / 0.25
    S = H * 0.01 * H + 0.25
    K = 0.01 * H / S
    assert est.hover == pytest.approx(0.5 + K * (0.0 - (G * 0.6 / 0.5 - G)), rel=1e-12)
    assert est.var == pytest.approx((1 - K * H) * 0.01, rel=1e-12)


def test_it_converges_to_the_true_hover_thrust_through_noise() -> None:
    rng = np.random.default_rng(0)
    est = HoverThrustEstimator(0.5, CFG)
    true_h = 0.62
    for _ in range(200):  # 20 s of 0.1 s windows
        u = 0.6 + 0.05 * rng.standard_normal()
        est.predict(0.1)
        est.update(u, G * u / true_h - G + 0.4 * rng.standard_normal(), 0.4**2)
    assert est.hover == pytest.approx(true_h, abs=0.01)


def test_outliers_are_gated_and_bounds_hold() -> None:
    est = HoverThrustEstimator(0.5, CFG)
    assert not est.update(0.5, 50.0, 0.25)  # a collision's jolt, not a thrust error
    assert est.hover == 0.5 and est.rejected == 1
    assert not est.update(0.01, 0.0, 0.25)  # no thrust, no information
    assert not est.update(math.nan, 0.0, 0.25)
    wild = HoverThrustEstimator(0.5, HoverEstimatorConfig(1.0, 1.0, 100.0, (0.1, 0.9), 0.3))
    for _ in range(20):  # "the vehicle falls on full thrust": it may correct by 30 %, no more
        wild.update(0.9, -9.0, 0.01)
    assert wild.hover == pytest.approx(0.65)
    wild = HoverThrustEstimator(0.5, HoverEstimatorConfig(1.0, 1.0, 100.0, (0.1, 0.9), 0.3))
    for _ in range(20):  # "it shoots up on a tenth of the thrust"
        wild.update(0.1, 30.0, 0.01)
    assert wild.hover == pytest.approx(0.35)


def test_the_feed_pairs_each_window_with_the_commands_that_made_it() -> None:
    feed = HoverFeed(window_s=0.1, delay_s=0.05, vel_noise_m_s=0.03)
    for k in range(60):  # commands every 5 ms (from 2.5 ms): 0.6 until 0.15 s, then 0.8
        t = 0.0025 + 0.005 * k
        feed.command(t, 0.6 if t < 0.15 else 0.8)
    assert feed.state(0.10, 0.0) is None  # the window's start
    m = feed.state(0.20, 0.3)  # 0.3 m/s gained in 0.1 s; commands of 0.05-0.15 s: all 0.6
    assert m is not None
    u, a, var = m
    assert u == pytest.approx(0.6) and a == pytest.approx(3.0)
    assert var == pytest.approx(2 * (0.03 / 0.1) ** 2 + 0.05**2)
    m = feed.state(0.30, 0.3)  # commands of 0.15-0.25 s: all 0.8
    assert m is not None and m[0] == pytest.approx(0.8) and m[1] == pytest.approx(0.0)
    assert feed.state(0.45, 0.3) is None  # commands end at 0.2975 s: that window is not covered
