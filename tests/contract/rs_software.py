"""A pyrealsense2 software device that behaves like a D435i for the driver's tests."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pyrealsense2 as rs

W, H, FPS = 320, 240, 60
SERIAL = "SW0001"


def _intrinsics(fx: float, fy: float, ppx: float, ppy: float) -> Any:
    i = rs.intrinsics()
    i.width, i.height = W, H
    i.fx, i.fy, i.ppx, i.ppy = fx, fy, ppx, ppy
    i.model = rs.distortion.brown_conrady
    i.coeffs = [0.0] * 5
    return i


class SoftwareD435i:
    """Depth z16 + colour rgb8 320x240 at 60 Hz, registered in ``self.ctx`` like a real device.

    ``feed(n)`` injects ``n`` frame pairs from a thread at the frame rate: depth
    ``1000 + k`` mm and colour value ``k % 256`` for frame k (1-based).
    """

    def __init__(self) -> None:
        self.ctx = rs.context()
        self.dev = rs.software_device()
        self.dev.register_info(rs.camera_info.name, "Software D435i")
        self.dev.register_info(rs.camera_info.serial_number, SERIAL)
        self.ds = self.dev.add_sensor("Stereo Module")
        self.cs = self.dev.add_sensor("RGB Camera")
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = rs.stream.depth, 0, 0
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = W, H, FPS, 2, rs.format.z16
        vs.intrinsics = _intrinsics(300.0, 300.0, 159.5, 119.5)
        self.dp = self.ds.add_video_stream(vs, True)
        cs = rs.video_stream()
        cs.type, cs.index, cs.uid = rs.stream.color, 0, 1
        cs.width, cs.height, cs.fps, cs.bpp, cs.fmt = W, H, FPS, 3, rs.format.rgb8
        cs.intrinsics = _intrinsics(305.0, 306.0, 160.0, 121.0)
        self.cp = self.cs.add_video_stream(cs, True)
        self.ds.add_read_only_option(rs.option.depth_units, 0.001)
        e = rs.extrinsics()
        e.rotation = [1, 0, 0, 0, 1, 0, 0, 0, 1]
        e.translation = [0.0, 0.0, 0.0]
        self.dp.register_extrinsics_to(self.cp, e)
        self.dev.create_matcher(rs.matchers.default)
        # librealsense 2.59 keeps only a weak reference to a software device added to a
        # context: hold the devices-changed event, or the pipeline finds no device.
        self._keep: list[Any] = []
        self.ctx.set_devices_changed_callback(lambda info: self._keep.append(info.get_new_devices()))
        self.dev.add_to(self.ctx)
        self._thread: threading.Thread | None = None
        self.stop_event = threading.Event()

    def _inject(self, sensor: Any, prof: Any, arr: np.ndarray, ts_ms: float, n: int, bpp: int) -> None:
        f = rs.software_video_frame()
        f.pixels = arr
        f.stride = arr.shape[1] * bpp
        f.bpp = bpp
        f.timestamp = ts_ms
        f.domain = rs.timestamp_domain.system_time
        f.frame_number = n
        f.profile = prof.as_video_stream_profile()
        sensor.on_video_frame(f)

    def inject_pair(self, k: int, t_ms: float) -> None:
        self._inject(self.ds, self.dp, np.full((H, W), 1000 + k, np.uint16), t_ms, k, 2)
        self._inject(self.cs, self.cp, np.full((H, W, 3), k % 256, np.uint8), t_ms, k, 3)

    def feed(self, n: int, period_s: float = 1.0 / FPS) -> threading.Thread:
        def run() -> None:
            t0 = time.time() * 1000.0
            for k in range(1, n + 1):
                if self.stop_event.is_set():
                    return
                self.inject_pair(k, t0 + k * 1000.0 * period_s)
                time.sleep(period_s)

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()
        return self._thread
