"""No JIT in flight with perception in its own process: from cold caches, nothing compiles
after arming, neither in the control process nor in the perception process.

A fresh interpreter with empty caches (tests/jit_probe.py; NUMBA_CACHE_DIR is inherited by
the spawned perception process and by ``rnav mock-px4``) flies a mission through MAVSDK
against the mock. The listener notes the parent's compilations; the perception process
reports its own after it was ready (``jit`` events in the record).
"""

from __future__ import annotations

from pathlib import Path

from app.flight.perception_process import _JitWatch
from tests.jit_probe import BEFORE_ARMING, fly_cold

FLIGHT = r"""
from app.fly import fly_against_mock_px4
from tests.missions import straight_north

assert s.runtime.perception_process
summary = fly_against_mock_px4(
    s, straight_north(14.0), "poles", out, seed=1, setup=lambda rt, fc, cam, clock: holder.update(rt=rt)
)
events = json.loads((out / "record.json").read_text())["events"]
print(json.dumps({"compiles": seen, "events": events, "reached_goal": summary.reached_goal}))
"""


def test_nothing_compiles_after_arming_in_either_process(tmp_path: Path) -> None:
    res = fly_cold(tmp_path, FLIGHT)
    assert res["reached_goal"]
    assert res["compiles"], "cold caches, yet nothing compiled in the parent: the listener saw nothing"
    late = [c for c in res["compiles"] if c[1] not in BEFORE_ARMING]
    assert not late, late
    ev = res["events"]
    t_arm = next(e["t_s"] for e in ev if e["kind"] == "mission" and e.get("state") == "arming")
    # The child compiles everything in its warm-up, before it says ready (nothing is reported
    # today); what compiled after that and before the flight is kept for the record.
    late_child = [e for e in ev if e["kind"] == "jit" and e["t_s"] >= t_arm]
    assert not late_child, late_child


def test_the_jit_watch_sees_a_compilation() -> None:
    """What the perception process reports with: a kernel compiled after start() is named."""
    import numba

    watch = _JitWatch()
    watch.start()

    @numba.njit(cache=False)
    def fresh_kernel(x: float) -> float:
        return x + 1.0

    assert fresh_kernel(1.0) == 2.0
    assert any("fresh_kernel" in n for n in watch.take())
    assert watch.take() == []
