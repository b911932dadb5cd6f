"""The perception loops of a flight: camera frames -> risk points in the shared memory.

- ``raw``: every camera frame, risk points from the sensed depth alone (short range, camera rate);
- ``net``: whenever the depth network is free, the newest frame through the network, depth
  completion and risk selection (long range, at the network's own rate: a network slower
  than the camera costs range, not safety).

The points of both feed one :class:`~app.core.perception.ttc.RiskMemory`; the newest frame
that counts as seen (not blind) sets :attr:`PerceptionLoops.perception_t`, whose age the
supervisor judges.
"""

from __future__ import annotations

import math
from collections.abc import Coroutine
from typing import Any, Literal

import numpy as np

from app.core.perception.depth_net import DepthNet
from app.core.perception.pipeline import Perception, PerceptionDebug
from app.core.perception.ttc import RiskMemory
from app.core.state_history import StateHistory
from app.core.types import PerceptionResult, RgbdFrame
from app.flight.faultlog import FaultLog
from app.records.events import EventKind
from app.records.record import FlightRecorder
from app.records.view import FlightView
from app.settings import Settings
from drivers.aio import Timeout, wait_timeout
from drivers.base import FlightController, RgbdCamera
from drivers.clock import Clock


def build_perception(
    settings: Settings, intr: Any, extr: Any, seed: int = 0, loop: Literal["raw", "completed"] = "raw"
) -> Perception:
    return Perception(intr, extr, settings.perception_config(loop), seed)


class PerceptionLoops:
    """The two perception loops of one flight (see the module docstring).

    ``history`` gives the state at each frame's time; ``memory`` receives the points;
    ``faults`` the blind and failed frames; ``view`` (optional) is shown the frames' images
    (those of the completed-depth loop, or of the sensed-depth loop without a network) and
    every frame's points.
    """

    def __init__(
        self,
        settings: Settings,
        camera: RgbdCamera,
        net: DepthNet | None,
        clock: Clock,
        history: StateHistory,
        memory: RiskMemory,
        rec: FlightRecorder,
        faults: FaultLog,
        view: FlightView | None = None,
    ) -> None:
        self.s, self.camera, self.net, self.clock = settings, camera, net, clock
        self.view = view
        self.history, self.memory, self.rec, self.faults = history, memory, rec, faults
        # The history holds estimates by arrival; the one of a frame's exposure arrives this much later.
        self.estimate_delay_s = settings.vehicle.estimate_delay_s
        #: The camera is a perception process (:mod:`app.flight.perception_process`): its
        #: frames are processed there, :meth:`remote_loop` takes the results.
        self.remote = bool(getattr(camera, "remote", False))
        if not self.remote:
            extr = settings.camera.camera_extrinsics()
            self.raw = build_perception(settings, camera.intrinsics, extr)
            self.completed = build_perception(settings, camera.intrinsics, extr, loop="completed")
            self.raw.warmup()  # compile (or load) the kernels now, not in the first control steps
        self.perception_t: float | None = None
        self._empty_since: float | None = None
        self._blind_empty = False
        self._episode = faults.episode

    @property
    def seen(self) -> bool:
        """Whether a frame has counted as perception yet (processed, not blind)."""
        return self.perception_t is not None

    async def state_feed(self, fc: FlightController, rate_hz: float = 200.0) -> None:
        """Keeps the state history current between control steps (each frame is processed
        with the state at its own time stamp)."""
        period = 1.0 / rate_hz
        t_next = self.clock.now()
        while True:
            t_next += period
            await self.clock.sleep_until(t_next)
            st = fc.state()
            if st is not None:
                self.history.add(st)

    def loops(self, fc: FlightController) -> list[tuple[str, Coroutine[Any, Any, None]]]:
        """The loops of a flight, named: the state feed; both perception loops, or (the camera
        is a perception process, whose loops run there) the one that takes its results."""
        if self.remote:
            return [("state-feed", self.state_feed(fc)), ("perception-process", self.remote_loop())]
        out = [("state-feed", self.state_feed(fc)), ("perception-raw", self.raw_loop())]
        if self.net is not None:
            out.append(("perception-net", self.net_loop()))
        return out

    async def remote_loop(self) -> None:
        """The results of a perception process, taken as this process takes its own; its
        faults into the flight's; a process that ends is a fault, and perception then goes
        stale (the supervisor's age rules: brake to hover, then land)."""
        proc: Any = self.camera
        proc.drain()  # what it processed before this flight began is not this flight's
        while True:
            msg = await proc.next_message()
            kind = msg[0]
            if kind == "result":
                _, source, stamp, res, frame, dbg, rel = msg
                self._take(frame if frame is not None else stamp, res, source, dbg, rel)
            elif kind == "episode":
                self._episode(msg[1], msg[2], msg[3])
            elif kind == "network_ms":
                self.rec.network_ms.append(msg[1])
            elif kind == "jit":
                self.rec.event(self.clock.now(), EventKind.JIT, f"perception process compiled {msg[1]}")
            elif kind in ("error", "exit"):
                self.faults.fault("perception_process", f"perception process {kind}: {msg[1]}")
                if kind == "exit":
                    return

    def _take(
        self,
        frame: Any,
        res: PerceptionResult,
        source: str,
        dbg: PerceptionDebug | None = None,
        rel: np.ndarray | None = None,
    ) -> None:
        """A processed frame: its points into the memory and the record (and the view, with
        the frame's images when ``dbg`` holds them), its timing, its freshness."""
        self.memory.add(frame.t_s, res.points, source, res.viewpoint_m, res.watch)
        self.rec.perception_ms.append(float(res.diagnostics.get("perception_ms", math.nan)))
        pts = res.points_world()
        if res.points:
            self.rec.points(frame.t_s, pts, source)
        if self.view is not None:
            ttc = np.array([p.ttc_s for p in res.points], dtype=float)
            self.view.points(frame.t_s, pts, ttc, source)
            if dbg is not None:
                uv = np.array([p.pixel_uv for p in res.points], dtype=float).reshape(-1, 2)
                completed = dbg.completed_depth_m.copy()  # the completion may reuse its buffer
                self.view.frame(frame.t_s, frame.rgb, frame.depth_m, rel, completed, dbg.ttc_s, uv, ttc)
        self._fresh(frame, res, source)

    def _show(self, frame: RgbdFrame, images_here: bool) -> bool:
        """Whether this frame's images go to the view (this loop shows them, and one is due)."""
        return images_here and self.view is not None and self.view.frame_due(frame.t_s)

    def _fresh(self, frame: RgbdFrame, res: PerceptionResult, source: str) -> None:
        """Count ``res`` as perception unless the frame was blind: mostly corrupt depth, or
        (if configured) no valid depth for longer than ``perception.empty_depth_blind_s``."""
        p = self.s.perception
        blind = res.corrupt_fraction > p.max_corrupt_fraction
        if source == "raw":
            self._episode(
                "depth_corrupt",
                blind,
                f"{res.corrupt_fraction * 100:.0f} % corrupt depth pixels (> {p.max_corrupt_fraction * 100:.0f} %)",
            )
            if res.valid_fraction > 0.0:
                self._empty_since = None
            elif self._empty_since is None:
                self._empty_since = frame.t_s
            empty = (
                p.empty_depth_blind_s is not None
                and self._empty_since is not None
                and frame.t_s - self._empty_since > p.empty_depth_blind_s
            )
            self._episode("depth_empty", empty, f"no valid depth for over {p.empty_depth_blind_s} s: blind")
            self._blind_empty = empty
        if blind or self._blind_empty:
            return
        self.perception_t = frame.t_s if self.perception_t is None else max(self.perception_t, frame.t_s)

    async def raw_loop(self) -> None:
        """Every frame: risk points from the sensed depth (near field)."""
        seq = 0
        while True:
            frame = await self.camera.wait_frame(seq, timeout_s=0.5)
            if frame is None:
                continue
            seq = frame.seq
            state = self.history.at(frame.t_s + self.estimate_delay_s)
            if state is None:
                continue
            keep = self._show(frame, self.net is None)
            res, dbg = await self.clock.offload(self.raw.process, frame, state, None, keep)
            self._take(frame, res, "raw", dbg)

    async def net_loop(self) -> None:
        """Whenever the network is free: the newest frame, completed, for long-range points."""
        assert self.net is not None
        net = self.net
        seq = 0
        deadline_s = self.s.perception.depth_net.deadline_ms / 1e3
        while True:
            frame = await self.camera.wait_frame(seq, timeout_s=0.5)
            if frame is None:
                continue
            seq = frame.seq
            # No RGB, no network input: the sensed-depth loop goes on alone (near field).
            self._episode("rgb_missing", frame.rgb is None, "frame without RGB: sensed depth only")
            if frame.rgb is None:
                continue
            t0 = self.clock.now()
            latency = net.sim_latency_s
            try:
                rel = await wait_timeout(
                    self.clock.offload(
                        net.relative_depth_for,
                        frame,
                        sim_latency_s=latency,
                        overlap=getattr(net, "self_contained", False),
                    ),
                    deadline_s,
                )
            except Timeout:
                self._episode(
                    "depth_net_deadline", True, f"inference over {deadline_s * 1e3:.0f} ms: sensed depth only"
                )
                continue
            except Exception as e:  # a network failure must not stop the flight
                self._episode("depth_net_error", True, f"{type(e).__name__}: {e}: sensed depth only")
                await self.clock.sleep(0.1)
                continue
            self._episode("depth_net_deadline", False)
            self._episode("depth_net_error", False)
            finite = bool(np.isfinite(rel).all())
            self._episode("depth_net_output", not finite, "non-finite network output refused: sensed depth only")
            if not finite:
                continue
            self.rec.network_ms.append((self.clock.now() - t0) * 1e3 if self.clock.lockstep is False else latency * 1e3)
            state = self.history.at(frame.t_s + self.estimate_delay_s)
            if state is None:
                continue
            keep = self._show(frame, True)
            res, dbg = await self.clock.offload(self.completed.process, frame, state, rel, keep)
            self._take(frame, res, "completed", dbg, rel)
