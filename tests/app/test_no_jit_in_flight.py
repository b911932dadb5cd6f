"""No JIT in flight: from cold caches, every numba kernel compiles before the vehicle arms.

A fresh interpreter with an empty NUMBA_CACHE_DIR and an empty NMPC cache flies a mission
in the simulator; a numba compile listener notes the mission state at each compilation.
(A compilation in flight is a stall of tens to hundreds of milliseconds on the control path.)
"""

from __future__ import annotations

from pathlib import Path

from tests.jit_probe import BEFORE_ARMING, fly_cold

FLIGHT = r"""
from app.mission import load_mission
from app.simulate import fly_simulated
from sitl.world import load_world

m = load_mission("default").model_copy(update={"cruise_speed_m_s": 4.0})
res = fly_simulated(s, m, load_world("forest"), setup=lambda sim, fc, cam, rt, clock: holder.update(rt=rt))
print(json.dumps({"compiles": seen, "reached_goal": res.summary.reached_goal}))
"""


def test_every_kernel_compiles_before_arming(tmp_path: Path) -> None:
    res = fly_cold(tmp_path, FLIGHT, timeout_s=600)
    assert res["reached_goal"]
    assert res["compiles"], "cold caches, yet nothing compiled: the listener saw nothing"
    late = [c for c in res["compiles"] if c[1] not in BEFORE_ARMING]
    assert not late, late
