"""rnav flies PX4 SITL (SIH) right and always ends safe, judged from PX4's log (SIH's truth).

Missions: ``rnav fly --mission default --config sim_mavlink --camera mock --world W`` in its
own process, default settings. Failures: SIGKILL and SIGTERM mid-flight, a take-off that
times out, a 60 ms stall. What each must end in is sitl/README's failure table.
"""

from __future__ import annotations

import asyncio
import math
import signal
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest

from sitl.px4_sih import fly_px4, px4_sih

pytestmark = pytest.mark.px4_sitl


def _flight_ok(v: dict[str, Any]) -> None:
    assert v["offboard_s"] > 5.0
    assert v["offboard_min_true_height_m"] > 0.3, v
    assert v["on_ground_offboard_s"] == 0.0, v
    assert v["min_clearance_m"] > 0.3, v  # true centre-to-surface distance
    assert v["ended_disarmed"], v


@pytest.mark.parametrize("world", ["empty", "poles", "forest"])
def test_mission_reaches_the_goal_and_lands(px4_build: Path, tmp_path: Path, world: str) -> None:
    f = fly_px4(px4_build, world, tmp_path)
    assert f.rc == 0, (tmp_path / "rnav.log").read_text()[-3000:]
    assert f.summary["reached_goal"] and f.summary["mission_state"] == "done"
    assert f.verdict["mode_after_offboard"] == "land"
    # The simulated autopilot's rate response (SIH_SETPOINT_DELAY_S, SIH_RATE_BANDWIDTH_1_S)
    # stands for this: keep them together (76-116 ms in the campaign of 93f2668).
    assert 70.0 < f.verdict["rate_lag_ms"] < 125.0, f.verdict["rate_lag_ms"]
    _flight_ok(f.verdict)


def test_sigkill_mid_flight_px4_returns_and_lands(px4_build: Path, tmp_path: Path) -> None:
    """rnav gone without a word: PX4's offboard-loss failsafe (COM_OF_LOSS_T 0.3 s, set by rnav's
    preflight) within 0.5 s of the last setpoint; without RC that is RTL, which lands and disarms."""
    f = fly_px4(px4_build, "empty", tmp_path, signal_after_offboard_s=(signal.SIGKILL, 2.0))
    v = f.verdict
    assert v["mode_after_offboard"] == "rtl", v["modes"]
    assert v["failsafe_after_last_setpoint_s"] < 0.5, v
    assert v["ended_disarmed"], v
    assert v["min_clearance_m"] > 0.3


def test_sigterm_mid_flight_rnav_lands_and_disarms(px4_build: Path, tmp_path: Path) -> None:
    f = fly_px4(px4_build, "poles", tmp_path, signal_after_offboard_s=(signal.SIGTERM, 2.0))
    v = f.verdict
    assert f.rc == 3  # aborted, not a crash
    assert v["mode_after_offboard"] == "land", v["modes"]
    assert v["failsafe_after_last_setpoint_s"] < 0.5, v
    assert v["ended_disarmed"], v


def test_takeoff_timeout_lands(px4_build: Path, tmp_path: Path) -> None:
    """Take-off not confirmed in time (here: a 2 s timeout): rnav lands; PX4 ends disarmed."""
    f = fly_px4(px4_build, "empty", tmp_path, extra_config="runtime: {takeoff_timeout_s: 2.0}")
    v = f.verdict
    assert f.summary["mission_state"] == "failed" and "takeoff" in f.summary["mission_reason"]
    assert "offboard" not in v["modes"] and "land" in v["modes"], v["modes"]
    assert v["ended_disarmed"], v


class _StallOnce:
    """The NMPC, but one step (``at_s`` after the first one in offboard) takes ``stall_s`` more."""

    def __init__(self, nmpc: Any, rt: Any, stall_s: float, at_s: float) -> None:
        self._nmpc, self._rt, self.stall_s, self.at_s = nmpc, rt, stall_s, at_s
        self._t0: float | None = None
        self.stalled_at: float | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._nmpc, name)

    def step(self, *args: Any) -> Any:
        if self._rt.state.value == "flying" and self.stalled_at is None:
            now = time.monotonic()
            self._t0 = self._t0 or now
            if now - self._t0 > self.at_s:
                self.stalled_at = now
                time.sleep(self.stall_s)
        return self._nmpc.step(*args)


@pytest.mark.parametrize("where", ["nmpc_step", "event_loop"])
def test_a_60_ms_stall_mid_flight_is_bridged(px4_build: Path, tmp_path: Path, where: str) -> None:
    """One 60 ms stall (an NMPC step in its worker thread, or the whole event loop blocked)
    3 s into offboard: bridged, the mission goes on to the goal."""
    from app.fly import fly
    from app.mission import load_mission
    from app.settings import load_settings

    stalls: list[Any] = []

    def setup(rt: Any, fc: Any, cam: Any, clock: Any) -> None:
        if where == "nmpc_step":
            rt.nmpc = _StallOnce(rt.nmpc, rt, 0.06, 3.0)
            stalls.append(rt.nmpc)
            return

        async def block() -> None:
            while rt.state.value != "flying":  # noqa: ASYNC110 - polling the runtime's public state
                await asyncio.sleep(0.05)
            await asyncio.sleep(3.0)
            time.sleep(0.06)  # noqa: ASYNC251 - the stall being injected
            stalls.append(time.monotonic())

        asyncio.get_running_loop().create_task(block())

    # thrust_to_weight as SIH's (1 / MPC_THR_HOVER): the NMPC is not built again at the
    # preflight, so the one wrapped here is the one that flies.
    s = load_settings("sim_mavlink").with_overrides({"vehicle": {"thrust_to_weight": 2.0}})
    with px4_sih(px4_build, tmp_path / "px4.log"):
        _summary, outcome = fly(
            s,
            load_mission("default"),
            tmp_path / "flight",
            camera="mock",
            world="empty",
            setup=setup,
        )
    assert stalls and (where == "event_loop" or stalls[0].stalled_at is not None)
    assert "setpoint_stale" not in outcome.faults and "stop" not in outcome.faults, outcome.faults
    assert outcome.state.value == "done" and outcome.reached_goal
    assert not math.isnan(outcome.t_goal_s)


def _fly_and_act(
    px4_build: Path,
    tmp_path: Path,
    world: str,
    after_s: float,
    act: Callable[[Any, Any, Any], Awaitable[None]],
    params: dict[str, float] | None = None,
) -> tuple[Any, dict[str, Any], list[float]]:
    """Fly the default mission against a fresh PX4 SIH (``params`` set over its ground-station
    link first); ``after_s`` into offboard, ``await act(rt, fc, cam)``; wait for PX4's disarm.
    Returns (rnav's outcome, PX4's verdict, [when acted])."""
    from app.fly import fly
    from app.mission import load_mission
    from app.settings import load_settings
    from sitl.px4_sih import set_px4_params, wait_px4
    from sitl.px4log import judge_ulog, newest_ulog
    from sitl.world import load_world

    acted: list[float] = []

    def setup(rt: Any, fc: Any, cam: Any, clock: Any) -> None:
        async def later() -> None:
            while rt.state.value != "flying":  # noqa: ASYNC110 - polling the runtime's public state
                await asyncio.sleep(0.05)
            await asyncio.sleep(after_s)
            await act(rt, fc, cam)
            acted.append(time.monotonic())

        asyncio.get_running_loop().create_task(later())

    t0 = time.time()
    with px4_sih(px4_build, tmp_path / "px4.log"):
        if params:
            set_px4_params(params)
        _summary, outcome = fly(
            load_settings("sim_mavlink"),
            load_mission("default"),
            tmp_path / "flight",
            camera="mock",
            world=world,
            setup=setup,
        )
        wait_px4("disarmed", 60.0)
    ulg = newest_ulog(px4_build, t0)
    assert ulg is not None
    return outcome, judge_ulog(ulg, load_world(world)).as_dict(), acted


def test_lost_thrust_that_cannot_hover_rnav_lands(px4_build: Path, tmp_path: Path) -> None:
    """SIH's motors lose 58 % of their thrust 3 s into offboard (``SIH_T_MAX`` 5 -> 2.1 N, set
    over rnav's own link: full thrust lifts 0.84 of the weight): the vehicle sinks; rnav lands,
    from the air (its thrust watch: at full thrust hovering needs 2.4 x MPC_THR_HOVER 0.5) or
    from the ground (held there while commanding a climb); PX4 disarms."""

    async def weaken(rt: Any, fc: Any, cam: Any) -> None:
        await fc.set_param("SIH_T_MAX", 2.1)

    outcome, v, acted = _fly_and_act(px4_build, tmp_path, "empty", 3.0, weaken)
    assert acted
    assert outcome.state.value == "aborted", (outcome.state, outcome.reason)
    assert "thrust lost" in outcome.reason or "on the ground" in outcome.reason, outcome.reason
    assert "land" in v["modes"] and v["ended_disarmed"], v


def test_lost_thrust_in_the_air_rnav_lands(px4_build: Path, tmp_path: Path) -> None:
    """The mock's ``thrust_loss`` fault on PX4: SIH made a thrust-to-weight-4 vehicle before
    take-off (``SIH_T_MAX`` 10 N, ``MPC_THR_HOVER`` 0.25, over the ground-station link); 3 s
    into offboard its motors lose 58 % (4.2 N): it can still hover, at 0.6, 2.4 x what PX4 and
    rnav were told. rnav's thrust watch lands it from the air, not on the ground; PX4 disarms."""

    async def weaken(rt: Any, fc: Any, cam: Any) -> None:
        await fc.set_param("SIH_T_MAX", 4.2)

    params = {"SIH_T_MAX": 10.0, "MPC_THR_HOVER": 0.25}
    outcome, v, acted = _fly_and_act(px4_build, tmp_path, "empty", 3.0, weaken, params=params)
    assert acted
    assert outcome.state.value == "aborted" and "thrust lost" in outcome.reason, (outcome.state, outcome.reason)
    assert "land" in v["modes"] and v["ended_disarmed"], v
    assert v["on_ground_offboard_s"] == 0.0, v


def test_a_perception_process_that_dies_mid_flight_brakes_then_lands(px4_build: Path, tmp_path: Path) -> None:
    """The perception process (camera, network, perception) killed 2 s into offboard in the
    poles: its points go stale, rnav brakes to hover, then lands; PX4 disarms; nothing hit."""

    async def kill(rt: Any, fc: Any, cam: Any) -> None:
        cam._proc.kill()

    outcome, v, acted = _fly_and_act(px4_build, tmp_path, "poles", 2.0, kill)
    assert acted
    assert "perception_process" in outcome.faults and not outcome.reached_goal, outcome.faults
    assert "land" in v["modes"][v["modes"].index("offboard") :] and v["ended_disarmed"], v
    assert v["min_clearance_m"] > 0.3, v
