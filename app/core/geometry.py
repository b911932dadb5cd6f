"""Frames, rotations, intrinsics and rays (numpy only).

Quaternions are ``[w, x, y, z]`` (Hamilton), rotating body FRD vectors into NED.
"""

from __future__ import annotations

import math

import numpy as np

from app.core.types import CameraExtrinsics, CameraIntrinsics, FloatArray

# Camera optical frame -> body FRD for a forward-looking camera:
# body forward = camera z, body right = camera x, body down = camera y.
R_BODY_CAM_FORWARD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def quat_to_rot(q: FloatArray) -> FloatArray:
    """Rotation matrix (3, 3) of a unit quaternion ``[w, x, y, z]``."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: FloatArray) -> FloatArray:
    """Unit quaternion ``[w, x, y, z]`` (w >= 0) of a rotation matrix (3, 3)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def rot_to_quat_batch(R: FloatArray) -> FloatArray:
    """Vectorised :func:`rot_to_quat`: rotation matrices (n, 3, 3) -> quaternions (n, 4), w >= 0."""
    R = np.asarray(R, dtype=float)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    # Magnitudes of each component from the diagonal; signs from the off-diagonal terms
    # of the largest one (Shepperd's method), all branches computed and selected.
    q2 = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=1)
    k = np.argmax(q2, axis=1)
    s = 2.0 * np.sqrt(np.maximum(q2[np.arange(len(R)), k], 1e-12))
    r21, r12 = R[:, 2, 1], R[:, 1, 2]
    r02, r20 = R[:, 0, 2], R[:, 2, 0]
    r10, r01 = R[:, 1, 0], R[:, 0, 1]
    cand = np.stack(
        [
            np.stack([0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s], axis=1),
            np.stack([(r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s], axis=1),
            np.stack([(r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s], axis=1),
            np.stack([(r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s], axis=1),
        ],
        axis=1,
    )
    q = cand[np.arange(len(R)), k]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(q[:, :1] < 0, -q, q)


def quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product ``a * b`` of quaternions ``[w, x, y, z]``."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def euler_to_quat(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """Quaternion of ZYX Euler angles (yaw, then pitch, then roll), body FRD -> NED."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def quat_to_euler(q: FloatArray) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw), rad, of a quaternion ``[w, x, y, z]``."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def cos_tilt(q: FloatArray) -> float:
    """cos of the angle between body down and world down (R_wb[2, 2] of the unit quaternion ``q``)."""
    _w, x, y, _z = q
    return float(1.0 - 2.0 * (x * x + y * y))


def tilt_rad(q: FloatArray) -> float:
    """Angle between body down and world down, rad."""
    return math.acos(max(-1.0, min(1.0, cos_tilt(q))))


def camera_extrinsics(pitch_up_deg: float = 0.0, t_body_cam_m: FloatArray | None = None) -> CameraExtrinsics:
    """Extrinsics of a forward camera tilted up by ``pitch_up_deg`` (rotation about body y)."""
    th = math.radians(pitch_up_deg)
    # Positive pitch about body y (FRD) turns forward towards up.
    R_pitch = np.array([[math.cos(th), 0.0, math.sin(th)], [0.0, 1.0, 0.0], [-math.sin(th), 0.0, math.cos(th)]])
    t = np.zeros(3) if t_body_cam_m is None else np.asarray(t_body_cam_m, dtype=float)
    return CameraExtrinsics(R_pitch @ R_BODY_CAM_FORWARD, t)


def pixel_rays(intr: CameraIntrinsics, dtype: type = np.float32) -> FloatArray:
    """Unit rays through every pixel centre, camera optical frame.

    Returns
    -------
    (H, W, 3) array; ray[v, u] points through pixel column u, row v.
    """
    u = np.arange(intr.width, dtype=np.float64)
    v = np.arange(intr.height, dtype=np.float64)
    uu, vv = np.meshgrid(u, v)
    d = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return d.astype(dtype)


def cam_to_world(
    s_cam_m: FloatArray, extr: CameraExtrinsics, R_world_body: FloatArray, p_world_m: FloatArray
) -> FloatArray:
    """Points (n, 3) in the camera frame -> world NED: ``R_WB (R_BC s + t_BC) + p``."""
    s_body = s_cam_m @ extr.R_body_cam.T + extr.t_body_cam_m
    return s_body @ R_world_body.T + p_world_m


def world_to_cam(
    s_world_m: FloatArray, extr: CameraExtrinsics, R_world_body: FloatArray, p_world_m: FloatArray
) -> FloatArray:
    """Inverse of :func:`cam_to_world` for points (n, 3)."""
    s_body = (s_world_m - p_world_m) @ R_world_body
    return (s_body - extr.t_body_cam_m) @ extr.R_body_cam
