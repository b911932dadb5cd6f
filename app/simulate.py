"""Fly a mission in the built-in simulator (the composition root of ``rnav sim``).

The mock drone and the mock camera stand in for MAVSDK and the RealSense behind the same
contracts; everything else is the runtime the drone runs. Lock-step (default): a
simulated clock, as fast as the computer allows. ``realtime``: wall-clock pace.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.compose import Parts, build, close_flight_view, flight_meta, flight_summary, open_flight_view
from app.core.control.nmpc import Nmpc
from app.flight.runtime import Outcome, Progress, Runtime
from app.mission import Mission, MissionState
from app.records import truth as ft
from app.records.record import FlightRecorder, summarize
from app.records.summary import FlightSummary, stats
from app.settings import Settings
from app.verify.faults import Injector
from drivers.clock import Clock, run
from sitl.settings import realized
from sitl.sim import Simulation
from sitl.world import World

log = logging.getLogger(__name__)


@dataclass
class SimResult:
    summary: FlightSummary
    outcome: Outcome
    recorder: FlightRecorder
    sim: Simulation


def fly_simulated(
    settings: Settings,
    mission: Mission,
    world: World,
    seed: int = 0,
    realtime: bool = False,
    progress: Callable[[Progress], None] | None = None,
    nmpc: Nmpc | None = None,
    mission_label: str = "",
    world_label: str = "",
    setup: Callable[[Simulation, Any, Any, Runtime, Clock], Any] | None = None,
    stop_on_collision: bool = False,
    after_abort_s: float = 8.0,
    faults: Injector | None = None,
) -> SimResult:
    """Fly ``mission`` in ``world``; returns the summary (not written to disk: see :func:`save`).

    ``setup(sim, drone, camera, runtime, clock)`` runs once the drivers and the runtime
    exist, before the flight (tests use it to reach the mock drivers). ``stop_on_collision``
    ends the flight at the first contact (benchmarks: a collided flight has failed, flying on
    only costs time).
    After an aborted mission the simulation runs on up to ``after_abort_s`` (until the
    autopilot disarms), so the autopilot's failsafe and any contact after the hand-over count.
    ``faults``: a fault injector (:mod:`app.verify.faults`): its faulty network and controller are
    wrapped around the real ones, and it schedules its fault.
    """
    settings = told_the_link_delay(settings, seed)
    rec = FlightRecorder()
    wall0 = time.perf_counter()
    built: list[Parts] = []

    opts = _Options(realtime, progress, nmpc, setup, stop_on_collision, after_abort_s, faults)
    outcome = run(
        functools.partial(_fly_in, settings, mission, world, seed, rec, built, opts),
        lockstep=not realtime,
        switch_interval_s=settings.runtime.gil_switch_interval_s,
        background_nice=settings.runtime.background_nice,
    )
    sim = built[0].sim
    sim.close()  # the frames still rendering when the flight ended: counted, or not, always alike
    labels = (world_label or world.name, mission_label or mission.name)
    summary = _summarize(
        settings, mission, world, seed, labels, rec, outcome, sim, time.perf_counter() - wall0, realtime
    )
    return SimResult(summary, outcome, rec, sim)


def told_the_link_delay(settings: Settings, seed: int) -> Settings:
    """rnav told the simulated estimate's delay (``vehicle.estimate_delay_s``), as a user measures
    their autopilot link's once, unless the settings set it themselves (the bench's latency
    ablation sets 0). The ideal simulator has none: nothing changes."""
    if "estimate_delay_s" in settings.vehicle.model_fields_set:
        return settings
    delay = realized(settings.sim, seed).estimate.delay_s
    return settings.with_overrides({"vehicle": {"estimate_delay_s": delay}}) if delay else settings


def _summarize(
    settings: Settings,
    mission: Mission,
    world: World,
    seed: int,
    labels: tuple[str, str],
    rec: FlightRecorder,
    outcome: Outcome,
    sim: Simulation,
    wall: float,
    realtime: bool,
) -> FlightSummary:
    """The simulated flight's record metadata (into ``rec``) and its summary, with the truth's
    verdicts; ``labels``: (world, mission); ``wall``: the flight's wall-clock time, s."""
    rec.meta.update(flight_meta(settings, mission, outcome, sim, world=labels[0], mission=labels[1], seed=seed))
    sim_time = outcome.t_end_s - outcome.t_start_s
    c = sim.collisions
    return summarize(
        rec,
        flight_summary(
            outcome,
            mission,
            *labels,
            wall,
            not realtime,
            seed,
            reached_goal=bool(outcome.reached_goal and not c.collided),
            collided=c.collided,
            first_collision_t_s=c.first_collision_t_s,
            min_clearance_m=c.min_clearance_m,
            ground_impact_m_s=c.ground_impact_m_s,
            realism=sim.settings.realism,
            wall_over_sim=wall / sim_time if sim_time > 0 else None,
            render_ms=stats(sim.render_ms),
            **_truth_figures(rec, sim, world, mission, outcome, settings.vehicle.r_safe_m),
        ),
    )


@dataclass(frozen=True)
class _Options:
    realtime: bool
    progress: Callable[[Progress], None] | None
    nmpc: Nmpc | None
    setup: Callable[..., Any] | None
    stop_on_collision: bool
    after_abort_s: float
    faults: Injector | None


async def _fly_in(
    settings: Settings,
    mission: Mission,
    world: World,
    seed: int,
    rec: FlightRecorder,
    built: list[Parts],
    o: _Options,
    clock: Clock,
) -> Outcome:
    """The simulated flight on ``clock``: the parts from the composition root, the runtime."""
    parts = build(settings, "sim", clock, world=world, seed=seed)
    built.append(parts)
    view = open_flight_view(settings, not o.realtime, clock.now(), world, mission, rec, f"{world.name}-s{seed}")
    sim, drone, camera, net = parts.sim, parts.fc, parts.camera, parts.net
    if o.faults is not None:
        o.faults.bind(settings, lockstep=not o.realtime)
        net = o.faults.wrap_net(net)
    rt = Runtime(
        settings,
        mission,
        drone,
        camera,
        net,
        clock,
        rec,
        truth=parts.truth,
        truth_clearance=parts.truth_clearance,
        progress=o.progress,
        nmpc=o.nmpc,
        wrap_controller=None if o.faults is None else o.faults.wrap_controller,
        view=view,
    )
    if o.faults is not None:
        o.faults.start(sim, drone, camera, rt, clock)
    if o.setup is not None:
        o.setup(sim, drone, camera, rt, clock)
    watcher = _collision_watch(sim, rt, clock) if o.stop_on_collision else None
    try:
        out = await rt.run()
        if out.state == MissionState.ABORTED and not sim.collisions.collided:
            await _after_hand_over(sim, clock, o.after_abort_s)
        return out
    finally:
        if watcher is not None:
            watcher.cancel()
        await camera.stop()
        await drone.close()
        await close_flight_view(view, not o.realtime)


def _collision_watch(sim: Simulation, rt: Runtime, clock: Clock) -> asyncio.Task[None]:
    """Benchmarks: a collided flight has failed; stop it at the first contact."""

    async def watch() -> None:
        while not sim.collisions.collided:
            await clock.sleep(0.02)
        rt.stop("collision (simulator)")

    return asyncio.get_running_loop().create_task(watch(), name="collision-watch")


async def _after_hand_over(sim: Simulation, clock: Clock, limit_s: float) -> None:
    """rnav handed the vehicle over mid-flight: the world goes on. Fly the autopilot's own
    response (hold, its failsafe, the pilot) until it is down or settled (at most ``limit_s``),
    so what happens after the hand-over is measured too."""
    t_end = clock.now() + limit_s
    while clock.now() < t_end and sim.autopilot.armed:
        await clock.sleep(0.05)


def _truth_figures(
    rec: FlightRecorder, sim: Simulation, world: World, mission: Mission, outcome: Outcome, r_safe_m: float
) -> dict[str, Any]:
    """The ground truth's verdicts (:mod:`app.records.truth`): contact by cause, the speed
    flown while cruising, risk-point precision, false aborts."""
    goal = mission.path_m()[-1]
    fly = np.array([r == "flying" for r in rec.column("mission_state")], dtype=bool)
    p = np.stack([rec.column("north_m"), rec.column("east_m"), rec.column("down_m")], axis=1) if rec.rows else None
    t = rec.column("t_s")
    start = p[fly][0] if p is not None and fly.any() else np.zeros(3)
    precision, n_pts = ft.risk_point_precision(world, rec.risk_points, world_t0_s=sim.t_s - sim.world_t_s)
    stop = sim.plant.x[0:3].copy()
    c = sim.collisions
    return {
        "obstacle_collision": bool(c.min_clearance_m < 0),
        "ground_impact": bool(c.ground_impact_m_s > c.ground_impact_limit_m_s),
        "achieved_speed_m_s": ft.cruise_speed(t, p, fly, start, goal, mission.cruise_speed_m_s, mission.accel_max_m_s2)
        if p is not None
        else math.nan,
        "risk_point_precision": precision,
        "risk_points_total": n_pts,
        "false_abort": ft.false_abort(world, outcome.faults, stop, goal, r_safe_m),
    }


def with_realism(settings: Settings, ideal: bool) -> Settings:
    """``rnav sim``'s simulator: realistic unless ``--ideal``; a settings file that sets
    ``sim.realism`` decides itself."""
    if "realism" in settings.sim.model_fields_set:
        return settings
    return settings.with_overrides({"sim": {"realism": "ideal" if ideal else "realistic"}})


def save(result: SimResult, folder: Path, report: bool = True) -> Path:
    """Write flight.csv, record.json, summary.json and (optionally) report.png into ``folder``."""
    folder = Path(folder)
    result.recorder.save(folder, result.summary)
    if report:
        from app.records.report import report_folder

        report_folder(folder)
    return folder
