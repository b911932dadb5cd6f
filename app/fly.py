"""The real-drone composition root (``rnav fly``) and the MAVLink simulation (``rnav sim --autopilot mavlink``).

``rnav fly`` builds the drivers the settings name (MAVSDK + RealSense on the drone; the
pose-rendering mock camera with ``--camera mock --world W`` when the autopilot is PX4 SITL
or ``rnav mock-px4``), runs the same :class:`~app.flight.runtime.Runtime` as the simulator on the
wall clock, and writes the flight record. SIGTERM and SIGINT cancel the mission: the
runtime commands the autopilot's landing and waits for the disarm before the drivers close
(a second signal exits at once, the autopilot still landing). rnav fly never exits leaving
the vehicle armed in a mode of rnav's: a mission that ends holding lands before the exit.

``rnav sim --autopilot mavlink`` starts ``rnav mock-px4`` as a separate process (its own
interpreter, so its physics never compete with rnav's loops for the GIL), flies through
MAVSDK over UDP on loopback with the pose-rendering camera, stops the mock and merges its
ground truth (collisions, clearance) into the summary.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import yaml

from app.compose import build, build_net, close_flight_view, flight_meta, flight_summary, open_flight_view
from app.flight.runtime import Outcome, Progress, Runtime
from app.mission import Mission
from app.records.record import FlightRecorder, summarize
from app.records.summary import FlightSummary, MockPx4Log, RealTime
from app.settings import Settings
from drivers.base import FlightController, RgbdCamera
from drivers.clock import Clock, run

log = logging.getLogger(__name__)


def _cancel_on_signals(on: bool) -> None:
    """SIGTERM and SIGINT cancel the current task (the mission: the runtime lands, then exits),
    or (``on=False``) no longer."""
    task = asyncio.current_task()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            if not on:
                loop.remove_signal_handler(sig)
                continue
            loop.add_signal_handler(
                sig,
                lambda s=sig: (
                    log.warning("signal %s: landing, then exiting", s.name),
                    task.cancel() if task else None,
                ),
            )


def fly(
    settings: Settings,
    mission: Mission,
    out_dir: Path,
    camera: str = "realsense",
    world: str | None = None,
    camera_file: Path | None = None,
    progress: Callable[[Progress], None] | None = None,
    mission_label: str = "",
    extra_meta: dict[str, Any] | None = None,
    setup: Callable[[Runtime, FlightController, RgbdCamera, Clock], Any] | None = None,
) -> tuple[FlightSummary, Outcome]:
    """Fly ``mission`` on the configured drivers; writes the record to ``out_dir``; returns (summary, outcome)."""
    rec = FlightRecorder()
    wall0 = time.perf_counter()
    net = build_net(settings, camera=camera)  # a checkpoint is loaded and checked before anything connects
    if settings.runtime.perception_process:
        net = None  # checked; the perception process loads its own
    folder_name = Path(out_dir).name

    async def main(clock: Clock) -> Outcome:
        parts = build(settings, "fly", clock, net=net, world=world, camera=camera, camera_file=camera_file)
        fc, cam = parts.fc, parts.camera
        shown = None
        if world is not None and camera == "mock" and settings.viz.rerun is not None:
            from sitl.world import load_world

            shown = load_world(world)
        view = open_flight_view(settings, False, clock.now(), shown, mission, rec, folder_name)
        rt = Runtime(settings, mission, fc, cam, parts.net, clock, rec, progress=progress, view=view)
        if setup is not None:
            setup(rt, fc, cam, clock)
        _cancel_on_signals(True)
        try:
            out = await rt.run()
            await rt.end_safe("rnav fly exits")
            return out
        except asyncio.CancelledError:
            return rt.outcome
        finally:
            _cancel_on_signals(False)
            with contextlib.suppress(Exception):
                await cam.stop()
            await fc.close()
            await close_flight_view(view, False)

    outcome = run(
        main,
        lockstep=False,
        switch_interval_s=settings.runtime.gil_switch_interval_s,
        background_nice=settings.runtime.background_nice,
    )
    summary = _summarize(settings, mission, rec, outcome, time.perf_counter() - wall0, world, mission_label, extra_meta)
    rec.save(out_dir, summary)
    return summary, outcome


def _summarize(
    settings: Settings,
    mission: Mission,
    rec: FlightRecorder,
    outcome: Outcome,
    wall: float,
    world: str | None,
    mission_label: str,
    extra_meta: dict[str, Any] | None,
) -> FlightSummary:
    """A flown flight's record metadata (into ``rec``) and its summary: no ground truth (a mock
    camera's ``world`` is what it renders, not a verdict), the real-time figures."""
    label = mission_label or mission.name
    rec.meta.update(
        flight_meta(settings, mission, outcome, None, mission=label, world=world or "real", **(extra_meta or {}))
    )
    return summarize(
        rec,
        flight_summary(
            outcome,
            mission,
            world or "real",
            label,
            wall,
            False,
            collided=None,
            min_clearance_m=None,
            wall_over_sim=None,
            realtime=realtime_figures(rec, outcome, settings),
        ),
    )


def _with_mock_truth(summary: FlightSummary, truth: dict[str, Any], seed: int) -> FlightSummary:
    """``summary`` with the mock autopilot's truth log (``truth``: its JSON): contact, clearance,
    and what it received."""
    collided = bool(truth.get("collided", False))
    clearance = truth.get("min_clearance_m")
    return summary.model_copy(
        update={
            "collided": collided,
            "min_clearance_m": clearance if clearance is not None else math.inf,
            "reached_goal": summary.reached_goal and not collided,
            "autopilot": "mock-px4 (MAVLink/UDP)",
            "seed": seed,
            "mock_px4": MockPx4Log(
                setpoints_received=len(truth.get("setpoint_t_s", [])),
                modes=truth.get("modes", []),
                malformed=truth.get("malformed", 0),
                events=truth.get("events", []),
                setpoint_t_s=truth.get("setpoint_t_s", []),
            ),
        }
    )


def realtime_figures(rec: FlightRecorder, outcome: Outcome, settings: Settings) -> RealTime:
    """How the loops kept time in a wall-clock flight (the figures the PX4 runs report).

    ``setpoint_gap_ms``: gaps between the setpoints sent in offboard (p50, p99, p99.9, max);
    ``nmpc_over_budget``: the fraction of NMPC steps slower than ``nmpc.budget_ms`` (flown up to
    ``nmpc.late_ms``); ``nmpc_late``: the fraction slower than ``late_ms`` (not flown, bridged);
    ``bridged_sends``: setpoints the streamer bridged (the last prediction, shifted).
    """
    import numpy as np

    t = np.asarray(outcome.setpoint_send_t_s, float)
    gaps = np.diff(t) * 1e3 if len(t) > 1 else np.zeros(0)
    ms = rec.column("nmpc_ms") if rec.rows else np.zeros(0)
    ms = ms[np.isfinite(ms)]

    def q(p: float) -> float | None:
        return round(float(np.percentile(gaps, p)), 2) if len(gaps) else None

    return RealTime(
        setpoints_sent=len(t),
        setpoint_gap_ms={"p50": q(50), "p99": q(99), "p99.9": q(99.9), "max": q(100)},
        nmpc_steps=len(ms),
        nmpc_over_budget=round(float((ms > settings.nmpc.budget_ms).mean()), 5) if len(ms) else None,
        nmpc_late=round(float((ms > settings.nmpc.late_ms).mean()), 5) if len(ms) else None,
        nmpc_ms_p99=round(float(np.percentile(ms, 99)), 2) if len(ms) else None,
        bridged_sends=outcome.bridged_sends,
    )


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _terminate(proc: subprocess.Popen[Any]) -> None:
    """SIGTERM (the mock writes its truth log), then SIGKILL after 10 s."""
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()


@contextlib.contextmanager
def mock_px4_process(
    tmp: Path, world: str = "empty", seed: int = 0, extra: tuple[str, ...] = ()
) -> Iterator[tuple[int, Path]]:
    """``rnav mock-px4`` as a separate process on a free UDP port; yields (port, truth log path).

    The process gets SIGTERM (and writes its truth log) on exit.
    """
    port = free_udp_port()
    truth = Path(tmp) / f"truth_{port}.json"
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "app", "mock-px4", "--world", world, "--seed", str(seed)),
            *("--target", f"127.0.0.1:{port}", "--listen-port", "0", "--truth-log", str(truth)),
            *("--duration", "300", *extra),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        yield port, truth
    finally:
        _terminate(proc)


def read_truth(path: Path, wait_s: float = 3.0) -> dict[str, Any]:
    """The mock autopilot's truth log (waits up to ``wait_s`` for it to appear)."""
    t_end = time.monotonic() + wait_s
    while not path.exists() and time.monotonic() < t_end:
        time.sleep(0.1)
    return dict(json.loads(path.read_text()))


def fly_against_mock_px4(
    settings: Settings,
    mission: Mission,
    world: str,
    out_dir: Path,
    seed: int = 0,
    progress: Callable[[Progress], None] | None = None,
    mission_label: str = "",
    port: int | None = None,
    setup: Callable[[Runtime, FlightController, RgbdCamera, Clock], Any] | None = None,
) -> FlightSummary:
    """``rnav sim --autopilot mavlink``: rnav through MAVSDK against ``rnav mock-px4`` in another
    process, which simulates what ``settings`` say (written to ``out_dir/mock_px4_settings.yaml``)."""
    from sitl.world import load_world, require_static

    require_static(load_world(world), world, "against rnav mock-px4")  # before anything starts
    port = port or free_udp_port()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    truth_path = out_dir / "mock_px4_truth.json"
    from app.simulate import told_the_link_delay

    settings = told_the_link_delay(settings, seed)
    config = out_dir / "mock_px4_settings.yaml"
    config.write_text(yaml.safe_dump(settings.model_dump(mode="json", exclude_unset=True), sort_keys=False))
    s = settings.with_overrides(
        {
            "drivers": {
                "flight_controller": "mavsdk",
                "camera": "mock",
                "mavsdk": {"address": f"udpin://127.0.0.1:{port}"},
            }
        }
    )
    cmd = [sys.executable, "-m", "app", "mock-px4", "--world", world, "--config", str(config), "--seed", str(seed)]
    cmd += ["--target", f"127.0.0.1:{port}", "--listen-port", "0", "--truth-log", str(truth_path)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        summary, _outcome = fly(
            s,
            mission,
            out_dir,
            camera="mock",
            world=world,
            progress=progress,
            mission_label=mission_label,
            extra_meta={"autopilot": "mock-px4 over MAVLink", "port": port},
            setup=setup,
        )
    finally:
        _terminate(proc)
    truth: dict[str, Any] = {}
    if truth_path.exists():
        truth = json.loads(truth_path.read_text())
    summary = _with_mock_truth(summary, truth, seed)
    (out_dir / "summary.json").write_text(summary.to_json())
    return summary
