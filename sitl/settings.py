"""The simulator's own settings (the ``sim:`` section of rnav's settings) and what it needs
of the vehicle and the camera (:class:`SimSpec`).

sitl imports nothing of the application: rnav's settings build a :class:`SimSpec`
(``Settings.sim_spec()``) and hand it to :class:`sitl.sim.Simulation`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import Field

from app.core.control.quad_model import QuadParams
from app.core.types import CameraExtrinsics, CameraIntrinsics
from app.core.yamlio import StrictModel


class SensorArtifacts(StrictModel):
    enabled: bool = True
    depth_min_m: float = Field(0.2, ge=0)
    depth_max_m: float = Field(3.0, gt=0, description="D435i range limit, m; beyond it depth is invalid")
    noise_coeff_1_m: float = Field(0.01, ge=0, description="depth noise std = coeff * z^2, 1/m")
    invalid_fraction: float = Field(0.02, ge=0, le=1, description="random invalid pixels")
    edge_threshold_m: float = Field(0.3, ge=0, description="depth jumps larger than this invalidate both sides")
    edge_width_px: int = Field(1, ge=0, le=5)


class SimDepthNet(StrictModel):
    """The simulated depth network: affine-invariant inverse depth with the errors such networks have."""

    scale_range: tuple[float, float] = (0.5, 2.0)
    shift_range: tuple[float, float] = (-0.05, 0.05)
    drift_per_s: float = Field(0.05, ge=0, description="random walk of scale and shift, fraction per sqrt(s)")
    noise_std: float = Field(0.01, ge=0, description="relative noise on the inverse depth")
    gamma: float = Field(0.9, gt=0, description="output = (scale/z)^gamma + shift: a mild non-affinity")
    far_m: float = Field(80.0, gt=0, description="depth given to the sky, m")


class EstimateSettings(StrictModel):
    """The autopilot's state estimate as rnav receives it (:mod:`sitl.estimate`); all zero: the truth."""

    delay_s: float = Field(0.0, ge=0, le=0.2, description="the estimate is the truth of this long ago, s")
    pos_noise_m: float = Field(0.0, ge=0, le=1, description="white noise on each position axis, m")
    vel_noise_m_s: float = Field(0.0, ge=0, le=1, description="white noise on each velocity axis, m/s")
    att_noise_rad: float = Field(0.0, ge=0, le=0.2, description="white noise on each attitude angle, rad")
    rate_noise_rad_s: float = Field(0.0, ge=0, le=1, description="white noise on each body rate, rad/s")
    bias_walk_m_sqrt_s: float = Field(
        0.0, ge=0, le=1, description="random walk of the horizontal position bias, m per sqrt(s)"
    )
    bias_max_m: float = Field(0.5, ge=0, description="the horizontal bias stays within this, m")
    height_bias_m: float = Field(
        0.0, ge=0, le=1, description="a constant height error of this size (sign drawn per flight), m"
    )


class SimSettings(StrictModel):
    realism: Literal["ideal", "realistic"] = Field(
        "ideal",
        description="ideal: the fields below as given (all errors off by default); realistic: each realism "
        "field the settings do not set is drawn per flight seed from a typical range (see REALISTIC)",
    )
    physics_rate_hz: float = Field(1000.0, ge=500, le=10000, description="plant integration rate, Hz")
    motor_time_constant_s: float = Field(0.02, ge=0, description="first-order motor lag, s (0 = none)")
    rate_bandwidth_1_s: tuple[float, float, float] = Field(
        (25.0, 25.0, 8.0),
        description="the simulated autopilot's body-rate loop (roll, pitch, yaw), 1/s; with the motor lag "
        "and sim.setpoint_delay_s its step response is PX4 SIH's (40-45 ms dead time, then tau 50-60 ms)",
    )
    setpoint_delay_s: float = Field(
        0.035,
        ge=0,
        le=0.5,
        description="dead time from an offboard setpoint's arrival to the simulated autopilot's rate loop "
        "acting on it, s (PX4 SIH: 40-45 ms from its own rates setpoint to the body rates responding)",
    )
    drag_coeff_1_s: float = Field(0.1, ge=0, description="linear drag on the plant, 1/s")
    wind_mean_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wind_gust_std_m_s: float = Field(0.0, ge=0, description="gust strength (Ornstein-Uhlenbeck), m/s")
    wind_gust_tau_s: float = Field(2.0, gt=0)
    plant_mass_scale: float = Field(
        1.0,
        gt=0.5,
        lt=2.0,
        description="the simulated vehicle's true mass / vehicle.mass_kg: a model error rnav does not know "
        "(its NMPC keeps vehicle.mass_kg; same motors, so the thrust-to-weight ratio changes with it)",
    )
    thrust_scale: float = Field(
        1.0,
        gt=0.5,
        lt=1.5,
        description="the motors' true thrust per offboard thrust command / what the autopilot's hover thrust "
        "(MPC_THR_HOVER) implies: a thrust-mapping error neither PX4's parameter nor rnav knows (the "
        "autopilot's own modes compensate, as PX4's hover-thrust estimator does)",
    )
    battery_sag_per_min: float = Field(
        0.0, ge=0, le=0.2, description="the thrust per command falls by this fraction per minute armed"
    )
    estimate: EstimateSettings = EstimateSettings()
    camera_latency_s: float = Field(0.01, ge=0, le=0.3, description="exposure-to-delivery delay of a frame, s")
    camera_jitter_s: float = Field(0.0, ge=0, le=0.1, description="uniform jitter added to that delay, s")
    camera_drop_fraction: float = Field(0.0, ge=0, le=0.5, description="frames lost between sensor and rnav")
    telemetry_rate_hz: float = Field(200.0, gt=0, description="state estimates from the mock autopilot, Hz")
    artifacts: SensorArtifacts = SensorArtifacts()
    depth_net: SimDepthNet = SimDepthNet()
    offboard_loss_timeout_s: float = Field(
        1.0, gt=0, description="COM_OF_LOSS_T of the mock autopilot before rnav checks it (PX4's default), s"
    )
    ground_impact_limit_m_s: float = Field(
        1.5,
        gt=0,
        description="a touchdown faster than this (downward) is a crash into the ground, m/s "
        "(the autopilot lands at 0.7, PX4's MPC_LAND_SPEED)",
    )


#: ``realistic``: each field's value, or (low, high) drawn uniformly per seed. The state estimate
#: as PX4's EKF delivers it over MAVLink (noise, a slow drift, 20 ms late); the D435i's frames
#: 30-60 ms after exposure, some lost; the plant other than rnav's model (thrust mapping, mass,
#: drag, motor lag, battery sag) and a steady wind with gusts.
REALISTIC: dict[str, Any] = {
    "estimate": {
        "delay_s": 0.02,
        "pos_noise_m": 0.02,
        "vel_noise_m_s": 0.03,
        "att_noise_rad": 0.005,
        "rate_noise_rad_s": 0.02,
        "bias_walk_m_sqrt_s": 0.02,
        "bias_max_m": 0.3,
        "height_bias_m": (0.0, 0.1),
    },
    "camera_latency_s": (0.03, 0.06),
    "camera_jitter_s": 0.005,
    "camera_drop_fraction": 0.02,
    "thrust_scale": (0.8, 1.2),
    "battery_sag_per_min": 0.02,
    "plant_mass_scale": (0.85, 1.15),
    "drag_coeff_1_s": (0.05, 0.2),
    "motor_time_constant_s": (0.015, 0.03),
    "wind_speed_m_s": (0.0, 2.0),  # the mean wind's speed, from a direction drawn too
    "wind_gust_std_m_s": 0.5,
}


def realized(sim: SimSettings, seed: int) -> SimSettings:
    """The settings a flight of ``seed`` simulates: ``sim`` itself when ideal; when realistic,
    every :data:`REALISTIC` field ``sim`` does not set drawn (uniformly, from its own stream)."""
    if sim.realism == "ideal":
        return sim
    rng = np.random.default_rng([seed, 7041])

    def draw(v: Any) -> Any:
        return float(rng.uniform(*v)) if isinstance(v, tuple) else v

    # Every value drawn, in a fixed order, whatever the settings set: a seed's draws stay the same.
    drawn = {n: {k: draw(x) for k, x in v.items()} if isinstance(v, dict) else draw(v) for n, v in REALISTIC.items()}
    speed, heading = drawn.pop("wind_speed_m_s"), float(rng.uniform(0.0, 2.0 * np.pi))
    drawn["wind_mean_m_s"] = (float(speed * np.cos(heading)), float(speed * np.sin(heading)), 0.0)
    estimate = drawn.pop("estimate")
    over = {k: v for k, v in drawn.items() if k not in sim.model_fields_set}
    given = sim.estimate.model_fields_set
    over["estimate"] = sim.estimate.model_copy(update={k: v for k, v in estimate.items() if k not in given})
    return sim.model_copy(update=over)


def plant_params(vehicle: QuadParams, sim: SimSettings) -> QuadParams:
    """The simulated vehicle as it really is: rnav's ``vehicle`` with the simulator's mass error
    (``plant_mass_scale``; the same motors) and its drag."""
    return dataclasses.replace(
        vehicle, mass_kg=vehicle.mass_kg * sim.plant_mass_scale, drag_coeff_1_s=sim.drag_coeff_1_s
    )


@dataclass(frozen=True)
class SimSpec:
    """What the simulator needs to know.

    Attributes
    ----------
    sim : the simulator's settings (``realism`` not yet drawn: :func:`realized` does that per seed).
    vehicle : the vehicle as rnav's settings describe it (the plant follows with
        :func:`plant_params`).
    intrinsics, extrinsics : the depth camera's pinhole model and mounting (FRD body frame).
    body_radius_m : the vehicle's collision radius, m.
    """

    sim: SimSettings
    vehicle: QuadParams
    intrinsics: CameraIntrinsics
    extrinsics: CameraExtrinsics
    body_radius_m: float
