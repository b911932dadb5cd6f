"""Fly from cold caches in a fresh interpreter and note every numba compilation (shared by
the no-JIT-in-flight tests): an empty NUMBA_CACHE_DIR (inherited by any process the flight
spawns) and an empty NMPC cache; a compile listener records the runtime's mission state at
each compilation of this interpreter."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

LISTENER = r"""
import json, sys
from pathlib import Path
import numba.core.event as ev
from app.settings import load_settings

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
out = Path(sys.argv[2])
"""

#: Mission states in which a compilation is harmless (nothing has armed yet).
BEFORE_ARMING = {"before the runtime", "idle", "connecting"}


def fly_cold(tmp_path: Path, flight: str, timeout_s: float = 900.0) -> dict[str, Any]:
    """Run ``flight`` (Python source after :data:`LISTENER`: it has ``s``, the settings, ``out``,
    a folder, and ``holder``, to be given the Runtime as ``holder["rt"]``; it prints one JSON
    line, which should carry ``seen``, the compilations) in a fresh interpreter; its JSON."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    out = subprocess.run(
        [sys.executable, "-c", LISTENER + flight, str(tmp_path / "nmpc"), str(tmp_path / "run")],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])
