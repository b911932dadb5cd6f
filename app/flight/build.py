"""The control step of a flight, built from the settings (the one place that maps them)."""

from __future__ import annotations

import math

import numpy as np

from app.core.control.baselines import CbfQpFilter
from app.core.control.detour import DetourConfig
from app.core.control.disturbance import DisturbanceConfig, DisturbanceEstimator
from app.core.control.fallback import BrakeController, TrackingGains
from app.core.control.hover import (
    HoverEstimatorConfig,
    HoverFeed,
    HoverThrustEstimator,
    OnlineHoverThrust,
    ThrustWatch,
)
from app.core.control.latency import predict_state
from app.core.control.nmpc import Nmpc, NmpcConfig
from app.core.control.quad_model import QuadParams
from app.core.control.trajectory import warmup_kernels as warm_up_reference
from app.core.perception.tracks import PointTracker, TrackerConfig
from app.core.perception.ttc import RiskMemory
from app.core.types import VehicleState
from app.flight.control import ControlStep, Episodes
from app.flight.controllers import Controller, NmpcController, OutputMap, TrackingController
from app.flight.reference import Reference
from app.flight.supervisor import GroundWatch, Limits, MissionLimits
from app.mission import Mission
from app.records.events import EventSink
from app.settings import Settings, derive


def build_controller(
    settings: Settings, quad: QuadParams, nmpc: Nmpc, output: OutputMap, gains: TrackingGains
) -> Controller:
    """The controller ``runtime.controller`` names: the NMPC, or a baseline (``cbf_qp``, ``tracking``)."""
    kind = settings.runtime.controller
    if kind == "nmpc":
        return NmpcController(nmpc, output)
    cfg = settings.nmpc_config()
    cbf = CbfQpFilter(cfg.r_safe_m, cfg.cbf_lambda) if kind == "cbf_qp" else None
    return TrackingController(kind, quad, settings.vehicle.hover_thrust or 0.5, gains, cbf)


def build_memory(settings: Settings) -> RiskMemory:
    """The short-term memory both perception loops feed and the control step reads."""
    p, cfg = settings.perception, settings.nmpc_config()
    trackers = None
    if p.track_motion:
        tc = TrackerConfig(min_speed_m_s=p.moving_min_speed_m_s)
        lateral = TrackerConfig(
            min_speed_m_s=p.completed_moving_min_speed_m_s,
            window_s=p.completed_track_window_s,
            min_frames=p.completed_track_min_frames,
            radial=False,
        )
        trackers = {"raw": PointTracker(tc), "completed": PointTracker(lateral)}
    memory = RiskMemory(
        p.point_memory_s,
        cfg.max_points,
        cfg.r_safe_m,
        merge_m=p.point_merge_m,
        keep_near_m=p.point_keep_near_m,
        trackers=trackers,
        moving_memory_s=p.moving_point_memory_s,
    )
    memory.warmup()  # its kernels compiled now, not in the first steps after arming
    return memory


def detour_config(settings: Settings) -> DetourConfig:
    """The deadlock breaker's configuration (``runtime.detour_*``; held ``r_safe`` + the margin short)."""
    rt = settings.runtime
    margin = rt.detour_hold_margin_m
    return DetourConfig(
        offset_m=rt.detour_offset_m,
        stall_s=rt.detour_stall_s,
        hold_clear_m=0.0 if margin is None else settings.vehicle.r_safe_m + margin,
        max_offset_m=rt.detour_max_offset_m,
    )


def mission_limits(settings: Settings, mission: Mission) -> MissionLimits:
    rt = settings.runtime
    return MissionLimits(
        goal_blocked_s=rt.goal_blocked_s,
        goal_blocked_frames=rt.goal_blocked_frames,
        no_progress_s=rt.no_progress_s,
        time_limit_s=mission.time_limit_s or rt.mission_time_limit_s,
        r_safe_m=settings.vehicle.r_safe_m,
        goal_radius_m=mission.goal_radius_m,
    )


def warm_up_control(cfg: NmpcConfig, quad: QuadParams) -> None:
    """Compile (or load from the cache) the control step's numba kernels before the flight:
    the reference table's lookup (a table is built when offboard flight begins, after arming)
    and the latency compensation's prediction (the NMPC's own are built with it)."""
    warm_up_reference()
    if cfg.rate_tau_s is not None:
        x = VehicleState.hover(0.0).as_vector()
        predict_state(x, 0.0, 0.01, np.zeros(1), cfg.inputs.hover(quad)[None], 0.005, quad, cfg.inputs)


def supervisor_limits(settings: Settings) -> Limits:
    rt = settings.runtime
    return Limits(
        state_max_age_s=rt.state_max_age_s,
        state_stop_age_s=rt.state_stop_age_s,
        perception_hover_age_s=rt.perception_hover_age_s,
        perception_land_age_s=rt.perception_land_age_s,
        nmpc_fail_steps=rt.nmpc_fail_steps,
        max_state_jump_m=rt.max_state_jump_m,
        ground_contact_s=rt.ground_contact_s,
        thrust_loss_ratio=rt.thrust_loss_ratio,
    )


def build_control_step(
    settings: Settings,
    mission: Mission,
    quad: QuadParams,
    nmpc: Nmpc,
    memory: RiskMemory,
    brake: BrakeController,
    events: EventSink,
    episodes: Episodes,
) -> ControlStep:
    """The control step for ``mission`` with the settings' controller (reset for a new flight).

    ``settings`` carry the hover thrust the flight uses (the autopilot's, read before arming);
    ``events(t_s, kind, detail, **fields)`` and ``episodes(kind, active, detail)`` reach the
    flight record.
    """
    s, rt = settings, settings.runtime
    cfg = s.nmpc_config()
    hover = s.vehicle.hover_thrust or 0.5
    reference = Reference(
        mission,
        quad,
        cfg.inputs,
        cfg.horizon_steps,
        cfg.dt_s,
        detour_config(s),
        events,
    )
    output = OutputMap(s.drivers.mavsdk.setpoint_mode, quad, hover, cfg.dt_s, s.nmpc.rate_lookahead_s, cfg)
    controller = build_controller(s, quad, nmpc, output, brake.gains)
    controller.reset()
    return ControlStep(
        controller,
        output,
        reference,
        memory,
        brake,
        supervisor_limits(s),
        cfg,
        quad,
        adaptive_weights=s.nmpc.adaptive_weights,
        sigmoid=(s.nmpc.sigmoid_a, s.nmpc.sigmoid_b, s.nmpc.nu_min),
        point_memory_s=s.perception.point_memory_s,
        late_ms=s.nmpc.late_ms,
        bridge_max_s=rt.bridge_max_s,
        min_altitude_m=s.nmpc.min_altitude_m,
        setpoint_latency_s=s.vehicle.setpoint_latency_s,
        rates_sent=s.drivers.mavsdk.setpoint_mode == "rates" and cfg.rate_tau_s is not None,
        hover_thrust=hover,
        events=events,
        episodes=episodes,
        hover_estimator=hover_estimator(s, hover),
        thrust_watch=thrust_watch(s, hover),
        disturbance=disturbance_estimator(s, quad),
        estimate_delay_s=s.vehicle.estimate_delay_s,
        ground=GroundWatch(rt.ground_contact_height_m, rt.ground_contact_thrust_ratio),
    )


def disturbance_estimator(settings: Settings, quad: QuadParams) -> DisturbanceEstimator | None:
    """The external-acceleration estimate on the controller's model ``quad`` (None:
    ``vehicle.disturbance_estimate`` off, or a setpoint mode other than rates + thrust)."""
    d = settings.vehicle.disturbance_estimate
    if not d.enabled or settings.drivers.mavsdk.setpoint_mode != "rates":
        return None
    return DisturbanceEstimator(quad, derive(DisturbanceConfig, d))


def hover_estimator(settings: Settings, hover: float) -> OnlineHoverThrust | None:
    """The online hover-thrust estimate, starting at ``hover`` (None: ``vehicle.hover_estimate``
    off, or a setpoint mode without a normalised thrust)."""
    h = settings.vehicle.hover_estimate
    if not h.enabled or settings.drivers.mavsdk.setpoint_mode not in ("rates", "attitude"):
        return None
    return OnlineHoverThrust(HoverThrustEstimator(hover, derive(HoverEstimatorConfig, h)), _hover_feed(settings))


def _hover_feed(settings: Settings) -> HoverFeed:
    """Measurement windows of ``vehicle.hover_estimate`` (the estimate and the thrust watch each have their own)."""
    h = settings.vehicle.hover_estimate
    return HoverFeed(h.window_s, h.delay_s, h.vel_noise_m_s)


def thrust_watch(settings: Settings, hover: float) -> ThrustWatch | None:
    """The thrust-loss watch on MPC_THR_HOVER ``hover``, measured in the hover estimate's windows
    (``vehicle.hover_estimate``, enabled or not), deciding on at least half of
    ``runtime.thrust_loss_window_s`` measured (None: a setpoint mode without a normalised thrust)."""
    h, rt = settings.vehicle.hover_estimate, settings.runtime
    if settings.drivers.mavsdk.setpoint_mode not in ("rates", "attitude"):
        return None
    n = max(1, math.ceil(0.5 * rt.thrust_loss_window_s / h.window_s))
    return ThrustWatch(hover, rt.thrust_loss_window_s, n, _hover_feed(settings))
