"""A safe end after every failure on rnav's side: the vehicle ends landed and disarmed.

In-process (lock-step) against the simulated PX4-like autopilot; the same rows against the
MAVLink mock are in tests/contract/test_mavlink_flight.py and against PX4 in tests/px4.
"""

from __future__ import annotations

from typing import Any

from app.settings import Settings
from app.simulate import fly_simulated
from sitl.world import load_world
from tests.missions import straight_north

MISSION = straight_north(8.0)


def _landed(res: Any) -> None:
    ap = res.sim.autopilot
    assert not ap.armed and ap.plant.on_ground
    modes = [e.detail for e in ap.events if e.kind == "mode"]
    assert any(m.split("->")[1].startswith("land") for m in modes), modes


def test_takeoff_timeout_lands(sim_settings: Settings) -> None:
    s = sim_settings.with_overrides({"runtime": {"takeoff_timeout_s": 0.5}})
    res = fly_simulated(s, MISSION, load_world("empty"), seed=0)
    assert res.summary.mission_state == "failed" and "takeoff" in res.summary.mission_reason
    assert res.sim.autopilot.setpoints_received == 0  # never reached offboard
    _landed(res)


def test_no_take_off_before_perception_has_seen(sim_settings: Settings) -> None:
    """A camera that never gives a frame perception can use (here: every frame dropped after
    processing): rnav does not arm; the mission fails with nothing moved."""
    s = sim_settings.with_overrides({"runtime": {"connect_timeout_s": 2.0}})

    def setup(sim: Any, fc: Any, cam: Any, rt: Any, clock: Any) -> None:
        rt.perception._fresh = lambda *_a: None  # no frame ever counts as seen

    res = fly_simulated(s, MISSION, load_world("empty"), seed=0, setup=setup)
    assert res.summary.mission_state == "failed" and "perception" in res.summary.mission_reason
    assert not any(e.kind == "armed" for e in res.sim.autopilot.events), res.sim.autopilot.events
    assert res.sim.plant.x[2] > -0.05  # still on the ground


def test_an_exception_after_takeoff_lands(sim_settings: Settings) -> None:
    """A bug in the mission sequence while the vehicle hovers after take-off."""

    def setup(sim: Any, fc: Any, cam: Any, rt: Any, clock: Any) -> None:
        def broken(*_a: Any) -> None:
            raise ZeroDivisionError("a bug")

        rt._start_control = broken  # called right after the take-off is confirmed

    res = fly_simulated(sim_settings, MISSION, load_world("empty"), seed=0, setup=setup)
    assert res.summary.mission_state == "failed" and "ZeroDivisionError" in res.summary.mission_reason
    assert "exception" in res.summary.faults
    _landed(res)
