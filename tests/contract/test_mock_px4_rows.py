"""``rnav mock-px4`` does what PX4 SITL (SIH) did, row by row (sitl/README's table).

The same probes run against PX4 in tests/px4/test_px4_rows.py. Rows here: offboard accepted
right after one setpoint from an independent MAVSDK client; hover thrust 0.5 of its own; a
height estimate offset from the truth; a take-off complete
NAV_MC_ALT_RAD short of its altitude, held there. Offboard loss (RTL), the landing-detection delay and
the mode after the disarm are checked on whole flights in test_mavlink_flight.py.
"""

from __future__ import annotations

import asyncio
import os
import time
from pathlib import Path

import pytest

from tests.contract import autopilot_rows
from tests.contract.mavlink_helpers import mock_px4, read_truth


def test_an_independent_client_gets_offboard_after_one_setpoint(tmp_path: Path) -> None:
    with mock_px4(tmp_path) as (port, _truth):
        seen = asyncio.run(autopilot_rows.offboard_after_one_setpoint(f"udpin://127.0.0.1:{port}"))
    assert seen["start_result"] == "SUCCESS"
    assert seen["offboard_after_s"] is not None and seen["offboard_after_s"] < 1.5, seen  # 1 Hz heartbeat
    assert seen["disarmed"]


def test_hover_thrust_is_its_own(tmp_path: Path) -> None:
    with mock_px4(tmp_path) as (port, _truth):
        assert asyncio.run(autopilot_rows.hover_thrust(f"udpin://127.0.0.1:{port}")) == pytest.approx(0.5)


def test_the_height_estimate_is_offset_from_the_truth(tmp_path: Path) -> None:
    """On the ground (truth: down = 0) LOCAL_POSITION_NED says about 0.55 m up, with noise."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    with mock_px4(tmp_path) as (port, truth_path):
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, dialect="common")
        downs: list[float] = []
        t_end = time.monotonic() + 10.0
        while len(downs) < 100 and time.monotonic() < t_end:
            msg = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1.0)
            if msg is not None:
                downs.append(float(msg.z))
        conn.close()
        time.sleep(1.2)  # the truth log is rewritten every second
        truth = read_truth(truth_path)
    assert len(downs) == 100
    true_down = [row[3] for row in truth["trajectory"]]
    assert max(abs(d) for d in true_down) < 0.01  # it sat on the ground
    mean = sum(downs) / len(downs)
    assert mean == pytest.approx(-0.55, abs=0.05)
    assert max(downs) - min(downs) > 0.02  # noisy, not a constant


def test_a_takeoff_completes_nav_mc_alt_rad_short_and_holds_there(tmp_path: Path) -> None:
    with mock_px4(tmp_path) as (port, truth_path):
        seen = asyncio.run(autopilot_rows.takeoff_ends_short(f"udpin://127.0.0.1:{port}", 2.0))
    log = read_truth(truth_path)
    t, h = [row[0] for row in log["trajectory"]], [-row[3] for row in log["trajectory"]]
    truth = autopilot_rows.takeoff_truth([(float(tm), str(m)) for tm, m in log["modes"]], t, h)
    autopilot_rows.check_takeoff_ends_short(seen, truth, 2.0)
