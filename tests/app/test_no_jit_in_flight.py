"""No JIT in flight: from cold caches, every numba kernel compiles before the vehicle arms.

A fresh interpreter with an empty NUMBA_CACHE_DIR and an empty NMPC cache flies a mission
in the simulator; a numba compile listener notes the mission state at each compilation.
(A compilation in flight is a stall of tens to hundreds of milliseconds on the control path.)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

SCRIPT = r"""
import json, sys
import numba.core.event as ev
from app.mission import load_mission
from app.settings import load_settings
from app.simulate import fly_simulated
from sitl.world import load_world

seen, holder = [], {}

class Note(ev.Listener):
    def on_start(self, event):
        rt = holder.get("rt")
        d = event.data.get("dispatcher") if isinstance(event.data, dict) else None
        name = getattr(getattr(d, "py_func", None), "__qualname__", "?")
        seen.append((name, rt.state.value if rt is not None else "before the runtime"))

    def on_end(self, event):
        pass

ev.register("numba:compile", Note())
s = load_settings("sim").with_overrides({"nmpc": {"cache_dir": sys.argv[1]}})
m = load_mission("default").model_copy(update={"cruise_speed_m_s": 4.0})
res = fly_simulated(s, m, load_world("forest"), setup=lambda sim, fc, cam, rt, clock: holder.update(rt=rt))
print(json.dumps({"compiles": seen, "reached_goal": res.summary.reached_goal}))
"""

BEFORE_ARMING = {"before the runtime", "idle", "connecting"}


def test_every_kernel_compiles_before_arming(tmp_path: Path) -> None:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(tmp_path / "nmpc")],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["reached_goal"]
    assert res["compiles"], "cold caches, yet nothing compiled: the listener saw nothing"
    late = [c for c in res["compiles"] if c[1] not in BEFORE_ARMING]
    assert not late, late
