"""The observer: a near-hovering drone at a nearly fixed altitude, camera looking down.

Its motion is what a position-holding multirotor does in light wind: a slow horizontal and
vertical drift (a few sinusoids of periods 6–40 s, random phases), the tilt that drift needs
(roll ≈ −a_y/g, pitch ≈ a_x/g in the FCU frame: a multirotor accelerates by tilting), small
attitude oscillations of its own loops and gusts (periods 0.4–3 s), and a slow yaw wander.
The pose is analytic in time, so the renderer evaluates it at any instant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..frames import GRAVITY


@dataclass(frozen=True)
class ObserverMotionSpec:
    """Amplitudes of the observer's motion (before the noise level's scale)."""

    position: tuple[float, float, float] = (0.0, 0.0, 12.0)  # world ENU [m]
    yaw_rad: float = 0.0
    drift_xy_m: float = 0.35  # peak horizontal drift per axis
    drift_z_m: float = 0.08
    oscillation_deg: float = 0.4  # roll/pitch oscillation amplitude
    yaw_wander_deg: float = 2.0
    still: bool = False  # no motion at all (tests)


@dataclass
class ObserverMotion:
    spec: ObserverMotionSpec
    scale: float
    _drift: np.ndarray  # (3, k, 3): axis, component, (amplitude, angular frequency, phase)
    _osc: np.ndarray  # (2, k, 3)
    _yaw: np.ndarray  # (k, 3)

    @staticmethod
    def create(spec: ObserverMotionSpec, scale: float, rng: np.random.Generator) -> "ObserverMotion":
        def comps(n, amp, period_lo, period_hi):
            w = 2 * np.pi / rng.uniform(period_lo, period_hi, n)
            a = amp * rng.uniform(0.5, 1.0, n) / np.sqrt(n)
            ph = rng.uniform(0, 2 * np.pi, n)
            return np.stack([a, w, ph], axis=1)

        drift = np.stack([comps(3, spec.drift_xy_m, 8, 40), comps(3, spec.drift_xy_m, 8, 40),
                          comps(3, spec.drift_z_m, 6, 25)])
        osc_amp = np.deg2rad(spec.oscillation_deg)
        osc = np.stack([comps(4, osc_amp, 0.4, 3.0), comps(4, osc_amp, 0.4, 3.0)])
        yaw = comps(2, np.deg2rad(spec.yaw_wander_deg), 15, 60)
        s = 0.0 if spec.still else scale
        return ObserverMotion(spec, s, drift, osc, yaw)

    @staticmethod
    def _sum(c: np.ndarray, t: np.ndarray, deriv: int = 0) -> np.ndarray:
        a, w, ph = c[:, 0:1], c[:, 1:2], c[:, 2:3]
        arg = w * t[None, :] + ph
        if deriv == 0:
            return (a * np.sin(arg)).sum(0)
        if deriv == 1:
            return (a * w * np.cos(arg)).sum(0)
        return (-a * w * w * np.sin(arg)).sum(0)

    def pose(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """Position (N, 3) and R_world_fcu (N, 3, 3) at times ``t_s`` [s]."""
        t = np.atleast_1d(np.asarray(t_s, float))
        s = self.scale
        p = np.empty((len(t), 3))
        acc = np.empty((len(t), 3))
        for k in range(3):
            p[:, k] = self.spec.position[k] + s * self._sum(self._drift[k], t)
            acc[:, k] = s * self._sum(self._drift[k], t, 2)
        yaw = self.spec.yaw_rad + s * self._sum(self._yaw, t)
        cy, sy = np.cos(yaw), np.sin(yaw)
        ax_b = cy * acc[:, 0] + sy * acc[:, 1]
        ay_b = -sy * acc[:, 0] + cy * acc[:, 1]
        roll = -ay_b / GRAVITY + s * self._sum(self._osc[0], t)
        pitch = ax_b / GRAVITY + s * self._sum(self._osc[1], t)
        return p, _rpy_matrices(roll, pitch, yaw)


def _rpy_matrices(roll, pitch, yaw) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), vectorised (same convention as frames.rotmat_from_rpy)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    R = np.empty(np.shape(roll) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R
