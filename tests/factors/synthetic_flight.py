"""A synthetic quadrotor flight and synthetic frontend measurements, for the estimator tests
and the benchmark (not part of ``factors``: the estimators never see how data was made).

Flight: a smooth position reference p(t) (sums of sinusoids); the thrust vector follows from
a = p̈: T/m = ‖a − g‖, b_z = (a − g)/‖a − g‖ (the paper's eq. a = (T/m) b_z + g exactly); the
attitude is b_z with the given heading; body rates ω and angular accelerations come from the
attitude by finite differences on a 1 kHz grid; the rotor speeds solve the X500 mixer
[T, τ_x, τ_y, τ_z] = A Ω² with τ = J ω̇ + k_ω ω (arms about a centre of mass that may be offset).

Measurements at the chunk rate (100 Hz), modelled on the frontend's error model:
* position with depth-anisotropic noise along the camera ray from an observer ``depth_m``
  above: σ_lat = ``lat_per_m``·Z, σ_depth = ``depth_per_m2``·Z² (Z = 5 m: 5 cm and 0.75 m);
* b_z with isotropic tangent noise of ``bz_sigma_deg`` per axis;
* RPM with ``rpm_rel_noise`` multiplicative white noise.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from factors import EstimatorInput, NoiseParams
from propsense.config import Motor, VehicleConfig
from propsense.frames import GRAVITY, GRAVITY_WORLD, roll_pitch_from_bz
from propsense.records import MEASUREMENT_DTYPE, set_cov_upper

ARM = 0.5 / (2 * np.sqrt(2))
MOTOR_POS = np.array([[ARM, -ARM, 0], [-ARM, ARM, 0], [ARM, ARM, 0], [-ARM, -ARM, 0]])
MOTOR_SPIN = np.array([1, 1, -1, -1])  # PX4 quad-X: 1 FR ccw, 2 RL ccw, 3 FL cw, 4 RR cw
MASS, JXX, JYY, JZZ = 2.0, 0.0217, 0.0217, 0.040
CF = MASS * GRAVITY / (4 * (4850 * 2 * np.pi / 60) ** 2)
CT = 0.014 * CF
K_OMEGA = 0.004


def synthetic_noise(**overrides) -> NoiseParams:
    """NoiseParams matching these synthetic flights, not the real frontend's defaults.

    Their measurements are white with exactly the covariance they state (the defaults inflate
    the frontend's covariance for its correlated residuals and floor its lateral σ), σ_bz is
    one fixed value (no per-measurement b_z covariance), the KF is the paper's (no thrust-
    direction term), no measurement-bias states (the errors are white), no rate damping (the
    synthetic rates follow the torque open-loop), and the process noises are those these
    flights were tuned with.
    """
    base = NoiseParams(q_vel=0.005, q_bz=3.0, q_bz_torque=1e-6, q_rate=1.0, q_rate_blind=1.0, sigma_bz=0.087,
                       bz_cov_scale=0.0, pos_cov_scale=1.0, sigma_lat_floor_m=0.0, thrust_dir_corr_s=0.0,
                       pos_bias_scale=0.0, bz_bias_scale=0.0, rate_damping_per_s=0.0, pos_cov_lateral_scale=1.0,
                       pos_scatter_window_s=0.0, drag_per_s=0.0)
    return replace(base, **overrides)


def x500_vehicle(k_roll: float = -1e-5, k_pitch: float = 1e-5) -> VehicleConfig:
    motors = tuple(Motor(id=i + 1, position_m=tuple(MOTOR_POS[i]), spin="ccw" if MOTOR_SPIN[i] > 0 else "cw")
                   for i in range(4))
    return VehicleConfig(mass_kg=MASS, thrust_coefficient=CF, torque_coefficient=CT, k_roll=k_roll,
                         k_pitch=k_pitch, hub_diagonal_m=0.5, propeller_radius_m=0.127, blades=2, motors=motors)


@dataclass
class SyntheticFlight:
    vehicle: VehicleConfig
    t_s: np.ndarray  # (N,) chunk times
    p: np.ndarray
    v: np.ndarray
    bz: np.ndarray
    roll_deg: np.ndarray
    pitch_deg: np.ndarray
    w_body: np.ndarray  # (N, 3)
    omega_true: np.ndarray  # (N, 4) [rad/s]
    omega_meas: np.ndarray  # (N, 4)
    measurements: np.ndarray  # MEASUREMENT_DTYPE (N,)
    yaw: np.ndarray
    rpm_window_s: float = 0.0
    centre_stamped: bool = False

    def inputs(self, yaw: bool = True, window: bool = True) -> list[EstimatorInput]:
        """Estimator inputs; ``window`` tells the estimators the RPM's averaging window."""
        w = self.rpm_window_s if window else 0.0
        return [EstimatorInput(t_s=float(self.t_s[k]), omega_rad_s=self.omega_meas[k], measurement=self.measurements[k],
                               yaw_rad=float(self.yaw[k]) if yaw else 0.0, rpm_window_s=w,
                               rpm_centre_stamped=self.centre_stamped) for k in range(len(self.t_s))]

    def truth_matrix(self) -> np.ndarray:
        return np.column_stack([self.p, self.v, self.roll_deg, self.pitch_deg])


def _sinusoids(rng, n, amp, period_lo, period_hi):
    a = amp * rng.uniform(0.5, 1.0, n) / np.sqrt(n)
    w = 2 * np.pi / rng.uniform(period_lo, period_hi, n)
    ph = rng.uniform(0, 2 * np.pi, n)
    return a, w, ph


def _eval(c, t, deriv):
    a, w, ph = c
    arg = w[None, :] * t[:, None] + ph[None, :]
    f = [np.sin, np.cos, lambda x: -np.sin(x), lambda x: -np.cos(x)][deriv % 4]
    return np.sum(a * w**deriv * f(arg), axis=1)


def _rot_from_bz_yaw(b, yaw):
    """R = Rz(ψ) Ry(θ) Rx(φ), φ θ the yaw-free decomposition of Rz(−ψ) b (N, 3, 3)."""
    c, s = np.cos(yaw), np.sin(yaw)
    bp = np.stack([c * b[:, 0] + s * b[:, 1], -s * b[:, 0] + c * b[:, 1], b[:, 2]], axis=1)
    roll, pitch = roll_pitch_from_bz(bp)
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    N = len(b)
    Rz = np.zeros((N, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1
    Ry = np.zeros((N, 3, 3))
    Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 1, 1], Ry[:, 2, 0], Ry[:, 2, 2] = cp, sp, 1, -sp, cp
    Rx = np.zeros((N, 3, 3))
    Rx[:, 0, 0], Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = 1, cr, -sr, sr, cr
    return Rz @ Ry @ Rx


def make_flight(duration_s: float = 20.0, seed: int = 0, chunk_s: float = 0.01, lateral_amp_m: float = 1.5,
                vertical_amp_m: float = 0.4, periods_s=(2.5, 8.0), depth_m: float = 5.0, lat_per_m: float = 0.01,
                depth_per_m2: float = 0.03, bz_sigma_deg: float = 5.0, rpm_rel_noise: float = 0.01,
                yaw_amp_rad: float = 0.0, com_offset_m=(0.0, 0.0, 0.0)) -> SyntheticFlight:
    rng = np.random.default_rng(seed)
    fine_dt = 1e-3
    tf = np.arange(0.0, duration_s + 2 * chunk_s + fine_dt, fine_dt)
    cx = _sinusoids(rng, 3, lateral_amp_m, *periods_s)
    cy = _sinusoids(rng, 3, lateral_amp_m, *periods_s)
    cz = _sinusoids(rng, 2, vertical_amp_m, *periods_s)
    cyaw = _sinusoids(rng, 2, yaw_amp_rad, 10.0, 30.0)
    p0 = np.array([1.0, -2.0, 10.0])
    P = np.stack([_eval(c, tf, 0) for c in (cx, cy, cz)], axis=1) + p0
    Vf = np.stack([_eval(c, tf, 1) for c in (cx, cy, cz)], axis=1)
    A = np.stack([_eval(c, tf, 2) for c in (cx, cy, cz)], axis=1)
    f = A - GRAVITY_WORLD
    s = np.linalg.norm(f, axis=1)
    b = f / s[:, None]
    yaw = _eval(cyaw, tf, 0) if yaw_amp_rad > 0 else np.zeros_like(tf)
    R = _rot_from_bz_yaw(b, yaw)
    # body rates from R_k^T R_{k+1} ≈ I + [ω]× dt (central differences)
    dR = np.einsum("nji,njk->nik", R[:-2], R[2:])
    w = np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]], axis=1) / (4 * fine_dt)
    w = np.vstack([w[:1], w, w[-1:]])
    wdot = np.gradient(w, fine_dt, axis=0)
    J = np.array([JXX, JYY, JZZ])
    tau = J * wdot + K_OMEGA * w + np.cross(w, J * w)
    r = MOTOR_POS - np.asarray(com_offset_m)
    alloc = np.array([CF * np.ones(4), CF * r[:, 1], -CF * r[:, 0], -CT * MOTOR_SPIN])
    om2 = np.linalg.solve(alloc, np.column_stack([MASS * s, tau]).T).T
    om_true_f = np.sqrt(np.maximum(om2, 0.0))

    t = np.arange(0.0, duration_s, chunk_s)
    idx = np.round(t / fine_dt).astype(int)
    p = P[idx]
    obs = p + np.column_stack([0.3 * np.sin(0.5 * t), 0.3 * np.cos(0.4 * t), np.full(len(t), depth_m)])
    axis = np.tile([0.0, 0.0, -1.0], (len(t), 1))
    fl = flight_from_truth(tf, P, Vf, b, w, om_true_f, yaw, t, obs, axis, rng, lat_per_m=lat_per_m,
                           depth_per_m2=depth_per_m2, bz_sigma_deg=bz_sigma_deg, rpm_rel_noise=rpm_rel_noise,
                           rpm_window_s=0.0)
    return fl


def flight_from_truth(tf, P, Vf, b, w, om_true_f, yaw, t, obs, optical_axis, rng, lat_per_m=0.01, depth_per_m2=0.03,
                      bz_sigma_deg=5.0, rpm_rel_noise=0.01, rpm_window_s=0.1, centre_stamped=False) -> SyntheticFlight:
    """Sample a fine-grid truth at chunk times ``t`` and make the measurements.

    ``obs`` (N, 3) camera positions and ``optical_axis`` (N, 3) its unit optical axis in world:
    depth Z is the target's distance along it. RPM is the mean true Ω over a window of
    ``rpm_window_s`` ending at t (causal, as an FFT window known online) or centred on t
    (``centre_stamped``), times (1 + ``rpm_rel_noise`` N(0, 1)).
    """
    fine_dt = tf[1] - tf[0]
    idx = np.clip(np.round((t - tf[0]) / fine_dt).astype(int), 0, len(tf) - 1)
    p, v, bz, wb, om_true, yk = P[idx], Vf[idx], b[idx], w[idx], om_true_f[idx], yaw[idx]
    N = len(t)
    roll, pitch = roll_pitch_from_bz(bz)

    meas = np.zeros(N, MEASUREMENT_DTYPE)
    meas["t_s"] = t
    ray = p - obs
    rng_ = np.linalg.norm(ray, axis=1)
    ray /= rng_[:, None]
    Z = np.abs(np.sum((p - obs) * optical_axis, axis=1))
    s_lat, s_dep = lat_per_m * Z, depth_per_m2 * Z**2
    C = s_lat[:, None, None] ** 2 * np.eye(3) + (s_dep**2 - s_lat**2)[:, None, None] * np.einsum("ni,nj->nij", ray, ray)
    noise = np.einsum("nij,nj->ni", np.linalg.cholesky(C), rng.standard_normal((N, 3)))
    zp = p + noise
    meas["px"], meas["py"], meas["pz"] = zp.T
    set_cov_upper(meas, "cov_p_", C)
    sig_b = np.radians(bz_sigma_deg)
    n = rng.standard_normal((N, 3)) * sig_b
    n -= np.sum(n * bz, axis=1, keepdims=True) * bz
    zb = bz + n
    zb /= np.linalg.norm(zb, axis=1, keepdims=True)
    meas["bz_x"], meas["bz_y"], meas["bz_z"] = zb.T
    Cb = sig_b**2 * (np.eye(3)[None] - np.einsum("ni,nj->nij", zb, zb)) + 1e-9 * np.eye(3)
    set_cov_upper(meas, "cov_bz_", Cb)
    mr, mp = roll_pitch_from_bz(zb)
    meas["roll_deg"], meas["pitch_deg"] = np.degrees(mr), np.degrees(mp)
    meas["depth_m"] = Z
    meas["ray_x"], meas["ray_y"], meas["ray_z"] = ray.T
    meas["pos_valid"] = True
    meas["bz_valid"] = True
    if rpm_window_s > 0:
        wn = max(int(round(rpm_window_s / fine_dt)), 1)
        csum = np.vstack([np.zeros((1, om_true_f.shape[1])), np.cumsum(om_true_f, axis=0)])
        end = idx + (wn // 2 if centre_stamped else 0) + 1
        end = np.clip(end, wn, len(tf))
        om_win = (csum[end] - csum[end - wn]) / wn
    else:
        om_win = om_true
    om_meas = om_win * (1 + rpm_rel_noise * rng.standard_normal(om_true.shape))

    # the paper's calibration of k_roll, k_pitch (least squares of ω on the mean-free differential)
    right, front = -np.sign(MOTOR_POS[:, 1]), np.sign(MOTOR_POS[:, 0])
    o2 = om_true_f**2
    d_roll = o2 @ right
    d_pitch = o2 @ front
    d_roll, d_pitch = d_roll - d_roll.mean(), d_pitch - d_pitch.mean()
    k_roll = float(d_roll @ w[:, 0] / (d_roll @ d_roll))
    k_pitch = float(d_pitch @ w[:, 1] / (d_pitch @ d_pitch))
    return SyntheticFlight(x500_vehicle(k_roll, k_pitch), t, p, v, bz, np.degrees(roll), np.degrees(pitch), wb,
                           om_true, om_meas, meas, yk, rpm_window_s, centre_stamped)


def sim_flight(scenario: str, duration_s: float = 20.0, seed: int = 0, chunk_s: float = 0.01,
               **noise) -> tuple[SyntheticFlight, SyntheticFlight]:
    """The simulator's dynamics for ``scenario`` (no events rendered) with synthetic measurements.

    Returns two flights with identical measurements, one with causal RPM (for ``kf`` and
    ``fixed-lag``), one with centre-stamped RPM (for ``batch``). Their vehicle is the
    simulator's meta.toml one (k_roll, k_pitch from its physics). The heading passed to the
    estimators is the target's true yaw (what motor assignment by world azimuth amounts to).
    """
    from propsense.frames import quat_to_rotmat
    from propsense.sim.camera import T_FCU_CAMERA
    from propsense.sim.simulator import build_flight, rate_gains_from_physics
    from propsense.sim.vehicle import vehicle_config

    sim = build_flight(scenario, duration_s=duration_s + 0.2, seed=seed)
    tr = sim.trajectory
    R = quat_to_rotmat(tr.q_xyzw)
    b = R[:, :, 2]
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    t = np.arange(0.0, duration_s, chunk_s)
    obs_p, R_wf = sim.observer.pose(t)
    cam = obs_p + np.einsum("nij,j->ni", R_wf, T_FCU_CAMERA.t)
    axis = np.einsum("nij,j->ni", R_wf, T_FCU_CAMERA.R[:, 2])
    vehicle = vehicle_config(sim.params, *rate_gains_from_physics(sim.params))
    out = []
    for centre in (False, True):
        rng = np.random.default_rng(1000 + seed)
        fl = flight_from_truth(tr.t_s, tr.p, tr.v, b, tr.w_body, tr.omega, yaw, t, cam, axis, rng,
                               centre_stamped=centre, **noise)
        fl.vehicle = vehicle
        out.append(fl)
    return out[0], out[1]


def estimate_errors(est: np.ndarray, flight: SyntheticFlight, warmup_s: float = 0.3) -> dict:
    """RMSE per axis (position, velocity, roll, pitch) and the NEES-in-band fraction (8 dof)."""
    from scipy import stats

    idx = np.searchsorted(flight.t_s, est["t_s"])
    keep = est["t_s"] >= flight.t_s[0] + warmup_s
    idx, est = idx[keep], est[keep]
    truth = flight.truth_matrix()[idx]
    cols = ["px", "py", "pz", "vx", "vy", "vz", "roll_deg", "pitch_deg"]
    E = np.column_stack([est[c] for c in cols]) - truth
    S = np.column_stack([est[f"{c}_sigma"] for c in cols])
    nees = np.sum((E / S) ** 2, axis=1)
    lo, hi = stats.chi2.ppf([0.025, 0.975], len(cols))
    out = {c: float(np.sqrt(np.mean(E[:, i] ** 2))) for i, c in enumerate(cols)}
    out["nees_in_band"] = float(np.mean((nees >= lo) & (nees <= hi)))
    out["nees_mean"] = float(np.mean(nees))
    return out
