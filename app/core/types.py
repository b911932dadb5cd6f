"""Typed values that cross module boundaries.

Frames (see ../shared/METHOD.md): world = local NED with its origin at the take-off point,
body = FRD, camera = optical (x right, y down, z forward). Quaternions are ``[w, x, y, z]``
and rotate body vectors into the world frame. Times are seconds on the runtime's clock
(monotonic, or simulated).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class VehicleState:
    """Rigid-body state of the vehicle.

    Attributes
    ----------
    t_s : time stamp of the estimate, s.
    p_world_m : (3,) position in NED, m.
    v_world_m_s : (3,) velocity in NED, m/s.
    q_wxyz : (4,) unit quaternion, body FRD -> NED, w first.
    omega_body_rad_s : (3,) body rates, FRD, rad/s.
    """

    t_s: float
    p_world_m: FloatArray
    v_world_m_s: FloatArray
    q_wxyz: FloatArray
    omega_body_rad_s: FloatArray

    def as_vector(self) -> FloatArray:
        """The NMPC state vector, shape (13,): p, v, q, omega."""
        return np.concatenate([self.p_world_m, self.v_world_m_s, self.q_wxyz, self.omega_body_rad_s])

    @staticmethod
    def from_vector(t_s: float, x: FloatArray) -> VehicleState:
        """Inverse of :meth:`as_vector`; ``x`` has shape (13,)."""
        x = np.asarray(x, dtype=float)
        return VehicleState(t_s, x[0:3].copy(), x[3:6].copy(), x[6:10].copy(), x[10:13].copy())

    @staticmethod
    def hover(t_s: float, p_world_m: FloatArray | None = None) -> VehicleState:
        """A level, motionless state at ``p_world_m`` (default: origin)."""
        p = np.zeros(3) if p_world_m is None else np.asarray(p_world_m, dtype=float)
        return VehicleState(t_s, p, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))

    def is_finite(self) -> bool:
        return bool(np.all(np.isfinite(self.as_vector())))


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the (depth-aligned) colour image, pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def scaled(self, width: int, height: int) -> CameraIntrinsics:
        """The same camera at another resolution (same field of view)."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            width, height, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5
        )


@dataclass(frozen=True, eq=False)
class CameraExtrinsics:
    """Camera pose in the body frame: ``s_B = R_body_cam @ s_C + t_body_cam_m``."""

    R_body_cam: FloatArray
    t_body_cam_m: FloatArray


@dataclass(frozen=True, eq=False)
class RgbdFrame:
    """One aligned RGB-D frame.

    Attributes
    ----------
    t_s : host time of the exposure, s (runtime clock).
    seq : frame counter from the camera.
    rgb : (H, W, 3) uint8, RGB order.
    depth_m : (H, W) float32, metres, 0 where the sensor gave no depth.
    intrinsics : the colour camera's intrinsics (depth is aligned to colour).
    device_t_s : the device's own time stamp, s (NaN where unknown).
    truth_depth_m : (H, W) float32 true optical depth (inf = nothing), filled only by the
        simulator; the simulated depth network and accuracy evaluations read it.
    """

    t_s: float
    seq: int
    rgb: NDArray[np.uint8] | None
    depth_m: NDArray[np.float32]
    intrinsics: CameraIntrinsics
    device_t_s: float = float("nan")
    truth_depth_m: NDArray[np.float32] | None = None


@dataclass(frozen=True, eq=False)
class RiskPoint:
    """A high-risk obstacle point selected by perception.

    Attributes
    ----------
    p_world_m : (3,) position in NED, m.
    ttc_s : time to collision at selection, s.
    pixel_uv : (u, v) pixel column and row of the pooled minimum.
    depth_m : completed depth at that pixel (optical z), m.
    moved : 1 it came into space an earlier frame saw free (a moving object), 0 it lies on
        what was seen there, -1 unknown (:class:`app.core.perception.tracks.FreeSpaceEvidence`).
    at_edge : its object may be partly cut off: its surface reaches the image's left or right
        border in its pooling cell's rows, or it is within a pooling cell of the size filter's
        border.
    sensed : its depth was measured by the sensor within its trusted range (False: the
        completion's extrapolation of the network's relative depth).
    watch : one point a pooling column across the vehicle's height slab, in the size filter
        and beside it, selected only to be tracked (a moving object walking towards the path is
        seen before it enters it, its whole profile as it does); never constrained unless it
        moves.
    inferred : not seen: a measured surface cut off by the image's border (top, bottom,
        left or right), continued past it
        (:attr:`app.core.perception.ttc.SelectorConfig.border_extension_m`); never tracked,
        never evidence of a surface (``sensed`` is False).
    """

    p_world_m: FloatArray
    ttc_s: float
    pixel_uv: tuple[int, int]
    depth_m: float
    moved: int = -1
    at_edge: bool = False
    sensed: bool = True
    watch: bool = False
    inferred: bool = False

    def with_moved(self, moved: int) -> RiskPoint:
        """This point with ``moved`` set (``dataclasses.replace`` costs ~5x this, per point)."""
        return RiskPoint(
            self.p_world_m,
            self.ttc_s,
            self.pixel_uv,
            self.depth_m,
            moved,
            self.at_edge,
            self.sensed,
            self.watch,
            self.inferred,
        )


@dataclass(frozen=True, eq=False)
class PerceptionResult:
    """Output of one perception step.

    Attributes
    ----------
    t_s : time stamp of the frame it came from, s.
    points : up to K risk points, lowest TTC first.
    min_ttc_s : smallest TTC over ``points`` (inf when none).
    source : which depth was used: "completed", "raw" or "none".
    diagnostics : free-form numbers for the flight record (fit residual, fallbacks...).
    valid_fraction : fraction of the frame's pixels with valid sensed depth, 0..1.
    corrupt_fraction : fraction with corrupt sensed depth (NaN, inf, negative, saturated),
        0..1 (a frame that is mostly corrupt is blind, not perception: see the runtime).
    viewpoint_m : (3,) the vehicle's position at the frame, NED m (None: not known).
    watch : the watched points, for the object tracker only (:attr:`RiskPoint.watch`).
    """

    t_s: float
    points: tuple[RiskPoint, ...]
    min_ttc_s: float
    source: str = "completed"
    diagnostics: dict[str, float | str] = field(default_factory=dict)
    valid_fraction: float = 1.0
    corrupt_fraction: float = 0.0
    viewpoint_m: FloatArray | None = None
    watch: tuple[RiskPoint, ...] = ()

    def points_world(self) -> FloatArray:
        """(n, 3) array of the points' world positions."""
        if not self.points:
            return np.zeros((0, 3))
        return np.stack([p.p_world_m for p in self.points])


class NmpcStatus(enum.IntEnum):
    """Outcome of one NMPC step. Anything but OK and SOFTENED means the caller falls back."""

    OK = 0
    SOFTENED = 1  # solved, but some constraint slack was used
    QP_FAILED = 2
    NAN = 3
    NOT_READY = 4


@dataclass(frozen=True, eq=False)
class NmpcResult:
    """Result of one real-time iteration.

    Attributes
    ----------
    status : see :class:`NmpcStatus`.
    u0 : (4,) the first input: motor thrusts, N, PX4 quad-x order (the ``motors`` input
        model), or the collective thrust, N, and the body-rate command, FRD rad/s (``rates``).
    x_pred : (N+1, 13) predicted states (node 0 = the measured state).
    u_pred : (N, 4) predicted inputs, as ``u0``.
    slack : largest constraint violation allowed by the soft constraints (CBF units, m^2/s^2).
    min_cbf_pred : smallest h_k over the prediction, m^2 (inf without points).
    solve_ms : wall time of the whole step, ms.
    qp_iter : QP solver iterations.
    nu : the tracking-weight scale used (sigmoid of the minimum TTC).
    """

    status: NmpcStatus
    u0: FloatArray
    x_pred: FloatArray
    u_pred: FloatArray
    slack: float
    min_cbf_pred: float
    solve_ms: float
    qp_iter: int
    nu: float

    @property
    def ok(self) -> bool:
        return self.status in (NmpcStatus.OK, NmpcStatus.SOFTENED)


@dataclass(frozen=True)
class RateThrustSetpoint:
    """Body-rate + collective-thrust setpoint, as PX4 offboard accepts it.

    Attributes
    ----------
    t_s : time it was computed, s.
    roll_rate_rad_s, pitch_rate_rad_s, yaw_rate_rad_s : FRD body rates, rad/s.
    thrust_norm : collective thrust on PX4's 0..1 scale.
    """

    t_s: float
    roll_rate_rad_s: float
    pitch_rate_rad_s: float
    yaw_rate_rad_s: float
    thrust_norm: float


@dataclass(frozen=True, eq=False)
class AttitudeThrustSetpoint:
    """Attitude + collective thrust setpoint: ``q_wxyz`` body -> NED, thrust on PX4's 0..1 scale."""

    t_s: float
    q_wxyz: FloatArray
    thrust_norm: float


@dataclass(frozen=True, eq=False)
class MotorSetpoint:
    """Per-motor normalised commands 0..1 (PX4 quad-x order), for autopilots that accept them."""

    t_s: float
    motors_norm: FloatArray


Setpoint = RateThrustSetpoint | AttitudeThrustSetpoint | MotorSetpoint


class FlightMode(str, enum.Enum):
    """The autopilot's flight mode, as far as rnav cares (PX4 custom modes map onto these)."""

    UNKNOWN = "unknown"
    MANUAL = "manual"
    HOLD = "hold"
    TAKEOFF = "takeoff"
    LAND = "land"
    OFFBOARD = "offboard"
    RETURN = "return"
    POSITION = "position"
    ALTITUDE = "altitude"
    STABILIZED = "stabilized"


@dataclass(frozen=True)
class FcStatus:
    """Autopilot status beside the state estimate.

    Attributes
    ----------
    t_s : time of the last update, s.
    armed : motors armed.
    mode : flight mode.
    in_air : the autopilot's landed detector says airborne.
    battery_v : battery voltage, V (NaN unknown).
    battery_remaining : 0..1 (NaN unknown).
    connected : a heartbeat was seen recently.
    """

    t_s: float
    armed: bool
    mode: FlightMode
    in_air: bool
    battery_v: float = float("nan")
    battery_remaining: float = float("nan")
    connected: bool = True
