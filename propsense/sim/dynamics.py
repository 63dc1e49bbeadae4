"""Rigid-body quadrotor flown by a cascaded controller, integrated at 1 kHz (RK4).

Model (body FLU, world ENU; the paper's Eq. 3–6 are the kinematic part):

    ṗ = v
    m v̇ = R(q) [0, 0, T] + m g − k_d (v − v_wind)            T = c_f Σ Ω_i²
    q̇ = ½ q ⊗ [ω, 0]
    I ω̇ = τ_rotors + τ_dist − k_ω ω − ω × I ω                 τ_rotors = A[1:] · Ω²
    Ω̇_i = (Ω_cmd,i − Ω_i) / τ_m                                (first-order motor lag)

Controller (each step, from the true state): position PID → desired thrust vector →
desired attitude with the reference yaw (geometric, Lee et al.) → body-rate P → torques →
mixer A⁻¹ → Ω_cmd clipped to [Ω_min, Ω_max]. The RPMs are therefore what the motion needs,
with the lag and the transients of the loops.

Each rotor's spin phase u_i = ∫ Ω_i dt is integrated with Ω linear over each step (the
trapezoid rule), the same interpolation the event renderer uses, so blade edges rendered
from u carry the true rotation rate at every instant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from ..frames import GRAVITY
from .vehicle import QuadrotorParams

PHYSICS_DT_S = 1e-3


@dataclass(frozen=True)
class ControllerGains:
    kp_pos: float = 3.2
    kd_pos: float = 3.4
    ki_pos: float = 0.5
    k_att_xy: float = 7.0
    k_att_z: float = 2.0
    k_rate_xy: float = 16.0
    k_rate_z: float = 4.0
    max_tilt_rad: float = 0.6
    max_accel_xy: float = 9.0


@dataclass
class Reference:
    """The scripted manoeuvre on the physics grid: position, its derivatives, yaw."""

    p: np.ndarray  # (N, 3)
    v: np.ndarray
    a: np.ndarray
    yaw: np.ndarray  # (N,)
    yaw_rate: np.ndarray


@dataclass
class FlightTrajectory:
    """The target's true state on the physics grid ``t_s`` (uniform, step ``dt_s``)."""

    t_s: np.ndarray
    p: np.ndarray  # (N, 3) world
    v: np.ndarray  # (N, 3) world
    q_xyzw: np.ndarray  # (N, 4) q_world_body
    w_body: np.ndarray  # (N, 3)
    omega: np.ndarray  # (N, 4) motor speeds [rad/s]
    phase: np.ndarray  # (N, 4) spin phase u_i = ∫Ω_i dt [rad]
    dt_s: float

    @property
    def rpm(self) -> np.ndarray:
        return self.omega * (60.0 / (2.0 * np.pi))


@numba.njit(cache=True)
def _quat_to_R(q):
    x, y, z, w = q[0], q[1], q[2], q[3]
    R = np.empty((3, 3))
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - z * w)
    R[0, 2] = 2 * (x * z + y * w)
    R[1, 0] = 2 * (x * y + z * w)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - x * w)
    R[2, 0] = 2 * (x * z - y * w)
    R[2, 1] = 2 * (y * z + x * w)
    R[2, 2] = 1 - 2 * (x * x + y * y)
    return R


@numba.njit(cache=True)
def _derivative(s, omega_cmd, wind, tau_dist, mass, inertia, alloc, drag, drag_rot, tau_m):
    # s = [p(3), v(3), q(4), w(3), Omega(4)]
    d = np.zeros(17)
    q = s[6:10]
    w = s[10:13]
    om = s[13:17]
    om2 = om * om
    u = alloc @ om2
    R = _quat_to_R(q)
    for k in range(3):
        d[k] = s[3 + k]
        d[3 + k] = (R[k, 2] * u[0] - drag * (s[3 + k] - wind[k])) / mass
    d[5] -= GRAVITY
    x, y, z, qw = q[0], q[1], q[2], q[3]
    d[6] = 0.5 * (qw * w[0] + y * w[2] - z * w[1])
    d[7] = 0.5 * (qw * w[1] + z * w[0] - x * w[2])
    d[8] = 0.5 * (qw * w[2] + x * w[1] - y * w[0])
    d[9] = 0.5 * (-x * w[0] - y * w[1] - z * w[2])
    Iw0, Iw1, Iw2 = inertia[0] * w[0], inertia[1] * w[1], inertia[2] * w[2]
    c0 = w[1] * Iw2 - w[2] * Iw1
    c1 = w[2] * Iw0 - w[0] * Iw2
    c2 = w[0] * Iw1 - w[1] * Iw0
    d[10] = (u[1] + tau_dist[0] - drag_rot * w[0] - c0) / inertia[0]
    d[11] = (u[2] + tau_dist[1] - drag_rot * w[1] - c1) / inertia[1]
    d[12] = (u[3] + tau_dist[2] - drag_rot * w[2] - c2) / inertia[2]
    for i in range(4):
        d[13 + i] = (omega_cmd[i] - om[i]) / tau_m
    return d


@numba.njit(cache=True)
def _controller(s, integ, p_ref, v_ref, a_ref, yaw_ref, yaw_rate_ref, gains, mass, inertia, alloc_inv,
                om_min, om_max, dt):
    kp, kd, ki, katt_xy, katt_z, krate_xy, krate_z, max_tilt, max_axy = (
        gains[0], gains[1], gains[2], gains[3], gains[4], gains[5], gains[6], gains[7], gains[8]
    )
    a_cmd = np.empty(3)
    for k in range(3):
        e = p_ref[k] - s[k]
        integ[k] += e * dt
        lim = 2.0
        if integ[k] > lim:
            integ[k] = lim
        elif integ[k] < -lim:
            integ[k] = -lim
        a_cmd[k] = a_ref[k] + kp * e + kd * (v_ref[k] - s[3 + k]) + ki * integ[k]
    axy = np.sqrt(a_cmd[0] ** 2 + a_cmd[1] ** 2)
    if axy > max_axy:
        a_cmd[0] *= max_axy / axy
        a_cmd[1] *= max_axy / axy
    F = mass * a_cmd
    F[2] += mass * GRAVITY
    if F[2] < 0.2 * mass * GRAVITY:
        F[2] = 0.2 * mass * GRAVITY
    # tilt limit
    fxy = np.sqrt(F[0] ** 2 + F[1] ** 2)
    if fxy > F[2] * np.tan(max_tilt):
        sc = F[2] * np.tan(max_tilt) / fxy
        F[0] *= sc
        F[1] *= sc
    R = _quat_to_R(s[6:10])
    T = F[0] * R[0, 2] + F[1] * R[1, 2] + F[2] * R[2, 2]
    nF = np.sqrt(F[0] ** 2 + F[1] ** 2 + F[2] ** 2)
    bz = F / nF
    xc = np.array([np.cos(yaw_ref), np.sin(yaw_ref), 0.0])
    by = np.cross(bz, xc)
    by /= np.sqrt(by[0] ** 2 + by[1] ** 2 + by[2] ** 2)
    bx = np.cross(by, bz)
    Rd = np.empty((3, 3))
    for k in range(3):
        Rd[k, 0] = bx[k]
        Rd[k, 1] = by[k]
        Rd[k, 2] = bz[k]
    E = Rd.T @ R - R.T @ Rd
    eR = 0.5 * np.array([E[2, 1], E[0, 2], E[1, 0]])
    # feed-forward yaw rate expressed in body
    wff = np.array([R[2, 0], R[2, 1], R[2, 2]]) * yaw_rate_ref
    w_des = np.array([-katt_xy * eR[0] + wff[0], -katt_xy * eR[1] + wff[1], -katt_z * eR[2] + wff[2]])
    w = s[10:13]
    Iw = inertia * w
    tau = np.empty(3)
    tau[0] = inertia[0] * krate_xy * (w_des[0] - w[0]) + (w[1] * Iw[2] - w[2] * Iw[1])
    tau[1] = inertia[1] * krate_xy * (w_des[1] - w[1]) + (w[2] * Iw[0] - w[0] * Iw[2])
    tau[2] = inertia[2] * krate_z * (w_des[2] - w[2]) + (w[0] * Iw[1] - w[1] * Iw[0])
    u = np.array([T, tau[0], tau[1], tau[2]])
    om2 = alloc_inv @ u
    cmd = np.empty(4)
    for i in range(4):
        o2 = om2[i]
        if o2 < om_min * om_min:
            o2 = om_min * om_min
        o = np.sqrt(o2)
        if o > om_max:
            o = om_max
        cmd[i] = o
    return cmd


@numba.njit(cache=True)
def _fly(s0, p_ref, v_ref, a_ref, yaw_ref, yaw_rate_ref, wind, tau_dist, gains, mass, inertia, alloc,
         alloc_inv, drag, drag_rot, tau_m, om_min, om_max, dt):
    n = p_ref.shape[0]
    out = np.empty((n, 17))
    phase = np.zeros((n, 4))
    s = s0.copy()
    integ = np.zeros(3)
    out[0] = s
    for k in range(n - 1):
        cmd = _controller(s, integ, p_ref[k], v_ref[k], a_ref[k], yaw_ref[k], yaw_rate_ref[k], gains, mass,
                          inertia, alloc_inv, om_min, om_max, dt)
        k1 = _derivative(s, cmd, wind[k], tau_dist[k], mass, inertia, alloc, drag, drag_rot, tau_m)
        k2 = _derivative(s + 0.5 * dt * k1, cmd, wind[k], tau_dist[k], mass, inertia, alloc, drag, drag_rot, tau_m)
        k3 = _derivative(s + 0.5 * dt * k2, cmd, wind[k], tau_dist[k], mass, inertia, alloc, drag, drag_rot, tau_m)
        k4 = _derivative(s + dt * k3, cmd, wind[k + 1], tau_dist[k + 1], mass, inertia, alloc, drag, drag_rot,
                         tau_m)
        s_new = s + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        qn = np.sqrt(s_new[6] ** 2 + s_new[7] ** 2 + s_new[8] ** 2 + s_new[9] ** 2)
        for j in range(6, 10):
            s_new[j] /= qn
        if s_new[9] < 0:  # keep qw >= 0 for a continuous, canonical series
            for j in range(6, 10):
                s_new[j] = -s_new[j]
        for i in range(4):
            phase[k + 1, i] = phase[k, i] + 0.5 * dt * (s[13 + i] + s_new[13 + i])
        s = s_new
        out[k + 1] = s
    return out, phase


def hover_state(params: QuadrotorParams, p0, yaw0: float = 0.0) -> np.ndarray:
    """A state at rest at ``p0`` with the hover motor speeds (trimmed for the centre of mass)."""
    s = np.zeros(17)
    s[0:3] = p0
    s[6:10] = [0.0, 0.0, np.sin(yaw0 / 2), np.cos(yaw0 / 2)]
    om2 = np.linalg.solve(params.allocation_matrix(), [params.mass_kg * GRAVITY, 0.0, 0.0, 0.0])
    s[13:17] = np.sqrt(np.maximum(om2, params.omega_min**2))
    return s


def fly(params: QuadrotorParams, reference: Reference, wind: np.ndarray, torque_disturbance: np.ndarray,
        gains: ControllerGains = ControllerGains(), dt_s: float = PHYSICS_DT_S,
        initial_state: np.ndarray | None = None) -> FlightTrajectory:
    """Integrate the closed loop over the reference grid (one step per reference sample)."""
    n = len(reference.yaw)
    if initial_state is None:
        initial_state = hover_state(params, reference.p[0], reference.yaw[0])
    A = params.allocation_matrix()
    g = np.array([gains.kp_pos, gains.kd_pos, gains.ki_pos, gains.k_att_xy, gains.k_att_z, gains.k_rate_xy,
                  gains.k_rate_z, gains.max_tilt_rad, gains.max_accel_xy])
    out, phase = _fly(
        np.asarray(initial_state, float), np.ascontiguousarray(reference.p), np.ascontiguousarray(reference.v),
        np.ascontiguousarray(reference.a), np.ascontiguousarray(reference.yaw),
        np.ascontiguousarray(reference.yaw_rate), np.ascontiguousarray(wind, dtype=float),
        np.ascontiguousarray(torque_disturbance, dtype=float), g, params.mass_kg,
        np.asarray(params.inertia, float), A, np.linalg.inv(A), params.drag_linear, params.drag_rotational,
        params.motor_tau_s, params.omega_min, params.omega_max, dt_s,
    )
    t = np.arange(n) * dt_s
    return FlightTrajectory(t_s=t, p=out[:, 0:3], v=out[:, 3:6], q_xyzw=out[:, 6:10], w_body=out[:, 10:13],
                            omega=out[:, 13:17], phase=phase, dt_s=dt_s)


def rate_gain_fit(traj: FlightTrajectory, right: list[int], left: list[int], front: list[int],
                  rear: list[int]) -> tuple[float, float]:
    """Least-squares k_roll, k_pitch of the paper's ω_x = k_roll (Σ_right Ω² − Σ_left Ω²) (and pitch).

    Motor indices are 0-based columns of ``traj.omega``. The gain is the one that best maps the
    instantaneous differential to the body rate over the given flight: k = Σ d ω / Σ d².
    """
    o2 = traj.omega**2
    d_roll = o2[:, right].sum(1) - o2[:, left].sum(1)
    d_pitch = o2[:, front].sum(1) - o2[:, rear].sum(1)
    d_roll = d_roll - d_roll.mean()
    d_pitch = d_pitch - d_pitch.mean()
    wx, wy = traj.w_body[:, 0], traj.w_body[:, 1]
    return float(d_roll @ wx / (d_roll @ d_roll)), float(d_pitch @ wy / (d_pitch @ d_pitch))
