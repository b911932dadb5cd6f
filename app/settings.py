"""The typed settings schema and its loader.

Every field has a unit in its name or description and a default; a settings file
(config/*.yaml) overrides the defaults it names and nothing else. Unknown keys are
errors, choices are Literals whose error lists the allowed values, and the loaded object
is frozen. ``load_settings`` raises :class:`app.core.yamlio.InputError` naming the file, the
field and the reason.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, Field, field_validator, model_validator

from app.core.control.nmpc import NmpcConfig
from app.core.control.quad_model import GRAVITY_M_S2, QuadParams
from app.core.geometry import camera_extrinsics
from app.core.perception.completion import CompletionConfig
from app.core.perception.pipeline import PerceptionConfig
from app.core.perception.tracks import EvidenceConfig
from app.core.perception.ttc import SelectorConfig
from app.core.types import CameraExtrinsics, CameraIntrinsics
from app.core.yamlio import StrictModel, read_yaml_file, validate_document
from app.core.yamlio import resolve_profile as yamlio_resolve_profile
from sitl.settings import SimSettings, SimSpec, plant_params

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = REPO_ROOT / "config"
#: A continuation of a surface past the image's border, m.
Extension = Annotated[float, Field(ge=0.0, le=5.0)]


T = TypeVar("T")


def derive(config: type[T], *sources: BaseModel, **given: Any) -> T:
    """A core configuration (a dataclass) built from the settings, the one source of its values.

    Each field is taken from ``given`` or else from the first of ``sources`` that has a field
    (or a property: ``vehicle.r_safe_m``) of that name. A field no source gives is an error, as
    is a ``given`` name the configuration lacks: the core configurations have no defaults of
    their own, so nothing reaches a flight unset.
    """
    names = {f.name for f in dataclasses.fields(config)}  # type: ignore[arg-type]
    if unknown := set(given) - names:
        raise TypeError(f"{config.__name__} has no field {sorted(unknown)}")
    values: dict[str, Any] = {}
    for name in names:
        if name in given:
            values[name] = given[name]
            continue
        source = next((s for s in sources if _gives(s, name)), None)
        if source is None:
            raise TypeError(f"{config.__name__}.{name}: no setting gives it")
        values[name] = getattr(source, name)
    return config(**values)


def _gives(settings: BaseModel, name: str) -> bool:
    """Whether ``settings`` has a field or a derived value (a property) called ``name``."""
    return name in type(settings).model_fields or isinstance(getattr(type(settings), name, None), property)


class HoverEstimateSettings(StrictModel):
    """The online hover-thrust estimate (:mod:`app.core.control.hover`): the autopilot's
    MPC_THR_HOVER is where it starts, the vertical acceleration each thrust command makes
    corrects it (a thrust-scale or mass error, the battery's sag)."""

    enabled: bool = Field(True, description="estimate the hover thrust in flight; false: MPC_THR_HOVER throughout")
    window_s: float = Field(0.1, gt=0.02, le=1, description="one measurement per window of this length, s")
    delay_s: float = Field(
        0.06, ge=0, le=0.3, description="from a thrust command to the thrust it makes (the link, PX4, the motors), s"
    )
    vel_noise_m_s: float = Field(0.03, gt=0, le=1, description="the velocity estimate's noise it assumes, m/s")
    process_noise_1_s: float = Field(0.01, gt=0, le=1, description="the hover thrust's drift it allows, per sqrt(s)")
    initial_std: float = Field(0.1, gt=0, le=0.5, description="uncertainty of MPC_THR_HOVER, normalised thrust")
    gate_sigma: float = Field(3.0, gt=1, description="innovations beyond this many standard deviations are dropped")
    bounds: tuple[float, float] = Field((0.1, 0.9), description="the estimate stays within these")
    max_change: float = Field(
        0.3, gt=0, le=1, description="and within this fraction of MPC_THR_HOVER either way (it corrects, not replaces)"
    )


class DisturbanceEstimateSettings(StrictModel):
    """Offset-free tracking (:mod:`app.core.control.disturbance`): what the NMPC's model lacks, a
    constant external acceleration (wind, an attitude error) and a linear drag, from the model's
    residual, as a parameter of the NMPC's model and of the baselines' acceleration command."""

    enabled: bool = Field(True, description="estimate the disturbance in flight; false: plan without it")
    window_s: float = Field(0.2, gt=0.02, le=1, description="one residual per window of this length, s")
    delay_s: float = Field(
        0.06, ge=0, le=0.3, description="from a thrust command to the thrust it makes (the link, PX4, the motors), s"
    )
    force_std_m_s2: float = Field(0.3, gt=0, le=5, description="prior uncertainty of each force component, m/s^2")
    force_walk_m_s2_sqrt_s: float = Field(0.05, gt=0, le=5, description="how fast the force may change, per sqrt(s)")
    drag_std_1_s: float = Field(0.2, gt=0, le=2, description="prior uncertainty of the drag the model lacks, 1/s")
    drag_walk_1_s_sqrt_s: float = Field(0.01, gt=0, le=1, description="how fast the drag may change, per sqrt(s)")
    residual_std_m_s2: float = Field(
        0.4, gt=0, le=10, description="a window's residual noise (the velocity estimate's, the model's), m/s^2"
    )
    max_m_s2: float = Field(1.5, gt=0, le=5, description="the force's norm stays within this, m/s^2")
    drag_bounds_1_s: tuple[float, float] = Field(
        (0.0, 0.4), description="the drag the model lacks stays within these, 1/s (0: never less than the model's)"
    )
    vertical: bool = Field(
        False, description="estimate the vertical force too (by default the hover-thrust estimate's job)"
    )


# --------------------------------------------------------------------------- camera
class IntrinsicsSettings(StrictModel):
    """Pinhole intrinsics at the configured resolution (the real driver reads them from the device)."""

    fx: float = Field(307.0, gt=0, description="focal length, px")
    fy: float = Field(307.0, gt=0, description="focal length, px")
    cx: float = Field(211.5, description="principal point column, px")
    cy: float = Field(119.5, description="principal point row, px")


class ExtrinsicsSettings(StrictModel):
    pitch_up_deg: float = Field(0.0, ge=-45, le=45, description="camera tilt above the body's forward axis, deg")
    t_body_cam_m: tuple[float, float, float] = Field((0.08, 0.0, 0.0), description="camera origin in body FRD, m")


class CameraSettings(StrictModel):
    width: int = Field(424, ge=32, le=1920, description="image width, px")
    height: int = Field(240, ge=24, le=1080, description="image height, px")
    rate_hz: float = Field(60.0, gt=0, le=120, description="frame rate, Hz")
    intrinsics: IntrinsicsSettings = IntrinsicsSettings()
    extrinsics: ExtrinsicsSettings = ExtrinsicsSettings()

    def camera_intrinsics(self) -> CameraIntrinsics:
        i = self.intrinsics
        return CameraIntrinsics(self.width, self.height, i.fx, i.fy, i.cx, i.cy)

    def camera_extrinsics(self) -> CameraExtrinsics:
        return camera_extrinsics(self.extrinsics.pitch_up_deg, self.extrinsics.t_body_cam_m)


# --------------------------------------------------------------------------- perception
class DepthNetSettings(StrictModel):
    backend: Literal["simulated", "depth_anything_v2", "onnx", "none"] = Field(
        "simulated", description="relative-depth source; 'none' uses the sensed depth only"
    )
    weights: Path | None = Field(None, description="checkpoint folder or file (depth_anything_v2) or .onnx file")
    encoder: Literal["vits", "vitb", "vitl"] = Field("vits", description="Depth Anything V2 encoder size")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="torch device; auto = CUDA when available")
    half: bool = Field(False, description="run the network in float16 (CUDA only)")
    input_width: int = Field(420, ge=14, description="network input width, px (rounded to a multiple of 14)")
    input_height: int = Field(238, ge=14, description="network input height, px (rounded to a multiple of 14)")
    onnx_providers: tuple[str, ...] = Field(
        ("CPUExecutionProvider",), description="onnxruntime execution providers, in order of preference"
    )
    deadline_ms: float = Field(150.0, gt=0, description="inference slower than this is a fault; raw depth is used")
    simulated_latency_ms: float = Field(
        19.0, ge=0, description="latency charged to simulated time per inference (the paper's Jetson figure)"
    )


class CompletionSettings(StrictModel):
    order: Literal[1, 2, 3] = Field(1, description="polynomial order of the fit")
    space: Literal["depth", "disparity"] = Field(
        "disparity", description="fit in depth (paper) or 1/depth (authors' code)"
    )
    ema_alpha: float | None = Field(0.1, gt=0, le=1, description="EMA weight of new coefficients; null = off")
    robust: Literal["none", "irls", "ransac"] = Field("none", description="robust fit option")
    depth_min_m: float = Field(0.1, gt=0, description="completed depth is clamped to at least this, m")
    depth_max_m: float = Field(20.0, gt=0, description="completed depth is clamped to at most this, m")
    min_valid_px: int = Field(300, ge=10, description="fewer valid pixels: keep the previous coefficients")
    max_fit_px: int = Field(4000, ge=100, description="valid pixels subsampled to at most this many for the fit")
    max_condition: float = Field(1e10, gt=1, description="ill-conditioned normal equations: keep the previous fit")
    keep_sensed: bool = Field(True, description="keep the sensed depth where valid; false = the fit everywhere (paper)")
    beyond_range: Literal["none", "clamp"] = Field(
        "none",
        description="what the fit puts at or beyond depth_max_m: none = no surface (inf: the far field and the sky "
        "are no obstacle), clamp = depth_max_m (a wall at the clamp, the risk points of which are phantoms)",
    )
    rel_median_px: Literal[0, 3, 5] = Field(
        3,
        description="the network's relative depth median-filtered over this many px square before the fit and the "
        "completion (0: not): the pooled minimum of a noisy map picks the noise's low tail, and the extrapolation "
        "magnifies it (1 % noise per pixel: completed risk points 0.68-0.81 on a real surface in dev flights, "
        "0.86-0.93 with the filter); a median keeps the edges of trunks where a mean would blur them into phantoms",
    )
    max_extrapolation: float | None = Field(
        3.0,
        gt=0,
        description="the completion reaches only this far past its fit's support, in widths of the sensed "
        "disparity's (or depth's) 5th-95th percentile band: past it the extrapolation's error grows to tens of "
        "per cent (measured against the simulator's truth) and its risk points are phantoms; beyond_range says what "
        "lies past it; null = up to depth_max_m",
    )

    @model_validator(mode="after")
    def _range(self) -> CompletionSettings:
        if self.depth_max_m <= self.depth_min_m:
            raise ValueError("depth_max_m must be greater than depth_min_m")
        return self


class PerceptionSettings(StrictModel):
    pool_size_px: int = Field(17, ge=1, le=64, description="min-pooling cell size P, px")
    max_points: int = Field(10, ge=0, le=200, description="K, risk points kept per frame")
    footprint_center: Literal["principal_point", "velocity"] = Field(
        "velocity", description="centre of the size filter: paper (principal point) or the velocity's image"
    )
    footprint_margin_m: float = Field(
        1.0,
        ge=0,
        description="added to the robot's half size in the size filter, m (0 = the paper's footprint)",
    )
    min_speed_m_s: float = Field(
        0.2,
        ge=0,
        description="below this speed the vehicle counts as creeping forward at it (a hovering vehicle "
        "still sees what is in front of it), m/s",
    )
    max_ttc_s: float = Field(10.0, gt=0, description="points with a larger TTC are not threats, s")
    point_memory_s: float = Field(
        3.0,
        ge=0,
        description="risk points of recent frames stay constrained this long, s (0 = last frame only)",
    )
    point_merge_m: float = Field(0.15, gt=0, description="remembered points closer than this are merged, m")
    point_keep_near_m: float = Field(
        1.5,
        ge=0,
        description="remembered points within this distance of the vehicle are not forgotten (beside the "
        "vehicle they are out of view and cannot be seen again), m; 0 = forget by age only",
    )
    track_motion: bool = Field(
        True,
        description="estimate each risk point's velocity (objects tracked frame to frame) and constrain "
        "moving points where they will be; false: every point static (the rnav_static ablation)",
    )
    moving_point_memory_s: float = Field(
        1.0, gt=0, description="a moving risk point is forgotten after this, s (a static one after point_memory_s)"
    )
    moving_min_speed_m_s: float = Field(0.5, ge=0, description="an object tracked slower than this is static, m/s")
    watch_points: int = Field(
        30,
        ge=0,
        le=200,
        description="with track_motion: up to this many points a frame beside the size filter (the vehicle's "
        "height +- 0.5 m, within watch_range_m, where the sensor measured the depth: raw_depth_max_m) are "
        "tracked too, and constrained while their object moves (a person walking towards the path is seen "
        "before it enters it); 0 = only the size filter's points",
    )
    watch_range_m: float = Field(
        8.0,
        gt=0,
        description="points beside the size filter are watched up to this depth, m (and only where the sensor "
        "measured it unless watch_completed)",
    )
    watch_completed: bool = Field(
        True,
        description="watch points beside the size filter on the completed depth too, beyond the sensor's "
        "range (a person crossing towards the path is seen at 3-8 m, not first at the sensor's ~3 m); their "
        "tracker keeps only the motion across the line of sight (the completion's range is off by up to "
        "10 %, differently frame to frame) and needs completed_track_window_s of it",
    )
    completed_track_window_s: float = Field(
        0.8, gt=0, le=3, description="the completed depth's object tracker fits its velocity over this window, s"
    )
    completed_track_min_frames: int = Field(
        8, ge=2, le=60, description="the completed depth's tracker fits an object seen in this many frames"
    )
    completed_moving_min_speed_m_s: float = Field(
        0.7, ge=0, description="an object the completed depth's tracker finds slower than this is static, m/s"
    )
    border_extension_m: tuple[Extension, Extension] = Field(
        (1.0, 0.5),
        description="(top and bottom, left and right): a surface the sensor measured at the image's border "
        "is continued this far past it (at the same depth) as inferred risk points, m; 0 = not. Near a wall "
        "the camera sees +-0.4 m of it at 1 m: without this the vehicle climbed or slid into the part it had "
        "not seen (bench world type wall)",
    )
    ground_ignore_m: float | None = Field(
        0.3,
        ge=0,
        description="points less than this above the take-off ground are not risk points (the NMPC's "
        "altitude floor keeps the vehicle off the ground), m; null = every surface is an obstacle",
    )
    raw_depth_max_m: float = Field(3.0, gt=0, description="sensed depth beyond this is ignored, m (D435i: ~3 m)")
    max_corrupt_fraction: float = Field(
        0.5,
        gt=0,
        le=1,
        description="a frame with more than this fraction of corrupt depth pixels (NaN, inf, negative, "
        "saturated) is blind: it does not count as fresh perception, so the vehicle brakes (zero, the "
        "sensor's no-data value, is not corrupt: it reads nothing within range, as in open space)",
    )
    empty_depth_blind_s: float | None = Field(
        None,
        gt=0,
        description="sensed depth with no valid pixel for longer than this is blind too (a covered or "
        "failed sensor), s; null = never: with the D435i's 3 m range an empty frame is normal in the "
        "open (half the frames of the simulated forest flights, runs up to 2.1 s at 3 m/s)",
    )
    depth_net: DepthNetSettings = DepthNetSettings()
    completion: CompletionSettings = CompletionSettings()


# --------------------------------------------------------------------------- vehicle
class VehicleSettings(StrictModel):
    mass_kg: float = Field(1.2, gt=0, le=50)
    inertia_kg_m2: tuple[float, float, float] = Field((0.0060, 0.0060, 0.0105), description="Jxx, Jyy, Jzz, kg m^2")
    arm_length_m: float = Field(0.125, gt=0, le=2, description="centre to motor (half the 25 cm motor span), m")
    yaw_coeff_m: float = Field(0.016, gt=0, le=1, description="yaw torque per newton of thrust, m")
    thrust_to_weight: float = Field(4.0, gt=1.0, le=15, description="all motors at full command / weight")
    size_m: tuple[float, float] = Field((0.35, 0.35), description="(Qx, Qy) robot dimensions with propellers, m")
    psi_m: float = Field(0.15, ge=0, le=5, description="safety margin psi for estimation error, m")
    body_radius_m: float = Field(0.2, gt=0, description="collision sphere radius used by the simulator, m")
    rate_time_constant_s: tuple[float, float, float] = Field(
        (0.06, 0.06, 0.14),
        description="time constant of the autopilot's body-rate response to a rates setpoint after its dead "
        "time (roll, pitch, yaw), s; the NMPC's 'rates' input model plans with it (PX4 SIH: 50-60 ms)",
    )
    setpoint_latency_s: float = Field(
        0.045,
        ge=0,
        le=0.5,
        description="from rnav computing a rates setpoint to the autopilot's rate loop acting on it, s (PX4 "
        "SIH: 40-45 ms inside PX4, plus the link); the NMPC plans from the state predicted to then, under "
        "the commands already sent (0 = from the estimate as it is)",
    )
    hover_thrust: float | None = Field(
        None,
        gt=0,
        lt=1,
        description="normalised thrust that hovers (PX4's MPC_THR_HOVER); linear thrust map through it. "
        "null = read MPC_THR_HOVER from the autopilot before arming (a pinned value that differs is reported)",
    )
    hover_estimate: HoverEstimateSettings = HoverEstimateSettings()
    disturbance_estimate: DisturbanceEstimateSettings = DisturbanceEstimateSettings()
    estimate_delay_s: float = Field(
        0.0,
        ge=0,
        le=0.2,
        description="how old the autopilot's state estimate is when it arrives, s (measure it on your link: "
        "PX4's EKF2 output predictor delivers a current estimate, the link adds a few ms); frames are placed "
        "with the state of their exposure time and the NMPC plans from the state predicted from the "
        "estimate's own time. Unset in simulation: the simulated estimate's delay",
    )
    thrust_from_hover: bool = Field(
        True,
        description="the controller's full thrust follows from the hover thrust in use: 1 / hover_thrust "
        "times the weight (a linear thrust curve through the hover point, PX4's THR_MDL_FAC 0; SIH's 0.5 "
        "gives 2, not thrust_to_weight's 4); false keeps thrust_to_weight",
    )

    @field_validator("inertia_kg_m2")
    @classmethod
    def _positive(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if min(v) <= 0:
            raise ValueError("inertia must be positive")
        return v

    @property
    def r_safe_m(self) -> float:
        return max(self.size_m) + self.psi_m

    def quad_params(self, mass_scale: float = 1.0, drag_coeff_1_s: float = 0.0) -> QuadParams:
        m = self.mass_kg * mass_scale
        return QuadParams(
            mass_kg=m,
            inertia_kg_m2=self.inertia_kg_m2,
            arm_length_m=self.arm_length_m,
            yaw_coeff_m=self.yaw_coeff_m,
            motor_thrust_max_N=self.thrust_to_weight * self.mass_kg * GRAVITY_M_S2 / 4.0,
            drag_coeff_1_s=drag_coeff_1_s,
        )


# --------------------------------------------------------------------------- NMPC
class NmpcSettings(StrictModel):
    horizon_steps: int = Field(10, ge=2, le=50, description="N shooting intervals")
    horizon_s: float = Field(1.0, gt=0, le=5, description="prediction horizon, s")
    rk4_substeps: int = Field(
        2, ge=1, le=8, description="RK4 steps per shooting interval (2: the rates model's 60 ms lag within 0.3 %)"
    )
    q_pos: tuple[float, float, float] = (60.0, 60.0, 80.0)
    q_vel: tuple[float, float, float] = (8.0, 8.0, 8.0)
    q_att: tuple[float, float, float, float] = Field(
        (20.0, 20.0, 20.0, 40.0),
        description="quaternion (w, x, y, z) weights: with w weighted the cost grows with the rotation "
        "angle all the way to 180 deg, so a plan never turns the long way round",
    )
    q_rate: tuple[float, float, float] = (1.0, 1.0, 1.0)
    terminal_scale: float = Field(2.0, gt=0)
    r_thrust: float = Field(0.05, gt=0, description="input weight per motor, N^-2")
    input_model: Literal["rates", "motors"] = Field(
        "rates",
        description="rates: inputs are the collective thrust and the body-rate command, which the "
        "autopilot's rate loop follows with vehicle.rate_time_constant_s (what PX4 does with the setpoint "
        "rnav sends); motors: the paper's four motor thrusts, the rates following the torques at once",
    )
    r_rate: float = Field(
        0.5, gt=0, description="'rates' model: weight on the rate command off the reference's rates, (rad/s)^-2"
    )
    cbf_lambda: float = Field(
        4.0, gt=0, description="lambda of the second-order CBF, 1/s (paper: 2; the pace past a point grows with it)"
    )
    fov_margin_deg: float | None = Field(
        None,
        ge=0,
        lt=40,
        description="keep the velocity this far inside the camera's field of view (horizontal and vertical), "
        "deg, above fov_free_speed_m_s: never fly where the camera has not looked; null: no such rows",
    )
    fov_free_speed_m_s: float = Field(
        0.3, ge=0, description="sideways or vertical speed allowed outside the field of view whatever the speed, m/s"
    )
    sigmoid_a: float = Field(3.0, gt=0, description="slope of nu = 1/(1+exp(-a (T* - b))), 1/s")
    sigmoid_b: float = Field(1.0, ge=0, description="TTC at which nu = 0.5, s")
    adaptive_weights: bool = Field(True, description="scale Q by nu (the paper's heuristic); false = nu = 1")
    nu_scales: Literal["all", "pos_vel", "horizontal"] = Field(
        "horizontal",
        description="weights nu scales: all (paper), position+velocity (keeps the camera heading), or "
        "horizontal position+velocity only (altitude tracked firmly too)",
    )
    nu_min: float = Field(0.05, gt=0, le=1, description="lower bound on nu, keeps the Hessian well conditioned")
    tilt_max_deg: float = Field(60.0, gt=0, lt=90)
    rate_max_rad_s: tuple[float, float, float] = Field(
        (8.0, 8.0, 1.5),
        description="body-rate bounds (roll, pitch, yaw), rad/s; the yaw bound keeps the camera from being "
        "spun away from the path in a hard avoidance",
    )
    speed_max_m_s: float = Field(15.0, gt=0)
    min_altitude_m: float = Field(
        0.5, ge=0, description="floor of the ground barrier, m above the take-off ground (the ground is an obstacle)"
    )
    max_altitude_m: float | None = Field(
        None, gt=0, description="ceiling of the same barrier, m above the take-off ground; null = no ceiling"
    )
    ground_lambda: float = Field(
        2.0, gt=0, description="lambda of the ground barrier, 1/s: descent at most lambda x height above the floor"
    )
    ground_penalty: float = Field(
        1e5, gt=0, description="L1 weight on the ground barrier's own slack (never traded for the points' slack)"
    )
    first_order_rows: bool = Field(True, description="also constrain psi1 = hd + lambda h >= 0 at every node")
    cbf_penalty: float = Field(1e4, gt=0, description="L1 weight on CBF violation when the QP must be softened")
    bound_penalty: float = Field(1e3, gt=0, description="L1 weight on state-bound violation")
    fov_penalty: float = Field(
        30.0,
        gt=0,
        description="with fov_margin_deg: L1 weight on the view rows' violation where no input keeps them, per m/s "
        "and node (the view is a preference: at 1e3, the bounds' weight, avoidance in the dense forest at 10 m/s hit "
        "trunks in 5 of 18 dev flights, at 30 in none)",
    )
    lm_regularisation: float = Field(1e-6, ge=0)
    qp_iter_limit: int = Field(200, ge=10)
    max_points: int | None = Field(
        20,
        ge=0,
        description="CBF slots compiled in (filled from the point memory); null = perception.max_points",
    )
    codegen: bool = Field(True, description="compile the linearisation to C (cached under cache_dir)")
    cache_dir: Path | None = Field(None, description="compiled artefacts; null = $XDG_CACHE_HOME/rnav")
    rate_lookahead_s: float = Field(
        0.05,
        ge=0,
        description="attitude setpoints (and the motors model's rates) are the prediction's this far ahead, s "
        "(dt = 'next state')",
    )
    budget_ms: float = Field(
        4.0, gt=0, description="the real-time target: a step slower than this counts as over budget (reported), ms"
    )
    late_ms: float = Field(
        15.0,
        gt=0,
        description="a step slower than this is too late to fly: a failed step, bridged by the previous plan, ms. "
        "Between budget_ms and this the result is flown: it plans from the state predicted "
        "vehicle.setpoint_latency_s ahead, and a fresh plan a few ms late beats the stale one (against PX4 SIH "
        "the slow steps were the softened QPs of hard avoidance, exactly when the old plan is wrong)",
    )

    @model_validator(mode="after")
    def _ceiling_above_floor(self) -> NmpcSettings:
        if self.max_altitude_m is not None and self.max_altitude_m <= self.min_altitude_m:
            raise ValueError("max_altitude_m must be greater than min_altitude_m")
        if self.late_ms < self.budget_ms:
            raise ValueError("late_ms must be at least budget_ms")
        return self


# --------------------------------------------------------------------------- runtime
class RuntimeSettings(StrictModel):
    controller: Literal["nmpc", "cbf_qp", "tracking"] = Field(
        "nmpc", description="nmpc (rnav); cbf_qp / tracking: the benchmark's baselines (filter, no avoidance)"
    )
    control_rate_hz: float = Field(200.0, gt=0, le=1000, description="NMPC rate, Hz")
    setpoint_rate_hz: float = Field(100.0, gt=2, le=1000, description="setpoint stream to the autopilot, Hz")
    state_max_age_s: float = Field(
        0.05, gt=0, description="an older state estimate is stale: the step flies the previous solution (bridge), s"
    )
    state_stop_age_s: float = Field(
        0.2, gt=0, description="a state estimate older than this stops commanding (then rnav lands), s"
    )
    perception_hover_age_s: float = Field(0.25, gt=0, description="risk points older than this: brake to hover")
    perception_land_age_s: float = Field(2.0, gt=0, description="risk points older than this: land")
    setpoint_bridge_s: float = Field(
        0.015,
        gt=0,
        description="a setpoint older than this is bridged by the streamer: the last NMPC prediction, "
        "shifted to now (one slow step is never an abort), s",
    )
    setpoint_max_age_s: float = Field(
        0.3,
        gt=0,
        description="a setpoint older than this is a sustained stall: rnav stops and lands, s (whole-process "
        "stalls of 100-290 ms were seen on 2 loaded cores; the bridged prediction covers them)",
    )
    nmpc_fail_steps: int = Field(10, ge=1, description="failed NMPC steps bridged by the previous solution")
    takeoff_timeout_s: float = Field(20.0, gt=0)
    takeoff_tolerance_m: float = Field(
        0.4,
        gt=0,
        description="take-off is done when the autopilot holds within this of the take-off altitude "
        "(above the point where it armed; PX4's height estimate scatters by tenths of a metre), m",
    )
    connect_timeout_s: float = Field(30.0, gt=0)
    hold_before_land_s: float = Field(1.0, ge=0, description="hover at the goal before landing, s")
    no_progress_s: float = Field(15.0, gt=0, description="no progress towards the goal this long: abort")
    mission_time_limit_s: float = Field(
        120.0, gt=0, description="a mission without its own time_limit_s aborts (hold, then land) after this, s"
    )
    goal_blocked_s: float = Field(
        0.5, gt=0, description="a risk point within r_safe of the goal for this long: the goal is unreachable, s"
    )
    goal_blocked_frames: int = Field(
        3,
        ge=1,
        description="and at least this many camera frames of the last perception.point_memory_s saw a point "
        "there (one frame's phantom, remembered for seconds, does not block the goal)",
    )
    unsafe_mission_action: Literal["land", "hold"] = Field(
        "land",
        description="after a goal found blocked or no progress: brake and hold runtime.abort_hold_s, then land, "
        "or hand over to the autopilot's hold",
    )
    detour_offset_m: float = Field(
        1.2,
        ge=0,
        le=10,
        description="stopped by an obstacle across the path, the reference steps this far sideways "
        "(breaks the CBF deadlock), m; 0 = never",
    )
    detour_stall_s: float = Field(1.0, gt=0, description="stopped this long in front of an obstacle: detour, s")
    detour_hold_margin_m: float | None = Field(
        0.3,
        ge=0,
        le=5,
        description="while detouring, the reference stays r_safe plus this short of the risk points its "
        "shifted line runs into (a wall wider than the step), m; null = not held",
    )
    detour_max_offset_m: float = Field(
        4.0,
        ge=0,
        le=20,
        description="while held short, the step grows to the first gap between the points ahead on its side "
        "(the wall's end, as the camera uncovers it), up to this, m; at most detour_offset_m: it never grows",
    )
    landed_timeout_s: float = Field(
        30.0, gt=0, description="after the landing command, wait this long for the disarm, s"
    )
    bridge_max_s: float = Field(
        0.5,
        gt=0,
        le=2.0,
        description="a failed control step flies the newest plan shifted to now while that plan is younger "
        "than this; older, the optimiser-free brake flies, s",
    )
    brake_decel_m_s2: float = Field(
        5.0, gt=0, le=15.0, description="deceleration of the optimiser-free brake and of the stop point ahead, m/s^2"
    )
    max_state_jump_m: float = Field(
        2.0,
        gt=0,
        description="a state estimate this far from the prediction of the previous one stops commanding (a reset "
        "or a bad fix), m",
    )
    ground_contact_s: float = Field(
        1.0,
        gt=0,
        description="held on the ground this long while commanding a climb (below ground_contact_height_m, "
        "the thrust sent at least ground_contact_thrust_ratio x hover, not rising): land, s",
    )
    ground_contact_height_m: float = Field(
        0.6,
        ge=0,
        description="below this estimated height above the take-off ground the vehicle may be on the ground, m "
        "(just over nmpc.min_altitude_m, where the ground barrier keeps a flying vehicle; PX4's baro-based "
        "estimate read 0.4-0.6 m while SIH's truth lay on the ground)",
    )
    ground_contact_thrust_ratio: float = Field(
        1.25, gt=1.0, le=5.0, description="a thrust sent this many times the hover thrust asks for a climb"
    )
    thrust_loss_ratio: float = Field(
        2.0,
        gt=1.0,
        le=10.0,
        description="land when the vehicle needs this many times the autopilot's MPC_THR_HOVER to hover, "
        "measured over thrust_loss_window_s (half its thrust lost: a damaged propeller, a failing motor or "
        "battery; the simulator's realistic extremes of mass, thrust scale and sag ask 1.5 at most); with "
        "MPC_THR_HOVER 0.5 or more it cannot be reached and ground_contact_s lands instead",
    )
    thrust_loss_window_s: float = Field(
        1.0,
        gt=0.2,
        le=10.0,
        description="the hover thrust needed is measured over this long (at least half of it in measurement "
        "windows of vehicle.hover_estimate's length, in flight within 20 deg of level; whether or not "
        "hover_estimate is enabled), s",
    )
    abort_hold_s: float = Field(
        2.0, ge=0, description="an aborted mission brakes and holds this long before it lands (or hands over), s"
    )
    gil_switch_interval_s: float = Field(
        0.0005,
        gt=0,
        le=0.005,
        description="Python's thread switch interval in real-time runs (sys.setswitchinterval; Python's "
        "default 5 ms is longer than the NMPC's 4 ms budget: a control step waiting for the GIL held by "
        "perception or the pose camera waited that long), s",
    )
    perception_process: bool = Field(
        True,
        description="real-time flights through MAVSDK (rnav fly, rnav serve on an autopilot): the camera, the "
        "depth network and perception in a process of their own (their Python no longer holds the GIL the "
        "control step waits for); false: threads of rnav's process",
    )
    background_nice: int = Field(
        10,
        ge=0,
        le=19,
        description="real-time runs: nice value of the threads that run perception and the pose camera "
        "(the NMPC step, the setpoint stream and the autopilot get the cores first); 0 = no difference",
    )


# --------------------------------------------------------------------------- drivers
class MavsdkSettings(StrictModel):
    address: str = Field("udpin://0.0.0.0:14540", description="MAVSDK connection URL (udpin://, serial://...)")
    setpoint_mode: Literal["rates", "attitude", "motors"] = Field(
        "rates", description="what is streamed: body rates + thrust (PX4 >= 1.14), attitude + thrust, motors"
    )
    telemetry_rate_hz: float = Field(100.0, gt=0)
    ground_truth: bool = Field(
        False,
        description="simulation only: ask the autopilot for HIL_STATE_QUATERNION (PX4 SITL, rnav mock-px4) "
        "and render the mock camera from the true pose (rnav still flies on the estimate)",
    )


class RealsenseSettings(StrictModel):
    serial: str | None = Field(None, description="device serial; null = the first D435i found")
    preset: str = Field("high_accuracy", description="'high_accuracy', 'default', or a path to a JSON preset")
    playback_file: Path | None = Field(None, description="play a .bag recording instead of a device")
    reconnect_s: float = Field(1.0, gt=0, description="retry period after a USB drop, s")


class DriverSettings(StrictModel):
    flight_controller: Literal["mock", "mavsdk"] = "mock"
    camera: Literal["mock", "realsense"] = "mock"
    mavsdk: MavsdkSettings = MavsdkSettings()
    realsense: RealsenseSettings = RealsenseSettings()


class AutopilotSettings(StrictModel):
    """What rnav requires of the autopilot's own failsafe, checked after connecting, before arming.

    If rnav dies (SIGKILL, a kernel panic, a power cut to the companion computer), nothing of
    rnav is left to act: the autopilot flies its last setpoint until its offboard-loss timeout
    (PX4's COM_OF_LOSS_T, 1 s by default), then its failsafe holds or lands. A held body-rate
    setpoint keeps the vehicle rotating, so that second is the danger: rnav makes it short.
    """

    params: Literal["set", "require", "ignore"] = Field(
        "set",
        description="COM_OF_LOSS_T outside [0.1 s, offboard_loss_timeout_s]: set writes "
        "offboard_loss_timeout_s and reads it back; require refuses to fly; ignore flies (recorded)",
    )
    offboard_loss_timeout_s: float = Field(
        0.3,
        ge=0.1,
        le=5.0,
        description="the longest COM_OF_LOSS_T rnav flies with, and the value it sets, s "
        "(at least 0.1: two periods of MAVSDK's 20 Hz setpoint resend)",
    )


class GeofenceSettings(StrictModel):
    """The site's geofence: every uploaded mission must stay inside it."""

    max_distance_m: float = Field(200.0, gt=0, description="horizontal distance from take-off, m")
    max_altitude_m: float = Field(30.0, gt=0, description="altitude above take-off, m")
    min_altitude_m: float = Field(0.3, ge=0, description="lowest waypoint altitude, m")


class ServiceSettings(StrictModel):
    """``rnav serve``: the HTTP API on the companion computer."""

    bind_host: str = Field("127.0.0.1", description="listen address; not loopback needs a token or mutual TLS")
    port: int = Field(8750, ge=1, le=65535)
    token: str | None = Field(None, min_length=16, description="bearer token for every request (or token_file)")
    token_file: Path | None = Field(None, description="file holding the bearer token")
    tls_cert: Path | None = Field(None, description="server certificate (PEM) for HTTPS")
    tls_key: Path | None = Field(None, description="server key (PEM)")
    tls_client_ca: Path | None = Field(None, description="CA of the client certificates: mutual TLS")
    data_dir: Path = Field(Path("~/.local/share/rnav"), description="stored missions and flight records")
    max_upload_bytes: int = Field(65536, ge=256, le=1 << 20, description="largest mission upload, bytes")
    abort_action: Literal["land", "hold"] = Field("land", description="after an abort: hold, then this")
    require_confirmation: bool = Field(False, description="a start waits for POST /confirm (an operator's GCS)")
    confirmation_timeout_s: float = Field(30.0, gt=0)
    geofence: GeofenceSettings = GeofenceSettings()
    sim_world: str = Field("forest", description="world of the mock drivers (drivers: mock)")
    ready_timeout_s: float = Field(60.0, gt=0, description="drivers must be ready within this, s")
    watchdog_period_s: float = Field(1.0, gt=0, description="systemd watchdog ping period when healthy, s")


RERUN_TARGET_HELP = "FILE.rrd, spawn, serve, or a viewer's address rerun+http://HOST:9876/proxy"


def check_rerun_target(target: str) -> str:
    """``target`` if it names a place a flight's view can go (:data:`RERUN_TARGET_HELP`), else ValueError."""
    t = target.strip()
    if t.endswith(".rrd") or t in ("spawn", "serve") or t.startswith(("rerun+http://", "rerun+https://", "rerun://")):
        return t
    raise ValueError(f"{target!r} is not a rerun target: expected {RERUN_TARGET_HELP}")


class VizSettings(StrictModel):
    """A flight's live view in rerun (:mod:`app.records.rerun_view`); off unless ``rerun`` is set
    (or ``rnav sim/fly --rerun``)."""

    rerun: str | None = Field(
        None,
        min_length=1,
        description="where the view goes: FILE.rrd, spawn (a local viewer), serve (a gRPC server here), "
        "or a viewer's address (rerun+http://HOST:9876/proxy, the operator's machine)",
    )
    frame_hz: float = Field(5.0, gt=0, le=60, description="camera images logged per second of flight")
    step_hz: float = Field(10.0, gt=0, le=200, description="control steps logged per second (pose, plan, plots)")
    queue: int = Field(
        64, ge=4, le=4096, description="log items waiting for the logging thread; in real time a full queue drops"
    )

    @field_validator("rerun")
    @classmethod
    def _target(cls, v: str | None) -> str | None:
        return None if v is None else check_rerun_target(v)


class Settings(StrictModel):
    """All of rnav's settings (see config/*.yaml for the shipped profiles)."""

    camera: CameraSettings = CameraSettings()
    perception: PerceptionSettings = PerceptionSettings()
    vehicle: VehicleSettings = VehicleSettings()
    nmpc: NmpcSettings = NmpcSettings()
    runtime: RuntimeSettings = RuntimeSettings()
    drivers: DriverSettings = DriverSettings()
    autopilot: AutopilotSettings = AutopilotSettings()
    sim: SimSettings = SimSettings()
    service: ServiceSettings = ServiceSettings()
    viz: VizSettings = VizSettings()

    @model_validator(mode="after")
    def _consistent(self) -> Settings:
        if self.nmpc.max_points is not None and self.nmpc.max_points < self.perception.max_points:
            raise ValueError("nmpc.max_points must be at least perception.max_points")
        if self.runtime.perception_land_age_s <= self.runtime.perception_hover_age_s:
            raise ValueError("runtime.perception_land_age_s must exceed runtime.perception_hover_age_s")
        if self.runtime.state_stop_age_s <= self.runtime.state_max_age_s:
            raise ValueError("runtime.state_stop_age_s must exceed runtime.state_max_age_s")
        if self.runtime.setpoint_max_age_s <= self.runtime.setpoint_bridge_s:
            raise ValueError("runtime.setpoint_max_age_s must exceed runtime.setpoint_bridge_s")
        return self

    def nmpc_config(self) -> NmpcConfig:
        """The NMPC's configuration: every field from these settings (``nmpc``, then ``vehicle``)."""
        n = self.nmpc
        return derive(
            NmpcConfig,
            n,
            self.vehicle,
            max_points=self.perception.max_points if n.max_points is None else n.max_points,
            rate_tau_s=self.vehicle.rate_time_constant_s if n.input_model == "rates" else None,
            fov=self._velocity_fov(),
        )

    def _velocity_fov(self) -> tuple[float, float, float, float] | None:
        """The NMPC's field-of-view rows (:class:`NmpcConfig` ``fov``): the tangents of the
        camera's half-angles less ``nmpc.fov_margin_deg`` (the vertical ones about its pitch),
        and the free speed; or None."""
        margin = self.nmpc.fov_margin_deg
        if margin is None:
            return None
        c = self.camera
        half_h = math.degrees(math.atan(c.width / (2.0 * c.intrinsics.fx))) - margin
        half_v = math.degrees(math.atan(c.height / (2.0 * c.intrinsics.fy))) - margin
        pitch = c.extrinsics.pitch_up_deg
        up, down = half_v + pitch, half_v - pitch
        if min(half_h, up, down) <= 1.0:
            raise ValueError(
                f"nmpc.fov_margin_deg: {margin} deg leaves no field of view "
                f"({half_h + margin:.0f} x {half_v + margin:.0f} deg half-angles, pitched up {pitch:.0f} deg)"
            )
        t = math.tan(math.radians(half_h)), math.tan(math.radians(up)), math.tan(math.radians(down))
        return (*t, self.nmpc.fov_free_speed_m_s)

    def perception_config(self, loop: Literal["raw", "completed"] = "raw") -> PerceptionConfig:
        """The perception pipeline's configuration for one loop: every field from these settings.
        The free-space test of the completed loop looks further back (its frames come at the
        network's rate) and allows the completion's error (~10 % of the depth, measured as
        6 % false "moved" points in a static forest at 3 %)."""
        p = self.perception
        evidence = None
        if p.track_motion:
            evidence = (
                EvidenceConfig() if loop == "raw" else EvidenceConfig(lag_s=0.4, tol_m=0.2, tol_rel=0.1, keep_s=0.8)
            )
        return PerceptionConfig(
            selector=derive(SelectorConfig, p, self.vehicle, watch_points=p.watch_points if p.track_motion else 0),
            completion=derive(CompletionConfig, p.completion),
            raw_depth_max_m=p.raw_depth_max_m,
            motion_evidence=evidence,
        )

    def controller_quad(self) -> QuadParams:
        """The controller's vehicle model: ``vehicle`` alone (no simulator field reaches a real flight)."""
        return self.vehicle.quad_params()

    def plant_quad(self) -> QuadParams:
        """The simulated plant's true parameters, ideal realism (``vehicle`` with the simulator's
        drag and mass error: :func:`sitl.settings.plant_params`)."""
        return plant_params(self.vehicle.quad_params(), self.sim)

    def sim_spec(self) -> SimSpec:
        """What the simulator needs of these settings (:class:`sitl.settings.SimSpec`)."""
        c = self.camera
        return SimSpec(
            self.sim,
            self.vehicle.quad_params(),
            c.camera_intrinsics(),
            c.camera_extrinsics(),
            self.vehicle.body_radius_m,
        )

    def digest(self) -> str:
        return hashlib.sha256(self.model_dump_json().encode()).hexdigest()[:12]

    def with_overrides(self, overrides: dict[str, Any]) -> Settings:
        """A copy with nested overrides applied and validated again (what was set stays set, what
        was left to its default stays so: ``sim.realism`` draws only what no one set)."""
        data = _deep_merge(self.model_dump(mode="json", exclude_unset=True), overrides)
        return Settings.model_validate(data)


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def resolve_profile(name_or_path: str | Path) -> Path:
    """A settings file path, or the name of a shipped profile in config/ (``sim``, ``default``...)."""
    return yamlio_resolve_profile(name_or_path, CONFIG_DIR)


def load_settings(name_or_path: str | Path) -> Settings:
    """Load a settings file over the defaults; raises :class:`app.core.yamlio.InputError`."""
    path = resolve_profile(name_or_path)
    doc = read_yaml_file(path, "settings")
    settings: Settings = validate_document(Settings, doc, str(path), "settings")
    return settings


def settings_json(settings: Settings) -> str:
    return json.dumps(settings.model_dump(mode="json"), indent=2, sort_keys=True)
