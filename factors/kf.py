"""The paper's baseline: two coupled linear Kalman filters (Section III-E), exactly.

Position KF on x = [p, v] (6 states):
    a = (T/m) b̂_z + g,   F = [[I, I Δt], [0, I]],   u = [½ a Δt², a Δt]
    x ← F x + u,         P ← F P Fᵀ + Q Δt,          Q = diag(q_p I₃, q_v I₃)
    (plus, beyond the paper, P_vv += (T/m)² P_b τ Δt: the thrust direction is the uncertain
    estimate b̂_z, whose error persists for about τ = ``thrust_dir_corr_s``; 0 is the paper's)
    update with H = [I 0], R = diag(σ_lat², σ_lat², σ_depth²).
Orientation KF on b̂_z (3 states):
    ω_b = [k_roll (Σ_right Ω² − Σ_left Ω²), k_pitch (Σ_front Ω² − Σ_rear Ω²), 0]
    b̂ ← normalise(b̂ + (R(b̂) ω_b × b̂) Δt),   P ← P + Q_ori Δt
    update with H = I, R = σ_m² I (the ellipse normal; σ_m per measurement, see inputs).
Coupling: the thrust direction of the position prediction over (t_{k−1}, t_k] is the
orientation estimate at t_{k−1}; thrust and rates come from the RPM given at t_k (the newest
known online). b̂_z starts at hover [0, 0, 1].
"""

from __future__ import annotations

import numpy as np

from propsense.config import VehicleConfig
from propsense.records import ESTIMATE_DTYPE

from .inputs import StepData
from .models import E_Z, gravity, paper_orientation_predict, roll_pitch_and_jacobian
from .params import FLAG_UNOBSERVED, NoiseParams


_G = gravity()
_I3 = np.eye(3)
_POS = slice(0, 3)
_ALL3 = slice(0, 3)


def position_transition(dt: float, accel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The paper's F (6×6) and u (6,) for a step Δt with world acceleration a."""
    F = np.eye(6)
    F[0:3, 3:6] = np.eye(3) * dt
    u = np.concatenate([0.5 * accel * dt * dt, accel * dt])
    return F, u


def inv3_sym(S: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive-definite 3×3 by the adjugate.

    Closed form rather than LAPACK: a 3×3 solve through a multi-threaded BLAS on a busy
    machine costs hundreds of µs in thread hand-off; this costs a few.
    """
    a, b, c = S[0, 0], S[0, 1], S[0, 2]
    d, e, f = S[1, 1], S[1, 2], S[2, 2]
    A = d * f - e * e
    B = c * e - b * f
    C = b * e - c * d
    det = a * A + b * B + c * C
    inv = np.array([[A, B, C], [B, a * f - c * c, b * c - a * e], [C, b * c - a * e, a * d - b * b]])
    return inv / det


def kalman_update_block(x: np.ndarray, P: np.ndarray, z: np.ndarray, sl: slice, R: np.ndarray):
    """Standard update with H selecting the 3 states ``sl`` (H = [I 0] or I):
    K = P Hᵀ (H P Hᵀ + R)⁻¹, x ← x + K (z − H x), P ← P − K S Kᵀ."""
    PHt = P[:, sl]
    S = PHt[sl, :] + R
    K = PHt @ inv3_sym(S)
    x = x + K @ (z - x[sl])
    P = P - K @ S @ K.T
    return x, 0.5 * (P + P.T)


def initial_prior(s: StepData, noise: NoiseParams, rate_states: bool) -> tuple[np.ndarray, np.ndarray]:
    """First-state prior [p, v, b_z, (ω_x, ω_y)] and its diagonal covariance.

    p at the first position measurement when there is one (else the origin), with the wide
    ``init_sigma_pos_m`` so the first measurement decides it; v at rest; b_z at hover
    [0, 0, 1] (paper); body rates and torque bias (torque model only) at zero.
    """
    p0 = s.z_pos if s.pos_ok else np.zeros(3)
    nr = 2 if rate_states else 0
    x = np.r_[p0, np.zeros(3), E_Z, np.zeros(2 * nr)]
    sig = np.r_[np.full(3, noise.init_sigma_pos_m), np.full(3, noise.init_sigma_vel), np.full(3, noise.init_sigma_bz),
                np.full(nr, noise.init_sigma_rate), np.full(nr, noise.init_sigma_torque_bias)]
    return x, np.diag(sig**2)


def estimate_row(t_s: float, p, v, b, P_pv: np.ndarray, P_b: np.ndarray, flag: int) -> np.ndarray:
    """One ESTIMATE_DTYPE row; roll/pitch σ by first-order propagation of the b_z covariance."""
    roll, pitch, J = roll_pitch_and_jacobian(np.asarray(b, float))
    var_roll = float(J[0] @ P_b @ J[0])
    var_pitch = float(J[1] @ P_b @ J[1])
    sig = np.sqrt(np.maximum(np.diagonal(P_pv)[:6], 0.0))
    deg = 180.0 / np.pi
    values = (float(t_s), *map(float, p), *map(float, v), roll * deg, pitch * deg, *map(float, sig),
              np.sqrt(max(var_roll, 0.0)) * deg, np.sqrt(max(var_pitch, 0.0)) * deg, int(flag))
    return np.array(values, ESTIMATE_DTYPE)


class PaperKF:
    """The coupled position and orientation KFs; one :meth:`step` per chunk."""

    def __init__(self, vehicle: VehicleConfig, noise: NoiseParams):
        self.vehicle, self.noise = vehicle, noise
        self.t: float | None = None
        self.x = np.zeros(6)
        self.P = np.eye(6)
        self.b = E_Z.copy()  # hover default before the first orientation
        self.Pb = np.eye(3)
        self.position_seen = False
        self._q_pv = np.r_[np.full(3, noise.q_pos), np.full(3, noise.q_vel)]

    def _initialise(self, s: StepData) -> None:
        """The prior shared with the graph back-ends (:func:`initial_prior`)."""
        x0, P0 = initial_prior(s, self.noise, rate_states=False)
        self.x, self.P = x0[0:6], P0[0:6, 0:6]
        self.b, self.Pb = x0[6:9], P0[6:9, 6:9]

    def predict(self, s: StepData, dt: float) -> None:
        n = self.noise
        accel = s.specific_thrust * self.b + _G
        F, u = position_transition(dt, accel)
        self.x = F @ self.x + u
        self.P = F @ self.P @ F.T + np.diag(self._q_pv * dt)
        if n.thrust_dir_corr_s > 0:
            # The thrust direction is the estimate b̂_z, uncertain by P_b; its error persists
            # for ~τ, so it drives v as a random walk of density (T/m)² P_b τ.
            self.P[3:6, 3:6] += (s.specific_thrust**2 * n.thrust_dir_corr_s * dt) * self.Pb
        self.b = paper_orientation_predict(self.b, s.paper_rates, dt, s.yaw)
        self.Pb = self.Pb + _I3 * (n.q_bz * dt)

    def update(self, s: StepData) -> None:
        if s.bz_ok:
            self.b, self.Pb = kalman_update_block(self.b, self.Pb, s.z_bz, _ALL3, _I3 * s.sigma_bz**2)
        if s.pos_ok:
            R = np.diag([s.sigma_lat**2, s.sigma_lat**2, s.sigma_depth**2])
            self.x, self.P = kalman_update_block(self.x, self.P, s.z_pos, _POS, R)
            self.position_seen = True

    def step(self, s: StepData) -> np.ndarray:
        """Predict to ``s.t_s`` (nothing on the first step) then update; returns the estimate row."""
        if self.t is None:
            self._initialise(s)
        else:
            dt = s.t_s - self.t
            if dt < 0:
                raise ValueError(f"inputs must be in time order: {s.t_s} after {self.t}")
            self.predict(s, dt)
        self.t = s.t_s
        self.update(s)
        flag = s.flag | (0 if self.position_seen else FLAG_UNOBSERVED)
        return estimate_row(s.t_s, self.x[0:3], self.x[3:6], self.b, self.P, self.Pb, flag)
