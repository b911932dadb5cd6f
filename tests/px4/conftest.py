"""tests/px4: rnav against PX4 SITL with the SIH quadrotor, judged from PX4's own log.

Run with ``make test-px4 PX4_BUILD=.../PX4-Autopilot/build/px4_sitl_default`` (marker
``px4_sitl``; ``make test`` deselects it). Without ``PX4_BUILD`` every test here is skipped,
saying so. Each flight starts a fresh PX4 (one at a time: it owns udp 14540 and 14550).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def px4_build() -> Path:
    b = os.environ.get("PX4_BUILD")
    if not b:
        pytest.skip("PX4_BUILD is not set: it names a PX4 SITL build (.../build/px4_sitl_default); see sitl/README.md")
    p = Path(b)
    if not (p / "bin" / "px4").exists():
        pytest.skip(f"PX4_BUILD={b} has no bin/px4: build it with `make px4_sitl sihsim_quadx` (sitl/README.md)")
    return p
