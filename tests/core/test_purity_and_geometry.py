"""app/core stays pure; frames and rotations are consistent."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from app.core.geometry import euler_to_quat, quat_mul, quat_to_euler, quat_to_rot, rot_to_quat, rot_to_quat_batch

CORE = Path(__file__).resolve().parents[2] / "app" / "core"
FORBIDDEN = {"asyncio", "mavsdk", "pyrealsense2", "drivers", "pymavlink", "fastapi", "uvicorn", "sitl"}


@pytest.mark.parametrize("path", sorted(CORE.rglob("*.py")), ids=lambda p: str(p.relative_to(CORE)))
def test_core_imports_nothing_impure(path: Path) -> None:
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module]
        for n in names:
            assert n.split(".")[0] not in FORBIDDEN, f"{path.name} imports {n}"


def test_quaternion_round_trips(rng: np.random.Generator) -> None:
    for _ in range(50):
        r, p, y = rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2), rng.uniform(-3, 3)
        q = euler_to_quat(r, p, y)
        np.testing.assert_allclose(quat_to_euler(q), (r, p, y), atol=1e-9)
        R = quat_to_rot(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        q2 = rot_to_quat(R)
        assert abs(abs(q2 @ q) - 1) < 1e-12
    qs = np.array([euler_to_quat(*rng.uniform(-3, 3, 3)) for _ in range(100)])
    Rs = np.array([quat_to_rot(q) for q in qs])
    qb = rot_to_quat_batch(Rs)
    np.testing.assert_allclose(np.abs((qb * qs).sum(1)), 1.0, atol=1e-10)


def test_ned_frd_conventions() -> None:
    # Yaw +90 deg: body forward points east.
    R = quat_to_rot(euler_to_quat(0.0, 0.0, math.pi / 2))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    # Pitch up: body forward points up (negative down).
    R = quat_to_rot(euler_to_quat(0.0, 0.3, 0.0))
    assert (R @ [1, 0, 0])[2] < 0
    # Composition matches matrices.
    a, b = euler_to_quat(0.1, 0.2, 0.3), euler_to_quat(-0.3, 0.5, 1.0)
    np.testing.assert_allclose(quat_to_rot(quat_mul(a, b)), quat_to_rot(a) @ quat_to_rot(b), atol=1e-12)
