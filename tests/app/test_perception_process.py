"""Perception in a process of its own (app/flight/perception_process.py): the state rings,
and the child itself (pose camera, both loops) seen from the parent."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from app.core.types import VehicleState
from app.flight.perception_process import PerceptionProcess, StateRing
from app.settings import load_settings


def _state(t: float) -> VehicleState:
    return VehicleState(t, np.array([t, 2 * t, -1.5]), np.array([1.0, 0, 0]), np.array([1.0, 0, 0, 0]), np.zeros(3))


def test_the_state_ring_hands_over_every_state_in_order() -> None:
    ring = StateRing.create(rows=16)
    reader = StateRing.attach(ring.name, 16)
    try:
        for i in range(5):
            ring.write(_state(0.01 * i))
        got = reader.read_new()
        assert [round(s.t_s, 6) for s in got] == [0.0, 0.01, 0.02, 0.03, 0.04]
        np.testing.assert_allclose(got[3].p_world_m, [0.03, 0.06, -1.5])
        assert reader.read_new() == []  # nothing new
        ring.write(_state(0.05))
        assert [round(s.t_s, 6) for s in reader.read_new()] == [0.05]
    finally:
        reader.close()
        ring.close()


def test_a_lapped_reader_gets_only_rows_the_writer_has_not_overwritten() -> None:
    ring = StateRing.create(rows=8)
    reader = StateRing.attach(ring.name, 8)
    try:
        for i in range(30):
            ring.write(_state(float(i)))
        got = reader.read_new()
        # The newest rows but one (the row the next write takes may be torn: skipped).
        assert [st.t_s for st in got] == [float(i) for i in range(23, 30)]
        for st in got:  # each row whole: p belongs to t
            np.testing.assert_allclose(st.p_world_m, [st.t_s, 2 * st.t_s, -1.5])
    finally:
        reader.close()
        ring.close()


@pytest.mark.realtime
def test_the_child_renders_perceives_and_returns_risk_points_then_ends_when_told() -> None:
    """A pose camera in the poles world, 2 m short of the first pole (within the sensed range), flying north at 2 m/s:
    the child returns results with risk points from both loops, its network's time, and
    ends on stop; its rings are released."""
    s = load_settings("sim")
    p, v, q = np.array([4.0, 0.0, -1.5]), np.array([2.0, 0.0, 0.0]), np.array([1.0, 0, 0, 0])

    async def main() -> tuple[dict[str, int], int, bool]:
        loop = asyncio.get_running_loop()
        proc = PerceptionProcess(s, "mock", "poles", start_timeout_s=240.0)
        await proc.start()
        counts = {"raw": 0, "completed": 0, "network_ms": 0}
        points = 0
        t_end = loop.time() + 20.0
        try:
            while loop.time() < t_end and (counts["raw"] < 5 or counts["completed"] < 3):
                proc.put_state(VehicleState(loop.time(), p, v, q, np.zeros(3)))  # the pose held, moving
                try:
                    msg = await asyncio.wait_for(proc.next_message(), 0.005)
                except asyncio.TimeoutError:
                    continue
                if msg[0] == "result":
                    counts[msg[1]] += 1
                    points = max(points, len(msg[3].points))
                elif msg[0] == "network_ms":
                    counts["network_ms"] += 1
                else:
                    assert msg[0] == "episode", msg
        finally:
            await proc.stop()
        return counts, points, proc.alive

    counts, points, alive = asyncio.run(main())
    assert counts["raw"] >= 5 and counts["completed"] >= 3, counts
    assert counts["network_ms"] >= 3
    assert points > 0  # the poles ahead are risks
    assert not alive


@pytest.mark.realtime
def test_a_child_that_dies_is_reported_to_the_parent() -> None:
    s = load_settings("sim")

    async def main() -> tuple[tuple, str | None]:
        proc = PerceptionProcess(s, "mock", "empty", start_timeout_s=240.0)
        await proc.start()
        try:
            proc._proc.kill()
            while True:
                msg = await asyncio.wait_for(proc.next_message(), 10.0)
                if msg[0] == "exit":
                    return msg, proc.exit_reason
        finally:
            await proc.stop()

    msg, why = asyncio.run(main())
    assert "exited" in msg[1] and why == msg[1]


@pytest.mark.parametrize(
    ("world", "why"), [(None, "needs --world"), ("crossing", "MAVLink"), ("no_such_world", "no_such_world")]
)
def test_a_wrong_pose_camera_world_fails_before_the_child_starts(world: str | None, why: str) -> None:
    """rnav fly --camera mock: no world, a moving one, or an unknown one is refused at build
    time, in this process, naming what is wrong (not as a child that never reports ready)."""
    from app.compose import build
    from drivers.clock import Clock

    s = load_settings("sim_mavlink")
    assert s.runtime.perception_process
    with pytest.raises((ValueError, FileNotFoundError)) as e:
        build(s, "fly", Clock(), camera="mock", world=world)
    assert why in str(e.value)
