"""The lock-step clock and the supervisor's policy (pure, clock passed in)."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from app.flight.supervisor import Action, Inputs, Limits, decide
from drivers.clock import Clock, LockstepDeadlock, run


def test_lockstep_time_jumps_to_deadlines() -> None:
    async def main(clock: Clock) -> list[float]:
        seen = []
        t_next = clock.now()
        for _ in range(5):
            t_next += 0.25
            await clock.sleep_until(t_next)
            seen.append(clock.now())
        await clock.sleep(100.0)
        seen.append(clock.now())
        return seen

    wall = time.perf_counter()
    seen = run(main, lockstep=True)
    assert seen == pytest.approx([0.25, 0.5, 0.75, 1.0, 1.25, 101.25])
    assert time.perf_counter() - wall < 2.0


def test_lockstep_offload_charges_the_modelled_latency() -> None:
    async def main(clock: Clock) -> tuple[int, float]:
        out = await clock.offload(lambda a, b: a + b, 2, 3, sim_latency_s=0.019)
        return out, clock.now()

    assert run(main, lockstep=True) == (5, pytest.approx(0.019))


def test_wall_clock_offload_runs_each_lane_on_its_own_threads_at_its_priority() -> None:
    """The NMPC's lane keeps the process's nice value; perception and the pose camera run
    niced, on other threads, so a control step never queues behind a frame; the switch
    interval holds for the run only."""
    import os
    import sys
    import threading

    def who() -> tuple[str, int]:
        return threading.current_thread().name, os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    base = os.getpriority(os.PRIO_PROCESS, 0)
    before = sys.getswitchinterval()

    async def main(clock: Clock) -> tuple[tuple[str, int], tuple[str, int], float]:
        control = await clock.offload(who, lane="control")
        background = await clock.offload(who)
        return control, background, sys.getswitchinterval()

    control, background, interval = run(main, lockstep=False, switch_interval_s=0.0005, background_nice=7)
    assert control[0].startswith("rnav-control") and control[1] == base
    assert background[0].startswith("rnav-background") and background[1] == min(base + 7, 19)
    assert interval == pytest.approx(0.0005)
    assert sys.getswitchinterval() == pytest.approx(before)


def test_lockstep_reports_a_deadlock_instead_of_hanging() -> None:
    async def main(clock: Clock) -> None:
        await asyncio.Event().wait()  # nothing will ever set it, and no timer is pending

    with pytest.raises(LockstepDeadlock, match="no task waits on time"):
        run(main, lockstep=True)


LIM = Limits(state_max_age_s=0.05, perception_hover_age_s=0.25, perception_land_age_s=2.0, nmpc_fail_steps=3)


def _inp(**kw: object) -> Inputs:
    base: dict = dict(
        now_s=10.0,
        state_t_s=9.99,
        state_finite=True,
        state_jump_m=0.0,
        perception_t_s=9.98,
        nmpc_ok=True,
        nmpc_fail_streak=0,
    )
    base.update(kw)
    return Inputs(**base)


@pytest.mark.parametrize(
    ("kw", "action"),
    [
        ({}, Action.NORMAL),
        ({"perception_t_s": 9.7}, Action.BRAKE),
        ({"perception_t_s": 7.9}, Action.LAND),
        ({"perception_t_s": None}, Action.LAND),
        ({"nmpc_ok": False, "nmpc_fail_streak": 1}, Action.BRIDGE),
        ({"nmpc_ok": False, "nmpc_fail_streak": 4}, Action.BRAKE_FALLBACK),
        ({"state_t_s": 9.9}, Action.BRIDGE),  # 100 ms late: bridged, not a stop
        ({"state_t_s": 9.7}, Action.STOP),  # 300 ms: past state_stop_age_s
        ({"state_t_s": None}, Action.STOP),
        ({"state_finite": False}, Action.STOP),
        ({"state_jump_m": 5.0}, Action.STOP),
        ({"link_ok": False}, Action.STOP),
        ({"pilot_override": True, "perception_t_s": 0.0}, Action.STOP),
        ({"brake_requested": True}, Action.BRAKE),
        ({"thrust_needed_ratio": 2.4}, Action.LAND),  # over thrust_loss_ratio (2): thrust lost
        ({"thrust_needed_ratio": 1.5}, Action.NORMAL),
        ({"thrust_needed_ratio": math.nan}, Action.NORMAL),  # not measured: no decision on it
        ({"thrust_needed_ratio": 2.4, "state_finite": False}, Action.STOP),
    ],
)
def test_decide(kw: dict, action: Action) -> None:
    d = decide(_inp(**kw), LIM)
    assert d.action == action
    assert (action == Action.NORMAL) == (not d.reasons)


def test_the_most_severe_reason_wins() -> None:
    d = decide(_inp(state_t_s=None, perception_t_s=None, nmpc_ok=False, nmpc_fail_streak=10), LIM)
    assert d.action == Action.STOP
    assert math.isinf(LIM.perception_land_age_s) is False


def test_goal_blocked_when_a_risk_point_is_within_r_safe_of_it() -> None:
    from app.flight.supervisor import goal_blocked

    goal = np.array([10.0, 0.0, -1.5])
    assert not goal_blocked(goal, np.zeros((0, 3)), 0.5)
    pts = np.array([[5.0, 0.0, -1.5], [10.0, 0.49, -1.5]])
    assert goal_blocked(goal, pts, 0.5)
    assert not goal_blocked(goal, pts[:1], 0.5)
    assert not goal_blocked(goal, np.array([[10.0, 0.51, -1.5]]), 0.5)


def test_lockstep_overlap_runs_beside_the_other_tasks_and_returns_at_the_same_simulated_time() -> None:
    """``offload(..., overlap=True)``: the work runs on a worker thread while its modelled
    latency passes and the other tasks go on; it returns when an inline call would (the
    result, the simulated time), calls run in the order made, an exception comes at the end
    of the latency."""
    import threading

    ran: list[tuple[str, str]] = []

    def work(name: str) -> str:
        ran.append((name, threading.current_thread().name))
        return name.upper()

    def fail() -> None:
        raise ValueError("network down")

    async def ticker(clock: Clock, seen: list[float]) -> None:
        for _ in range(4):
            await clock.sleep(0.005)
            seen.append(clock.now())

    async def main(clock: Clock) -> tuple[str, str, float, list[float], float]:
        seen: list[float] = []
        tick = asyncio.create_task(ticker(clock, seen))
        a, b = await asyncio.gather(
            clock.offload(work, "a", sim_latency_s=0.019, overlap=True),
            clock.offload(work, "b", sim_latency_s=0.019, overlap=True),
        )
        t_done = clock.now()
        await tick
        with pytest.raises(ValueError, match="network down"):
            await clock.offload(fail, sim_latency_s=0.01, overlap=True)
        return a, b, t_done, seen, clock.now()

    a, b, t_done, seen, t_fail = run(main, lockstep=True)
    assert (a, b) == ("A", "B")
    assert t_done == pytest.approx(0.019)
    assert seen == pytest.approx([0.005, 0.010, 0.015, 0.020])  # the ticker went on meanwhile
    assert [r[0] for r in ran] == ["a", "b"]
    assert all(r[1].startswith("rnav-overlap") for r in ran)
    assert t_fail == pytest.approx(0.03)  # the failure came after its latency
