"""Start and stop ``rnav mock-px4`` for the tests (a separate process on a free UDP port)."""

from __future__ import annotations

from contextlib import AbstractContextManager
from pathlib import Path

from app.fly import mock_px4_process, read_truth

__all__ = ["mock_px4", "read_truth"]


def mock_px4(tmp: Path, world: str = "empty", extra: tuple[str, ...] = ()) -> AbstractContextManager[tuple[int, Path]]:
    """Yields (port, truth_path); the process gets SIGTERM (and writes its truth log) on exit."""
    return mock_px4_process(tmp, world=world, extra=extra)
