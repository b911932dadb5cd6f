"""Start and stop ``rnav mock-px4`` for the tests (a separate process on a free UDP port)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from app.fly import free_udp_port


@contextmanager
def mock_px4(tmp: Path, world: str = "empty", extra: tuple[str, ...] = ()) -> Any:
    """Yields (port, truth_path); the process gets SIGTERM (and writes its truth log) on exit."""
    port = free_udp_port()
    truth = tmp / f"truth_{port}.json"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "app",
            "mock-px4",
            "--world",
            world,
            "--target",
            f"127.0.0.1:{port}",
            "--listen-port",
            "0",
            "--truth-log",
            str(truth),
            "--duration",
            "120",
            *extra,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        yield port, truth
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


def read_truth(path: Path, wait_s: float = 3.0) -> dict[str, Any]:
    t_end = time.monotonic() + wait_s
    while not path.exists() and time.monotonic() < t_end:
        time.sleep(0.1)
    return json.loads(path.read_text())
