"""From one :class:`EstimatorInput` to the numbers every back-end uses at that step.

The same conditioning runs for every back-end, so they see identical inputs:

* Motor speeds: an unknown Ω_i is held at its last known value; a motor never seen takes the
  mean Ω² of the known ones; with none ever known, hover (T = m g shared equally). Any
  substitution sets ``FLAG_RPM_INCOMPLETE``.
* Position: the frontend's covariance (times ``pos_cov_scale``) when it is finite and positive
  definite, else the fallback σ_lat, σ_depth = k Z² along the camera ray. The lateral and depth
  σ (σ_depth² = rayᵀ C ray, σ_lat² = (tr C − σ_depth²)/2) feed the paper's KF as
  R = diag(σ_lat², σ_lat², σ_depth²); the graph uses the full world covariance, i.e. the same
  σ rotated from the camera ray into the world.
* b_z: any finite measurement with ``bz_valid`` is used, normalised; R = σ_m² I₃ (paper).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from propsense.config import VehicleConfig
from propsense.frames import GRAVITY

from .models import paper_body_rates, thrust_accel, torque_angular_accel
from .params import FLAG_PREDICTED, FLAG_RPM_INCOMPLETE, EstimatorInput, NoiseParams


@dataclass
class StepData:
    t_s: float
    omega_sq: np.ndarray  # (n_motors,) substituted Ω² [rad²/s²]
    specific_thrust: float  # T/m [m/s²]
    paper_rates: np.ndarray  # (2,) ω_x, ω_y of the paper's model [rad/s]
    torque_accel: np.ndarray  # (2,) α_x, α_y [rad/s²]
    yaw: float
    pos_ok: bool
    z_pos: np.ndarray  # (3,)
    R_pos: np.ndarray  # (3, 3) world covariance
    sigma_lat: float
    sigma_depth: float
    bz_ok: bool
    z_bz: np.ndarray  # (3,) unit
    flag: int


class InputConditioner:
    """Turns a stream of :class:`EstimatorInput` into :class:`StepData` (carries RPM state)."""

    def __init__(self, vehicle: VehicleConfig, noise: NoiseParams):
        self.vehicle, self.noise = vehicle, noise
        n = len(vehicle.motors)
        self._last_omega_sq = np.full(n, np.nan)
        self._hover_omega_sq = vehicle.mass_kg * GRAVITY / (vehicle.thrust_coefficient * n)

    def condition_rpm(self, omega_rad_s) -> tuple[np.ndarray, bool]:
        n = len(self.vehicle.motors)
        om = np.asarray(omega_rad_s, float).ravel() if omega_rad_s is not None else np.full(n, np.nan)
        if om.shape != (n,):
            raise ValueError(f"omega_rad_s must have one value per motor ({n}), got shape {om.shape}")
        sq = om * om
        known = np.isfinite(sq)
        self._last_omega_sq[known] = sq[known]
        incomplete = not known.all()
        if incomplete:
            sq = np.where(known, sq, self._last_omega_sq)
            missing = ~np.isfinite(sq)
            if missing.any():
                sq[missing] = np.mean(sq[~missing]) if (~missing).any() else self._hover_omega_sq
        return sq, incomplete

    def position(self, m) -> tuple[bool, np.ndarray, np.ndarray, float, float]:
        bad = (False, np.full(3, np.nan), np.eye(3), np.nan, np.nan)
        if m is None or not bool(m["pos_valid"]):
            return bad
        z = np.array([m["px"], m["py"], m["pz"]], float)
        if not np.all(np.isfinite(z)):
            return bad
        ray = np.array([m["ray_x"], m["ray_y"], m["ray_z"]], float)
        ray_norm = np.linalg.norm(ray) if np.all(np.isfinite(ray)) else 0.0
        ray = ray / ray_norm if ray_norm > 1e-9 else np.array([0.0, 0.0, -1.0])
        C = np.empty((3, 3))
        idx = {"x": 0, "y": 1, "z": 2}
        for c in ("xx", "xy", "xz", "yy", "yz", "zz"):
            C[idx[c[0]], idx[c[1]]] = C[idx[c[1]], idx[c[0]]] = m[f"cov_p_{c}"]
        C = C * self.noise.pos_cov_scale
        if not (np.all(np.isfinite(C)) and np.all(np.linalg.eigvalsh(C) > 1e-12)):
            depth = float(m["depth_m"])
            if not (np.isfinite(depth) and depth > 0):
                return bad
            s_lat, s_depth = self.noise.sigma_lat_m, self.noise.sigma_depth_per_m2 * depth**2
            C = s_lat**2 * np.eye(3) + (s_depth**2 - s_lat**2) * np.outer(ray, ray)
        s_depth2 = float(ray @ C @ ray)
        s_lat2 = max(0.5 * (np.trace(C) - s_depth2), 1e-12)
        return True, z, C, float(np.sqrt(s_lat2)), float(np.sqrt(max(s_depth2, 1e-12)))

    @staticmethod
    def bz(m) -> tuple[bool, np.ndarray]:
        if m is None or not bool(m["bz_valid"]):
            return False, np.full(3, np.nan)
        z = np.array([m["bz_x"], m["bz_y"], m["bz_z"]], float)
        nz = np.linalg.norm(z) if np.all(np.isfinite(z)) else 0.0
        if not nz > 1e-6:
            return False, np.full(3, np.nan)
        return True, z / nz

    def __call__(self, inp: EstimatorInput) -> StepData:
        if not np.isfinite(inp.t_s):
            raise ValueError(f"EstimatorInput.t_s must be finite, got {inp.t_s}")
        sq, incomplete = self.condition_rpm(inp.omega_rad_s)
        pos_ok, z, R, s_lat, s_depth = self.position(inp.measurement)
        bz_ok, zb = self.bz(inp.measurement)
        yaw = float(inp.yaw_rad) if np.isfinite(inp.yaw_rad) else 0.0
        flag = (0 if (pos_ok and bz_ok) else FLAG_PREDICTED) | (FLAG_RPM_INCOMPLETE if incomplete else 0)
        n = self.noise
        return StepData(
            t_s=float(inp.t_s),
            omega_sq=sq,
            specific_thrust=float(thrust_accel(sq, self.vehicle)),
            paper_rates=paper_body_rates(sq, self.vehicle),
            torque_accel=torque_angular_accel(sq, self.vehicle, n.inertia_xx_kg_m2, n.inertia_yy_kg_m2),
            yaw=yaw,
            pos_ok=pos_ok,
            z_pos=z,
            R_pos=R,
            sigma_lat=s_lat,
            sigma_depth=s_depth,
            bz_ok=bz_ok,
            z_bz=zb,
            flag=flag,
        )
