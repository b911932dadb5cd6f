"""The RealSense D435i driver: the only module that imports pyrealsense2.

Depth and colour through ``rs.pipeline``, depth aligned to colour (``rs.align``), the High
Accuracy preset (or a JSON preset file), intrinsics and depth scale read from the device,
frames stamped on the host's monotonic clock (the runtime's) with the device time stamps
kept, reconnection after a USB drop, and playback of a recording (``.db3``, as
librealsense 2.59 writes them; ``.bag`` is read where the SDK still can).

The blocking reads live on their own thread, which hands only the newest frame to the event
loop (``loop.call_soon_threadsafe`` into a newest-only slot): a slow consumer drops frames,
it never queues them.

Stream modes: the D435i has no 320x240 depth mode, so the driver asks for the first of
``MODES`` the device can resolve (depth 640x480 + colour at the configured size, then the
configured size for both, then 424x240 + 424x240), aligns depth to colour, and resizes to the
configured resolution if they still differ (intrinsics scaled with it).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyrealsense2 as rs

from app.core.types import CameraIntrinsics, RgbdFrame
from drivers.base import CameraError
from drivers.slot import LatestSlot

log = logging.getLogger(__name__)

PRESETS = {"default": 1, "high_accuracy": 3, "high_density": 4, "medium_density": 5}


@dataclass
class RealsenseStats:
    frames: int = 0
    incomplete: int = 0
    reconnects: int = 0
    dropped: int = 0
    last_error: str = ""


class _PlaybackSource:
    """A recording opened sensor by sensor into a syncer, the pipeline's interface where used.

    ``rs.pipeline`` playback drops frames when the file is read faster than real time (its
    queue holds one frameset); loading the device and starting its sensors into a deep
    syncer does not (measured: 40 of 40 runs complete, against about 1 in 10 incomplete).
    """

    def __init__(self, ctx: Any, path: Path, realtime: bool) -> None:
        if not path.is_file():
            raise CameraError("playback", f"{path}: no such recording (.db3, or .bag where the SDK still reads it)")
        self.ctx, self.path = ctx, path
        self.device = ctx.load_device(str(path))
        pb = self.device.as_playback()
        pb.set_real_time(realtime)
        self.playback = pb
        self.sync = rs.syncer(100)
        self.sensors = list(self.device.query_sensors())
        self.color_intrinsics = None
        for sensor in self.sensors:
            profiles = sensor.get_stream_profiles()
            for p in profiles:
                if p.stream_type() == rs.stream.color:
                    self.color_intrinsics = p.as_video_stream_profile().get_intrinsics()
            sensor.open(profiles)
        if self.color_intrinsics is None:
            raise CameraError("playback", f"{path}: the recording has no colour stream")
        for sensor in self.sensors:
            sensor.start(self.sync)

    def try_wait_for_frames(self, timeout_ms: int) -> tuple[bool, Any]:
        return self.sync.try_wait_for_frames(timeout_ms)

    def stop(self) -> None:
        for sensor in self.sensors:
            with contextlib.suppress(RuntimeError):
                sensor.stop()
            with contextlib.suppress(RuntimeError):
                sensor.close()
        with contextlib.suppress(RuntimeError):
            self.ctx.unload_device(str(self.path))


class RealSenseCamera:
    """RgbdCamera over a D435i (or a recording, or a software device for tests).

    Parameters
    ----------
    width, height, fps : the output resolution and rate.
    serial : a device serial (None: the first device).
    preset : "high_accuracy", "default", ... or a path to a JSON preset.
    playback_file : play this recording instead of a device.
    realtime_playback : play a recording at its recorded pace (False: as fast as read).
    reconnect_s : wait between reconnection attempts, s.
    context : an ``rs.context`` (tests pass one holding a software device).
    frame_timeout_s : no frame for this long counts as a lost device, s.
    """

    def __init__(
        self,
        width: int = 424,
        height: int = 240,
        fps: int = 60,
        serial: str | None = None,
        preset: str = "high_accuracy",
        playback_file: Path | None = None,
        realtime_playback: bool = True,
        reconnect_s: float = 1.0,
        context: Any | None = None,
        frame_timeout_s: float = 1.0,
    ) -> None:
        self.width, self.height, self.fps = width, height, int(fps)
        self.serial, self.preset = serial, preset
        self.playback_file = Path(playback_file) if playback_file else None
        self.realtime_playback = realtime_playback
        self.reconnect_s, self.frame_timeout_s = reconnect_s, frame_timeout_s
        self.ctx = context if context is not None else rs.context()
        self._slot: LatestSlot[RgbdFrame] = LatestSlot()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._started = threading.Event()
        self._removed = threading.Event()
        self._intr: CameraIntrinsics | None = None
        self.stats = RealsenseStats()
        self.playback_finished = threading.Event()
        self.device_name = ""
        self._seq = 0  # continues across reconnections, so waiters never see it go back

    # ------------------------------------------------------------------ contract
    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self._intr is None:
            raise CameraError("intrinsics", "the camera has not started yet")
        return self._intr

    async def start(self, timeout_s: float = 10.0) -> None:
        """Open the device (or file) and start the reader thread; raises CameraError on timeout."""
        if self._thread is not None:
            return
        self._loop = asyncio.get_running_loop()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="realsense", daemon=True)
        self._thread.start()
        t_end = time.monotonic() + timeout_s
        while not self._started.is_set():
            if time.monotonic() > t_end:
                self._stop.set()
                raise CameraError("start", f"no device or stream within {timeout_s:.0f} s ({self.stats.last_error})")
            await asyncio.sleep(0.02)

    async def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 5.0)
            self._thread = None

    def latest(self) -> RgbdFrame | None:
        return self._slot.latest()

    async def wait_frame(self, after_seq: int, timeout_s: float) -> RgbdFrame | None:
        return await self._slot.wait_newer(after_seq, timeout_s, key=lambda f: f.seq)

    # ------------------------------------------------------------------ the reader thread
    def _config(self, pipe: Any) -> tuple[Any, str]:
        modes = [
            ((640, 480), (self.width, self.height)),
            ((self.width, self.height), (self.width, self.height)),
            ((424, 240), (424, 240)),
            ((640, 480), (640, 480)),
        ]
        for (dw, dh), (cw, ch) in modes:
            cfg = rs.config()
            if self.serial:
                cfg.enable_device(self.serial)
            cfg.enable_stream(rs.stream.depth, dw, dh, rs.format.z16, self.fps)
            cfg.enable_stream(rs.stream.color, cw, ch, rs.format.rgb8, self.fps)
            if cfg.can_resolve(rs.pipeline_wrapper(pipe)):
                return cfg, f"depth {dw}x{dh} + colour {cw}x{ch} @ {self.fps} Hz"
        raise CameraError("configure", f"no supported depth+colour mode at {self.fps} Hz")

    def _apply_preset(self, dev: Any) -> None:
        sensor = next((s for s in dev.query_sensors() if s.supports(rs.option.depth_units)), None)
        if sensor is None:
            return
        for s in dev.query_sensors():
            if s.supports(rs.option.global_time_enabled):
                with contextlib.suppress(RuntimeError):
                    s.set_option(rs.option.global_time_enabled, 1)
        if self.preset in PRESETS:
            if sensor.supports(rs.option.visual_preset):
                sensor.set_option(rs.option.visual_preset, PRESETS[self.preset])
            return
        path = Path(self.preset)
        if not path.is_file():
            raise CameraError("preset", f"{path}: neither a preset name ({', '.join(PRESETS)}) nor a JSON file")
        try:
            adv = rs.rs400_advanced_mode(dev)
            if not adv.is_enabled():
                raise CameraError("preset", "advanced mode is off on this device (enable it once with the Viewer)")
            adv.load_json(path.read_text())
        except RuntimeError as e:
            raise CameraError("preset", f"this device does not take JSON presets ({e})") from e

    def _open(self) -> tuple[Any, Any, float]:
        if self.playback_file is not None:
            src = _PlaybackSource(self.ctx, self.playback_file, self.realtime_playback)
            dev, color, how = src.device, src.color_intrinsics, f"playback of {self.playback_file}"
            pipe: Any = src
        else:
            pipe = rs.pipeline(self.ctx)
            cfg, how = self._config(pipe)
            profile = pipe.start(cfg)
            dev = profile.get_device()
            color = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.device_name = dev.get_info(rs.camera_info.name) if dev.supports(rs.camera_info.name) else "?"
        if self.playback_file is None:
            self._apply_preset(dev)
        scale = 0.001
        for s in dev.query_sensors():
            if s.supports(rs.option.depth_units):
                scale = float(s.get_option(rs.option.depth_units))
                break
        sx, sy = self.width / color.width, self.height / color.height
        self._intr = CameraIntrinsics(
            self.width,
            self.height,
            color.fx * sx,
            color.fy * sy,
            (color.ppx + 0.5) * sx - 0.5,
            (color.ppy + 0.5) * sy - 0.5,
        )
        log.info("RealSense %s: %s, depth scale %.5f m", self.device_name, how, scale)
        return pipe, rs.align(rs.stream.color), scale

    def _run(self) -> None:
        with contextlib.suppress(RuntimeError):
            self.ctx.set_devices_changed_callback(self._devices_changed)
        while not self._stop.is_set():
            try:
                pipe, align, scale = self._open()
            except (RuntimeError, CameraError) as e:
                self.stats.last_error = str(e)
                log.warning("RealSense: %s; retrying in %.1f s", e, self.reconnect_s)
                self._stop.wait(self.reconnect_s)
                continue
            self._started.set()
            self._removed.clear()
            try:
                self._read(pipe, align, scale)
            finally:
                with contextlib.suppress(RuntimeError):
                    pipe.stop()
            if self.playback_file is not None:
                self.playback_finished.set()
                return
            if not self._stop.is_set():
                self.stats.reconnects += 1
                log.warning("RealSense lost (%s); reconnecting", self.stats.last_error)
                self._stop.wait(self.reconnect_s)

    def _devices_changed(self, info: Any) -> None:
        # On a librealsense thread: only set a flag.
        with contextlib.suppress(RuntimeError):
            for dev in self.ctx.query_devices():
                if info.was_removed(dev):
                    self._removed.set()

    def _read(self, pipe: Any, align: Any, scale: float) -> None:
        timeout_ms = int(self.frame_timeout_s * 1000)
        while not self._stop.is_set() and not self._removed.is_set():
            ok, fs = pipe.try_wait_for_frames(timeout_ms)
            if not ok:
                self.stats.last_error = f"no frame within {self.frame_timeout_s:.1f} s"
                return
            t_arrival = time.monotonic()
            depth, color = fs.get_depth_frame(), fs.get_color_frame()
            if not depth or not color:
                self.stats.incomplete += 1
                continue
            try:
                aligned = align.process(fs)
                d = aligned.get_depth_frame()
                units = d.get_units() or scale
                depth_m = np.asanyarray(d.get_data()).astype(np.float32) * np.float32(units)
                rgb = np.array(np.asanyarray(color.get_data()), copy=True)
            except RuntimeError as e:
                self.stats.incomplete += 1
                self.stats.last_error = str(e)
                continue
            if depth_m.shape != (self.height, self.width):
                depth_m = cv2.resize(depth_m, (self.width, self.height), interpolation=cv2.INTER_NEAREST)
            if rgb.shape[:2] != (self.height, self.width):
                rgb = cv2.resize(rgb, (self.width, self.height), interpolation=cv2.INTER_AREA)
            ts_ms = color.get_timestamp()
            t_exp = t_arrival
            if color.get_frame_timestamp_domain() == rs.timestamp_domain.global_time:
                # The device clock mapped onto the host's wall clock: move it onto monotonic time.
                t_exp = t_arrival - max(0.0, time.time() - ts_ms / 1000.0)
            self._seq += 1
            self.stats.frames += 1
            frame = RgbdFrame(
                t_s=t_exp,
                seq=self._seq,
                rgb=rgb,
                depth_m=depth_m,
                intrinsics=self.intrinsics,
                device_t_s=ts_ms / 1000.0,
            )
            loop = self._loop
            if loop is not None and not loop.is_closed():
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(self._slot.put, frame)
        if self._removed.is_set():
            self.stats.last_error = "device removed"
