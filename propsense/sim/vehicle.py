"""The simulated target: an X500-class quadrotor (parameters, geometry, mixer).

Numbers and where they come from
--------------------------------
- mass 2.0 kg, inertia diag(0.0217, 0.0217, 0.040) kg m²: the PX4 X500 airframe model.
- hub-to-hub diagonal 0.5 m (hubs at (±0.177, ±0.177) m), 10-inch 2-blade propellers
  (radius 0.127 m).
- ``thrust_coefficient`` c_f is chosen so that hover, m·g = c_f·ΣΩ², falls at about
  4850 RPM (blade-passage 162 Hz for 2 blades), inside the paper's validation range
  143–197 Hz (about 4300–5900 RPM): c_f = m g / (4 Ω_h²).
- ``torque_coefficient`` c_τ = 0.014 m · c_f (torque-to-thrust ratio of a 10x4.5 propeller).
- first-order motor lag τ_m = 35 ms, linear drag 0.25 N/(m/s), rotational damping
  k_ω = 0.004 N m s/rad. The centre of mass sits at the geometric centre by default
  (``com_offset_m``): any offset needs a trim differential in hover, which the paper's
  ω = k (Σ_right Ω² − Σ_left Ω²) would read as a large constant body rate.

Motor numbering follows PX4's quad-X: 1 front-right CCW, 2 rear-left CCW, 3 front-left CW,
4 rear-right CW (spin seen from above, +z body). Body frame FLU.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config import Motor, VehicleConfig
from ..frames import GRAVITY

ARM_XY = 0.5 / (2.0 * np.sqrt(2.0))  # 0.1768 m: half the 0.5 m diagonal, per axis


@dataclass(frozen=True)
class BodyGeometry:
    """What the camera sees of the target, in the body frame (FLU, metres).

    Layers from the top: the battery/top box at ``top_z``, the rotor plane at ``rotor_z`` (the
    blades, the motor bells of radius ``motor_radius``), the arms and the centre plate at z = 0.
    Log intensities are relative to the mean log intensity of the ground.
    """

    top_half_x: float = 0.075
    top_half_y: float = 0.045
    top_z: float = 0.075
    plate_half: float = 0.075
    arm_half_width: float = 0.013
    rotor_z: float = 0.045
    motor_radius: float = 0.022
    blade_chord_root: float = 0.026  # [m] at rho = blade_root
    blade_chord_tip: float = 0.014  # [m] at the tip
    blade_root: float = 0.025
    log_top: float = 0.35  # a light battery strap/label
    log_plate: float = -0.55
    log_arm: float = -0.75
    log_motor: float = -0.15  # anodised bells catch light
    log_blade: float = -0.6  # black plastic blades over grass: darker, but glossy; 0–3 events per edge


@dataclass(frozen=True)
class QuadrotorParams:
    mass_kg: float = 2.0
    inertia: tuple[float, float, float] = (0.0217, 0.0217, 0.040)
    thrust_coefficient: float = 1.9e-5
    torque_ratio_m: float = 0.014
    motor_tau_s: float = 0.035
    omega_min: float = 150.0  # [rad/s] idle
    omega_max: float = 1000.0  # [rad/s] full throttle
    drag_linear: float = 0.25  # [N/(m/s)]
    drag_rotational: float = 0.004  # [N m/(rad/s)]
    com_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    propeller_radius_m: float = 0.127
    blades: int = 2
    motor_positions: tuple[tuple[float, float, float], ...] = (
        (ARM_XY, -ARM_XY, 0.0),
        (-ARM_XY, ARM_XY, 0.0),
        (ARM_XY, ARM_XY, 0.0),
        (-ARM_XY, -ARM_XY, 0.0),
    )
    motor_spins: tuple[int, ...] = (1, 1, -1, -1)  # +1 ccw seen from above
    geometry: BodyGeometry = field(default_factory=BodyGeometry)

    @property
    def torque_coefficient(self) -> float:
        return self.torque_ratio_m * self.thrust_coefficient

    @property
    def hover_omega(self) -> float:
        """Ω_h with m g = c_f · 4 Ω_h² [rad/s]."""
        return float(np.sqrt(self.mass_kg * GRAVITY / (4.0 * self.thrust_coefficient)))

    def positions_from_com(self) -> np.ndarray:
        """Motor positions relative to the centre of mass (the torque arms), (4, 3)."""
        return np.asarray(self.motor_positions) - np.asarray(self.com_offset_m)

    def allocation_matrix(self) -> np.ndarray:
        """A with [T, τx, τy, τz] = A · [Ω_1², …, Ω_4²] (body frame, about the centre of mass).

        τ = Σ r_i × (0, 0, c_f Ω_i²) + (0, 0, −s_i c_τ Ω_i²): the reaction torque opposes the
        propeller's spin s_i.
        """
        r = self.positions_from_com()
        cf, ct = self.thrust_coefficient, self.torque_coefficient
        s = np.asarray(self.motor_spins, float)
        return np.array([cf * np.ones(4), cf * r[:, 1], -cf * r[:, 0], -ct * s])


def x500() -> QuadrotorParams:
    return QuadrotorParams()


def x500_with_payload() -> QuadrotorParams:
    """The X500 carrying a tall stack on its top plate (battery, companion computer, GPS).

    The body box grows to 18 x 12 cm and 16 cm high, 11.5 cm above the rotor plane: seen
    obliquely it hides the inner part of the disks behind it. Mass and inertia unchanged
    (the dynamics do not depend on what the stack looks like).
    """
    from dataclasses import replace

    return QuadrotorParams(geometry=replace(BodyGeometry(), top_half_x=0.09, top_half_y=0.06, top_z=0.16))


def vehicle_config(params: QuadrotorParams, k_roll: float, k_pitch: float) -> VehicleConfig:
    """The ``[vehicle]`` table of meta.toml for these parameters (motor ids 1..4).

    A motor's ``position_m`` is its hub as drawn: in the rotor plane, ``geometry.rotor_z`` above
    the body origin (the dynamics' torque arms ignore z: thrust is along body z)."""
    rotor_z = float(params.geometry.rotor_z)
    motors = tuple(
        Motor(id=i + 1, position_m=(float(pos[0]), float(pos[1]), rotor_z), spin="ccw" if s > 0 else "cw")
        for i, (pos, s) in enumerate(zip(params.motor_positions, params.motor_spins))
    )
    p = np.asarray(params.motor_positions)
    diag = float(np.linalg.norm(p[0, :2] - p[1, :2]))
    return VehicleConfig(
        mass_kg=params.mass_kg,
        thrust_coefficient=params.thrust_coefficient,
        torque_coefficient=params.torque_coefficient,
        k_roll=float(k_roll),
        k_pitch=float(k_pitch),
        hub_diagonal_m=round(diag, 6),
        propeller_radius_m=params.propeller_radius_m,
        blades=params.blades,
        motors=motors,
        linear_drag_n_s_m=float(params.drag_linear),
    )
