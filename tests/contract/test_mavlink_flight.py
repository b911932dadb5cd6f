"""Full missions through MAVSDK against the MAVLink mock autopilot, and PX4's offboard-loss behaviour."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from app.fly import fly_against_mock_px4
from app.records.summary import FlightSummary
from app.settings import load_settings
from tests.contract.mavlink_helpers import mock_px4, read_truth
from tests.missions import straight_north

SHORT = straight_north(14.0)


def _modes(summary: FlightSummary) -> list[str]:
    out: list[str] = []
    for _t, m in summary.mock_px4.modes:
        if not out or out[-1] != m:
            out.append(m)
    return out


def _in_flight(act: Callable[..., None], after_s: float = 1.0) -> Callable[..., None]:
    """A ``fly`` setup hook: ``act(rt, fc, cam, clock)`` once the mission has flown ``after_s`` s."""

    def setup(rt, fc, cam, clock) -> None:
        async def later() -> None:
            while rt.state.value != "flying":  # noqa: ASYNC110 - polling the runtime's public state
                await asyncio.sleep(0.05)
            await asyncio.sleep(after_s)
            act(rt, fc, cam, clock)

        asyncio.get_running_loop().create_task(later())

    return setup


def test_full_mission_through_mavsdk_against_the_mock(tmp_path: Path) -> None:
    """Connect, arm, take off, offboard, avoid the poles, land, disarm; check what the autopilot received."""
    s = load_settings("sim")
    summary = fly_against_mock_px4(s, SHORT, "poles", tmp_path / "run", seed=1, mission_label="short")
    assert summary.mission_state == "done", summary.mission_reason
    assert summary.reached_goal and not summary.collided
    assert summary.min_clearance_m > 0.05
    modes = _modes(summary)
    assert modes[:4] == ["hold", "takeoff", "hold", "offboard"]
    assert "land" in modes[modes.index("offboard") :]
    t = np.array(summary.mock_px4.setpoint_t_s)
    offboard_t = next(tt for tt, m in summary.mock_px4.modes if m == "offboard")
    land_t = [tt for tt, m in summary.mock_px4.modes if m == "land"][-1]
    inside = t[(t > offboard_t) & (t < land_t - 0.1)]
    gaps = np.diff(inside)
    rate = len(inside) / (inside[-1] - inside[0])
    # The stream never starved (half its rate: on a loaded 2-core machine it measured 78-99 Hz
    # of 100; the real-time figures themselves are the PX4 campaign's, sitl/README).
    assert rate > 0.5 * s.runtime.setpoint_rate_hz
    assert gaps.max() < s.runtime.setpoint_max_age_s + 0.03  # no gap longer than the limit (plus scheduling slack)
    assert summary.mock_px4.malformed == 0


def test_control_loop_death_is_noticed_and_the_vehicle_lands(tmp_path: Path) -> None:
    """rnav's control loop dies in flight: the streamer bridges, then (a sustained stall)
    stops commanding and lands; the vehicle ends landed and disarmed."""
    s = load_settings("sim")
    killed: dict[str, float] = {}

    def kill_control(rt, fc, cam, clock) -> None:
        for t in rt._tasks:
            if t.get_name() == "control":
                t.cancel()
                killed["t"] = clock.now()

    summary = fly_against_mock_px4(s, SHORT, "empty", tmp_path / "run", setup=_in_flight(kill_control))
    assert killed
    assert summary.mission_state == "aborted"
    assert "setpoint_stale" in summary.faults
    modes = _modes(summary)
    i = modes.index("offboard")
    assert "land" in modes[i + 1 : i + 3], modes  # rnav commanded the landing (perhaps via the driver's hold)
    assert any(e["kind"] == "disarmed" for e in summary.mock_px4.events)
    assert not summary.collided


def test_a_perception_process_that_dies_in_flight_brakes_then_lands(tmp_path: Path) -> None:
    """The perception process (camera, network, perception) is killed in flight: the parent
    reports it, its risk points go stale, the supervisor brakes to hover, then lands; the
    vehicle ends landed and disarmed, hitting nothing."""
    s = load_settings("sim")
    assert s.runtime.perception_process
    killed: dict[str, float] = {}

    def kill_perception(rt, fc, cam, clock) -> None:
        cam._proc.kill()
        killed["t"] = clock.now()

    summary = fly_against_mock_px4(s, SHORT, "poles", tmp_path / "run", setup=_in_flight(kill_perception))
    assert killed
    assert not summary.reached_goal
    assert "perception_process" in summary.faults
    modes = _modes(summary)
    assert "land" in modes[modes.index("offboard") + 1 :], modes
    assert any(e["kind"] == "disarmed" for e in summary.mock_px4.events)
    assert not summary.collided


@pytest.mark.slow
def _fly_then_signal(tmp_path: Path, sig: signal.Signals, after_s: float = 3.0) -> tuple[dict, int]:
    """``rnav fly`` against ``rnav mock-px4``; ``sig`` 1 s into offboard. (truth log, exit code)."""
    cfg = tmp_path / "cfg.yaml"
    with mock_px4(tmp_path) as (port, truth_path):
        cfg.write_text(
            "drivers: {flight_controller: mavsdk, camera: mock, "
            f"mavsdk: {{address: 'udpin://127.0.0.1:{port}'}}}}\n"
            "perception: {depth_net: {backend: simulated}}\n"
        )
        mission = tmp_path / "m.yaml"
        mission.write_text("name: long\ncruise_speed_m_s: 1.0\nwaypoints: [{north_m: 30, east_m: 0, down_m: -1.5}]\n")
        proc = subprocess.Popen(
            [
                *(sys.executable, "-m", "app", "fly", "--mission", str(mission), "--config", str(cfg)),
                *("--camera", "mock", "--world", "empty", "--out", str(tmp_path / "flights"), "-q", "--no-report"),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=dict(os.environ),
        )
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end:
            time.sleep(0.2)
            if truth_path.exists() and any(m == "offboard" for _t, m in read_truth(truth_path)["modes"]):
                break
        time.sleep(1.0)
        proc.send_signal(sig)
        rc = proc.wait(40)
        time.sleep(after_s)  # COM_OF_LOSS_T (0.3 s, set by rnav), then the failsafe's return and landing
        truth = read_truth(truth_path)
    return truth, rc


def test_sigterm_lands_disarms_and_exits_cleanly(tmp_path: Path) -> None:
    """systemd's stop mid-flight: rnav commands the landing itself at once, waits for the
    disarm, writes its record, exits (no failsafe needed)."""
    truth, rc = _fly_then_signal(tmp_path, signal.SIGTERM)
    assert rc == 3  # the mission did not finish: aborted, not a crash
    modes = [m for _t, m in truth["modes"]]
    i = modes.index("offboard")
    assert modes[i + 1] == "land", modes
    assert any(e["kind"] == "disarmed" for e in truth["events"])
    assert not [e for e in truth["events"] if e["kind"] == "failsafe"]
    assert (tmp_path / "flights").exists() and list((tmp_path / "flights").rglob("summary.json"))


def test_sigkill_leaves_the_autopilot_to_its_offboard_loss_failsafe(tmp_path: Path) -> None:
    """rnav killed mid-flight: the mock autopilot's own COM_OF_LOSS_T failsafe starts 0.3 s
    after the last setpoint (rnav set COM_OF_LOSS_T, PX4's default 1 s, before arming) and,
    as PX4 without RC, returns (climb, home) and lands; the disarm comes seconds after the
    touchdown (PX4's landing detection) and the mode then goes back to OFFBOARD (as PX4's did)."""
    truth, _rc = _fly_then_signal(tmp_path, signal.SIGKILL, after_s=22.0)
    modes = [m for _t, m in truth["modes"]]
    i = modes.index("offboard")
    assert modes[i + 1 :] == ["return", "land", "offboard"], modes
    ev = truth["events"]
    t_disarm = next(e["t_s"] for e in ev if e["kind"] == "disarmed")
    traj = [r for r in truth["trajectory"] if r[0] < t_disarm]
    t_touch = next(r[0] for r in reversed(traj) if r[3] < -0.05)  # last moment 5 cm up
    assert t_disarm - t_touch > 3.0  # landing detection: seconds, not instant
    assert max(-r[3] for r in traj) > 4.5  # the return climbed to RTL altitude
    fs = [e for e in truth["events"] if e["kind"] == "failsafe"]
    assert fs, truth["events"]
    last_sp = truth["setpoint_t_s"][-1]
    assert fs[0]["t_s"] - last_sp == pytest.approx(0.3, abs=0.1)
    kinds = [e["kind"] for e in truth["events"]]
    assert kinds.index("param") < kinds.index("armed")
    assert truth["events"][kinds.index("param")]["detail"] == "COM_OF_LOSS_T=0.3"
