"""One contract, two drivers: the in-process mock drone and MAVSDK against ``rnav mock-px4``.

Both must behave like MAVSDK over PX4 does where rnav can tell: telemetry with time stamps,
commands acknowledged or refused with a result, offboard refused without a setpoint and
confirmed from the flight mode, stop_offboard leaves the vehicle holding; positions in the
mission frame (origin where the vehicle armed, whatever the autopilot's height estimate
said there: the MAVLink mock, like PX4 SIH, reports its height 0.55 m off the truth).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.core.types import FlightMode, RateThrustSetpoint
from app.flight.preflight import takeoff_request_m
from app.settings import load_settings
from drivers.base import FlightController, FlightControllerError
from drivers.clock import Clock, run
from tests.contract.mavlink_helpers import mock_px4


async def _wait(cond: Callable[[], bool], clock: Clock, timeout_s: float) -> bool:
    t_end = clock.now() + timeout_s
    while not cond():
        if clock.now() > t_end:
            return False
        await asyncio.sleep(0.02)
    return True


async def exercise(fc: FlightController, clock: Clock) -> dict[str, Any]:
    seen: dict[str, Any] = {}
    await fc.connect(10.0)
    st = fc.state()
    assert st is not None and st.is_finite()
    assert clock.now() - st.t_s < 0.5
    assert not fc.status().armed
    seen["of_loss_before"] = await fc.get_param("COM_OF_LOSS_T")
    await fc.set_param("COM_OF_LOSS_T", 0.3)
    seen["of_loss_after"] = await fc.get_param("COM_OF_LOSS_T")
    with pytest.raises(FlightControllerError):
        await fc.get_param("NO_SUCH_PARAM")
    with pytest.raises(FlightControllerError) as ei:
        await fc.start_offboard()
    seen["no_setpoint"] = ei.value.result
    seen["hover"] = await fc.get_param("MPC_THR_HOVER")
    await fc.arm()
    assert fc.status().armed
    armed = fc.state()
    assert armed is not None
    seen["down_at_arming"] = float(armed.p_world_m[2])
    # As rnav's take-off: PX4 calls it complete NAV_MC_ALT_RAD short of the altitude asked.
    seen["alt_rad"] = await fc.get_param("NAV_MC_ALT_RAD")
    await fc.takeoff(takeoff_request_m(1.5, seen["alt_rad"]))

    def at_alt() -> bool:
        s = fc.state()
        return s is not None and abs(-s.p_world_m[2] - 1.5) < 0.25 and fc.status().mode == FlightMode.HOLD

    seen["takeoff"] = await _wait(at_alt, clock, 12.0)
    hover = RateThrustSetpoint(0.0, 0.0, 0.0, 0.0, seen["hover"])
    for _ in range(30):
        await fc.send(hover)
        await asyncio.sleep(0.01)
    await fc.start_offboard()
    seen["offboard_mode"] = fc.status().mode
    for _ in range(50):
        await fc.send(hover)
        await asyncio.sleep(0.01)
    await fc.stop_offboard()
    seen["after_stop"] = await _wait(lambda: fc.status().mode == FlightMode.HOLD, clock, 2.5)
    await fc.land()
    seen["landed"] = await _wait(lambda: not fc.status().armed, clock, 20.0)
    s = fc.state()
    seen["final_down"] = None if s is None else float(s.p_world_m[2])
    await fc.close()
    return seen


def _check(seen: dict[str, Any]) -> None:
    assert seen["of_loss_before"] == pytest.approx(1.0)  # the simulated autopilot starts at PX4's default
    assert seen["of_loss_after"] == pytest.approx(0.3)
    assert seen["no_setpoint"] == "no_setpoint_set"
    assert seen["alt_rad"] == pytest.approx(0.8)  # PX4's default, the mock's own
    assert seen["takeoff"]
    assert seen["offboard_mode"] == FlightMode.OFFBOARD
    assert seen["after_stop"]
    assert seen["landed"]
    assert seen["final_down"] == pytest.approx(0.0, abs=0.15)  # back where it armed
    assert seen["down_at_arming"] == pytest.approx(0.0, abs=0.08)


def test_mock_drone_meets_the_contract() -> None:
    from drivers.mock.drone import MockDrone
    from sitl.sim import Simulation
    from sitl.world import load_world

    s = load_settings("sim")

    async def main(clock: Clock) -> dict[str, Any]:
        sim = Simulation(s.sim_spec(), load_world("empty"), 0)
        return await exercise(MockDrone(sim, clock), clock)

    seen = run(main, lockstep=True)
    _check(seen)
    assert seen["hover"] == pytest.approx(0.25)  # the in-process plant's: m g / (4 T_max)


def test_mavsdk_driver_meets_the_contract(tmp_path: Path) -> None:
    from drivers.mavsdk_fc import MavsdkFlightController

    with mock_px4(tmp_path) as (port, _truth):

        async def main(clock: Clock) -> dict[str, Any]:
            fc = MavsdkFlightController(f"udpin://127.0.0.1:{port}", clock)
            seen = await exercise(fc, clock)
            seen["origin"] = fc.origin_ned_m
            return seen

        seen = run(main, lockstep=False)
    _check(seen)
    assert seen["hover"] == pytest.approx(0.5)  # the MAVLink mock's own, as SIH's MPC_THR_HOVER
    assert seen["origin"][2] == pytest.approx(-0.55, abs=0.1)  # its height estimate at arming, removed


def test_mavsdk_errors_are_typed(tmp_path: Path) -> None:
    from drivers.mavsdk_fc import MavsdkFlightController

    async def main(clock: Clock) -> None:
        fc = MavsdkFlightController(f"udpin://127.0.0.1:{np.random.default_rng().integers(20000, 30000)}", clock)
        try:
            await fc.connect(1.0)
        finally:
            await fc.close()

    with pytest.raises(FlightControllerError, match="connect failed: timeout"):
        run(main, lockstep=False)


def test_mavsdk_driver_reads_the_simulators_truth(tmp_path: Path) -> None:
    """ground_truth: HIL_STATE_QUATERNION asked for and turned into the true pose in the
    mission frame, next to the (offset) estimate; after take-off both say about 1.5 m up."""
    from drivers.mavsdk_fc import MavsdkFlightController

    with mock_px4(tmp_path) as (port, _truth):

        async def main(clock: Clock) -> dict[str, Any]:
            fc = MavsdkFlightController(f"udpin://127.0.0.1:{port}", clock, ground_truth=True)
            seen: dict[str, Any] = {}
            try:
                await fc.connect(10.0)
                seen["truth_seen"] = await _wait(lambda: fc.truth_state() is not None, clock, 3.0)
                seen["est_down_before_arming"] = float(fc.state().p_world_m[2])  # type: ignore[union-attr]
                seen["truth_down_before_arming"] = float(fc.truth_state().p_world_m[2])  # type: ignore[union-attr]
                await fc.arm()
                await fc.takeoff(takeoff_request_m(1.5, await fc.get_param("NAV_MC_ALT_RAD")))
                await _wait(lambda: fc.status().mode == FlightMode.TAKEOFF, clock, 3.0)
                await _wait(lambda: fc.status().mode == FlightMode.HOLD, clock, 12.0)
                await asyncio.sleep(0.5)
                t = fc.truth_state()
                assert t is not None
                seen["truth_alt"], seen["truth_age"] = -float(t.p_world_m[2]), clock.now() - t.t_s
                seen["truth_q_norm"] = float(np.linalg.norm(t.q_wxyz))
                await fc.land()
                await _wait(lambda: not fc.status().armed, clock, 20.0)
            finally:
                await fc.close()
            return seen

        seen = run(main, lockstep=False)
    assert seen["truth_seen"]
    assert seen["est_down_before_arming"] == pytest.approx(-0.55, abs=0.1)  # the mock's height offset
    assert seen["truth_down_before_arming"] == pytest.approx(0.0, abs=0.01)
    assert seen["truth_alt"] == pytest.approx(1.5, abs=0.25)
    assert seen["truth_age"] < 0.2 and seen["truth_q_norm"] == pytest.approx(1.0)
