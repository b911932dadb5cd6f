"""The online hover-thrust estimate in flight: a thrust-mapping error the autopilot's
MPC_THR_HOVER does not know, and the battery's sag (``sim.thrust_scale``, ``battery_sag_per_min``)."""

from __future__ import annotations

import numpy as np
import pytest

from app.settings import Settings, load_settings
from app.simulate import SimResult, fly_simulated
from sitl.world import load_world
from tests.missions import straight_north

#: The estimate as an EKF delivers it (sitl/estimate.py): the estimator must work through it.
NOISY = {"pos_noise_m": 0.02, "vel_noise_m_s": 0.03, "att_noise_rad": 0.005, "rate_noise_rad_s": 0.02, "delay_s": 0.02}


def _fly(sim: dict, estimate: bool, length_m: float = 10.0) -> SimResult:
    s: Settings = load_settings("sim").with_overrides(
        {"sim": {**sim, "estimate": NOISY}, "vehicle": {"hover_estimate": {"enabled": estimate}}}
    )
    return fly_simulated(s, straight_north(length_m, 1.0), load_world("empty"), seed=2)


def _height_error(res: SimResult, after_s: float) -> np.ndarray:
    """True height less the reference's, m, while flying, ``after_s`` after offboard began."""
    r = res.recorder
    t, fly = r.column("t_s"), np.array([m == "flying" for m in r.column("mission_state")])
    err = r.column("ref_down_m") - r.column("down_m")
    return err[fly & (t >= t[fly][0] + after_s)]


@pytest.mark.parametrize("scale", [0.8, 1.2])
def test_a_20_percent_thrust_error_settles_within_2_s(scale: float) -> None:
    res = _fly({"thrust_scale": scale}, estimate=True)
    assert res.summary.reached_goal
    err = _height_error(res, 2.0)
    assert np.sqrt(np.mean(err**2)) < 0.1, np.sqrt(np.mean(err**2))


def test_without_the_estimate_the_same_error_stays() -> None:
    """The comparison: MPC_THR_HOVER alone leaves the 20 % error as a height offset."""
    err = _height_error(_fly({"thrust_scale": 0.8}, estimate=False), 2.0)
    assert np.sqrt(np.mean(err**2)) > 0.12


def test_the_height_holds_while_the_battery_sags() -> None:
    res = _fly({"battery_sag_per_min": 0.2}, estimate=True, length_m=20.0)  # 20 %/min: 7 % over the flight
    assert res.summary.reached_goal
    assert np.abs(_height_error(res, 1.0)).max() < 0.15


def test_the_realistic_worst_case_is_not_a_thrust_loss() -> None:
    """The simulator's realistic extremes at once (15 % heavier, 20 % less thrust per command,
    a 20 %/min sag: 1.6 x MPC_THR_HOVER by the end) fly to the goal: the thrust watch reads them and
    does not land (runtime.thrust_loss_ratio 2)."""
    res = _fly({"thrust_scale": 0.8, "plant_mass_scale": 1.15, "battery_sag_per_min": 0.2}, True, length_m=20.0)
    assert res.summary.reached_goal and res.summary.mission_state == "done", res.summary.mission_reason
    assert "land" not in res.summary.faults


def test_rnav_is_told_the_simulated_links_delay_unless_its_settings_say() -> None:
    """As a user measures their link's delay once: the realistic simulator's estimate delay
    becomes ``vehicle.estimate_delay_s``; the ideal one has none; a value set is kept."""
    from app.settings import load_settings
    from app.simulate import told_the_link_delay
    from sitl.settings import realized

    s = load_settings("sim")
    assert told_the_link_delay(s, 0) == s
    real = s.with_overrides({"sim": {"realism": "realistic"}})
    assert told_the_link_delay(real, 3).vehicle.estimate_delay_s == realized(real.sim, 3).estimate.delay_s > 0
    pinned = real.with_overrides({"vehicle": {"estimate_delay_s": 0.0}})
    assert told_the_link_delay(pinned, 3).vehicle.estimate_delay_s == 0.0
