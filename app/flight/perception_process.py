"""Perception in a process of its own, for real-time flights through MAVSDK.

On 2 cores the control step waited for the GIL held by the Python of perception and the
pose camera (py-spy against PX4 SIH: those threads took ~1.1 of the 2 cores, niced or not;
the control loop ran at 49-87 Hz instead of 200 on a slow day). Here the camera, the depth
network and both perception loops run in a child interpreter (spawned, never forked: the
parent has threads), at ``runtime.background_nice``, so the control process holds its GIL
alone. What crosses:

- parent -> child: the state estimates (and the simulator's true pose, which the pose camera
  renders from) through shared-memory rings (:class:`StateRing`): the parent never blocks on
  the child, whatever the child does;
- child -> parent: each processed frame's :class:`~app.core.types.PerceptionResult` (the
  risk points, a few kB), the faults the loops see (as episodes, on change only), the
  network's time, and the live view's images when one is due, through a pipe that the
  parent reads on its event loop.

The child runs the same :class:`~app.flight.perceive.PerceptionLoops` code as a flight in one
process; the parent's loops take its results as they take their own (memory, record,
freshness), so every age rule of the supervisor holds unchanged: a child that stops or dies
is stale perception (brake to hover, then land), reported as the fault
``perception_process``. The child ends with its parent (:func:`drivers.clock.exit_with_parent`)
and is killed by :meth:`PerceptionProcess.stop` if it does not end when told.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import multiprocessing as mp
import os
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from app.core.state_history import StateHistory
from app.core.types import CameraIntrinsics, VehicleState
from app.flight.perceive import PerceptionLoops
from app.settings import Settings

log = logging.getLogger(__name__)

#: Columns of a state row: t, p (3), v (3), q (4), omega (3).
_COLS = 14


class StateRing:
    """Vehicle states in shared memory: one writer (the parent), one reader (the child).

    ``rows`` rows of (t_s, p NED m (3), v NED m/s (3), q wxyz (4), omega body rad/s (3)) and a
    count of rows written. The writer never waits; the reader takes the rows written since
    its last read that the writer has not lapped (``rows`` is 1.3 s at 200 Hz).
    """

    def __init__(self, shm: shared_memory.SharedMemory, rows: int, owner: bool) -> None:
        self.shm, self.rows, self.owner = shm, rows, owner
        self._count = np.ndarray((1,), dtype=np.int64, buffer=shm.buf, offset=0)
        self._data = np.ndarray((rows, _COLS), dtype=np.float64, buffer=shm.buf, offset=8)
        self._read = 0

    @classmethod
    def create(cls, rows: int = 256) -> StateRing:
        shm = shared_memory.SharedMemory(create=True, size=8 + rows * _COLS * 8)
        ring = cls(shm, rows, owner=True)
        ring._count[0] = 0
        return ring

    @classmethod
    def attach(cls, name: str, rows: int) -> StateRing:
        return cls(shared_memory.SharedMemory(name=name), rows, owner=False)

    @property
    def name(self) -> str:
        return self.shm.name

    def write(self, s: VehicleState) -> None:
        """Append ``s`` (the writer's side)."""
        n = int(self._count[0])
        row = self._data[n % self.rows]
        row[0] = s.t_s
        row[1:4] = s.p_world_m
        row[4:7] = s.v_world_m_s
        row[7:11] = s.q_wxyz
        row[11:14] = s.omega_body_rad_s
        self._count[0] = n + 1  # published after the row (x86 and ARM keep this store order here: one writer)

    def read_new(self) -> list[VehicleState]:
        """The states written since the last call, oldest first (the reader's side)."""
        n = int(self._count[0])
        first = max(self._read, n - self.rows + 1)  # the row being written next may be torn: skip it
        rows = [self._data[i % self.rows].copy() for i in range(first, n)]
        if int(self._count[0]) - self.rows >= first:  # lapped while copying: drop what may be torn
            keep = int(self._count[0]) - self.rows + 1 - first
            rows = rows[keep:]
        self._read = n
        return [VehicleState.from_vector(float(r[0]), r[1:]) for r in rows]

    def close(self) -> None:
        # The numpy views must go before the buffer can be released.
        del self._count, self._data
        self.shm.close()
        if self.owner:
            with contextlib.suppress(FileNotFoundError):
                self.shm.unlink()


@dataclass(frozen=True)
class FrameStamp:
    """A frame's time and number, as the parent knows it (the images stay in the child)."""

    t_s: float
    seq: int


@dataclass(frozen=True)
class ChildSpec:
    """What the child builds its camera, network and perception from (all picklable)."""

    settings_json: str
    camera: str
    world: str | None
    camera_file: str | None
    estimate_ring: str
    truth_ring: str
    ring_rows: int
    view_frame_hz: float | None
    nice: int
    seed: int = 0


class PerceptionProcess:
    """The parent's side: the child process, seen by the runtime as its camera.

    Parameters
    ----------
    settings : the flight's settings (the child gets a copy).
    camera : ``mock`` (the pose-rendering camera in ``world``) or ``realsense``.
    world : the world the autopilot simulates (``camera="mock"``).
    camera_file : a RealSense recording to play back.
    state_source : the flight controller's newest state estimate (None before one), sent to
        the child every 5 ms while it runs (frames are placed with the state of their time).
    truth_source : the simulator's true pose (the pose camera renders from it), or None.
    view_frame_hz : the live view's image rate (None: no images cross).
    start_timeout_s : how long the child may take to build and warm up its kernels, s.
    """

    #: Marks this camera for :class:`~app.flight.perceive.PerceptionLoops` (its loops run elsewhere).
    remote = True

    def __init__(
        self,
        settings: Settings,
        camera: str,
        world: str | None = None,
        camera_file: Path | None = None,
        state_source: Callable[[], VehicleState | None] | None = None,
        truth_source: Callable[[], VehicleState | None] | None = None,
        view_frame_hz: float | None = None,
        start_timeout_s: float = 60.0,
        seed: int = 0,
    ) -> None:
        self.settings, self.camera_kind, self.world, self.camera_file = settings, camera, world, camera_file
        self.state_source, self.truth_source = state_source, truth_source
        self._feeder: asyncio.Task[None] | None = None
        self.view_frame_hz, self.start_timeout_s, self.seed = view_frame_hz, start_timeout_s, seed
        self._intr = settings.camera.camera_intrinsics()
        self._proc: Any = None
        self._conn: Connection | None = None
        self._est: StateRing | None = None
        self._truth: StateRing | None = None
        self._messages: collections.deque[tuple[Any, ...]] = collections.deque(maxlen=256)
        self._wake = asyncio.Event()
        self._latest: FrameStamp | None = None
        self._last_est_t = -np.inf
        self._last_truth_t = -np.inf
        self.exit_reason: str | None = None

    # ------------------------------------------------------------------ RgbdCamera
    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intr

    def latest(self) -> FrameStamp | None:  # type: ignore[override]
        """The newest frame the child has processed (or seen first), or None before it."""
        return self._latest

    async def wait_frame(self, after_seq: int, timeout_s: float) -> Any:
        raise NotImplementedError("the frames of a perception process stay in its process")

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    async def start(self) -> None:
        """Start the child and wait until it has built its camera and network and compiled
        its kernels (``ready``); a child that fails or takes longer than ``start_timeout_s``
        raises :class:`RuntimeError` with its reason."""
        if self._proc is not None:
            return
        self._est, self._truth = StateRing.create(), StateRing.create()
        spec = ChildSpec(
            self.settings.model_dump_json(),
            self.camera_kind,
            self.world,
            None if self.camera_file is None else str(self.camera_file),
            self._est.name,
            self._truth.name,
            self._est.rows,
            self.view_frame_hz,
            self.settings.runtime.background_nice,
            self.seed,
        )
        ctx = mp.get_context("spawn")  # never fork a process whose threads are running
        parent_end, child_end = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(target=child_main, args=(child_end, spec), name="rnav-perception", daemon=True)
        self._proc.start()
        child_end.close()
        self._conn = parent_end
        asyncio.get_running_loop().add_reader(parent_end.fileno(), self._on_readable)
        msg = await self._wait_for(("ready", "error"), self.start_timeout_s)
        if msg is None:
            await self.stop()
            raise RuntimeError(f"perception process: not ready within {self.start_timeout_s:.0f} s")
        if msg[0] == "error":
            await self.stop()
            raise RuntimeError(f"perception process failed to start: {msg[1]}")
        self._intr = msg[1]
        if self.state_source is not None:
            self._feeder = asyncio.create_task(self._feed(self.state_source), name="perception-process-states")

    async def _feed(self, source: Callable[[], VehicleState | None]) -> None:
        loop = asyncio.get_running_loop()
        t_next = loop.time()
        while True:
            t_next += 0.005
            await asyncio.sleep(max(0.0, t_next - loop.time()))
            st = source()
            if st is not None:
                self.put_state(st)

    async def _wait_for(self, kinds: tuple[str, ...], timeout_s: float) -> tuple[Any, ...] | None:
        loop = asyncio.get_running_loop()
        t_end = loop.time() + timeout_s
        while True:
            while self._messages:
                msg = self._messages.popleft()
                if msg[0] in kinds:
                    return msg
            remaining = t_end - loop.time()
            if remaining <= 0:
                return None
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._wake.wait(), remaining)
            self._wake.clear()

    def _on_readable(self) -> None:
        """The event loop's reader: every whole message now in the pipe into the queue."""
        conn = self._conn
        if conn is None:
            return
        try:
            while conn.poll():
                msg = conn.recv()
                if msg[0] == "frame":  # the first frame: only its stamp, for latest()
                    self._latest = msg[1]
                    continue
                if msg[0] == "result":
                    self._latest = msg[2]
                self._messages.append(msg)
        except (EOFError, OSError) as e:
            self._detach(f"exited ({type(e).__name__}; exit code {self._proc.exitcode if self._proc else None})")
        self._wake.set()

    def _detach(self, why: str) -> None:
        if self._conn is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(self._conn.fileno())
            self._conn.close()
            self._conn = None
        if self.exit_reason is None:
            self.exit_reason = why
            self._messages.append(("exit", why))

    def drain(self) -> None:
        """Forget the messages not yet taken (a new mission starts from the child's next frame),
        but its compilations (``jit``): the flight's record says what compiled before it."""
        kept = [m for m in self._messages if m[0] == "jit"]
        self._messages.clear()
        self._messages.extend(kept)

    async def next_message(self) -> tuple[Any, ...]:
        """The next message from the child: ``("result", source, FrameStamp, PerceptionResult,
        frame | None, PerceptionDebug | None, rel | None)``, ``("episode", kind, active,
        detail)``, ``("network_ms", ms)``, ``("jit", kernel)`` (a numba kernel compiled after
        ready), ``("exit", why)`` (the child is gone)."""
        while not self._messages:
            self._wake.clear()
            await self._wake.wait()
        return self._messages.popleft()

    def put_state(self, estimate: VehicleState) -> None:
        """The newest estimate (and the simulator's truth, where there is one) for the child;
        never blocks (``state_source`` calls it every 5 ms)."""
        if self._est is None:
            return
        if estimate.t_s > self._last_est_t:
            self._est.write(estimate)
            self._last_est_t = estimate.t_s
        truth = self.truth_source() if self.truth_source is not None else None
        if truth is not None and self._truth is not None and truth.t_s > self._last_truth_t:
            self._truth.write(truth)
            self._last_truth_t = truth.t_s

    async def stop(self) -> None:
        """Tell the child to end; kill it if it has not within 2 s; release the rings."""
        proc, conn = self._proc, self._conn
        if self._feeder is not None:
            self._feeder.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._feeder
            self._feeder = None
        if conn is not None:
            with contextlib.suppress(Exception):
                conn.send(("stop",))
        self._detach("stopped")
        if proc is not None:
            await asyncio.to_thread(proc.join, 2.0)
            if proc.is_alive():
                proc.kill()
                await asyncio.to_thread(proc.join, 2.0)
        self._proc = None
        for ring in (self._est, self._truth):
            if ring is not None:
                ring.close()
        self._est = self._truth = None


# ---------------------------------------------------------------------------- the child
class _RingFeed:
    """The child's flight controller, as far as its camera needs one: the newest states."""

    def __init__(self, estimate: StateRing, truth: StateRing, history: StateHistory) -> None:
        self.estimate, self.truth, self.history = estimate, truth, history
        self._state: VehicleState | None = None
        self._truth: VehicleState | None = None

    def pull(self) -> None:
        for s in self.estimate.read_new():
            self.history.add(s)
            self._state = s
        new = self.truth.read_new()
        if new:
            self._truth = new[-1]

    def state(self) -> VehicleState | None:
        return self._state

    def truth_state(self) -> VehicleState | None:
        return self._truth


class _Episodes:
    """The loops' fault episodes, sent to the parent on change only (the parent's
    :class:`~app.flight.faultlog.FaultLog` writes them)."""

    def __init__(self, send: Callable[[tuple[Any, ...]], None]) -> None:
        self.send = send
        self._active: set[str] = set()

    def episode(self, kind: str, active: bool, detail: str = "") -> None:
        if active != (kind in self._active):
            (self._active.add if active else self._active.discard)(kind)
            self.send(("episode", kind, active, detail))


class _NetTimes:
    """``rec.network_ms`` of the child: each time goes to the parent's record."""

    def __init__(self, send: Callable[[tuple[Any, ...]], None]) -> None:
        self.send = send

    def append(self, ms: float) -> None:
        self.send(("network_ms", ms))


class _JitWatch:
    """Numba compilations in this process from :meth:`start` on (qualified names), for the
    parent's record: a kernel compiled after ``ready`` is a stall of tens to hundreds of ms
    of perception (the vehicle brakes at ``runtime.perception_hover_age_s``). The listener
    may fire on any thread; :meth:`take` is called on the event loop."""

    def __init__(self) -> None:
        self._names: collections.deque[str] = collections.deque()

    def start(self) -> _JitWatch:
        import numba.core.event as ev

        names = self._names

        class _Listener(ev.Listener):
            def on_start(self, event: Any) -> None:
                d = event.data.get("dispatcher") if isinstance(event.data, dict) else None
                names.append(getattr(getattr(d, "py_func", None), "__qualname__", "?"))

            def on_end(self, event: Any) -> None:
                pass

        ev.register("numba:compile", _Listener())
        return self

    def take(self) -> list[str]:
        out = []
        while self._names:
            out.append(self._names.popleft())
        return out

    def forward(self, send: Callable[[tuple[Any, ...]], None]) -> None:
        """Each compilation since the last call as a ``("jit", name)`` message."""
        for name in self.take():
            send(("jit", name))


def child_main(conn: Connection, spec: ChildSpec) -> None:
    """The child process: build the camera, the network and perception, then run both
    perception loops until told to stop (or the parent is gone)."""
    from drivers.clock import exit_with_parent, run

    exit_with_parent(0.2)
    if spec.nice > 0:
        with contextlib.suppress(OSError):
            os.nice(spec.nice)
    try:
        run(lambda clock: _child(conn, spec, clock), lockstep=False, switch_interval_s=None)
    except Exception as e:  # to the parent, which judges (its supervisor sees perception go stale)
        with contextlib.suppress(Exception):
            conn.send(("error", f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=6)}"))
    finally:
        conn.close()


async def _child(conn: Connection, spec: ChildSpec, clock: Any) -> None:
    from app.compose import build_camera, build_net

    settings = Settings.model_validate_json(spec.settings_json)
    est = StateRing.attach(spec.estimate_ring, spec.ring_rows)
    truth = StateRing.attach(spec.truth_ring, spec.ring_rows)
    history = StateHistory(1.0)
    feed = _RingFeed(est, truth, history)
    cam_file = None if spec.camera_file is None else Path(spec.camera_file)
    camera = build_camera(settings, clock, feed, spec.camera, spec.world, cam_file)  # type: ignore[arg-type]
    net = build_net(settings, camera=spec.camera)
    if net is None and settings.perception.depth_net.backend == "simulated":
        net = build_net(settings, camera.depth_net)  # type: ignore[attr-defined]  # the pose camera's model
    warm = getattr(camera, "warmup", None)
    if warm is not None:
        warm()  # the renderer's kernels compiled before ready, not in the first frames
    loops = _ChildLoops(settings, camera, net, clock, history, conn.send, spec.view_frame_hz)
    await camera.start()
    jit = _JitWatch().start()  # compilations from here on go to the parent's record
    conn.send(("ready", camera.intrinsics))
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()

    def on_readable() -> None:
        try:
            while conn.poll():
                if conn.recv()[0] == "stop":
                    stop.set()
        except (EOFError, OSError):
            stop.set()  # the parent is gone

    loop.add_reader(conn.fileno(), on_readable)

    async def pull() -> None:
        while True:
            feed.pull()
            jit.forward(conn.send)
            await clock.sleep(0.005)

    async def first_frame() -> None:
        frame = await camera.wait_frame(0, timeout_s=settings.runtime.connect_timeout_s)
        if frame is not None:
            conn.send(("frame", FrameStamp(frame.t_s, frame.seq)))

    tasks = [asyncio.create_task(c) for c in (pull(), first_frame(), loops.raw_loop())]
    if net is not None:
        tasks.append(asyncio.create_task(loops.net_loop()))
    try:
        await stop.wait()
    finally:
        loop.remove_reader(conn.fileno())
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        with contextlib.suppress(Exception):
            await camera.stop()
        est.close()
        truth.close()


class _ChildLoops(PerceptionLoops):
    """:class:`~app.flight.perceive.PerceptionLoops` whose frames go to the parent."""

    def __init__(
        self,
        settings: Settings,
        camera: Any,
        net: Any,
        clock: Any,
        history: StateHistory,
        send: Callable[[tuple[Any, ...]], None],
        view_frame_hz: float | None,
    ) -> None:
        episodes = _Episodes(send)
        rec = type("_ChildRecord", (), {"network_ms": _NetTimes(send)})()
        faults = type("_ChildFaults", (), {"episode": episodes.episode})()
        super().__init__(settings, camera, net, clock, history, None, rec, faults)  # type: ignore[arg-type]
        self.send = send
        self.view_frame_hz = view_frame_hz
        self._next_view_t = -np.inf

    def _show(self, frame: Any, images_here: bool) -> bool:
        if not images_here or self.view_frame_hz is None or frame.t_s < self._next_view_t - 1e-6:
            return False
        self._next_view_t = frame.t_s + 1.0 / self.view_frame_hz
        return True

    def _take(self, frame: Any, res: Any, source: str, dbg: Any = None, rel: Any = None) -> None:
        stamp = FrameStamp(frame.t_s, frame.seq)
        if dbg is None:
            self.send(("result", source, stamp, res, None, None, None))
        else:
            self.send(("result", source, stamp, res, frame, dbg, rel))
