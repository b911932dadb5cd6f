"""Reading rerun recordings in tests: rerun's own command line, of the pinned rerun-sdk
(constraints/dev.txt). Its Python read-back API changes between releases; the CLI's
``rrd print`` summary lines (one per chunk: rows, entity path, columns) do not."""

from __future__ import annotations

import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

RERUN = shutil.which("rerun", path=str(Path(sys.executable).parent)) or "rerun"
CHUNK = re.compile(r"^Chunk\(\S+\) with (\d+) rows .* - (/\S*) - data columns: \[(.*)\]$")


def entities(rrd: Path) -> dict[str, tuple[int, set[str]]]:
    """Entity path -> (rows, archetypes) of a recording, from ``rerun rrd print``."""
    out = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True, check=True).stdout
    found: dict[str, tuple[int, set[str]]] = {}
    for line in out.splitlines():
        m = CHUNK.match(line.strip())
        if m:
            rows, path, cols = int(m.group(1)), m.group(2), m.group(3)
            n, kinds = found.get(path, (0, set()))
            found[path] = (n + rows, kinds | {c.split(":")[0] for c in cols.split()})
    return found


def verify(rrd: Path) -> None:
    """``rerun rrd verify`` accepts the file."""
    r = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


class Viewer:
    """A stand-in for the operator's viewer: ``rerun --port P --save FILE`` listens for an SDK
    (as a viewer does) and writes what arrives to ``save_to``; :attr:`address` is where to
    connect. :meth:`stop` interrupts it (it then finishes the file); also on leaving a ``with``."""

    def __init__(self, save_to: Path) -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.path = save_to
        self.address = f"rerun+http://127.0.0.1:{port}/proxy"
        self._log = open(save_to.with_suffix(".log"), "w")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [RERUN, "--port", str(port), "--save", str(save_to)], stdout=self._log, stderr=self._log
        )
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end and self.proc.poll() is None:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    return
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"rerun did not listen on {port}: see {save_to.with_suffix('.log')}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self._log.close()

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
