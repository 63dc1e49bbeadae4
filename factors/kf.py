"""The paper's baseline: two coupled linear Kalman filters (Section III-E), exactly.

Position KF on x = [p, v] (6 states):
    a = (T/m) b̂_z + g,   F = [[I, I Δt], [0, I]],   u = [½ a Δt², a Δt]
    x ← F x + u,         P ← F P Fᵀ + Q Δt,          Q = diag(q_p I₃, q_v I₃)
    update with H = [I 0], R = diag(σ_lat², σ_lat², σ_depth²).
Orientation KF on b̂_z (3 states):
    ω_b = [k_roll (Σ_right Ω² − Σ_left Ω²), k_pitch (Σ_front Ω² − Σ_rear Ω²), 0]
    b̂ ← normalise(b̂ + (R(b̂) ω_b × b̂) Δt),   P ← P + Q_ori Δt
    update with H = I, R = σ_m² I (the ellipse normal).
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


def position_transition(dt: float, accel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The paper's F (6×6) and u (6,) for a step Δt with world acceleration a."""
    F = np.eye(6)
    F[0:3, 3:6] = np.eye(3) * dt
    u = np.concatenate([0.5 * accel * dt * dt, accel * dt])
    return F, u


def process_noise_pv(noise: NoiseParams, dt: float) -> np.ndarray:
    """Q Δt with Q = diag(q_p I₃, q_v I₃)."""
    return np.diag(np.r_[np.full(3, noise.q_pos), np.full(3, noise.q_vel)]) * dt


def kalman_update(x: np.ndarray, P: np.ndarray, z: np.ndarray, H: np.ndarray, R: np.ndarray):
    """Standard update: K = P Hᵀ (H P Hᵀ + R)⁻¹, x ← x + K (z − H x), P ← (I − K H) P (Joseph form)."""
    S = H @ P @ H.T + R
    K = np.linalg.solve(S, H @ P).T
    x = x + K @ (z - H @ x)
    IKH = np.eye(len(x)) - K @ H
    P = IKH @ P @ IKH.T + K @ R @ K.T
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
    row = np.zeros((), ESTIMATE_DTYPE)
    roll, pitch, J = roll_pitch_and_jacobian(np.asarray(b, float))
    cov_rp = J @ P_b @ J.T
    row["t_s"] = t_s
    for i, c in enumerate("xyz"):
        row[f"p{c}"], row[f"v{c}"] = p[i], v[i]
        row[f"p{c}_sigma"] = np.sqrt(max(P_pv[i, i], 0.0))
        row[f"v{c}_sigma"] = np.sqrt(max(P_pv[3 + i, 3 + i], 0.0))
    row["roll_deg"], row["pitch_deg"] = np.degrees(roll), np.degrees(pitch)
    row["roll_deg_sigma"] = np.degrees(np.sqrt(max(cov_rp[0, 0], 0.0)))
    row["pitch_deg_sigma"] = np.degrees(np.sqrt(max(cov_rp[1, 1], 0.0)))
    row["flag"] = flag
    return row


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

    def _initialise(self, s: StepData) -> None:
        """The prior shared with the graph back-ends (:func:`initial_prior`)."""
        x0, P0 = initial_prior(s, self.noise, rate_states=False)
        self.x, self.P = x0[0:6], P0[0:6, 0:6]
        self.b, self.Pb = x0[6:9], P0[6:9, 6:9]

    def predict(self, s: StepData, dt: float) -> None:
        n = self.noise
        accel = s.specific_thrust * self.b + gravity()
        F, u = position_transition(dt, accel)
        self.x = F @ self.x + u
        self.P = F @ self.P @ F.T + process_noise_pv(n, dt)
        self.b = paper_orientation_predict(self.b, s.paper_rates, dt, s.yaw)
        self.Pb = self.Pb + np.eye(3) * n.q_bz * dt

    def update(self, s: StepData) -> None:
        if s.bz_ok:
            self.b, self.Pb = kalman_update(self.b, self.Pb, s.z_bz, np.eye(3), np.eye(3) * self.noise.sigma_bz**2)
        if s.pos_ok:
            H = np.hstack([np.eye(3), np.zeros((3, 3))])
            R = np.diag([s.sigma_lat**2, s.sigma_lat**2, s.sigma_depth**2])
            self.x, self.P = kalman_update(self.x, self.P, s.z_pos, H, R)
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
