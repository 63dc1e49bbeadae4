"""The physics the estimators share, as pure functions (paper, Section III-E).

Symbols follow the paper: Ω_i motor speed [rad/s], T = c_f ΣΩ_i² total thrust, m mass,
b_z the body z-axis in the world frame, g = [0, 0, −9.81] m/s².

* Thrust acceleration (paper eq. a = (T/m) b̂_z + g).
* The paper's rate model: ω_x = k_roll (Σ_right Ω² − Σ_left Ω²), ω_y = k_pitch (Σ_front Ω² − Σ_rear Ω²).
* The torque model (beyond the paper): τ_x = c_f Σ y_i Ω_i², τ_y = −c_f Σ x_i Ω_i² (hub at
  (x_i, y_i) in FLU body, thrust along +z), ω̇ = τ/J − β ω (paper eq. quad_dynamics2 adds −β ω).
* b_z kinematics ḃ_z = ω_w × b_z with ω_w the body rate rotated into the world by the
  yaw-free attitude R(b_z) = R_z(ψ) R_y(θ) R_x(φ) (φ, θ from the paper's decomposition, ψ the
  assumed heading). Since R e_z ∝ b_z, ω_w × b_z = ‖b_z‖ R (ω_b × e_z): only ω_x, ω_y act.

All functions broadcast over a leading batch axis where it makes sense, so the smoothers
linearise every step of a log in one call.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from propsense.config import VehicleConfig
from propsense.frames import GRAVITY_WORLD

E_Z = np.array([0.0, 0.0, 1.0])


# --------------------------------------------------------------------------- vehicle constants


def motor_arms(vehicle: VehicleConfig) -> tuple[np.ndarray, np.ndarray]:
    """Hub positions x_i, y_i [m] (body FLU), in ``vehicle.motors`` order."""
    pos = np.array([m.position_m for m in vehicle.motors], float)
    return pos[:, 0], pos[:, 1]


def side_signs(vehicle: VehicleConfig) -> tuple[np.ndarray, np.ndarray]:
    """(+1 right, −1 left, 0 on the axis) and (+1 front, −1 rear) per motor, motors order."""
    x, y = motor_arms(vehicle)
    return -np.sign(y), np.sign(x)


def thrust_accel(omega_sq: np.ndarray, vehicle: VehicleConfig) -> np.ndarray:
    """Specific thrust T/m = c_f ΣΩ_i² / m [m/s²] of (..., n_motors) squared speeds."""
    return vehicle.thrust_coefficient * np.sum(omega_sq, axis=-1) / vehicle.mass_kg


def paper_body_rates(omega_sq: np.ndarray, vehicle: VehicleConfig) -> np.ndarray:
    """The paper's body rates [ω_x, ω_y] [rad/s] from the RPM differential (..., 2)."""
    right, front = side_signs(vehicle)
    wx = vehicle.k_roll * np.sum(omega_sq * right, axis=-1)
    wy = vehicle.k_pitch * np.sum(omega_sq * front, axis=-1)
    return np.stack([wx, wy], axis=-1)


def torque_angular_accel(omega_sq: np.ndarray, vehicle: VehicleConfig, jxx: float, jyy: float) -> np.ndarray:
    """Angular acceleration [α_x, α_y] = τ/J [rad/s²] from the differential thrust (..., 2)."""
    x, y = motor_arms(vehicle)
    cf = vehicle.thrust_coefficient
    ax = cf * np.sum(omega_sq * y, axis=-1) / jxx
    ay = -cf * np.sum(omega_sq * x, axis=-1) / jyy
    return np.stack([ax, ay], axis=-1)


# --------------------------------------------------------------------------- b_z kinematics


def rot_z(yaw: np.ndarray) -> np.ndarray:
    """R_z(ψ) (..., 3, 3)."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros(np.shape(yaw) + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def yaw_free_attitude(b: np.ndarray, yaw: float = 0.0) -> np.ndarray:
    """R = R_z(ψ) R_y(θ) R_x(φ) with φ, θ of R_z(−ψ) b by the paper's decomposition (3, 3)."""
    Rz = rot_z(yaw)
    bp = Rz.T @ b
    bp = bp / np.linalg.norm(bp)
    roll = np.arcsin(np.clip(-bp[1], -1, 1))
    pitch = np.arctan2(bp[0], bp[2])
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


def paper_orientation_predict(b: np.ndarray, w_body: np.ndarray, dt: float, yaw: float = 0.0) -> np.ndarray:
    """Paper eq. ori_predict: b⁺ = normalise(b + (ω_w × b) Δt), ω_w = R(b) [ω_x, ω_y, 0].

    R(b)'s first two columns are written out from b' = R_z(−ψ) b without trigonometry:
    R e_x = R_z [cos θ, 0, −sin θ], R e_y = R_z [sin θ sin φ, cos φ, cos θ sin φ] with
    cos θ = b'_z/n, sin θ = b'_x/n, sin φ = −b'_y/r, cos φ = n/r (:func:`yaw_free_attitude`).
    """
    return np.array(orientation_predict_scalar(float(b[0]), float(b[1]), float(b[2]), float(w_body[0]),
                                               float(w_body[1]), float(dt), float(yaw)))


@numba.njit(cache=True)
def orientation_predict_scalar(b0, b1, b2, wx, wy, dt, yaw):
    """:func:`paper_orientation_predict` on scalars, compiled (the one implementation: the KF's
    compiled step calls it too); returns the three components of b⁺."""
    c, s = math.cos(yaw), math.sin(yaw)
    x, y, z = c * b0 + s * b1, -s * b0 + c * b1, b2
    n = math.sqrt(max(x * x + z * z, 1e-24))
    r = math.sqrt(n * n + y * y)
    ct, st, sp, cp = z / n, x / n, -y / r, n / r
    # ω in the yaw-free frame, then rotated by R_z(ψ)
    o0 = wx * ct + wy * st * sp
    o1 = wy * cp
    o2 = -wx * st + wy * ct * sp
    w0, w1, w2 = c * o0 - s * o1, s * o0 + c * o1, o2
    n0 = b0 + (w1 * b2 - w2 * b1) * dt
    n1 = b1 + (w2 * b0 - w0 * b2) * dt
    n2 = b2 + (w0 * b1 - w1 * b0) * dt
    inv = 1.0 / math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    return n0 * inv, n1 * inv, n2 * inv


def bz_rate(b: np.ndarray, w: np.ndarray, yaw) -> np.ndarray:
    """ḃ_z = ω_w × b_z for (N, 3) b, (N, 2) body rates [ω_x, ω_y], (N,) or scalar yaw.

    In the yaw-free frame (b' = R_z(−ψ) b, n = √(b'_x² + b'_z²), r = ‖b'‖):
    ḃ' = ω_y (r/n) [b'_z, 0, −b'_x] + ω_x [b'_x b'_y / n, −n, b'_z b'_y / n], then ḃ = R_z(ψ) ḃ'.
    """
    return bz_rate_and_jacobians(b, w, yaw, jacobians=False)[0]


def bz_rate_and_jacobians(b: np.ndarray, w: np.ndarray, yaw, jacobians: bool = True):
    """ḃ_z (N, 3) and its analytic Jacobians ∂ḃ/∂b (N, 3, 3), ∂ḃ/∂ω (N, 3, 2) (None unless ``jacobians``)."""
    b = np.atleast_2d(np.asarray(b, float))
    w = np.atleast_2d(np.asarray(w, float))
    N = len(b)
    yaw = np.broadcast_to(np.asarray(yaw, float), (N,))
    rotate = bool(np.any(yaw != 0.0))
    if rotate:
        Rz = rot_z(yaw)
        bp = np.einsum("nji,nj->ni", Rz, b)
    else:
        bp = b
    bx, by, bz = bp[:, 0], bp[:, 1], bp[:, 2]
    n2 = np.maximum(bx * bx + bz * bz, 1e-12)
    n = np.sqrt(n2)
    r = np.sqrt(n2 + by * by)
    wx, wy = w[:, 0], w[:, 1]
    u = np.zeros((N, 3))
    u[:, 0], u[:, 2] = bz, -bx
    A = (r / n)[:, None] * u  # ∂ḃ'/∂ω_y
    C = np.empty((N, 3))  # ∂ḃ'/∂ω_x
    C[:, 0], C[:, 1], C[:, 2] = bx * by / n, -n, bz * by / n
    rate_p = wy[:, None] * A + wx[:, None] * C
    if not jacobians:
        return (np.einsum("nij,nj->ni", Rz, rate_p) if rotate else rate_p), None, None

    dn = np.zeros((N, 3))  # ∂n/∂b'
    dn[:, 0], dn[:, 2] = bx / n, bz / n
    d_r_over_n = bp / (r * n)[:, None] - (r / n2)[:, None] * dn
    du = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    dA = u[:, :, None] * d_r_over_n[:, None, :] + (r / n)[:, None, None] * du[None]
    n3 = n2 * n
    dC = np.empty((N, 3, 3))
    dC[:, 0, 0] = by / n - bx * bx * by / n3
    dC[:, 0, 1] = bx / n
    dC[:, 0, 2] = -bx * by * bz / n3
    dC[:, 1, :] = -dn
    dC[:, 2, 0] = -bz * by * bx / n3
    dC[:, 2, 1] = bz / n
    dC[:, 2, 2] = by / n - bz * bz * by / n3
    J_bp = wy[:, None, None] * dA + wx[:, None, None] * dC

    J_wp = np.empty((N, 3, 2))
    J_wp[:, :, 0], J_wp[:, :, 1] = C, A
    if not rotate:
        return rate_p, J_bp, J_wp
    rate = np.einsum("nij,nj->ni", Rz, rate_p)
    J_b = Rz @ J_bp @ np.transpose(Rz, (0, 2, 1))
    J_w = Rz @ J_wp
    return rate, J_b, J_w


# --------------------------------------------------------------------------- outputs


def roll_pitch_and_jacobian(b: np.ndarray) -> tuple[float, float, np.ndarray]:
    """φ = asin(−b_y/‖b‖), θ = atan2(b_x, b_z) [rad] and ∂(φ, θ)/∂b (2, 3) for one b."""
    roll, pitch, j00, j01, j02, j10, j11, j12 = roll_pitch_jacobian_scalar(float(b[0]), float(b[1]), float(b[2]))
    return roll, pitch, np.array([[j00, j01, j02], [j10, j11, j12]])


@numba.njit(cache=True)
def roll_pitch_jacobian_scalar(bx, by, bz):
    """:func:`roll_pitch_and_jacobian` on scalars, compiled (the one implementation: the compiled
    estimate rows call it too); returns φ, θ and ∂(φ, θ)/∂b row by row."""
    n2 = max(bx * bx + bz * bz, 1e-24)
    n = math.sqrt(n2)
    r2 = n2 + by * by
    roll = math.asin(min(max(-by / math.sqrt(r2), -1.0), 1.0))
    pitch = math.atan2(bx, bz)
    k = by / r2
    return roll, pitch, k * bx / n, (k * by - 1.0) / n, k * bz / n, bz / n2, 0.0, -bx / n2


def gravity() -> np.ndarray:
    return GRAVITY_WORLD.copy()
