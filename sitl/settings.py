"""The simulator's own settings (the ``sim:`` section of rnav's settings) and what it needs
of the vehicle and the camera (:class:`SimSpec`).

sitl imports nothing of the application: rnav's settings build a :class:`SimSpec`
(``Settings.sim_spec()``) and hand it to :class:`sitl.sim.Simulation`.
"""

from __future__ import annotations

from dataclasses import dataclass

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


class SimSettings(StrictModel):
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
    state_noise_pos_m: float = Field(0.0, ge=0, description="noise on the reported position, m")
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


@dataclass(frozen=True)
class SimSpec:
    """What the simulator needs to know.

    Attributes
    ----------
    sim : the simulator's settings.
    plant : the vehicle as it really is (mass, inertia, thrust, drag).
    intrinsics, extrinsics : the depth camera's pinhole model and mounting (FRD body frame).
    body_radius_m : the vehicle's collision radius, m.
    """

    sim: SimSettings
    plant: QuadParams
    intrinsics: CameraIntrinsics
    extrinsics: CameraExtrinsics
    body_radius_m: float
