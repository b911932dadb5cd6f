"""The simulated world in one object: plant, PX4-like autopilot, obstacles, camera model.

Shared by the mock drone and the mock camera (in-process) and by the MAVLink mock
autopilot. Everything is advanced lazily to the time it is asked about, in time order, so
the simulation is deterministic for a given seed under the lock-step clock.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from app.core.geometry import quat_to_rot
from app.core.types import CameraIntrinsics, FloatArray, RgbdFrame, VehicleState
from sitl.autopilot import AutopilotConfig, SimAutopilot
from sitl.estimate import EstimateModel
from sitl.physics import Plant, WindModel
from sitl.render import Renderer
from sitl.sensor import D435iModel, SimulatedDepthNet
from sitl.settings import SimSpec, plant_params, realized
from sitl.world import World


@dataclass
class CollisionMonitor:
    """Ground truth: clearance between the body sphere and the obstacles, and ground impacts.

    A touchdown faster than ``ground_impact_limit_m_s`` (downward, m/s) is a crash into the
    ground and counts as a collision (``collided``, with ``ground_impact_m_s`` set); a landing
    at the autopilot's descent speed is not.
    """

    world: World
    body_radius_m: float
    ground_impact_limit_m_s: float = math.inf
    min_clearance_m: float = math.inf
    collided: bool = False
    first_collision_t_s: float | None = None
    ground_impact_m_s: float = 0.0
    samples: list[tuple[float, float]] = field(default_factory=list)

    def check(self, t_s: float, p: FloatArray, impact_m_s: float = 0.0, world_t_s: float = 0.0) -> float:
        """Clearance (m) of position ``p`` (NED, m) at ``t_s``, the obstacles where they are at
        ``world_t_s`` (s from the simulation's start: :meth:`World.at`); ``impact_m_s``: the
        plant's largest downward speed at ground contact so far."""
        c = self.world.at(world_t_s).distance(p) - self.body_radius_m
        if c < self.min_clearance_m:
            self.min_clearance_m = c
        hit = c < 0
        if impact_m_s > self.ground_impact_m_s:
            self.ground_impact_m_s = impact_m_s
            hit = hit or impact_m_s > self.ground_impact_limit_m_s
        if hit and not self.collided:
            self.collided = True
            self.first_collision_t_s = t_s
        return c


class Simulation:
    """Plant + autopilot + world + sensor models, seeded.

    Parameters
    ----------
    spec : what the simulator needs (``Settings.sim_spec()``: the sim settings, the true
        vehicle, the camera).
    world : the obstacles.
    seed : fixes the sensor noise, the simulated network's distortion and the wind.
    """

    def __init__(self, spec: SimSpec, world: World, seed: int = 0) -> None:
        self.spec = spec
        self.world = world
        #: the settings this flight simulates (``sim.realism`` drawn for ``seed``)
        self.settings = sim = realized(spec.sim, seed)
        self.rng = np.random.default_rng(seed)
        wind = None
        if sim.wind_gust_std_m_s > 0 or any(sim.wind_mean_m_s):
            wind = WindModel(
                np.asarray(sim.wind_mean_m_s, float),
                sim.wind_gust_std_m_s,
                sim.wind_gust_tau_s,
                np.random.default_rng(seed + 1),
            )
        self.plant = Plant(
            plant_params(spec.vehicle, sim),
            sim.physics_rate_hz,
            sim.motor_time_constant_s,
            rate_gains_1_s=sim.rate_bandwidth_1_s,
            wind=wind,
        )
        self.autopilot = SimAutopilot(
            self.plant,
            AutopilotConfig(
                offboard_loss_timeout_s=sim.offboard_loss_timeout_s,
                setpoint_delay_s=sim.setpoint_delay_s,
                thrust_scale=sim.thrust_scale,
                battery_sag_per_min=sim.battery_sag_per_min,
            ),
        )
        self.intrinsics: CameraIntrinsics = spec.intrinsics
        self.extrinsics = spec.extrinsics
        self.renderer = Renderer(world, self.intrinsics)
        self.sensor = D435iModel(sim.artifacts, np.random.default_rng(seed + 2))
        self.depth_net = SimulatedDepthNet(sim.depth_net, np.random.default_rng(seed + 3))
        self.sensor.warmup()  # their kernels compile now, not in the first frames of a flight
        self.depth_net.warmup()
        self.collisions = CollisionMonitor(world, spec.body_radius_m, sim.ground_impact_limit_m_s)
        self.estimator = EstimateModel(sim.estimate, np.random.default_rng(seed + 4))
        #: the camera link's jitter and drops (:class:`drivers.mock.camera.MockCamera`)
        self.camera_rng = np.random.default_rng(seed + 5)
        self.frames_rendered = 0
        self.render_ms: list[float] = []
        self._t0_s = self.autopilot.t_s
        self._render_pool: ThreadPoolExecutor | None = None  # the render thread (capture_later)
        #: shade the colour image (False: black, where nothing reads its pixels: the composition
        #: root knows, :func:`app.compose.build`)
        self.shade_rgb = True

    @property
    def t_s(self) -> float:
        return self.autopilot.t_s

    @property
    def world_t_s(self) -> float:
        """The simulation's time from its start (s): the moving obstacles' clock."""
        return self.autopilot.t_s - self._t0_s

    def world_now(self) -> World:
        """The obstacles where they are now (:meth:`World.at`)."""
        return self.world.at(self.world_t_s)

    def clearance(self) -> float:
        """True centre-to-surface distance (m) of the body sphere to the obstacles now."""
        return self.world_now().distance(self.plant.x[0:3]) - self.spec.body_radius_m

    def start_clock(self, t_s: float) -> None:
        """Put the simulation's time origin at ``t_s`` (e.g. a wall clock's now), before anything ran.

        Without it, a simulation started against the monotonic wall clock (``--realtime``,
        ``rnav serve`` with the mock drivers) would first integrate the machine's uptime.
        """
        self.autopilot.start_clock(t_s)
        self._t0_s = self.autopilot.t_s

    def advance_to(self, t_s: float) -> None:
        if t_s > self.autopilot.t_s:
            self.autopilot.advance_to(t_s)
            self.collisions.check(self.autopilot.t_s, self.plant.x[0:3], self.plant.max_impact_m_s, self.world_t_s)

    def truth(self) -> VehicleState:
        return self.autopilot.state()

    def estimate(self, t_s: float) -> VehicleState:
        """The autopilot's state estimate delivered at ``t_s`` (:class:`sitl.estimate.EstimateModel`:
        the truth, or late, noisy and biased as ``sim.estimate`` says); stamped ``t_s``, as a
        receiver stamps it (the lag is not known to rnav)."""
        self.advance_to(t_s)
        return VehicleState.from_vector(t_s, self.estimator.estimate(t_s, self.plant.x.copy()))

    def camera_pose(self) -> tuple[FloatArray, FloatArray]:
        """(p_world_cam, R_world_cam) of the camera now."""
        R_wb = quat_to_rot(self.plant.x[6:10])
        p = self.plant.x[0:3] + R_wb @ self.extrinsics.t_body_cam_m
        return p, R_wb @ self.extrinsics.R_body_cam

    def capture(self, t_s: float, seq: int) -> RgbdFrame:
        """Render and sense one frame at ``t_s`` (waits for it: :meth:`capture_later`)."""
        return self.capture_later(t_s, seq).result()

    def capture_later(self, t_s: float, seq: int) -> Future[RgbdFrame]:
        """Begin the frame exposed at ``t_s``: the plant is advanced and the camera's pose taken
        now; rendering and the D435i model run on the simulation's render thread, one frame
        after another in the order asked (the sensor's noise is drawn in frame order), and the
        future holds the frame.

        The kernels release the GIL, so the caller goes on meanwhile: a lock-step camera
        renders during the link's modelled latency (:class:`drivers.mock.camera.MockCamera`).
        The render thread touches only the renderer and the sensor model, so the frames are
        the same as rendered inline, whatever the timing.
        """
        self.advance_to(t_s)
        p, R = self.camera_pose()
        if self._render_pool is None:
            self._render_pool = ThreadPoolExecutor(1, thread_name_prefix="sim-render")
        return self._render_pool.submit(self._render, t_s, seq, p, R, self.world_t_s)

    def close(self) -> None:
        """Wait for the frames still rendering and end the render thread (a later capture starts
        a new one): a flight's frame count and render times are then complete."""
        if self._render_pool is not None:
            self._render_pool.shutdown(wait=True)
            self._render_pool = None

    def _render(self, t_s: float, seq: int, p: FloatArray, R: FloatArray, world_t_s: float) -> RgbdFrame:
        t0 = time.perf_counter()
        view = self.renderer.render(p, R, world_t_s, rgb=self.shade_rgb)
        self.render_ms.append((time.perf_counter() - t0) * 1e3)
        depth = self.sensor.sense(view.depth_m)
        self.frames_rendered += 1
        return RgbdFrame(
            t_s=t_s,
            seq=seq,
            rgb=view.rgb,
            depth_m=depth,
            intrinsics=self.intrinsics,
            device_t_s=t_s,
            truth_depth_m=view.depth_m,
        )
