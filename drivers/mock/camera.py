"""The mock camera: renders the simulated world at the camera rate, through the D435i model.

Frames are stamped with their exposure time and delivered ``latency_s`` later into a
newest-only slot, like the RealSense driver does.
"""

from __future__ import annotations

import asyncio
import contextlib
from concurrent.futures import Future

from app.core.types import CameraIntrinsics, RgbdFrame
from drivers.clock import Clock
from drivers.slot import LatestSlot
from sitl.sim import Simulation


class _SlotCamera:
    """What both mock cameras share: a frame loop task (``_run``) filling a newest-only slot."""

    task_name = "camera"

    def __init__(self, clock: Clock, period_s: float) -> None:
        self.clock = clock
        self.period_s = period_s
        self._slot: LatestSlot[RgbdFrame] = LatestSlot()
        self._task: asyncio.Task[None] | None = None
        self._seq = 0

    async def _run(self) -> None:
        raise NotImplementedError

    async def start(self) -> None:
        if self._task is None:
            self._task = asyncio.create_task(self._run(), name=self.task_name)

    def latest(self) -> RgbdFrame | None:
        return self._slot.latest()

    async def wait_frame(self, after_seq: int, timeout_s: float) -> RgbdFrame | None:
        return await self._slot.wait_newer(after_seq, timeout_s, key=lambda f: f.seq)

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None


class MockCamera(_SlotCamera):
    """RgbdCamera over :class:`sitl.sim.Simulation`.

    Parameters
    ----------
    sim : the simulation (shared with the mock drone).
    clock : the runtime's clock.
    rate_hz : frame rate, Hz.
    latency_s : exposure-to-delivery delay, s; ``jitter_s``: uniform 0..jitter_s added per frame.
    drop_fraction : frames lost on the link (rendered, never delivered).
    """

    task_name = "mock-camera"

    def __init__(
        self,
        sim: Simulation,
        clock: Clock,
        rate_hz: float = 60.0,
        latency_s: float = 0.01,
        jitter_s: float = 0.0,
        drop_fraction: float = 0.0,
    ) -> None:
        super().__init__(clock, 1.0 / rate_hz)
        self.sim = sim
        self.latency_s, self.jitter_s, self.drop_fraction = latency_s, jitter_s, drop_fraction
        self.dropped = 0
        self._last_at = -float("inf")
        # Fault hooks: frames stop (paused) or are held back and released together (burst).
        self.paused = False
        self.extra_delay_s = 0.0
        self.transform = None  # optional callable(frame) -> frame, for corrupted-data faults
        self._failed: Exception | None = None  # a render on the render thread failed

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.sim.intrinsics

    async def _run(self) -> None:
        t_next = self.clock.now()
        while True:
            t_next += self.period_s
            await self.clock.sleep_until(t_next)
            if self._failed is not None:
                raise self._failed
            if self.paused:
                continue
            self._seq += 1
            frame: RgbdFrame | Future[RgbdFrame]
            if self.clock.lockstep and self.transform is None:
                # Lock-step: the frame renders on the simulation's render thread while the
                # flight goes on, and is waited for when the link delivers it (the same frame,
                # in the same simulated time, as rendered here and now).
                frame = self.sim.capture_later(t_next, self._seq)
            else:
                frame = self.sim.capture(t_next, self._seq)
                if self.transform is not None:
                    frame = self.transform(frame)
            if self.drop_fraction > 0 and self.sim.camera_rng.random() < self.drop_fraction:
                self.dropped += 1  # lost on the link: rnav never sees it
                continue
            jitter = self.jitter_s * self.sim.camera_rng.random() if self.jitter_s > 0 else 0.0
            delay = self.latency_s + jitter + self.extra_delay_s
            now = self.clock.now()
            if now + delay < self._last_at:  # in order, as a camera's link delivers
                delay = self._last_at - now
            self._last_at = now + delay
            if delay > 0:
                asyncio.get_running_loop().call_later(delay, self._deliver, frame)
            else:
                self._deliver(frame)

    def _deliver(self, frame: RgbdFrame | Future[RgbdFrame]) -> None:
        """Put a frame into the slot (waiting for its render); a render that failed ends the
        camera's task at its next frame, as a failure in :meth:`_run` itself does."""
        if isinstance(frame, Future):
            try:
                frame = frame.result()
            except Exception as e:
                self._failed = e
                return
        self._slot.put(frame)


class PoseCamera(_SlotCamera):
    """A mock camera for a vehicle simulated elsewhere (``rnav mock-px4``, PX4 SITL).

    It renders ``world`` at the camera rate from the pose ``pose_source()`` returns (the
    flight controller's state estimate), through the same D435i model as the in-process
    mock camera, so rnav can fly against a separate autopilot process with simulated
    vision. Rendering runs off the event loop (:meth:`Clock.offload`).

    Parameters
    ----------
    world : the obstacles (the same world the autopilot process simulates).
    settings : camera and sensor-model settings.
    clock : the runtime's clock.
    pose_source : returns the newest vehicle state, or None.
    seed : sensor noise.
    """

    task_name = "pose-camera"

    def __init__(self, world, settings, clock: Clock, pose_source, seed: int = 0) -> None:
        import numpy as np

        from sitl.render import Renderer
        from sitl.sensor import D435iModel, SimulatedDepthNet

        super().__init__(clock, 1.0 / settings.camera.rate_hz)
        self.settings = settings
        self._intr = settings.camera.camera_intrinsics()
        self._extr = settings.camera.camera_extrinsics()
        self.renderer = Renderer(world, self._intr)
        self.sensor = D435iModel(settings.sim.artifacts, np.random.default_rng(seed + 2))
        self.depth_net = SimulatedDepthNet(settings.sim.depth_net, np.random.default_rng(seed + 3))
        self.pose_source = pose_source

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intr

    def warmup(self) -> None:
        """Render and sense one frame (compiles, or loads, the renderer's kernels now, not in
        the first frames of a flight)."""
        from app.core.types import VehicleState

        self._capture(VehicleState.hover(0.0), 0)  # the renderer's and the D435i model's kernels
        self.depth_net.warmup()

    def _capture(self, state, seq: int) -> RgbdFrame:
        from app.core.geometry import quat_to_rot

        R_wb = quat_to_rot(state.q_wxyz)
        p = state.p_world_m + R_wb @ self._extr.t_body_cam_m
        view = self.renderer.render(p, R_wb @ self._extr.R_body_cam)
        depth = self.sensor.sense(view.depth_m)
        return RgbdFrame(state.t_s, seq, view.rgb, depth, self._intr, device_t_s=state.t_s, truth_depth_m=view.depth_m)

    async def _run(self) -> None:
        t_next = self.clock.now()
        while True:
            t_next += self.period_s
            await self.clock.sleep_until(t_next)
            state = self.pose_source()
            if state is None:
                continue
            self._seq += 1
            frame = await self.clock.offload(self._capture, state, self._seq)
            self._slot.put(frame)
