"""A flight in rerun (rerun-sdk): what the vehicle saw and decided, frame by frame.

:class:`RerunView` is a :class:`~app.records.view.FlightView`. The flight's side only puts
references on a bounded queue (the queue's feeder thread pickles them: arrays are copied,
nothing is converted), a frame's images copied into a slot of shared memory
(:class:`ImageSlots`) instead; a separate process at the lowest priority builds the rerun archetypes (turbo TTC
colours, JPEG by OpenCV) and hands them to the SDK. A process, not a thread: the logging is
Python-heavy (~0.1-0.2 s of CPU per second of flight on a slow 2-core machine), and in a
thread it held the GIL the control loop waits for (measured: the real-time step's p99
doubled). Lock-step (simulated clock) a full queue waits, so a recording is complete; in real
time it drops the item and counts it (:attr:`RerunView.dropped`), images first: logging
never holds up the control loop.

Entities (world = the mission frame, NED, metres; ``RIGHT_HAND_Z_DOWN``):

- ``world/obstacles/{cylinders,boxes,spheres}``, ``world/mission`` (waypoints): static;
- ``world/vehicle`` (pose: the simulator's truth in simulation), ``world/vehicle/body``,
  ``world/trail`` (the path flown, every 0.5 s); ``world/vehicle/camera`` (extrinsics + pinhole, optical RDF) with
  the images ``rgb``, ``depth`` (sensed), ``network_depth`` (relative, normalised per frame),
  ``completed_depth``, ``ttc`` (red = soon) and ``selected`` (the chosen pixels);
- ``world/risk_points/{raw,completed}`` (the last frame's selection of each loop) and ``world/risk_memory`` (every point
  remembered), coloured by TTC (red = soon; the memory's from the vehicle's current motion);
- ``world/nmpc/predicted`` and ``world/nmpc/reference`` (over the horizon);
- ``plots/{min_h_m2,nu,speed_m_s,height_m,nmpc_ms,risk_points,clearance_m}`` and ``events``
  (the record's events as a text log).

Timeline: ``sim_time`` (the simulated clock, s) in lock-step, ``wall_time`` otherwise
(``flight_time``, the flight clock's seconds, in the replay of a real-time flight).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import os
import queue
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.core.perception.ttc import closing_ttc
from app.records.events import Event
from app.settings import Settings, VizSettings, check_rerun_target

log = logging.getLogger(__name__)

TTC_COLOR_MAX_S = 5.0  # TTC at and above this shows blue


@functools.cache
def _turbo() -> np.ndarray:
    """OpenCV's turbo colour map as a (256, 3) uint8 RGB table."""
    import cv2

    return np.ascontiguousarray(
        cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cv2.COLORMAP_TURBO)[:, 0, ::-1]
    )


def ttc_colors(ttc_s: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 RGB colours for TTCs (...) s on the turbo map: red at 0 s, through yellow
    and green, to blue at and above :data:`TTC_COLOR_MAX_S` (inf, NaN: blue); for a point
    list (n,) and a TTC map (H, W) alike."""
    x = np.nan_to_num(np.asarray(ttc_s, dtype=np.float32), nan=TTC_COLOR_MAX_S, posinf=TTC_COLOR_MAX_S)
    # Turbo's blue from a tenth up (its lowest tenth is near black), its red at the top.
    level = (25.5 + (1.0 - np.clip(x / TTC_COLOR_MAX_S, 0.0, 1.0)) * 229.5).astype(np.uint8)
    return _turbo()[level]


def _jpeg(rgb: np.ndarray, quality: int = 80) -> bytes:
    """An RGB image (H, W, 3) uint8 as JPEG bytes (OpenCV: off the GIL)."""
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def _mm(depth_m: np.ndarray) -> np.ndarray:
    """Depth in metres (0 or inf: none) as uint16 millimetres (0: none), for ``DepthImage(meter=1000)``."""
    d = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m, 0.0)
    return np.clip(d * 1000.0, 0, 65535).astype(np.uint16)


def _pad(nbytes: int) -> int:
    return (nbytes + 63) // 64 * 64


class ImageSlots:
    """A frame's images through shared memory: ``n`` fixed slots of ``slot_bytes`` in one
    block. The flight's side copies the arrays into a free slot (one memcpy each) and queues
    only their layout; the logging process reads them there and hands the slot back. This
    spares the flight's process pickling ~1.4 MB a frame and writing it through a pipe (a GIL
    hand-over at each write): with a logger that discarded everything, that transport alone
    raised the real-time control step's p99 by 43 % (#20)."""

    def __init__(self, shm: Any, slot_bytes: int) -> None:
        self.shm, self.slot_bytes = shm, slot_bytes

    @classmethod
    def create(cls, slot_bytes: int, n: int) -> ImageSlots:
        from multiprocessing import shared_memory

        return cls(shared_memory.SharedMemory(create=True, size=slot_bytes * n), slot_bytes)

    @classmethod
    def attach(cls, name: str, slot_bytes: int) -> ImageSlots:
        """The logging process's side: the block the flight created (and will unlink)."""
        from multiprocessing import shared_memory

        # (Python < 3.13 registers an attached block with the resource tracker as if this
        # process owned it; a spawned child shares its parent's tracker, so the name is
        # registered once and the flight's unlink unregisters it: nothing to undo here.)
        return cls(shared_memory.SharedMemory(name=name), slot_bytes)

    @property
    def name(self) -> str:
        return str(self.shm.name)

    def write(self, slot: int, arrays: tuple[np.ndarray | None, ...]) -> list[tuple[int, tuple, str] | None] | None:
        """Copy ``arrays`` into ``slot``; their layout ``(offset, shape, dtype)`` (None for a
        None), or None when they do not fit (then nothing was written)."""
        if sum(_pad(a.nbytes) for a in arrays if a is not None) > self.slot_bytes:
            return None
        base, pos, layout = slot * self.slot_bytes, 0, []
        for a in arrays:
            if a is None:
                layout.append(None)
                continue
            np.ndarray(a.shape, a.dtype, buffer=self.shm.buf, offset=base + pos)[...] = a
            layout.append((pos, tuple(a.shape), a.dtype.str))
            pos += _pad(a.nbytes)
        return layout

    def read(self, slot: int, layout: list[tuple[int, tuple, str] | None]) -> list[np.ndarray | None]:
        """Views (not copies) of a slot's arrays: valid until the slot is handed back."""
        base = slot * self.slot_bytes
        return [
            None if x is None else np.ndarray(x[1], np.dtype(x[2]), buffer=self.shm.buf, offset=base + x[0])
            for x in layout
        ]

    def close(self, unlink: bool = False) -> None:
        self.shm.close()
        if unlink:
            with contextlib.suppress(FileNotFoundError):
                self.shm.unlink()


#: Image slots in flight between the two processes (a frame a slot).
IMAGE_SLOTS = 4


class RerunView:
    """A flight's view in rerun (see the module docstring): the flight's side.

    Parameters
    ----------
    target : where it goes (:func:`app.settings.check_rerun_target`).
    viz : rates and queue size.
    intrinsics, extrinsics : the camera (:class:`~app.core.types.CameraIntrinsics`,
        :class:`~app.core.types.CameraExtrinsics`), for the pinhole and its pose on the body.
    lockstep : the flight's clock is simulated (timeline ``sim_time``), or the view is a replay:
        a full queue waits.
    clock_now_s : the flight clock's reading now (real time: maps it to wall-clock time).
    timeline : the timeline's name (default ``sim_time`` lock-step, ``wall_time`` otherwise);
        any but ``wall_time`` counts the flight clock's seconds.
    nice : the logging process's nice value (19, the lowest priority: on a busy machine it
        runs on what the flight leaves idle; in real time it then drops, lock-step the flight waits).
    recording_id : the recording's name (the flight's run name).

    Attributes (after :meth:`close`): ``dropped`` items (queue full, real time), ``logged``,
    ``errors`` (items that failed to log: counted, never raised), ``cpu_s`` (the logging
    process's CPU time, s), ``url`` (``serve``: where a viewer connects).
    """

    def __init__(
        self,
        target: str,
        viz: VizSettings,
        intrinsics: Any,
        extrinsics: Any,
        lockstep: bool,
        clock_now_s: float = 0.0,
        nice: int = 19,
        recording_id: str | None = None,
        timeline: str | None = None,
        start_timeout_s: float = 60.0,
    ) -> None:
        import multiprocessing as mp

        self.target = check_rerun_target(target)
        self.viz, self.lockstep = viz, lockstep
        line = timeline or ("sim_time" if lockstep else "wall_time")
        ctx = mp.get_context("spawn")  # never fork a process with the flight's threads running
        self._q: Any = ctx.Queue(maxsize=viz.queue)
        self._back: Any = ctx.Queue()
        self._free: Any = ctx.Queue()  # the image slots the logging process has handed back
        hw = int(intrinsics.width) * int(intrinsics.height)
        # rgb (uint8 x 3) and four maps of up to 8 bytes a pixel; frames that do not fit are pickled
        self._slots = ImageSlots.create(_pad(3 * hw) + 4 * _pad(8 * hw), IMAGE_SLOTS)
        for i in range(IMAGE_SLOTS):
            self._free.put(i)
        args = (self.target, intrinsics, extrinsics, line, time.time() - clock_now_s, nice, recording_id)
        slots = (self._slots.name, self._slots.slot_bytes)
        self._proc = ctx.Process(
            target=_log_process, args=(args, self._q, self._back, self._free, slots), name="rerun-view", daemon=True
        )
        self._proc.start()
        try:
            ready = self._back.get(timeout=start_timeout_s)
        except queue.Empty:
            ready = {"error": f"the logging process did not start within {start_timeout_s:.0f} s"}
        if "error" in ready:
            self._proc.kill()
            self._slots.close(unlink=True)
            raise RuntimeError(f"rerun view ({self.target}): {ready['error']}")
        self.url: str | None = ready.get("url")
        if self.url:
            log.warning("rerun: a viewer connects with: rerun %s", self.url)
        self.dropped = 0
        self.errors = 0
        self.logged = 0
        self.cpu_s = math.nan
        self._closed = False
        self._next_frame_t = -math.inf
        self._next_step_t = -math.inf
        self._next_points_t: dict[str, float] = {}

    # -- the runtime's side: cheap, never blocking in real time -------------------------

    def _put(self, name: str, *args: Any) -> bool:
        """Queue the logging process's method ``name`` with ``args`` (pickled off this
        thread, by the queue's feeder); False if it was dropped (real time, queue full)."""
        if self._closed:
            return False
        if self.lockstep:
            self._q.put((name, args))
            return True
        try:
            self._q.put_nowait((name, args))
        except queue.Full:
            self.dropped += 1
            return False
        return True

    def world(self, geometry: dict[str, Any], path_m: np.ndarray) -> None:
        self._put("world", geometry, np.asarray(path_m, dtype=float))

    def frame_due(self, t_s: float) -> bool:
        if t_s < self._next_frame_t - 1e-6:
            return False
        self._next_frame_t = t_s + 1.0 / self.viz.frame_hz
        return True

    def frame(
        self,
        t_s: float,
        rgb: np.ndarray | None,
        depth_m: np.ndarray,
        rel_depth: np.ndarray | None,
        completed_m: np.ndarray | None,
        ttc_s: np.ndarray | None,
        pixels_uv: np.ndarray,
        points_ttc_s: np.ndarray,
    ) -> None:
        if self._closed:
            return
        if not self.lockstep and self._q.qsize() > self.viz.queue // 2:
            self.dropped += 1  # the logger lags: images (the heaviest items) go first
            return
        try:
            slot = self._free.get(timeout=60.0) if self.lockstep else self._free.get_nowait()
        except queue.Empty:
            self.dropped += 1  # every slot still with the logger
            return
        layout = self._slots.write(slot, (rgb, depth_m, rel_depth, completed_m, ttc_s))
        if layout is None:  # larger than the camera's: through the pipe
            self._free.put(slot)
            self._put("frame", t_s, rgb, depth_m, rel_depth, completed_m, ttc_s, pixels_uv, points_ttc_s)
        elif not self._put("frame_slot", t_s, slot, layout, pixels_uv, points_ttc_s):
            self._free.put(slot)

    def points(self, t_s: float, points_m: np.ndarray, ttc_s: np.ndarray, source: str) -> None:
        # Each loop's points at most at the step rate (the sensed-depth loop runs at the camera's).
        if t_s < self._next_points_t.get(source, -math.inf) - 1e-6:
            return
        self._next_points_t[source] = t_s + 1.0 / self.viz.step_hz
        self._put("points", t_s, points_m, ttc_s, source)

    def step_due(self, t_s: float) -> bool:
        if t_s < self._next_step_t - 1e-6:
            return False
        self._next_step_t = t_s + 1.0 / self.viz.step_hz
        return True

    def step(
        self,
        t_s: float,
        row: dict[str, Any],
        plan_m: np.ndarray | None,
        ref_m: np.ndarray | None,
        memory_m: np.ndarray,
    ) -> None:
        self._put("step", t_s, row, plan_m, ref_m, memory_m)

    def event(self, ev: Event) -> None:
        self._put("event", ev)

    def close(self, timeout_s: float = 60.0) -> None:
        """Waits (at most ``timeout_s``) for the logging process to write what is queued and
        end; then its figures are known."""
        if self._closed:
            return
        self._closed = True
        try:
            self._q.put(None, timeout=timeout_s)
            done = self._back.get(timeout=timeout_s)
            self.logged, self.errors, self.cpu_s = done["logged"], done["errors"], done["cpu_s"]
        except (queue.Full, queue.Empty):
            log.warning("rerun: the logging process did not finish within %.0f s; stopped", timeout_s)
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            self._proc.kill()
        self._slots.close(unlink=True)
        if self.dropped or self.errors:
            log.warning("rerun: %d items dropped (queue full), %d failed to log", self.dropped, self.errors)


def _log_process(args: tuple[Any, ...], q: Any, back: Any, free: Any, slots: tuple[str, int]) -> None:
    """The logging process: builds the recording's sink, then logs what the flight queues
    until ``None``; reports ``{"url"}`` (or ``{"error"}``) at the start and its figures at the end.
    A frame's images come in a slot of the shared block ``slots`` (name, slot bytes), handed
    back on ``free`` once logged."""
    from drivers.clock import exit_with_parent

    exit_with_parent()
    try:
        logger = _Logger(*args, slots=ImageSlots.attach(*slots), free=free)
    except Exception as e:  # a target that cannot be reached: the flight's side says so
        back.put({"error": f"{type(e).__name__}: {e}"})
        return
    back.put({"url": logger.url})
    cpu0 = time.process_time()
    while True:
        item = q.get()
        if item is None:
            break
        name, a = item
        try:
            getattr(logger, "_" + name)(*a)
            logger.logged += 1
        except Exception:  # a view must never take the flight down
            logger.errors += 1
            if logger.errors == 1:
                log.exception("rerun: logging failed (further failures counted, not shown)")
    logger.rec.flush(timeout_sec=60.0)
    logger.rec.disconnect()  # a file gets its footer; a server (serve) frees its port for the next flight
    logger.slots.close()
    back.put({"logged": logger.logged, "errors": logger.errors, "cpu_s": time.process_time() - cpu0})


class _Logger:
    """The logging process's side: rerun's recording stream and the archetypes."""

    def __init__(
        self,
        target: str,
        intrinsics: Any,
        extrinsics: Any,
        timeline: str,
        wall_offset_s: float,
        nice: int,
        recording_id: str | None,
        slots: ImageSlots,
        free: Any,
    ) -> None:
        import rerun as rr

        if nice > 0 and hasattr(os, "nice"):
            os.nice(nice)
            if hasattr(os, "SCHED_IDLE"):
                # Linux's idle class, for this thread and the ones rerun starts from it: a core
                # only when nothing else wants one, and a flight thread that wakes preempts it
                # at once (nice 19 alone still delays a waking thread by a time slice).
                with contextlib.suppress(OSError):
                    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        self.rr, self.intr, self.extr, self.timeline = rr, intrinsics, extrinsics, timeline
        self.slots, self.free = slots, free  # a frame's images, and where their slot goes back
        self._wall_offset_s = wall_offset_s
        self.logged = self.errors = 0
        self._trail: list[np.ndarray] = []
        self._next_trail_t = -math.inf
        self.rec = rr.RecordingStream("rnav", recording_id=recording_id)
        self.url: str | None = None
        if target.endswith(".rrd"):
            Path(target).parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(target)
        elif target == "spawn":
            self.rec.spawn()
        elif target == "serve":
            self.url = self.rec.serve_grpc()
        else:
            self.rec.connect_grpc(target)
        self._static()

    def _frame_slot(
        self, t_s: float, slot: int, layout: list[Any], pixels_uv: np.ndarray, points_ttc_s: np.ndarray
    ) -> None:
        """:meth:`_frame` of the images in ``slot`` (every archetype converts them: nothing
        keeps the slot's memory), then the slot goes back to the flight."""
        try:
            rgb, depth, rel, completed, ttc = self.slots.read(slot, layout)
            self._frame(t_s, rgb, depth, rel, completed, ttc, pixels_uv, points_ttc_s)  # type: ignore[arg-type]
        finally:
            self.free.put(slot)

    def _stall(self, seconds: float) -> None:
        """Sleep (tests: a logger that lags)."""
        time.sleep(seconds)

    def _fail(self) -> None:
        """Raise (tests: an item that fails to log)."""
        raise RuntimeError("an item that fails to log")

    def _time(self, t_s: float) -> None:
        if self.timeline == "wall_time":
            self.rec.set_time("wall_time", timestamp=t_s + self._wall_offset_s)
        else:
            self.rec.set_time(self.timeline, duration=t_s)

    def _static(self) -> None:
        rr, rec, intr, extr = self.rr, self.rec, self.intr, self.extr
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)
        rec.log("world/vehicle/body", rr.Boxes3D(half_sizes=[[0.15, 0.15, 0.04]], colors=[[40, 40, 40]]), static=True)
        R = np.asarray(extr.R_body_cam, dtype=float)
        rec.log(
            "world/vehicle/camera",
            rr.Transform3D(translation=np.asarray(extr.t_body_cam_m, dtype=float), mat3x3=R),
            static=True,
        )
        rec.log(
            "world/vehicle/camera",
            rr.Pinhole(
                focal_length=[intr.fx, intr.fy],
                principal_point=[intr.cx, intr.cy],
                resolution=[intr.width, intr.height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=1.0,
            ),
            static=True,
        )
        for name in ("min_h_m2", "nu", "speed_m_s", "height_m", "nmpc_ms", "risk_points", "clearance_m"):
            rec.log(f"plots/{name}", rr.SeriesLines(names=name), static=True)

    def _world(self, geometry: dict[str, Any], path_m: np.ndarray) -> None:
        rr, rec = self.rr, self.rec
        cyl = np.asarray(geometry.get("cylinders", []), dtype=float).reshape(-1, 5)
        if len(cyl):
            centers = np.stack([cyl[:, 0], cyl[:, 1], 0.5 * (cyl[:, 3] + cyl[:, 4])], axis=1)
            rec.log(
                "world/obstacles/cylinders",
                rr.Cylinders3D(lengths=cyl[:, 4] - cyl[:, 3], radii=cyl[:, 2], centers=centers, colors=[[139, 90, 43]]),
                static=True,
            )
        box = np.asarray(geometry.get("boxes", []), dtype=float).reshape(-1, 8)
        if len(box):
            half = np.arctan2(box[:, 7], box[:, 6]) / 2
            quats = np.stack([np.zeros(len(box)), np.zeros(len(box)), np.sin(half), np.cos(half)], axis=1)
            rec.log(
                "world/obstacles/boxes",
                rr.Boxes3D(centers=box[:, 0:3], half_sizes=box[:, 3:6], quaternions=quats, colors=[[112, 128, 144]]),
                static=True,
            )
        sph = np.asarray(geometry.get("spheres", []), dtype=float).reshape(-1, 4)
        if len(sph):
            rec.log(
                "world/obstacles/spheres",
                rr.Ellipsoids3D(
                    centers=sph[:, 0:3], half_sizes=np.repeat(sph[:, 3:4], 3, axis=1), colors=[[70, 130, 180]]
                ),
                static=True,
            )
        if len(path_m):
            rec.log("world/mission", rr.LineStrips3D([path_m], colors=[[0, 160, 0]], radii=0.03), static=True)

    def _frame(
        self,
        t_s: float,
        rgb: np.ndarray | None,
        depth_m: np.ndarray,
        rel: np.ndarray | None,
        completed_m: np.ndarray | None,
        ttc_s: np.ndarray | None,
        pixels_uv: np.ndarray,
        points_ttc_s: np.ndarray,
    ) -> None:
        rr, rec = self.rr, self.rec
        self._time(t_s)
        cam = "world/vehicle/camera"
        if rgb is not None:
            rec.log(f"{cam}/rgb", rr.EncodedImage(contents=_jpeg(rgb), media_type="image/jpeg"))
        rec.log(f"{cam}/depth", rr.DepthImage(_mm(depth_m), meter=1000.0, colormap="turbo"))
        if rel is not None:
            r = np.nan_to_num(np.asarray(rel, dtype=np.float32))
            lo, hi = float(r.min()), float(r.max())
            img = ((r - lo) / (hi - lo) * 255).astype(np.uint8) if hi > lo else np.zeros(r.shape, np.uint8)
            rec.log(f"{cam}/network_depth", rr.Image(img, color_model="L"))
        if completed_m is not None:
            rec.log(f"{cam}/completed_depth", rr.DepthImage(_mm(completed_m), meter=1000.0, colormap="turbo"))
        if ttc_s is not None:
            rec.log(f"{cam}/ttc", rr.EncodedImage(contents=_jpeg(ttc_colors(ttc_s)), media_type="image/jpeg"))
        uv = np.asarray(pixels_uv, dtype=float).reshape(-1, 2)
        rec.log(f"{cam}/selected", rr.Points2D(uv, colors=ttc_colors(points_ttc_s), radii=3.0))

    def _points(self, t_s: float, points_m: np.ndarray, ttc_s: np.ndarray, source: str) -> None:
        rr = self.rr
        self._time(t_s)
        pts = np.asarray(points_m, dtype=float).reshape(-1, 3)
        self.rec.log(f"world/risk_points/{source}", rr.Points3D(pts, colors=ttc_colors(ttc_s), radii=0.06))

    def _step(
        self, t_s: float, row: dict[str, Any], plan_m: np.ndarray | None, ref_m: np.ndarray | None, memory_m: np.ndarray
    ) -> None:
        rr, rec = self.rr, self.rec
        self._time(t_s)
        p = np.array([row["north_m"], row["east_m"], row["down_m"]], dtype=float)
        v = np.array([row["vn_m_s"], row["ve_m_s"], row["vd_m_s"]], dtype=float)
        q = np.array([row["qx"], row["qy"], row["qz"], row["qw"]], dtype=float)
        if np.isfinite(p).all() and np.isfinite(q).all():
            rec.log("world/vehicle", rr.Transform3D(translation=p, quaternion=rr.Quaternion(xyzw=q)))
            if t_s >= self._next_trail_t:
                self._next_trail_t = t_s + 0.5
                self._trail.append(p)
                rec.log("world/trail", rr.LineStrips3D([np.array(self._trail)], colors=[[30, 30, 200]]))
        if plan_m is not None:
            rec.log("world/nmpc/predicted", rr.LineStrips3D([plan_m], colors=[[230, 120, 0]], radii=0.03))
        if ref_m is not None:
            rec.log("world/nmpc/reference", rr.LineStrips3D([ref_m], colors=[[0, 160, 0]], radii=0.02))
        mem = np.asarray(memory_m, dtype=float).reshape(-1, 3)
        d = mem - p
        dist = np.sqrt((d * d).sum(axis=1))
        _closing, ttc = closing_ttc(d, dist, v)
        rec.log("world/risk_memory", rr.Points3D(mem, colors=ttc_colors(ttc), radii=0.03))
        series = {
            "min_h_m2": row.get("min_cbf"),
            "nu": row.get("nu"),
            "speed_m_s": float(np.linalg.norm(v)),
            "height_m": -p[2],
            "nmpc_ms": row.get("nmpc_ms"),
            "risk_points": row.get("n_points"),
            "clearance_m": row.get("clearance_m"),
        }
        for name, val in series.items():
            try:
                x = float(val)  # type: ignore[arg-type]
            except (TypeError, ValueError):
                continue
            if math.isfinite(x):
                rec.log(f"plots/{name}", rr.Scalars(x))

    def _event(self, ev: Event) -> None:
        self._time(ev.t_s)
        level = "WARN" if ev.kind.value in ("fault", "abort", "inject") else "INFO"
        what = ev.action or ev.state or ev.fault or ev.what or ""
        text = f"{ev.kind.value}: {what} {ev.detail}".strip()
        self.rec.log("events", self.rr.TextLog(text, level=level))


def open_view(
    settings: Settings, lockstep: bool, clock_now_s: float = 0.0, recording_id: str | None = None
) -> RerunView | None:
    """The view ``settings.viz.rerun`` asks for, or None (off)."""
    target = settings.viz.rerun
    if target is None:
        return None
    try:
        import rerun  # noqa: F401
    except ImportError as e:
        raise RuntimeError("viz.rerun (--rerun) needs rerun-sdk: pip install -e '.[viz]'") from e
    return RerunView(
        target,
        settings.viz,
        settings.camera.camera_intrinsics(),
        settings.camera.camera_extrinsics(),
        lockstep,
        clock_now_s,
        recording_id=recording_id,
    )
