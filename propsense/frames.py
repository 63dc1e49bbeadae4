"""Frame conventions: the one place that says which frame is which.

Frames
------
``world``   ENU: x east, y north, z up. Gravity is ``GRAVITY_WORLD = [0, 0, -9.81]``.
``body``    the target quadrotor's body frame, FLU: x forward, y left, z up (thrust axis).
``fcu``     the observer's flight-controller frame, FLU as well.
``camera``  OpenCV optical frame: x right in the image, y down, z along the optical axis.

Transforms are named ``T_a_b``: the rigid transform that maps a point written in frame ``b``
to frame ``a`` (``p_a = R_a_b @ p_b + t_a_b``). ``R_a_b`` alone is its rotation. Quaternions
are Hamilton, scalar last ``[qx, qy, qz, qw]``, and ``q_a_b`` rotates ``b`` vectors into ``a``
(so an ``observer.csv`` quaternion is ``q_world_fcu``).

A downward-facing camera mounted without tilt has ``R_fcu_camera`` =
``[[0, -1, 0], [-1, 0, 0], [0, 0, -1]]``: image right is the FCU's -y (right side), image
down is the FCU's -x (backwards), the optical axis is the FCU's -z (down).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRAVITY = 9.81
GRAVITY_WORLD = np.array([0.0, 0.0, -GRAVITY])

#: How far from 1 a quaternion's norm may be (a logger's rounding is far inside) before it is
#: taken for an error (a zero or scaled one) rather than normalised: meta.toml and the pose logs.
QUATERNION_NORM_TOLERANCE = 0.1
R_FCU_CAMERA_DOWNWARD = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def quat_to_rotmat(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of Hamilton quaternions (..., 4) in scalar-last order."""
    q = np.asarray(q_xyzw, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Scalar-last Hamilton quaternion (..., 4) of rotation matrices (..., 3, 3), qw >= 0."""
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    Rf = R.reshape(-1, 3, 3)
    out = np.empty((Rf.shape[0], 4))
    for i, m in enumerate(Rf):
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
        elif m[1, 1] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
        q = np.array([x, y, z, w])
        out[i] = q if w >= 0 else -q
    return out.reshape(shape + (4,))


def quat_multiply(a_xyzw: np.ndarray, b_xyzw: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b, scalar-last."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a_xyzw, float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b_xyzw, float), -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def rotmat_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R_world_body = Rz(yaw) Ry(pitch) Rx(roll), angles in radians (ZYX Euler)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def roll_pitch_from_bz(b_z_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The paper's yaw-free decomposition of the body z-axis b_z (world frame).

    φ = asin(−b_y), θ = atan2(b_x, b_z)  (paper, Section III-E-2). Radians; works on (..., 3).
    """
    b = np.asarray(b_z_world, dtype=float)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    roll = np.arcsin(np.clip(-b[..., 1], -1.0, 1.0))
    pitch = np.arctan2(b[..., 0], b[..., 2])
    return roll, pitch


def bz_from_roll_pitch(roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Inverse of :func:`roll_pitch_from_bz`: the unit b_z with that roll and pitch."""
    roll = np.asarray(roll, float)
    pitch = np.asarray(pitch, float)
    by = -np.sin(roll)
    c = np.cos(roll)
    return np.stack([c * np.sin(pitch), by, c * np.cos(pitch)], axis=-1)


@dataclass(frozen=True)
class RigidTransform:
    """T_a_b: maps points from frame b to frame a."""

    R: np.ndarray
    t: np.ndarray

    def apply(self, p_b: np.ndarray) -> np.ndarray:
        return np.asarray(p_b, float) @ self.R.T + self.t

    def inverse(self) -> "RigidTransform":
        return RigidTransform(self.R.T, -self.R.T @ self.t)

    def compose(self, other: "RigidTransform") -> "RigidTransform":
        """self ∘ other: T_a_b.compose(T_b_c) = T_a_c."""
        return RigidTransform(self.R @ other.R, self.R @ other.t + self.t)

    @staticmethod
    def from_quat(t_xyz, q_xyzw) -> "RigidTransform":
        return RigidTransform(quat_to_rotmat(np.asarray(q_xyzw, float)), np.asarray(t_xyz, float))


def slerp_quat(t_query: np.ndarray, t_s: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """Spherical interpolation of a quaternion time series at ``t_query`` (clamped at the ends)."""
    t_query = np.atleast_1d(np.asarray(t_query, float))
    idx = np.clip(np.searchsorted(t_s, t_query) - 1, 0, len(t_s) - 2)
    t0, t1 = t_s[idx], t_s[idx + 1]
    u = np.clip((t_query - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0, 1.0)[:, None]
    q0, q1 = q_xyzw[idx], q_xyzw[idx + 1].copy()
    dot = np.sum(q0 * q1, axis=1)
    q1[dot < 0] *= -1
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))[:, None]
    small = theta[:, 0] < 1e-6
    s = np.sin(theta)
    w0 = np.where(small[:, None], 1 - u, np.sin((1 - u) * theta) / np.where(small[:, None], 1, s))
    w1 = np.where(small[:, None], u, np.sin(u * theta) / np.where(small[:, None], 1, s))
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)
