"""The online hover-thrust estimate against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core.control.hover import HoverEstimatorConfig, HoverFeed, HoverThrustEstimator, ThrustWatch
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


def _watch_flight(true_h: float, seconds: float, seed: int = 0, start_s: float = 0.0) -> tuple[ThrustWatch, float]:
    """A :class:`ThrustWatch` on MPC_THR_HOVER 0.25 fed 0.1 s windows of a vehicle whose true
    hover thrust is ``true_h``, with the feed's acceleration noise (0.43 m/s^2): the largest
    ratio it answered, and the watch."""
    rng = np.random.default_rng(seed)
    watch = ThrustWatch(0.25, 1.0, 5)
    worst = -math.inf
    for k in range(int(seconds * 10)):
        t = start_s + 0.1 * (k + 1)
        u = true_h * (1.0 + 0.2 * rng.standard_normal())  # climbing a little, sinking a little
        watch.add(t, u, G * u / true_h - G + 0.43 * rng.standard_normal())
        r = watch.ratio(t)
        if math.isfinite(r):
            worst = max(worst, r)
    return watch, worst


def test_the_thrust_watch_reads_the_needed_hover_thrust() -> None:
    """Over a 1 s window the ratio is the true hover thrust over the reference, within noise:
    the simulator's realistic extreme (1.5 x) stays clear of rnav's 2.0, a 58 % loss (2.4 x) is far over."""
    for seed in range(20):
        _, worst = _watch_flight(0.25 * 1.5, 60.0, seed)
        assert 1.3 < worst < 1.8, (seed, worst)
    watch, _ = _watch_flight(0.25 / 0.42, 1.0)
    assert watch.ratio(1.0) == pytest.approx(1 / 0.42, rel=0.05)


def test_the_thrust_watch_needs_half_its_window_and_forgets_old_measurements() -> None:
    watch = ThrustWatch(0.25, 1.0, 5)
    for k in range(4):
        watch.add(0.1 * k, 0.6, 0.0)  # hanging still on 0.6: needs 0.6 = 2.4 x
    assert math.isnan(watch.ratio(0.35))  # four measurements: not enough to decide
    watch.add(0.4, 0.6, 0.0)
    assert watch.ratio(0.45) == pytest.approx(0.6 / 0.25)
    assert math.isnan(watch.ratio(1.35))  # the oldest four have left the window: one is not enough
    watch.add(1.4, float("nan"), 0.0)  # not kept
    watch.add(1.4, 0.01, 0.0)  # no thrust commanded: says nothing about the thrust
    assert math.isnan(watch.ratio(1.45))


def test_the_thrust_watch_in_free_fall_answers_inf() -> None:
    watch = ThrustWatch(0.25, 1.0, 3)
    for k in range(3):
        watch.add(0.1 * k, 0.5, -G)  # full fall on half thrust
    assert watch.ratio(0.25) == math.inf


def test_the_thrust_watch_refuses_a_bad_configuration() -> None:
    with pytest.raises(ValueError):
        ThrustWatch(0.0, 1.0, 5)
    with pytest.raises(ValueError):
        ThrustWatch(0.25, 1.0, 0)
