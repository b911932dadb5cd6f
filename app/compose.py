"""The one composition root: drivers, depth network, simulator truth and record metadata
for ``rnav sim``, ``rnav fly`` and ``rnav serve``.

:func:`build_net` builds the depth network the settings name (a checkpoint is loaded and
checked before anything connects); :func:`build` the drivers of a mode:

- ``sim``: the built-in simulator (physics, the autopilot's behaviour) behind the mock drone
  and camera, its ground truth for the record;
- ``fly``: MAVSDK to the autopilot, and the RealSense, or (``camera="mock"`` with a world:
  PX4 SITL or ``rnav mock-px4``) the pose-rendering camera;
- ``serve``: as ``sim`` when ``drivers.flight_controller`` is ``mock`` (in the world
  ``service.sim_world``), as ``fly`` otherwise.

:func:`flight_meta` is the flight record's metadata, the same fields for every mode.
"""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from app import __version__
from app.core.perception.depth_net import DepthNet, SimulatedNet
from app.core.types import VehicleState
from app.mission import Mission
from app.records.record import FlightRecorder
from app.records.view import FlightView
from app.settings import Settings
from drivers.base import FlightController, RgbdCamera
from drivers.clock import Clock

Mode = Literal["sim", "fly", "serve"]


@dataclass
class Parts:
    """What a flight flies with.

    Attributes
    ----------
    fc, camera : the drivers.
    net : the depth network (None: sensed depth only).
    sim : the built-in simulator (``sim``, ``serve`` on the mock drone), else None.
    truth : the simulator's true state for the record (None: the estimate is recorded).
    truth_clearance : the simulator's true centre-to-surface distance, m (None without one).
    world_label : the world's name for the record (``real`` on a real drone).
    """

    fc: FlightController
    camera: RgbdCamera
    net: DepthNet | None
    sim: Any = None
    truth: Callable[[], VehicleState] | None = None
    truth_clearance: Callable[[], float] | None = None
    world_label: str = "real"


def build_net(settings: Settings, simulated_source: Any = None, camera: str = "realsense") -> DepthNet | None:
    """The depth network of ``perception.depth_net``.

    ``simulated``: relative depth from a simulator's depth model (``simulated_source``, a
    :class:`sitl.sensor.SimulatedDepthNet`, or the mock camera's); it needs a simulator or
    the mock camera. A real backend's checkpoint is loaded here, so a wrong file fails before
    anything connects.
    """
    dn = settings.perception.depth_net
    if dn.backend == "none":
        return None
    if dn.backend == "simulated":
        if simulated_source is None:
            if camera != "mock":
                raise ValueError("the simulated depth network needs the simulator or the mock camera")
            return None  # built with the camera (its depth model), see build()
        return SimulatedNet(simulated_source.relative_depth, dn.simulated_latency_ms / 1e3)
    from app.depth_backends import build_depth_net

    return build_depth_net(settings)


def _simulated(settings: Settings, clock: Clock, world: Any, seed: int, net: DepthNet | None) -> Parts:
    from drivers.mock.camera import MockCamera
    from drivers.mock.drone import MockDrone
    from sitl.sim import Simulation

    sim = Simulation(settings.sim_spec(), world, seed)
    net = net if net is not None else build_net(settings, sim.depth_net)
    # The colour image is shaded only for what looks at its pixels: a real network, the view.
    sim.shade_rgb = settings.viz.rerun is not None or (net is not None and type(net) is not SimulatedNet)
    return Parts(
        MockDrone(sim, clock, settings.sim.telemetry_rate_hz),
        MockCamera(
            sim,
            clock,
            settings.camera.rate_hz,
            sim.settings.camera_latency_s,
            sim.settings.camera_jitter_s,
            sim.settings.camera_drop_fraction,
        ),
        net,
        sim,
        truth=sim.truth,
        truth_clearance=sim.clearance,
        world_label=world.name,
    )


def build_flight_controller(settings: Settings, clock: Clock) -> FlightController:
    """MAVSDK to the autopilot at ``drivers.mavsdk.address``."""
    if settings.drivers.flight_controller != "mavsdk":
        raise ValueError("rnav fly flies through MAVSDK: set drivers.flight_controller: mavsdk")
    from drivers.mavsdk_fc import MavsdkFlightController

    m = settings.drivers.mavsdk
    return MavsdkFlightController(
        m.address,
        clock,
        m.setpoint_mode,
        m.telemetry_rate_hz,
        setpoint_max_age_s=max(0.1, 2 * settings.runtime.setpoint_max_age_s),
        ground_truth=m.ground_truth,
    )


def pose_camera_world(world: str | None) -> Any:
    """The :class:`sitl.world.World` the pose camera renders: ``world`` (the one the autopilot
    simulates) loaded, static; a ValueError names what is wrong."""
    from sitl.world import load_world, require_static

    if world is None:
        raise ValueError("--camera mock needs --world (the world the autopilot simulates)")
    return require_static(load_world(world), world, "with an autopilot over MAVLink")


def build_camera(
    settings: Settings, clock: Clock, fc: FlightController, camera: str, world: str | None, camera_file: Path | None
) -> RgbdCamera:
    """The RealSense (``camera="realsense"``, or a recorded ``.bag``), or the pose-rendering
    mock camera in ``world`` (the world the autopilot simulates), rendering from the
    simulator's true pose where the autopilot streams it (``drivers.mavsdk.ground_truth``)."""
    if camera == "mock":
        from drivers.mock.camera import PoseCamera

        truth = getattr(fc, "truth_state", None) if settings.drivers.mavsdk.ground_truth else None

        def pose() -> VehicleState | None:
            # What a real camera sees: the simulator's true pose when the autopilot gives it.
            t = truth() if truth is not None else None
            return t if t is not None else fc.state()

        return PoseCamera(pose_camera_world(world), settings, clock, pose)
    from drivers.realsense import RealSenseCamera

    rs_cfg = settings.drivers.realsense
    c = settings.camera
    return RealSenseCamera(
        c.width,
        c.height,
        int(c.rate_hz),
        serial=rs_cfg.serial,
        preset=rs_cfg.preset,
        playback_file=camera_file or rs_cfg.playback_file,
        reconnect_s=rs_cfg.reconnect_s,
    )


def perception_process(
    settings: Settings, fc: FlightController, camera: str, world: str | None, camera_file: Path | None
) -> RgbdCamera:
    """The camera, the depth network and perception in a process of their own
    (:mod:`app.flight.perception_process`); the pose camera there renders from the
    simulator's true pose where the autopilot streams it (``drivers.mavsdk.ground_truth``)."""
    from app.flight.perception_process import PerceptionProcess

    if camera == "mock":
        pose_camera_world(world)  # a wrong world fails here, not in the child
    truth = getattr(fc, "truth_state", None) if settings.drivers.mavsdk.ground_truth else None
    viz = settings.viz
    return PerceptionProcess(  # type: ignore[return-value]
        settings,
        camera,
        world,
        camera_file,
        state_source=fc.state,
        truth_source=truth,
        view_frame_hz=viz.frame_hz if viz.rerun is not None else None,
        # Before arming: a cold start compiles the kernels (measured up to ~40 s on a loaded 2-core machine).
        start_timeout_s=max(settings.runtime.connect_timeout_s, 120.0),
    )


def build(
    settings: Settings,
    mode: Mode,
    clock: Clock,
    *,
    net: DepthNet | None = None,
    world: Any = None,
    seed: int = 0,
    camera: str = "realsense",
    camera_file: Path | None = None,
) -> Parts:
    """The drivers of ``mode`` (see the module docstring). ``net``: the network from
    :func:`build_net` (built first, so a wrong checkpoint fails before anything connects).
    ``world``: a :class:`sitl.world.World` (``sim``) or a world name (``fly`` with the mock
    camera); ``serve`` uses ``service.sim_world``."""
    if mode == "serve":
        if settings.drivers.flight_controller == "mock":
            from sitl.world import load_world

            return _simulated(settings, clock, load_world(settings.service.sim_world), 0, net)
        camera = settings.drivers.camera
        world = settings.service.sim_world if camera == "mock" else None
        mode = "fly"
    if mode == "sim":
        return _simulated(settings, clock, world, seed, net)
    fc = build_flight_controller(settings, clock)
    if settings.runtime.perception_process:
        proc = perception_process(settings, fc, camera, world, camera_file)
        return Parts(fc, proc, None, world_label=world or "real")
    cam = build_camera(settings, clock, fc, camera, world, camera_file)
    if net is None and settings.perception.depth_net.backend == "simulated":
        net = build_net(settings, cam.depth_net)  # type: ignore[attr-defined]  # the pose camera's model
    return Parts(fc, cam, net, world_label=world or "real")


def flight_meta(settings: Settings, plan: Mission, outcome: Any, parts_sim: Any = None, **extra: Any) -> dict[str, Any]:
    """The flight record's metadata (``record.json``): version, settings, mission, outcome,
    and the world's geometry when a simulator flew it. ``plan``: the mission flown; ``extra``
    adds (or replaces) fields (``mission``: its label, ``world``, ``seed``...)."""
    meta: dict[str, Any] = {
        "rnav_version": __version__,
        "cruise_speed_m_s": plan.cruise_speed_m_s,
        "goal_ned_m": plan.path_m()[-1].tolist(),
        "settings": settings.model_dump(mode="json"),
        "mission_doc": plan.model_dump(mode="json"),
        "outcome": {"state": outcome.state.value, "reason": outcome.reason, "faults": outcome.faults},
    }
    if parts_sim is not None:
        meta["world_geometry"] = world_geometry(parts_sim.world)
        meta["autopilot_events"] = [dataclasses.asdict(e) for e in parts_sim.autopilot.events]
    meta.update(extra)
    return meta


def world_geometry(world: Any) -> dict[str, Any]:
    """A :class:`sitl.world.World`'s obstacles as lists (``record.json``'s ``world_geometry``)."""
    return {
        "cylinders": world.cylinders.tolist(),
        "boxes": world.boxes.tolist(),
        "spheres": world.spheres.tolist(),
        "colors": np.asarray(world.colors).tolist(),
    }


def open_flight_view(
    settings: Settings,
    lockstep: bool,
    now_s: float,
    world: Any,
    plan: Mission,
    rec: FlightRecorder,
    name: str | None = None,
) -> FlightView | None:
    """The live view ``viz.rerun`` asks for (None: off), shown ``world`` (a
    :class:`sitl.world.World`, None on a real drone), the mission's waypoints and every event
    ``rec`` records; the runtime shows it the frames and the control steps."""
    if settings.viz.rerun is None:
        return None
    from app.records.rerun_view import open_view

    view = open_view(settings, lockstep, now_s, recording_id=name)
    if view is not None:
        view.world(world_geometry(world) if world is not None else {}, plan.path_m())
        rec.taps.append(view.event)
    return view


async def close_flight_view(view: FlightView | None, lockstep: bool) -> None:
    """Writes what the view still holds: lock-step here, in real time off the event loop."""
    if view is None:
        return
    if lockstep:
        view.close()
    else:
        await asyncio.to_thread(view.close)


def flight_summary(
    outcome: Any,
    plan: Mission,
    world_label: str,
    mission_label: str,
    wall_s: float,
    lockstep: bool,
    seed: int | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """The summary fields every flight has, whichever mode flew it (``summary.json``; the
    record's own figures are added by :func:`app.records.record.summarize`). ``extra`` adds (or
    replaces) the mode's own fields."""
    sim_time = outcome.t_end_s - outcome.t_start_s
    out: dict[str, Any] = {
        "reached_goal": bool(outcome.reached_goal),
        "mission_state": outcome.state.value,
        "mission_reason": outcome.reason,
        "faults": outcome.faults,
        "sim_time_s": sim_time,
        "time_to_goal_s": outcome.time_to_goal_s if outcome.reached_goal else None,
        "wall_time_s": wall_s,
        "world": world_label,
        "mission": mission_label,
        "cruise_speed_m_s": plan.cruise_speed_m_s,
        "seed": seed,
        "lockstep": lockstep,
        "rnav_version": __version__,
    }
    out.update(extra)
    return out
