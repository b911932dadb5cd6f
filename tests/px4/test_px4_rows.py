"""PX4 SITL (SIH) does what rnav and its mock assume, row by row (sitl/README's table).

The same probes as tests/contract/test_mock_px4_rows.py, against PX4.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import pytest

from sitl.px4_sih import px4_sih
from tests.contract import autopilot_rows

pytestmark = pytest.mark.px4_sitl

ADDRESS = "udpin://0.0.0.0:14540"


def test_an_independent_client_gets_offboard_after_one_setpoint(px4_build: Path, tmp_path: Path) -> None:
    with px4_sih(px4_build, tmp_path / "px4.log"):
        seen = asyncio.run(autopilot_rows.offboard_after_one_setpoint(ADDRESS))
    assert seen["start_result"] == "SUCCESS"
    assert seen["offboard_after_s"] is not None and seen["offboard_after_s"] < 1.5, seen  # 1 Hz heartbeat
    assert seen["disarmed"]


def test_hover_thrust_is_half(px4_build: Path, tmp_path: Path) -> None:
    with px4_sih(px4_build, tmp_path / "px4.log"):
        assert asyncio.run(autopilot_rows.hover_thrust(ADDRESS)) == pytest.approx(0.5)


def test_a_takeoff_completes_nav_mc_alt_rad_short_and_holds_there(px4_build: Path, tmp_path: Path) -> None:
    from sitl.px4log import modes_and_true_height, newest_ulog

    t0 = time.time()
    with px4_sih(px4_build, tmp_path / "px4.log"):
        seen = asyncio.run(autopilot_rows.takeoff_ends_short(ADDRESS, 2.0))
    log = newest_ulog(px4_build, after_unix_s=t0)
    assert log is not None, "PX4 wrote no ULog"
    truth = autopilot_rows.takeoff_truth(*modes_and_true_height(log))
    autopilot_rows.check_takeoff_ends_short(seen, truth, 2.0)
