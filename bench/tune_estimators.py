"""Tune and check the estimators' NoiseParams through the real frontend (not synthetic data).

Usage (simulate and run the frontend once per log first, see README "Estimators")::

    .venv/bin/python bench/tune_estimators.py calibrate LOG FE_DIR      # measurement residuals
    .venv/bin/python bench/tune_estimators.py evaluate LOG FE_DIR [LOG FE_DIR ...] [--old]
    .venv/bin/python bench/tune_estimators.py fit LOG FE_DIR           # the frontend's position-error model
    .venv/bin/python bench/tune_estimators.py disagreement LOG FE_DIR [LOG FE_DIR ...]  # its range-disagreement κ
    .venv/bin/python bench/tune_estimators.py rates LOG FE_DIR [LOG FE_DIR ...]  # the body-rate noise densities
    .venv/bin/python bench/tune_estimators.py rescale LOG FE_DIR [LOG FE_DIR ...]  # NEES under constant σ factors

``calibrate`` compares the frontend's measurements with the ground truth: the position
residual whitened by the frontend's own covariance (per world axis, along the camera ray and
across it; a consistent covariance gives RMS 1 and a mean NIS of 3) and the b_z residual
against the σ_bz the estimators assume. That is where ``pos_cov_scale`` and ``sigma_bz``
come from. It also prints, for the PnP rows in camera axes, the normalised error binned by
the target's image speed (true relative velocity across the ray) and by its tilt to the line
of sight (what ``frontend.measure.position_error_covariance`` models: flat bins = honest), and
the time shift of the truth that best matches the measurements (the image leads its stamp),
how much slower than white the position errors are by the target's speed relative to the camera
(:func:`decorrelation_by_speed`: 1 s blocks, the variance of 3-, 10- and 30-row means against
white rows'), how much of the error along the ray survives averaging over 0.1–5 s windows
beside what the estimators' noise model says of it (:func:`window_mean_rms`,
:func:`model_window_mean_rms`; a bias lasting the flight stays in), and the position σ's calibration curve (:func:`calibration_by_stated_sigma`: the error's robust
and RMS σ by fifths of the stated σ, along and across the ray; a flat robust σ means the stated
one does not tell good rows from bad) with how far consecutive chunks' lateral σ jump
(:func:`sigma_step_ratio`).
``fit`` fits that model's coefficients (the Measurer's ``pnp_*_var_scale``, ``motion_*sigma_s``,
``tilt_sigma_*``) to the PnP rows' errors, see :func:`fit_position_error_model`; the geometric
covariance is recovered from the written one by undoing the parameters the frontend run had
(the current defaults unless ``--used`` says otherwise; the range-disagreement term first),
per flight and, given several, once more on all their rows pooled (one flight's fit is poorly
identified: its regressors move together, and the seventeen tuning flights' depth scales span 0.09–5.4).
``disagreement`` scans the Measurer's ``range_disagreement_var_scale`` κ: the pooled Gaussian
log-likelihood of the position errors over every flight given, and their χ² tails, with the
written covariance's own κ backed out (:func:`range_disagreement_scan`). ``rates`` measures
what the torque model's ``q_rate`` and ``q_rate_blind`` should be (:func:`rate_model_figures`).
``evaluate`` runs all three back-ends with the current ``NoiseParams()``
defaults (``--old`` for the first, synthetic-data tuning, ``--previous`` for the white-noise
set before the measurement-bias states; ``--lag`` the fixed-lag window, 0.5 s) and prints RMSE per axis and the
NEES figures exactly as ``eval.sequence.evaluate_state`` computes them (6-D position-velocity
NEES with the full covariance, ``eval.metrics.nees_full``, share inside the two-sided 95 %
χ²(6) band), the shares below and above the band and e/σ per component. ``rescale`` does the
same, then the NEES in band again with every position σ and every velocity σ multiplied by
constants (a grid, mean over the flights given; :func:`nees_in_band_rescaled`): how far a
constant re-scaling of the covariance could take the consistency figure.
``--measurer NAME=VALUE`` (calibrate, evaluate, rescale) first rebuilds every position row's
covariance as a Measurer with that position-error parameter would have written it
(:func:`with_measurer_parameters`; the positions do not depend on these parameters), so the
frontend's error model and the estimators' noises can be tuned together without running the
frontend once per setting. It agrees with a frontend run made with the parameter to the CSV's
nine digits.

Tuning is done on the tuning flights only (the ``validation`` scenario's seeds 0 and 100–103 and,
since session 9, ``validation_far`` / ``validation_gusty`` / ``validation_dash`` seeds 0 and 1);
the test scenarios are evaluated with
the defaults chosen there, never tuned on.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy import stats

import factors
from factors.models import thrust_accel
from eval import metrics as M
from eval.sequence import STATE_COMPONENTS, evaluate_rpm, evaluate_state
from eval.truth import GroundTruth, interp_inside
from propsense.errors import run_script
from propsense.estimation import backend_file_stem, noise_params_from_items, run_backend
from propsense.flightlog import FlightLog
from propsense.frames import GRAVITY_WORLD, quat_to_rotmat, slerp_quat
from propsense.io.tables import read_table
from propsense.records import (DETECTION_DTYPE, MEASUREMENT_DTYPE, MEASUREMENT_LATER_COLUMNS, RPM_DTYPE, RPM_LATER_COLUMNS,
                              cov_from_upper, pv_covariance)

#: The first defaults (tuned on synthetic measurements), for comparison (``--old``).
OLD_NOISE = factors.NoiseParams(
    q_pos=1e-6, q_vel=0.005, q_bz=3.0, q_bz_torque=1e-6, q_rate=1.0, q_rate_blind=1.0, sigma_bz=0.087,
    bz_cov_scale=0.0, pos_cov_scale=1.0, sigma_lat_floor_m=0.0, thrust_dir_corr_s=0.0, pos_bias_scale=0.0,
    bz_bias_scale=0.0, rate_damping_per_s=0.0,
)
#: The defaults before the measurement-bias states (white R inflated by the errors' correlation
#: time, undamped rates), for comparison (``--previous``).
PREVIOUS_NOISE = factors.NoiseParams(
    q_vel=0.2, q_rate=1000.0, q_rate_blind=1000.0, rate_damping_per_s=0.0, pos_cov_scale=40.0, pos_bias_scale=0.0,
    bz_bias_scale=0.0,
)


@dataclasses.dataclass
class Sequence:
    name: str
    log: FlightLog
    gt: GroundTruth
    rpm: np.ndarray
    detections: np.ndarray
    measurements: np.ndarray
    t_start_s: float


def load(log_dir: Path, fe_dir: Path) -> Sequence:
    log = FlightLog(log_dir)
    gt = GroundTruth(log)
    t_start = gt.t_start_s
    timing = fe_dir / "timing.json"
    if timing.is_file():
        t_start = float(json.loads(timing.read_text()).get("t_start_s", t_start) or t_start)
    return Sequence(
        name=Path(log_dir).name, log=log, gt=gt,
        rpm=read_table(fe_dir / "rpm.csv", RPM_DTYPE, RPM_LATER_COLUMNS),
        detections=read_table(fe_dir / "detections.csv", DETECTION_DTYPE),
        measurements=read_table(fe_dir / "measurements.csv", MEASUREMENT_DTYPE, MEASUREMENT_LATER_COLUMNS),
        t_start_s=t_start,
    )


# --------------------------------------------------------------------------- body-rate model


def white_equivalent_density(x: np.ndarray, dt: float) -> tuple[float, float, float]:
    """(RMS, correlation time τ, white-noise density 2 σ² τ) of a sampled signal: τ the
    integral of its autocorrelation up to the first zero crossing. A signal correlated over τ
    acts on an integrator, over times longer than τ, like white noise of that density."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) < 3:
        return math.nan, math.nan, math.nan
    x = x - x.mean()
    var = float(x.var())
    if not var > 0:
        return math.nan, math.nan, math.nan
    n = len(x)
    spec = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(spec * np.conj(spec))[:n] / (var * n)
    first_neg = int(np.argmax(ac < 0)) if np.any(ac < 0) else n
    tau = float(ac[:first_neg].sum() * dt)
    return math.sqrt(var), tau, 2.0 * var * tau


def rate_model_figures(seq: Sequence, noise: factors.NoiseParams) -> dict:
    """What the torque model's rate noise should be, measured against the truth.

    * The simulated vehicle obeys ω̇ = τ/J: the correlation of the truth's ω̇ with the torque of
      its true motor speeds (``models.torque_angular_accel``) and the RMS of ω̇ − τ/J against
      that of ω̇; and the residual ω̇ + β ω − τ/J of the damped model at β = 100 (the default
      before session 17), which its q_rate had to absorb.
    * ``q_rate``: the white-equivalent density of the error of the torque the estimators take
      from the frontend's speeds (causal as the fixed-lag takes them, centre-stamped as the
      batch), at the chunks where every speed is known.
    * ``q_rate_blind`` − ``q_rate``: the density of the true τ/J itself, which a zeroed torque
      (a substituted speed) leaves out.
    * The truth's body rates: RMS and correlation time."""
    from factors.models import torque_angular_accel
    from propsense.estimation import motor_of_detections, omega_per_motor

    veh = seq.log.meta.vehicle
    jxx, jyy = noise.inertia_xx_kg_m2, noise.inertia_yy_kg_m2
    tt, rt = seq.gt.target, seq.gt.rpm
    order = [rt.motor_ids.index(i) for i in veh.motor_ids()]
    om_true = rt.rpm[:, order] * (2 * np.pi / 60)
    alpha_rpm_grid = torque_angular_accel(om_true**2, veh, jxx, jyy)
    dt_truth = float(np.median(np.diff(tt.t_s)))
    alpha_true = np.column_stack([np.interp(tt.t_s, rt.t_s, alpha_rpm_grid[:, j]) for j in range(2)])
    w = tt.w_body[:, :2]
    w_dot = np.gradient(w, tt.t_s, axis=0)
    out = {
        "truth_corr_wdot_torque": [float(np.corrcoef(w_dot[:, j], alpha_true[:, j])[0, 1]) for j in range(2)],
        "truth_rms_wdot": np.sqrt(np.mean(w_dot**2, axis=0)),
        "truth_rms_wdot_minus_torque": np.sqrt(np.mean((w_dot - alpha_true) ** 2, axis=0)),
        "truth_rms_damped_residual_beta100": np.sqrt(np.mean((w_dot + 100.0 * w - alpha_true) ** 2, axis=0)),
        "truth_rate_rms_tau_s": [white_equivalent_density(w[:, j], dt_truth)[:2] for j in range(2)],
        "truth_torque_rms_tau_density": [white_equivalent_density(alpha_true[:, j], dt_truth) for j in range(2)],
    }
    t = seq.measurements["t_s"].astype(float)
    dt_chunk = float(np.median(np.diff(t)))
    _, det_motor = motor_of_detections(seq.detections, seq.log.meta, seq.log.observer(), seq.measurements)
    a_at_chunks = np.column_stack([np.interp(t, rt.t_s, alpha_rpm_grid[:, j]) for j in range(2)])
    for label, causal in (("causal", True), ("centre", False)):
        om = omega_per_motor(t, seq.rpm, seq.detections, det_motor, veh.motor_ids(), causal=causal,
                             gate_ratio=noise.rpm_gate_ratio)
        known = np.all(np.isfinite(om), axis=1)
        err = torque_angular_accel(np.where(known[:, None], om, 0.0) ** 2, veh, jxx, jyy) - a_at_chunks
        err[~known] = np.nan
        out[f"frontend_torque_error_{label}_rms_tau_density"] = [white_equivalent_density(err[:, j], dt_chunk)
                                                                 for j in range(2)]
        out[f"frontend_speeds_known_{label}_share"] = float(known.mean())
    return out


# --------------------------------------------------------------------------- measurement calibration


def truth_bz(gt: GroundTruth, t: np.ndarray) -> np.ndarray:
    return quat_to_rotmat(slerp_quat(t, gt.target.t_s, gt.target.q_xyzw))[:, :, 2]


def calibrate(seq: Sequence, noise: factors.NoiseParams) -> dict:
    """Normalised measurement residuals against the truth (frontend covariance as written)."""
    m = seq.measurements
    m = m[m["t_s"] >= seq.t_start_s + M.WARMUP_S]
    t = m["t_s"].astype(float)
    out: dict = {}

    res = position_residuals(seq, m)
    pos = m[m["pos_valid"]]
    ok = (np.isfinite(res.e).all(axis=1) & np.isfinite(res.C).all(axis=(1, 2)))[m["pos_valid"]]
    sel = np.flatnonzero(m["pos_valid"])[ok]
    e, C, ray, e_ray, s_ray = res.e[sel], res.C[sel], res.ray[sel], res.e_ray[sel], res.s_ray[sel]
    nis = np.einsum("ni,nij,nj->n", e, np.linalg.inv(C), e)
    e_lat = e - e_ray[:, None] * ray
    s_lat = res.s_lat[sel]
    out["pos_n"] = int(len(e))
    out["pos_rmse_m"] = np.sqrt(np.mean(e**2, axis=0))
    out["pos_sigma_median_m"] = np.median(np.sqrt(np.diagonal(C, axis1=1, axis2=2)), axis=0)
    out["pos_normalised_rms_xyz"] = np.sqrt(np.mean(e**2 / np.diagonal(C, axis1=1, axis2=2), axis=0))
    out["pos_normalised_rms_ray"] = float(np.sqrt(np.mean((e_ray / s_ray) ** 2)))
    out["pos_normalised_rms_lateral"] = float(np.sqrt(np.mean(np.sum(e_lat**2, axis=1) / (2 * s_lat**2))))
    out["pos_nis_mean"] = float(np.mean(nis))  # 3 when consistent
    out["pos_nis_median"] = float(np.median(nis))  # 2.37 (χ²(3) median) when consistent
    out["pos_nis_in_band_pct"] = M.nees_in_band(nis, 3)
    # Scale s with NIS/s ~ χ²(3): the median matches when s = median(NIS)/2.366 (robust to the
    # heavy tails of mismatched ellipses); the mean when s = mean(NIS)/3.
    out["pos_scale_median"] = float(np.median(nis) / 2.366)
    out["pos_scale_mean"] = float(np.mean(nis) / 3.0)
    # Whether the stated σ tells a good row from a bad one (docs/estimators-tuning-log.md, "The
    # lateral covariance's chunk-to-chunk noise"): the error's σ by fifths of the stated σ.
    for label, err, sigma, dof in (("ray", e_ray[:, None], s_ray, 1), ("lateral", e_lat, s_lat, 2)):
        out[f"pos_{label}_sigma_mm_by_stated_fifth (stated / robust / RMS)"] = [
            f"{1e3 * b.stated:.1f}/{1e3 * b.robust:.1f}/{1e3 * b.rms:.1f}"
            for b in calibration_by_stated_sigma(err, sigma, dof)]
    out["pos_lateral_sigma_step_ratio_p50_p90"] = sigma_step_ratio(s_lat, t[sel])
    for w in POSITION_WINDOW_MEAN_S:
        # what measurement averaging alone can reach over w: against pos_rmse_m / sqrt(n)
        mean_e = information_weighted_window_mean(t[sel], e, C, w)
        out[f"pos_info_mean_rms_m_xyz ({w:g} s windows)"] = np.sqrt(np.mean(mean_e**2, axis=0))

    bz = m[m["bz_valid"]]
    tb = bz["t_s"].astype(float)
    zb = np.column_stack([bz["bz_x"], bz["bz_y"], bz["bz_z"]])
    zb /= np.linalg.norm(zb, axis=1, keepdims=True)
    eb = zb - truth_bz(seq.gt, tb)
    okb = np.isfinite(eb).all(axis=1)
    eb = eb[okb]
    ang = np.degrees(2 * np.arcsin(np.clip(np.linalg.norm(eb, axis=1) / 2, 0, 1)))
    out["bz_n"] = int(len(eb))
    out["bz_rms_per_component"] = np.sqrt(np.mean(eb**2, axis=0))
    out["bz_angle_deg_p50_p90_p99"] = np.percentile(ang, [50, 90, 99])
    # b_z is a unit vector: its error lives in the 2-D tangent plane, so the per-component σ
    # with NIS ~ χ²(2) over the two tangent directions is sqrt(mean |e|² / 2).
    out["bz_sigma_from_rms"] = float(np.sqrt(np.mean(np.sum(eb**2, axis=1)) / 2))
    out["bz_sigma_from_median"] = float(np.sqrt(np.median(np.sum(eb**2, axis=1)) / (2 * 0.6931)))
    Cb = cov_from_upper(bz, "cov_bz_")[okb]
    against_sigma_m: dict = {}
    if np.isfinite(Cb).all() and len(Cb):
        tr = np.trace(Cb, axis1=1, axis2=2)
        out["bz_frontend_sigma_median"] = float(np.median(np.sqrt(tr / 2)))
        out["bz_frontend_normalised_rms"] = float(np.sqrt(np.mean(np.sum(eb**2, axis=1) / np.maximum(tr, 1e-12))))
        # the b_z error over the σ_m the estimators give it (inputs: max(sigma_bz, sqrt(scale tr C / 2)))
        s_m = np.maximum(noise.sigma_bz, np.sqrt(noise.bz_cov_scale * tr / 2))
        zb = np.full((len(m), 2), np.nan)
        rows = np.flatnonzero(m["bz_valid"])[okb]
        zb[rows] = np.clip(eb[:, :2] / s_m[:, None], -5, 5)
        against_sigma_m["bz_err/sigma_m_variance"] = float(np.mean(zb[rows] ** 2))
        against_sigma_m[f"bz_err_autocorr_at_{'/'.join(map(str, AUTOCORR_LAGS))}_chunks"] = _autocorr_on_chunk_grid(
            t, zb, AUTOCORR_LAGS)
    out["bz_normalised_rms_at_sigma_bz"] = float(np.sqrt(np.mean(np.sum(eb**2, axis=1) / 2)) / noise.sigma_bz)
    out.update(against_sigma_m)
    rpm_res = evaluate_rpm("calibrate", seq.rpm, seq.gt, seq.t_start_s, float(t[-1]) if len(t) else seq.t_start_s)
    if rpm_res.n:
        rel = (rpm_res.rpm - rpm_res.truth_rpm) / rpm_res.truth_rpm
        out["rpm_err_rms_pct / p99_pct"] = (float(100 * np.sqrt(np.mean(rel**2))), float(100 * np.percentile(np.abs(rel), 99)))
        sig = seq.rpm["rpm_sigma"][seq.rpm["valid"]].astype(float)
        out["rpm_sigma_written_p5 / p95"] = tuple(np.nanpercentile(sig, [5, 95])) if sig.size else (np.nan, np.nan)
    out["measured_fraction"] = float(np.mean(m["pos_valid"])), float(np.mean(m["bz_valid"]))
    out.update(error_correlation_and_range_bias(seq, m, res, noise))
    out.update(motion_model_residual(seq, drag_per_s=noise.for_vehicle(seq.log.meta.vehicle).drag))
    out.update(camera_frame_diagnosis(seq, pos[ok]))
    return out


@dataclasses.dataclass(frozen=True)
class CalibrationBin:
    """One bin of :func:`calibration_by_stated_sigma` (σ per axis, in the input's unit)."""

    n: int
    stated: float  # the bin's median stated σ
    robust: float  # the error's σ from its median norm (heavy tails do not move it)
    rms: float  # the error's σ from its mean square


def calibration_by_stated_sigma(err: np.ndarray, sigma: np.ndarray, dof: int, n_bins: int = 5) -> list[CalibrationBin]:
    """The calibration curve of a stated σ: the rows (``err`` (N, k) errors with ``dof``
    independent axes of σ ``sigma`` (N,) each; k = dof, or 3 for an error confined to a plane,
    dof 2) split into ``n_bins`` equal-count bins of ``sigma``. Per bin the median stated σ, the
    robust σ median(|e|) / median(χ_dof) and the RMS σ √(mean |e|² / dof). A consistent σ gives
    the three alike in every bin; a robust σ flat across the bins means that the stated σ does
    not tell good rows from bad ones. Rows with a non-finite error or σ are left out."""
    e = np.asarray(err, float).reshape(len(sigma), -1)
    s = np.asarray(sigma, float)
    ok = np.isfinite(e).all(axis=1) & np.isfinite(s) & (s > 0)
    norm, s = np.linalg.norm(e[ok], axis=1), s[ok]
    if len(s) < n_bins:
        return []
    chi_median = float(np.sqrt(stats.chi2.ppf(0.5, dof)))
    order = np.argsort(s, kind="stable")
    return [CalibrationBin(n=len(idx), stated=float(np.median(s[idx])), robust=float(np.median(norm[idx]) / chi_median),
                           rms=float(np.sqrt(np.mean(norm[idx] ** 2) / dof)))
            for idx in np.array_split(order, n_bins)]


def sigma_step_ratio(sigma: np.ndarray, t_s: np.ndarray, max_gap_s: float = 0.015) -> tuple[float, float]:
    """Median and 90th percentile of max/min of consecutive rows' stated σ (rows at most
    ``max_gap_s`` apart, one chunk): 1 for a σ that follows slow conditions only; the
    frontend's lateral σ, driven by each chunk's own b_z, jumps by several times."""
    s = np.asarray(sigma, float)
    t = np.asarray(t_s, float)
    pair = (np.diff(t) <= max_gap_s) & np.isfinite(s[1:]) & np.isfinite(s[:-1]) & (s[1:] > 0) & (s[:-1] > 0)
    if not pair.any():
        return (math.nan, math.nan)
    r = np.maximum(s[1:], s[:-1])[pair] / np.minimum(s[1:], s[:-1])[pair]
    return (float(np.median(r)), float(np.percentile(r, 90)))


#: Windows [s] of the information-weighted mean position error ``calibrate`` prints.
POSITION_WINDOW_MEAN_S = (0.5, 2.0)

#: Lags [s] of the motion-model residual's autocorrelation, and the block length [s] whose
#: mean's variance gives its low-frequency density.
MOTION_RESIDUAL_LAGS_S = (0.1, 0.5, 1.0)
MOTION_RESIDUAL_BLOCK_S = 2.0


def motion_model_residual(seq: Sequence, dt: float = 0.01, drag_per_s: float = 0.0) -> dict:
    """What the estimators' motion model leaves out, with *true* inputs: r = a − ((T/m) b_z + g)
    per world axis, a the truth's acceleration (central differences of its velocity), T/m from
    the truth's motor speeds (:func:`factors.models.thrust_accel`), b_z the truth's.

    Printed: r's mean, SD, autocorrelation at ``MOTION_RESIDUAL_LAGS_S`` and its low-frequency
    density S = Var(mean of r over a block) · block [m²/s³], the white-acceleration density
    (``NoiseParams.q_vel``) that would integrate to the same velocity error over a block; and the
    linear drag κ [1/s] of the least-squares fit r_xy = −κ v_xy + c (one κ, c per axis: a steady
    wind), which the paper's model has not. The simulator's target has drag 0.25 N/(m/s) on 2 kg
    (κ 0.125 /s) in a mean wind of 1.0 / 0.5 m/s (x / y) plus turbulence, by default. Then, with
    the estimators' drag ``drag_per_s`` κ put in (r + κ v), the mean, SD and autocorrelation at
    0.5 s of what is left: the wind's κ w and its gusts, which ``NoiseParams.accel_bias_sigma``
    and ``accel_bias_tau_s`` describe."""
    t = np.arange(seq.t_start_s + M.WARMUP_S, seq.gt.t_end_s - 0.5, dt)
    if len(t) < 10:
        return {}
    st = seq.gt.state_at(t)
    omega_sq = (interp_inside(t, seq.gt.rpm.t_s, seq.gt.rpm.rpm) * (2 * np.pi / 60)) ** 2
    a_model = thrust_accel(omega_sq, seq.log.meta.vehicle)[:, None] * truth_bz(seq.gt, t) + GRAVITY_WORLD
    r = np.gradient(st.v, t, axis=0) - a_model
    ok = np.isfinite(r).all(axis=1) & np.isfinite(st.v).all(axis=1)
    r, v = r[ok], st.v[ok]
    out: dict = {"motion_residual_mean_m_s2_xyz": r.mean(axis=0), "motion_residual_sd_m_s2_xyz": r.std(axis=0)}
    rc = r - r.mean(axis=0)
    lag_steps = [int(round(L / dt)) for L in MOTION_RESIDUAL_LAGS_S]
    lags = "/".join(f"{L:g}" for L in MOTION_RESIDUAL_LAGS_S)
    for i, axis in enumerate("xyz"):
        out[f"motion_residual_autocorr_{axis}_at_{lags}_s"] = _autocorr_on_chunk_grid(t[ok], rc[:, i:i + 1], lag_steps)
    nb = int(round(MOTION_RESIDUAL_BLOCK_S / dt))
    blocks = rc[: len(rc) // nb * nb].reshape(-1, nb, 3).mean(axis=1)
    out[f"motion_residual_density_m2_s3_xyz ({MOTION_RESIDUAL_BLOCK_S:g} s blocks)"] = (
        blocks.var(axis=0) * MOTION_RESIDUAL_BLOCK_S if len(blocks) >= 3 else np.full(3, np.nan))
    A = np.column_stack([np.concatenate([-v[:, 0], -v[:, 1]]),
                         np.concatenate([np.ones(len(v)), np.zeros(len(v))]),
                         np.concatenate([np.zeros(len(v)), np.ones(len(v))])])
    kappa = np.linalg.lstsq(A, np.concatenate([r[:, 0], r[:, 1]]), rcond=None)[0][0]
    out["motion_residual_drag_fit_per_s"] = float(kappa)
    if drag_per_s > 0:
        rd = r + drag_per_s * v
        rdc = rd - rd.mean(axis=0)
        half_s = int(round(0.5 / dt))
        out[f"with_drag_{drag_per_s:g}_residual_mean_m_s2_xyz"] = rd.mean(axis=0)
        out[f"with_drag_{drag_per_s:g}_residual_sd_m_s2_xyz"] = rd.std(axis=0)
        out[f"with_drag_{drag_per_s:g}_residual_autocorr_xyz_at_0.5_s"] = np.array(
            [_autocorr_on_chunk_grid(t[ok], rdc[:, i:i + 1], [half_s])[0] for i in range(3)])
    return out


#: Chunk lags of the error autocorrelations ``calibrate`` prints.
AUTOCORR_LAGS = (1, 10, 50, 100)
#: Depth bins [m] of the median relative range error ``calibrate`` prints.
RANGE_BIAS_DEPTH_EDGES_M = (0.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 12.0)


#: Relative-speed class edges [m/s], block length [s], windows [rows] and minimum rows per block
#: of the decorrelation-by-speed figures ``calibrate`` prints (:func:`decorrelation_by_speed`).
DECORRELATION_SPEED_EDGES_M_S = (0.2, 0.8)
DECORRELATION_BLOCK_S = 1.0
DECORRELATION_WINDOWS = (3, 10, 30)
DECORRELATION_MIN_ROWS = 80
#: Windows [s] over which ``calibrate`` averages the whitened error along the ray
#: (:func:`window_mean_rms`), beside what the estimators' noise model says of them
#: (:func:`model_window_mean_rms`).
WINDOW_MEAN_S = (0.1, 0.3, 1.0, 2.0, 5.0)


def _window_variance_terms(z: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(A, B) per column of ``z`` (n, k), A / B being :func:`window_variance_ratio`: A the variance
    of the ``w``-row means times w over the white rows' (1 − w/n) / (1 − 1/n), B the variance,
    both about the series' mean; for white rows E[A] = E[B]. None with fewer than two windows."""
    z = np.asarray(z, float)
    n = len(z)
    if z.ndim != 2 or w < 1 or n < 2 * w:
        return None
    zc = z - z.mean(axis=0)
    nw = n // w
    means = zc[:nw * w].reshape(nw, w, -1).mean(axis=1)
    white = (1.0 - w / n) / (1.0 - 1.0 / n)
    return np.mean(means**2, axis=0) * w / white, np.mean(zc**2, axis=0)


def window_variance_ratio(z: np.ndarray, w: int) -> np.ndarray:
    """How much slower than white a short series is, per column of ``z`` (n, k): the variance of
    the means of its consecutive, non-overlapping ``w``-row windows times w over its variance,
    both about the series' own mean, divided by what white rows give for that,
    (1 − w/n) / (1 − 1/n) (removing the mean takes that much from the windows' spread). 1 for
    white rows; 1 + 2 Σ_{j<w} (1 − j/w) ρ_j for a long series of autocorrelation ρ, up to the
    same finite-length effect on the correlated part. NaN with fewer than two windows."""
    terms = _window_variance_terms(z, w)
    if terms is None:
        return np.full(np.asarray(z).shape[1] if np.ndim(z) == 2 else 1, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        return terms[0] / terms[1]


def decorrelation_by_speed(t_s: np.ndarray, z: np.ndarray, speed_m_s: np.ndarray,
                           edges_m_s=DECORRELATION_SPEED_EDGES_M_S, block_s: float = DECORRELATION_BLOCK_S,
                           windows=DECORRELATION_WINDOWS, min_rows: int = DECORRELATION_MIN_ROWS) -> dict:
    """:func:`window_variance_ratio` of whitened errors ``z`` (n, k) in ``block_s`` blocks of their
    stamps (rows with a non-finite value or speed left out, so a window may span their gap; a
    block needs ``min_rows``), each block classed by its median ``speed_m_s`` (the target's speed
    relative to the camera) between ``edges_m_s``, and pooled over a class's blocks as ΣA / ΣB (:func:`_window_variance_terms`; a
    median or mean of the blocks' own ratios is biased by their few windows). Returns
    {(class, w): (blocks, ratio per column)}, class 0 the slowest. The frontend's outline errors
    persist while the target's image stands still and decorrelate as it moves across the pixels
    (docs/estimators-tuning-log.md, session 23)."""
    t = np.asarray(t_s, float)
    z = np.asarray(z, float).reshape(len(t), -1)
    v = np.asarray(speed_m_s, float)
    ok = np.isfinite(t) & np.isfinite(v) & np.isfinite(z).all(axis=1)
    t, z, v = t[ok], z[ok], v[ok]
    if len(t) == 0:
        return {}
    found: dict = {}
    block = np.floor((t - t[0]) / block_s).astype(int)
    for b in np.unique(block):
        sel = block == b
        if sel.sum() < min_rows:
            continue
        cls = int(np.searchsorted(edges_m_s, np.median(v[sel]), side="right"))
        for w in windows:
            terms = _window_variance_terms(z[sel], w)
            if terms is not None:
                found.setdefault((cls, w), []).append(terms)
    out = {}
    for key, terms in sorted(found.items()):
        a = np.sum([x[0] for x in terms], axis=0)
        b = np.sum([x[1] for x in terms], axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[key] = (len(terms), a / b)
    return out


def window_mean_rms(t_s: np.ndarray, z: np.ndarray, window_s: float, min_fill: float = 0.6) -> float:
    """RMS over the consecutive, non-overlapping ``window_s`` windows of the stamps ``t_s`` (from
    the first) of the mean of ``z`` in each, its finite rows only; a window counts when it holds
    at least ``min_fill`` of the rows the median stamp spacing puts in it. Not about the series'
    own mean: a bias that lasts the whole flight stays in it, as it does in an estimate. For
    unit-variance white rows it is 1/√n with n rows per window; for a slow error it stays up.
    NaN without a full window."""
    t = np.asarray(t_s, float)
    z = np.asarray(z, float)
    ok = np.isfinite(t) & np.isfinite(z)
    t, z = t[ok], z[ok]
    if len(t) < 2 or not window_s > 0:
        return math.nan
    spacing = float(np.median(np.diff(t)))
    need = max(1, int(min_fill * window_s / spacing)) if spacing > 0 else 1
    k = np.floor((t - t[0]) / window_s).astype(int)
    counts = np.bincount(k)
    sums = np.bincount(k, weights=z)
    full = counts >= need
    if not full.any():
        return math.nan
    return float(np.sqrt(np.mean((sums[full] / counts[full]) ** 2)))


def gauss_markov_window_mean_var(var: float, tau_s: float, window_s: float) -> float:
    """Variance of the mean over ``window_s`` (T) of a stationary first-order Gauss–Markov process
    of variance ``var`` and time constant ``tau_s`` (τ), in continuous time:
    var · 2 (τ/T)² (T/τ − 1 + e^(−T/τ)); var for τ → ∞, var · 2τ/T for T ≫ τ."""
    if not tau_s > 0:
        return 0.0
    x = window_s / tau_s
    if x < 1e-6:
        return float(var)
    return float(var * 2.0 / x**2 * (x - 1.0 + math.exp(-x)))


def model_window_mean_rms(noise: factors.NoiseParams, window_s: float, chunk_s: float = 0.01) -> float:
    """What the estimators' position-noise model says :func:`window_mean_rms` of the error along
    the ray, whitened by the frontend's written σ, should be: its white part (``pos_cov_scale``,
    one draw per chunk), the fast bias (``pos_bias_scale``, τ_p) and the slow one
    (``pos_bias_slow_scale``, its τ), each a share of the written covariance (along the ray the
    lateral scale does not act), with the scatter scale at 1 (it shrinks the white part and the
    fast bias where the positions scatter little, as in a hover)."""
    n = max(1.0, window_s / chunk_s)
    var = noise.pos_cov_scale / n
    if noise.pos_bias:
        var += gauss_markov_window_mean_var(noise.pos_bias_scale, noise.pos_bias_tau_s, window_s)
    if noise.pos_bias_slow:
        var += gauss_markov_window_mean_var(noise.pos_bias_slow_scale, noise.pos_bias_slow_tau_s, window_s)
    return float(math.sqrt(var))


def _autocorr_on_chunk_grid(t: np.ndarray, z: np.ndarray, lags) -> np.ndarray:
    """Normalised autocorrelation E[z_k z_{k+lag}] / E[z²] of the columns of z (pooled), rows
    placed on the chunk grid of their stamps so that missing rows are gaps, not neighbours."""
    if len(t) < 2:
        return np.full(len(lags), np.nan)
    chunk = float(np.median(np.diff(t)))
    k = np.round((t - t[0]) / chunk).astype(int)
    grid = np.full((int(k.max()) + 1, z.shape[1]), np.nan)
    grid[k] = z
    fin = np.isfinite(grid)
    var = float(np.mean(grid[fin] ** 2)) if fin.any() else float("nan")
    out = []
    for lag in lags:
        a, b = grid[:-lag], grid[lag:]
        g = np.isfinite(a) & np.isfinite(b)
        out.append(float(np.mean(a[g] * b[g]) / var) if g.sum() > 10 else float("nan"))
    return np.array(out)


def information_weighted_window_mean(t: np.ndarray, e: np.ndarray, C: np.ndarray, window_s: float) -> np.ndarray:
    """The information-weighted mean (Σ C⁻¹)⁻¹ Σ C⁻¹ e of the errors ``e`` (N, 3) with covariances
    ``C`` (N, 3, 3) over each run of consecutive rows whose stamps ``t`` span less than
    ``window_s``, one window starting at every row (the rows sorted by time); (M, 3).

    This is the error a smoother left with the measurements alone (no motion model) would keep
    over that window, weighting each row by the covariance it was given: white errors average
    down as 1/√n, a slow error (a bias that lasts the window) does not; and where the weights
    favour the rows whose errors are slow, it stays above the plain mean's."""
    if len(t) == 0:
        return np.empty((0, 3))
    W = np.linalg.inv(C)
    cW = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(W, axis=0)])
    cWe = np.concatenate([np.zeros((1, 3)), np.cumsum(np.einsum("nij,nj->ni", W, e), axis=0)])
    start = np.arange(len(t))
    end = np.searchsorted(t, t + window_s - 1e-9)  # rows start..end-1 lie inside
    full = t[end - 1] - t >= 0.5 * window_s  # the window mostly filled (end > start: a row is in its own)
    start, end = start[full], end[full]
    return np.linalg.solve(cW[end] - cW[start], (cWe[end] - cWe[start])[..., None])[..., 0]


@dataclasses.dataclass
class PositionResiduals:
    """Every measurement row's position error against the truth, in world axes and along /
    across its camera ray, with the written covariance (NaN where a row has none)."""

    e: np.ndarray  # (N, 3) measured − true position [m]
    truth: np.ndarray  # (N, 3) the true position [m]
    C: np.ndarray  # (N, 3, 3) the written covariance [m²]
    ray: np.ndarray  # (N, 3) unit camera ray in world axes
    e_ray: np.ndarray  # (N,) the error along the ray [m]
    s_ray: np.ndarray  # (N,) the covariance's σ along the ray [m]
    s_lat: np.ndarray  # (N,) its σ per axis across the ray, √((tr C − σ_ray²) / 2) [m]


def position_residuals(seq: Sequence, m: np.ndarray) -> PositionResiduals:
    """:class:`PositionResiduals` of the rows ``m`` (all of them, valid or not)."""
    truth = seq.gt.state_at(m["t_s"].astype(float)).p
    ray = np.column_stack([m["ray_x"], m["ray_y"], m["ray_z"]]).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        e = np.column_stack([m["px"], m["py"], m["pz"]]).astype(float) - truth
        C = cov_from_upper(m, "cov_p_")
        s_ray = np.sqrt(np.einsum("ni,nij,nj->n", ray, C, ray))
        s_lat = np.sqrt(0.5 * (np.trace(C, axis1=1, axis2=2) - s_ray**2))
    return PositionResiduals(e=e, truth=truth, C=C, ray=ray, e_ray=np.einsum("ni,ni->n", e, ray), s_ray=s_ray,
                             s_lat=s_lat)


def on_pnp_ray(m: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """Per row whether the written position lies on the PnP position's line of sight ``ray``:
    the rows the Measurer measured by PnP, plainly or with the span range blended in (both move
    along the ray only); False on span and circle rows and without a PnP position."""
    p = np.column_stack([m["px"], m["py"], m["pz"]]).astype(float)
    p_pnp = np.column_stack([m["px_pnp"], m["py_pnp"], m["pz_pnp"]]).astype(float)
    with np.errstate(invalid="ignore"):
        off = p_pnp - p
        across = np.linalg.norm(off - np.einsum("ni,ni->n", off, ray)[:, None] * ray, axis=1)
        return across < 1e-6 * np.maximum(1.0, np.linalg.norm(p_pnp, axis=1))


def range_disagreement_m(m: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """Per row the d of ``frontend.measure.range_disagreement_covariance`` [m]: (p_pnp − p_span)
    · û, û the written ray (the world frame's rotation and the camera's origin drop out of the
    difference); 0 on the rows the Measurer adds nothing to: without both ranges, or whose
    position is not on the PnP's ray (:func:`on_pnp_ray`; a span or circle position)."""
    p_pnp = np.column_stack([m["px_pnp"], m["py_pnp"], m["pz_pnp"]]).astype(float)
    p_span = np.column_stack([m["px_span"], m["py_span"], m["pz_span"]]).astype(float)
    with np.errstate(invalid="ignore"):
        d = np.einsum("ni,ni->n", p_pnp - p_span, ray)
    return np.where(np.isfinite(d) & on_pnp_ray(m, ray), d, 0.0)


def range_disagreement_shape(d: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """d² û ûᵀ per row (N, 3, 3): the term ``frontend.measure.range_disagreement_covariance``
    adds, per unit κ."""
    return (d**2)[:, None, None] * ray[:, :, None] * ray[:, None, :]


def without_range_disagreement(C: np.ndarray, d: np.ndarray, ray: np.ndarray, var_scale: float) -> np.ndarray:
    """The written covariances ``C`` (N, 3, 3) less the term a Measurer with
    ``range_disagreement_var_scale`` = ``var_scale`` added, κ d² û ûᵀ."""
    return C - var_scale * range_disagreement_shape(d, ray)


#: κ the ``disagreement`` command tries
DISAGREEMENT_SCALES = (0.0, 0.05, 0.1, 0.25, 0.5, 1.0, 2.0)
#: a row's NIS counts at most this in the log-likelihood (a few wrong hub labellings, NIS in the
#: thousands, would otherwise decide the fit)
NIS_CAP = 50.0


def range_disagreement_scan(rows: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                            scales=DISAGREEMENT_SCALES) -> list[dict]:
    """For each κ in ``scales``: the pooled mean Gaussian log-likelihood per row of the position
    errors under C₀ + κ d² û ûᵀ (up to the constant, NIS capped at ``NIS_CAP``), the share of
    rows beyond the χ²(3) 99 % point (1 % if consistent) and the median NIS (2.37), pooled and
    per flight, over the rows whose covariance is positive definite (``eval.metrics.nees_full``).
    ``rows``: per flight (name, e, C₀, û, d), C₀ the covariance without the term."""
    from scipy.stats import chi2

    shapes = [range_disagreement_shape(d, ray) for _, _, _, ray, d in rows]
    out = []
    for k in scales:
        ll, n, per_flight, nis_all = 0.0, 0, {}, []
        for (name, e, C0, _, _), shape in zip(rows, shapes):
            C = C0 + k * shape
            nis = M.nees_full(e, C)  # of a measurement: its normalised innovation e'C⁻¹e
            ok = np.isfinite(nis)
            nis = nis[ok]
            ll += float(np.sum(-0.5 * (np.linalg.slogdet(C[ok])[1] + np.minimum(nis, NIS_CAP))))
            n += len(nis)
            per_flight[name] = 100 * float(np.mean(nis > chi2.ppf(0.99, 3)))
            nis_all.append(nis)
        nis_all = np.concatenate(nis_all)
        out.append({"scale": float(k), "loglik_per_row": ll / n, "tails_pct": 100 * float(np.mean(nis_all > chi2.ppf(0.99, 3))),
                    "median_nis": float(np.median(nis_all)), "tails_pct_per_flight": per_flight})
    return out


def disagreement_rows(seq: Sequence, used_scale: float) -> tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One flight's input to :func:`range_disagreement_scan`: its valid position rows after the
    warm-up whose covariance is finite once the term (at the run's ``used_scale``) is backed out."""
    m = seq.measurements
    m = m[(m["t_s"] >= seq.t_start_s + M.WARMUP_S) & m["pos_valid"].astype(bool)]
    res = position_residuals(seq, m)
    d = range_disagreement_m(m, res.ray)
    C0 = without_range_disagreement(res.C, d, res.ray, used_scale)
    ok = np.isfinite(res.e).all(axis=1) & np.isfinite(C0).all(axis=(1, 2))
    return seq.name, res.e[ok], C0[ok], res.ray[ok], d[ok]


def error_correlation_and_range_bias(seq: Sequence, m: np.ndarray, res: PositionResiduals | None = None,
                                     noise: factors.NoiseParams | None = None) -> dict:
    """How slow the position error is and how the range error grows with depth.

    The autocorrelation at ``AUTOCORR_LAGS`` chunks of the error along the camera ray and of its
    world-x part across the ray, each normalised by the written covariance's σ in that direction
    (clipped at ±6 σ so that a few wild rows do not set it; rows without a position count as
    gaps, not as neighbours). The estimators' position-bias states model this correlation
    (``NoiseParams.pos_bias_*``). And the median relative range error (along the ray, % of the
    depth) of the selected, PnP and span positions in ``RANGE_BIAS_DEPTH_EDGES_M`` depth bins.
    And the RMS of the along-ray error's means over ``WINDOW_MEAN_S`` windows
    (:func:`window_mean_rms`) beside what ``noise`` (default: the defaults) says of them
    (:func:`model_window_mean_rms`)."""
    noise = factors.NoiseParams() if noise is None else noise
    out: dict = {}
    t = m["t_s"].astype(float)
    res = position_residuals(seq, m) if res is None else res
    truth, ray, e, e_ray, s_ray, s_lat = res.truth, res.ray, res.e, res.e_ray, res.s_ray, res.s_lat
    with np.errstate(invalid="ignore"):
        valid = m["pos_valid"].astype(bool)
        z_ray = np.where(valid, np.clip(e_ray / s_ray, -6, 6), np.nan)
        z_lat = np.where(valid, np.clip((e - e_ray[:, None] * ray)[:, 0] / s_lat, -6, 6), np.nan)
    for name, z in (("ray", z_ray), ("lateral", z_lat)):
        out[f"pos_{name}_err_autocorr_at_{'/'.join(map(str, AUTOCORR_LAGS))}_chunks"] = _autocorr_on_chunk_grid(
            t, z[:, None], AUTOCORR_LAGS)
    # the same errors' correlation by the target's speed relative to the camera
    _, p_cam = seq.gt.camera_pose_at(t)
    with np.errstate(invalid="ignore"):
        rel = truth - p_cam
        speed = np.linalg.norm(np.gradient(rel, t, axis=0), axis=1) if len(t) > 1 else np.full(len(t), np.nan)
    names = [f"<{DECORRELATION_SPEED_EDGES_M_S[0]:g}"] + [
        f"{a:g}-{b:g}" for a, b in zip(DECORRELATION_SPEED_EDGES_M_S[:-1], DECORRELATION_SPEED_EDGES_M_S[1:])] + [
        f">{DECORRELATION_SPEED_EDGES_M_S[-1]:g}"]
    for (cls, w), (n_blocks, ratio) in decorrelation_by_speed(t, np.column_stack([z_ray, z_lat]), speed).items():
        out[f"pos_err_window{w}_variance_ratio_ray/lateral at {names[cls]} m/s ({n_blocks} blocks)"] = ratio
    # how much of the error along the ray survives averaging, against the noise model's claim
    windows = "/".join(f"{w:g}" for w in WINDOW_MEAN_S)
    out[f"pos_ray_err/sigma_window_mean_rms at {windows} s"] = np.array(
        [window_mean_rms(t, z_ray, w) for w in WINDOW_MEAN_S])
    out[f"pos_ray_err/sigma_window_mean_rms at {windows} s, the model's"] = np.array(
        [model_window_mean_rms(noise, w) for w in WINDOW_MEAN_S])
    depth = m["depth_m"].astype(float)
    edges = RANGE_BIAS_DEPTH_EDGES_M
    for label, cols in (("selected", ("px", "py", "pz")), ("pnp", ("px_pnp", "py_pnp", "pz_pnp")),
                        ("span", ("px_span", "py_span", "pz_span"))):
        p = np.column_stack([m[c] for c in cols]).astype(float)
        rel = 100 * np.einsum("ni,ni->n", p - truth, ray) / depth
        cells = []
        for a, b in zip(edges[:-1], edges[1:]):
            sel = np.isfinite(rel) & (depth >= a) & (depth < b)
            if sel.sum() >= 30:
                cells.append(f"{a:g}-{b:g} m: {np.median(rel[sel]):+.2f}")
        out[f"range_err_median_pct_by_depth_{label}"] = ", ".join(cells) if cells else "none"
    return out


def camera_frame_diagnosis(seq: Sequence, pos: np.ndarray) -> dict:
    """PnP-row position errors in camera axes, normalised by the written covariance, binned by
    the true image speed and tilt; and the truth time shift that best matches the measurements."""
    out: dict = {}
    t = pos["t_s"].astype(float)
    z = np.column_stack([pos["px"], pos["py"], pos["pz"]]).astype(float)
    pnp = np.all(np.isclose(z, np.column_stack([pos["px_pnp"], pos["py_pnp"], pos["pz_pnp"]]), atol=1e-9, rtol=0), axis=1)
    R_wc, o_wc = seq.gt.camera_pose_at(t)
    good = pnp & np.isfinite(R_wc).all(axis=(1, 2))
    t, z, R_wc, o_wc, pos = t[good], z[good], R_wc[good], o_wc[good], pos[good]
    if len(t) < 20:
        return out
    to_cam = lambda R, v: np.einsum("nji,nj->ni", R, v)  # noqa: E731
    zc = to_cam(R_wc, z - o_wc)
    pc = to_cam(R_wc, seq.gt.state_at(t).p - o_wc)
    e = zc - pc
    C = np.einsum("nji,njk,nkl->nil", R_wc, cov_from_upper(pos, "cov_p_"), R_wc)
    zn = e / np.sqrt(np.diagonal(C, axis1=1, axis2=2))
    dt = 1e-3
    R1, o1 = seq.gt.camera_pose_at(t + dt)
    R0, o0 = seq.gt.camera_pose_at(t - dt)
    v = (to_cam(R1, seq.gt.state_at(t + dt).p - o1) - to_cam(R0, seq.gt.state_at(t - dt).p - o0)) / (2 * dt)
    speed = np.linalg.norm(v[:, :2], axis=1)
    bt = to_cam(R_wc, truth_bz(seq.gt, t))
    tilt = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ni,ni->n", bt, pc / np.linalg.norm(pc, axis=1, keepdims=True))), 0, 1)))
    out["pnp_cam_err_rms_cm_xyz"] = 100 * np.sqrt(np.nanmean(e**2, axis=0))
    out["pnp_cam_e/sigma_rms_xyz"] = np.sqrt(np.nanmean(zn**2, axis=0))
    for name, f in (("image_speed_m_s", speed), ("tilt_deg", tilt)):
        edges = np.nanpercentile(f, [0, 25, 50, 75, 100])
        for a, b in zip(edges[:-1], edges[1:]):
            sel = (f >= a) & (f <= b)
            lat = np.sqrt(np.nanmean(zn[sel, :2] ** 2))
            dep = np.sqrt(np.nanmean(zn[sel, 2] ** 2))
            out[f"{name} [{a:.3g}, {b:.3g}]"] = (lat, dep, 100 * np.sqrt(np.nanmean(e[sel, :2] ** 2)))
    out["  (bins: lateral e/σ, depth e/σ, lateral RMS cm)"] = ""
    shifts = np.arange(-20, 61, 5) * 1e-3
    med = []
    for sh in shifts:
        Rs, os_ = seq.gt.camera_pose_at(t + sh)
        es = zc - to_cam(Rs, seq.gt.state_at(t + sh).p - os_)
        med.append(np.nanmedian(np.linalg.norm(es[:, :2], axis=1)))
    out["lateral median |e| cm at truth shift -20..60 ms (5 ms)"] = 100 * np.array(med)
    out["best truth shift ms"] = float(1e3 * shifts[int(np.nanargmin(med))])
    return out


# --------------------------------------------------------------------------- position-error model fit

#: The Measurer parameters of the written position covariance (frontend.measure.position_error_covariance).
POSITION_ERROR_PARAMS = ("pnp_lateral_var_scale", "pnp_depth_var_scale", "motion_sigma_s", "motion_depth_sigma_s",
                         "tilt_sigma_lat", "tilt_sigma_depth", "motion_geom_lat_s2", "motion_geom_depth_s2")


def _trimmed_consistency(keep: float) -> float:
    """E[z² | |z| < c] for z ~ N(0, 1) and P(|z| < c) = ``keep``: what trimming at the
    two-sided ``keep`` quantile leaves of a Gaussian's variance (0.873 at 0.98)."""
    from scipy.stats import norm

    c = float(norm.ppf(0.5 + keep / 2))
    return 1.0 - 2.0 * c * float(norm.pdf(c)) / keep


def _column_scale(A: np.ndarray) -> np.ndarray:
    """Per-column scale of a regression matrix, for NNLS's conditioning (columns span decades)."""
    return np.maximum(np.abs(A).max(axis=0), 1e-300)


def fit_position_error_model(e_cam: np.ndarray, c_geom_diag: np.ndarray, v_m_s: np.ndarray, tilt2_m2: np.ndarray,
                             keep: float = 0.98, geom_motion: bool = False, weighted_iterations: int = 0) -> dict:
    """Fit the coefficients of :func:`frontend.measure.position_error_covariance` to per-chunk
    PnP position errors in camera axes.

    The model is, per sample n (no constant term; :func:`frontend.measure.position_error_added_variance`)::

        E[e_x²] = s_lat C_geom,xx + m_lat² v_x² + t_lat² Z² sin²θ + g_lat |v|² C_geom,xx   (likewise y, the same coefficients)
        E[e_z²] = s_dep C_geom,zz + m_dep² |v|² + t_dep² Z² sin²θ + g_dep |v|² C_geom,zz

    linear in (s, m², t², g): a non-negative least-squares fit of the squared errors on
    [C_geom, v², Z² sin²θ, |v|² C_geom] (the last left out, g = 0, when ``geom_motion`` is
    False), the lateral axes pooled, trimmed in two passes: the plain fit (all
    samples) predicts each sample's σ²; the samples whose e²/σ² exceeds the χ²(1) ``keep``
    quantile (|e| > 2.33σ at 0.98: mis-fitted outlines, circle-ambiguity flips) are left out,
    and the kept ones fitted again with their squared errors divided by the variance that
    trimming leaves of a Gaussian (:func:`_trimmed_consistency`): unbiased for Gaussian errors
    of the model, and robust to gross outliers. ``keep = 1`` is the plain fit.
    ``weighted_iterations`` > 0 then refits that many times with each row divided by its fitted
    σ² (Var(e²) = 2σ⁴ for Gaussian errors: the scoring step of the Gaussian likelihood),
    re-trimming at the same quantile of e²/σ̂²: the unweighted fit is dominated by the chunks
    with the largest variance (fast, tilted, far), so it can over-state the small variance of a
    still, level target, which a regressor of little weight there sets.

    Two alternatives were rejected: trimming the largest squared errors themselves (the
    previous fit's 98 % trim) removes mostly the large-σ samples, so on data drawn from the
    model it returned the motion variance at 0.46 of the truth, the depth scale at 0.7;
    iterating the normalised trimming to convergence, on validation's heavy-tailed fast chunks
    (7 % beyond 2.33σ instead of 2 %), let them fall out one pass after the other and drove the
    lateral motion term to ~0 (the image-speed bins then rise 0.8 → 1.6 in e/σ).

    ``e_cam`` (N, 3) errors [m], ``c_geom_diag`` (N, 3) the geometric covariance's diagonal
    [m²] (hub-pixel noise through PnP, before any scaling), ``v_m_s`` (N, 2) the image motion
    at the target's depth [m/s], ``tilt2_m2`` (N,) Z² sin²θ [m²] (sin²θ from
    :func:`frontend.measure.tilt_sin2`, as the Measurer computes it). Returns the coefficients under
    the Measurer's parameter names (σ's as square roots) plus ``n_lateral``/``n_depth``, the
    samples kept per group.
    """
    from scipy.optimize import nnls
    from scipy.stats import chi2

    e = np.asarray(e_cam, float)
    C = np.asarray(c_geom_diag, float)
    v = np.asarray(v_m_s, float)
    t2 = np.asarray(tilt2_m2, float)
    ok = np.isfinite(e).all(axis=1) & np.isfinite(C).all(axis=1) & np.isfinite(v).all(axis=1) & np.isfinite(t2)
    e, C, v, t2 = e[ok], C[ok], v[ok], t2[ok]
    v2 = np.sum(v**2, axis=1)
    groups = {
        "lateral": (np.concatenate([e[:, 0], e[:, 1]]) ** 2,
                    np.column_stack([np.concatenate([C[:, 0], C[:, 1]]), np.concatenate([v[:, 0], v[:, 1]]) ** 2,
                                     np.concatenate([t2, t2]), np.concatenate([v2 * C[:, 0], v2 * C[:, 1]])])),
        "depth": (e[:, 2] ** 2, np.column_stack([C[:, 2], v2, t2, v2 * C[:, 2]])),
    }
    out: dict = {}
    for name, (y, A) in groups.items():
        if not geom_motion:
            A = A[:, :3]
        if len(y) < 3:
            raise ValueError(f"fit_position_error_model: {len(y)} {name} samples, need at least 3")
        col = _column_scale(A)
        coef = nnls(A / col, y)[0] / col
        kept = np.ones(len(y), bool)
        threshold = float(chi2.ppf(keep, 1)) if keep < 1 else np.inf
        consistency = _trimmed_consistency(keep) if keep < 1 else 1.0
        if keep < 1:
            kept = y <= threshold * np.maximum(A @ coef, 1e-300)
            coef = nnls(A[kept] / col, y[kept] / consistency)[0] / col
        for _ in range(weighted_iterations):
            # Var(e²) = 2σ⁴: each row weighted by 1/σ̂² of the previous fit (Gaussian likelihood
            # scoring), so still targets' small errors count as much as fast ones' large errors
            w = 1.0 / np.maximum(A @ coef, 1e-300)
            kept = y * w <= threshold
            Aw, yw = A[kept] * w[kept, None], y[kept] * w[kept] / consistency
            colw = _column_scale(Aw)
            coef = nnls(Aw / colw, yw)[0] / colw
        scale, motion2, tilt2 = coef[:3]
        geom = float(coef[3]) if geom_motion else 0.0
        if name == "lateral":
            out.update(pnp_lateral_var_scale=scale, motion_sigma_s=np.sqrt(motion2), tilt_sigma_lat=np.sqrt(tilt2),
                       motion_geom_lat_s2=geom, n_lateral=int(kept.sum()))
        else:
            out.update(pnp_depth_var_scale=scale, motion_depth_sigma_s=np.sqrt(motion2),
                       tilt_sigma_depth=np.sqrt(tilt2), motion_geom_depth_s2=geom, n_depth=int(kept.sum()))
    return out


def measurer_defaults() -> dict:
    """The current defaults of the position-error parameters (and ``motion_window_s``)."""
    import inspect

    from frontend.measure import Measurer

    sig = inspect.signature(Measurer.__init__).parameters
    return {k: float(sig[k].default) for k in POSITION_ERROR_PARAMS + ("motion_window_s", "range_disagreement_var_scale")}


def on_line_of_sight_axes(P_c: np.ndarray, e: np.ndarray, C: np.ndarray, v: np.ndarray):
    """Camera-axis errors ``e`` (N, 3), covariances ``C`` (N, 3, 3) and image motions ``v`` (N, 2)
    [m/s] of positions ``P_c`` (N, 3) on the axes of each one's line-of-sight frame
    (``frontend.measure.line_of_sight_axes``: the Measurer's ``covariance_line_of_sight`` model),
    the motion as that model takes it, (R (v_x, v_y, 0))[:2]."""
    from frontend.measure import line_of_sight_axes

    R = np.stack([line_of_sight_axes(p) for p in P_c])
    return (np.einsum("nij,nj->ni", R, e), np.einsum("nij,njk,nlk->nil", R, C, R),
            np.einsum("nij,nj->ni", R[:, :2, :2], v))


def measurer_row_inputs(seq: Sequence, window_s: float):
    """Per valid position row, what the Measurer had beside the geometry when it wrote that row's
    covariance: the image motion from the tracked detection centres
    (``frontend.measure.image_velocity_px_s`` over ``window_s``, the chunks' detections as
    detections.csv has them, as the Measurer's ``_remember_tracks`` keeps them) and the newest
    measured b_z with its written covariance (NaN before the first). The Measurer holds an
    earlier chunk's b_z in that chunk's camera axes, so on a row without a b_z of its own the
    earlier one is turned with the camera, R_now R_thenᵀ, as the Measurer's fixed camera-axis
    vector is in world axes now. Returns (row indices into ``seq.measurements``, image motion
    (N, 2) [px/s], b_z (N, 3) and its covariance (N, 3, 3) in world axes at the row's time)."""
    from frontend.measure import image_velocity_px_s

    m = seq.measurements
    dets = seq.detections
    det_t = dets["t_s"].astype(float)
    order = np.argsort(det_t, kind="stable")
    dets, det_t = dets[order], det_t[order]
    cov_bz_all = cov_from_upper(m, "cov_bz_")
    tracks: dict = {}
    rows = []
    newest_bz_row = -1
    j = 0
    for i in range(len(m)):
        t = float(m["t_s"][i])
        k = j
        while k < len(dets) and det_t[k] <= t + 1e-9:
            k += 1
        for r in dets[j:k]:
            if abs(float(r["t_s"]) - t) < 1e-6 and r["valid"] and np.isfinite(r["u_px"]) and np.isfinite(r["v_px"]):
                tracks.setdefault(int(r["prop_id"]), []).append((t, float(r["u_px"]), float(r["v_px"])))
        j = k
        oldest = t - window_s - 1e-9
        for pid in list(tracks):
            kept = [h for h in tracks[pid] if h[0] > oldest]
            if kept:
                tracks[pid] = kept
            else:
                del tracks[pid]
        bz_w = np.array([m["bz_x"][i], m["bz_y"][i], m["bz_z"][i]], float)
        if m["bz_valid"][i] and np.isfinite(bz_w).all():
            newest_bz_row = i
        if m["pos_valid"][i]:
            rows.append((i, image_velocity_px_s(tracks, t, window_s), newest_bz_row))
    idx = np.array([r[0] for r in rows], np.int64)
    v_px = np.array([r[1] for r in rows], float).reshape(-1, 2)
    src = np.array([r[2] for r in rows], np.int64)
    bz = np.full((len(rows), 3), np.nan)
    cov_bz = np.full((len(rows), 3, 3), np.nan)
    have = src >= 0
    if have.any():
        R_all = seq.gt.camera_pose_at(m["t_s"].astype(float))[0]
        turn = np.einsum("nij,nkj->nik", R_all[idx[have]], R_all[src[have]])  # R_now R_thenᵀ
        bz_src = np.column_stack([m["bz_x"], m["bz_y"], m["bz_z"]]).astype(float)[src[have]]
        bz[have] = np.einsum("nij,nj->ni", turn, bz_src)
        cov_bz[have] = np.einsum("nij,njk,nlk->nil", turn, cov_bz_all[src[have]], turn)
    return idx, v_px, bz, cov_bz


def position_error_regressors(seq: Sequence, used: dict, use_bz_cov: bool = True) -> dict:
    """The fit's samples from a frontend run: the PnP rows' errors in camera axes against the
    truth, and the regressors as the Measurer computed them — the image motion from the
    tracked detection centres (``frontend.measure.image_velocity_px_s`` over the same window,
    the chunks' detections as detections.csv has them), sin²θ by ``frontend.measure.tilt_sin2``
    from the measured b_z and its written covariance (the newest, as the Measurer holds it)
    and the written ray, Z the measured depth — and the geometric covariance's diagonal,
    recovered from the written one by undoing ``used`` (the Measurer parameters the run had;
    ``used["tilt_bz_cov"] = 0`` for a run by the Measurer before its tilt term was corrected for
    the b_z noise, commit 0921699 and earlier)
    with ``frontend.measure.position_error_added_variance``, the Measurer's own function:
    C_geom,ii = (C_cam,ii − added_i) / (scale_i + g_i |v|²), ``added`` without the g term, C_cam
    the written covariance less its range-disagreement term (:func:`without_range_disagreement`,
    ``used["range_disagreement_var_scale"]``). For a run whose Measurer had the model on the
    line-of-sight axes (``used["covariance_line_of_sight"]`` 1) the errors, the covariance and the
    image motion are taken on those axes (``frontend.measure.line_of_sight_axes``), x and y across
    the line of sight and z along it, and the fit is of that model."""
    from frontend.measure import position_error_added_variance, tilt_sin2

    cam = seq.log.meta.camera
    m = seq.measurements
    idx, v_px, bz_w, cov_bz_w = measurer_row_inputs(seq, used["motion_window_s"])
    after_warmup = m["t_s"][idx] >= seq.t_start_s + M.WARMUP_S
    idx, v_px, bz_w, cov_bz_w = idx[after_warmup], v_px[after_warmup], bz_w[after_warmup], cov_bz_w[after_warmup]
    if not len(idx):
        raise ValueError("no valid position measurements")
    pos = m[idx]
    t = pos["t_s"].astype(float)
    z = np.column_stack([pos["px"], pos["py"], pos["pz"]]).astype(float)
    pnp = np.all(np.isclose(z, np.column_stack([pos["px_pnp"], pos["py_pnp"], pos["pz_pnp"]]), atol=1e-9, rtol=0), axis=1)
    R_wc, o_wc = seq.gt.camera_pose_at(t)
    to_cam = lambda R, x: np.einsum("nji,nj->ni", R, x)  # noqa: E731
    zc = to_cam(R_wc, z - o_wc)
    e = zc - to_cam(R_wc, seq.gt.state_at(t).p - o_wc)
    ray_w = np.column_stack([pos["ray_x"], pos["ray_y"], pos["ray_z"]]).astype(float)
    C_w = without_range_disagreement(cov_from_upper(pos, "cov_p_"), range_disagreement_m(pos, ray_w), ray_w,
                                     used.get("range_disagreement_var_scale", 0.0))
    C_cam = np.einsum("nji,njk,nkl->nil", R_wc, C_w, R_wc)
    Z = zc[:, 2]
    v = v_px * np.column_stack([Z / cam.fx, Z / cam.fy])
    v[~np.isfinite(v).all(axis=1)] = 0.0
    if used.get("covariance_line_of_sight", 0.0):
        # a run with the model on the line-of-sight axes: errors, covariance and image motion on them
        e, C_cam, v = on_line_of_sight_axes(zc, e, C_cam, v)
    # frame-free: b_z, its covariance and the ray in world axes
    sin2 = tilt_sin2(bz_w, ray_w, cov_bz_w if use_bz_cov else None)
    sin2_run = tilt_sin2(bz_w, ray_w, cov_bz_w if used.get("tilt_bz_cov", 1.0) else None)
    tilt2 = sin2 * Z**2
    added = position_error_added_variance(Z, v, sin2_run, np.zeros_like(zc), used["motion_sigma_s"], used["motion_depth_sigma_s"],
                                          used["tilt_sigma_lat"], used["tilt_sigma_depth"])
    v2 = np.sum(v**2, axis=1)
    scale = np.column_stack([used["pnp_lateral_var_scale"] + used["motion_geom_lat_s2"] * v2] * 2
                            + [used["pnp_depth_var_scale"] + used["motion_geom_depth_s2"] * v2])
    c_geom = (np.diagonal(C_cam, axis1=1, axis2=2) - added) / scale
    good = pnp & np.isfinite(e).all(axis=1) & np.isfinite(c_geom).all(axis=1)
    return {"e_cam": e[good], "c_geom_diag": c_geom[good], "v_m_s": v[good], "tilt2_m2": tilt2[good],
            "n_pnp": int(good.sum()), "n_c_geom_nonpositive": int(np.sum(np.any(c_geom[good] <= 0, axis=1)))}


#: parameters ``--measurer`` cannot rebuild, and why
MEASURER_NOT_REBUILDABLE = {
    "motion_window_s": "the image-motion window also steers the body-sector fit, so it moves positions",
    "tilt_bz_cov": "it describes old frontend runs (--used), not a Measurer parameter",
    "covariance_line_of_sight": "the line-of-sight model is not covered",
}


def with_measurer_parameters(seq: Sequence, used: dict, new: dict) -> tuple[Sequence, int]:
    """``seq`` with every position row's covariance rebuilt as a Measurer with the position-error
    parameters ``new`` would have written it, from the one written by a Measurer with ``used``
    (``measurer_defaults`` keys, with ``tilt_bz_cov``), without running the frontend again: the
    positions do not depend on these parameters, only their covariance does (``motion_window_s``,
    which also steers the body-sector fit, must stay the run's).

    Per row, in camera axes (:func:`frontend.measure.position_error_covariance`, the Measurer's
    model): the geometric covariance is recovered by undoing ``used``, C_geom,ii = (C_ii −
    added_i) / (s_i + g_i |v|²) and C_geom,ij = C_ij / √(s_i s_j), with the same image motion,
    sin²θ and range the Measurer had (:func:`measurer_row_inputs`; s the ``pnp_*_var_scale`` on
    the rows whose position lies on the PnP's ray, the plain and the span-blended PnP rows, and 1
    on the span and circle rows, as the Measurer scales them), the range-disagreement term taken
    off first; then the model is applied again with ``new``. Rows whose recovered C_geom is not
    positive definite keep their written covariance. The line-of-sight model is not covered, and
    on a run with the fused b_z (``--bz fused``) only the rows with a b_z of their own are exact.
    Returns the new sequence and the number of rows rebuilt."""
    from frontend.measure import position_error_added_variance, tilt_sin2

    for name, params in (("used", used), ("new", new)):
        if params.get("covariance_line_of_sight", 0.0):
            raise ValueError(f"{name}: covariance_line_of_sight=1 is not covered (camera axes only)")
    if new["motion_window_s"] != used["motion_window_s"]:
        raise ValueError(f"motion_window_s: {MEASURER_NOT_REBUILDABLE['motion_window_s']}")
    cam = seq.log.meta.camera
    m = seq.measurements.copy()
    idx, v_px, bz_w, cov_bz_w = measurer_row_inputs(seq, used["motion_window_s"])
    pos = m[idx]
    t = pos["t_s"].astype(float)
    z = np.column_stack([pos["px"], pos["py"], pos["pz"]]).astype(float)
    ray_w = np.column_stack([pos["ray_x"], pos["ray_y"], pos["ray_z"]]).astype(float)
    R_wc, o_wc = seq.gt.camera_pose_at(t)
    d = range_disagreement_m(pos, ray_w)
    C_w = without_range_disagreement(cov_from_upper(pos, "cov_p_"), d, ray_w, used["range_disagreement_var_scale"])
    C_cam = np.einsum("nji,njk,nkl->nil", R_wc, C_w, R_wc)
    Z = np.einsum("nji,nj->ni", R_wc, z - o_wc)[:, 2]
    on_pnp = on_pnp_ray(pos, ray_w)

    def model_terms(params, v_img):
        v = v_img * np.column_stack([Z / cam.fx, Z / cam.fy])
        v[~np.isfinite(v).all(axis=1)] = 0.0
        sin2 = np.where(np.isfinite(bz_w).all(axis=1),
                        tilt_sin2(bz_w, ray_w, cov_bz_w if params.get("tilt_bz_cov", 1.0) else None), 0.0)
        added = position_error_added_variance(Z, v, sin2, np.zeros_like(z), params["motion_sigma_s"],
                                              params["motion_depth_sigma_s"], params["tilt_sigma_lat"],
                                              params["tilt_sigma_depth"])
        scale = np.where(on_pnp[:, None], np.array([params["pnp_lateral_var_scale"]] * 2 + [params["pnp_depth_var_scale"]]),
                         1.0)
        g = np.array([params["motion_geom_lat_s2"]] * 2 + [params["motion_geom_depth_s2"]])[None, :] * np.sum(v**2, axis=1)[:, None]
        return added, scale, g

    added, scale, g = model_terms(used, v_px)
    root = np.sqrt(scale)
    C_geom = C_cam / (root[:, :, None] * root[:, None, :])
    diag = np.arange(3)
    C_geom[:, diag, diag] = (C_cam[:, diag, diag] - added) / (scale + g)
    added, scale, g = model_terms(new, v_px)
    root = np.sqrt(scale)
    C_new = C_geom * (root[:, :, None] * root[:, None, :])
    C_new[:, diag, diag] += added + g * C_geom[:, diag, diag]
    C_new_w = np.einsum("nij,njk,nlk->nil", R_wc, C_new, R_wc) + new["range_disagreement_var_scale"] * range_disagreement_shape(d, ray_w)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(C_geom).all(axis=(1, 2)) & np.isfinite(C_new_w).all(axis=(1, 2))
        ok[ok] = np.all(np.linalg.eigvalsh(0.5 * (C_geom[ok] + np.swapaxes(C_geom[ok], 1, 2))) > 0, axis=1)
    rows = idx[ok]
    for a in ("xx", "xy", "xz", "yy", "yz", "zz"):
        r, c = "xyz".index(a[0]), "xyz".index(a[1])
        m[f"cov_p_{a}"][rows] = C_new_w[ok, r, c]
    return dataclasses.replace(seq, measurements=m), int(ok.sum())


# --------------------------------------------------------------------------- back-ends


def run_all(seq: Sequence, noise: factors.NoiseParams, backends=("kf", "fixed-lag", "batch"), lag_s: float = 0.5) -> dict:
    res = {}
    obs = seq.log.observer()
    for b in backends:
        start = time.perf_counter()
        run = run_backend(b, seq.log.meta, obs, seq.rpm, seq.detections, seq.measurements, lag_s=lag_s, noise=noise)
        r = evaluate_state(backend_file_stem(b), run.estimates, seq.gt, seq.t_start_s)
        res[b] = r
        res[b].wall_s = time.perf_counter() - start
        # the position–velocity covariance of each evaluated sample (for ``rescale``)
        est = run.estimates[run.estimates["t_s"] >= seq.t_start_s + M.WARMUP_S]
        res[b].pv_cov = pv_covariance(est)[np.searchsorted(est["t_s"].astype(float), r.t_s)]
    return res


RESCALE_POSITION = (0.8, 0.9, 1.0, 1.1, 1.2, 1.3)
RESCALE_VELOCITY = (0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1)


def nees_in_band_rescaled(error6: np.ndarray, cov6: np.ndarray, scale) -> float:
    """Share [%] of the samples whose 6-D position–velocity NEES is inside the 95 % χ²(6) band
    when every covariance is D C D, D = diag(``scale``) (a factor on each component's σ): what
    re-scaling the σ's by constants, after the fact, could reach. Samples with a non-finite
    error or covariance (or one not positive definite) are left out, as
    ``eval.sequence.evaluate_state`` does, through the same ``eval.metrics`` functions."""
    D = np.asarray(scale, float)
    return M.nees_in_band(M.nees_full(error6, cov6 * np.outer(D, D)[None]), 6)


def format_results(name: str, res: dict) -> str:
    # velocity in cm/s, as the README's tables: at two decimals in m/s the smoothers' 0.01–0.03 m/s
    # left ratios between runs meaningless
    lines = [f"{name}: {'backend':<10} {'px':>6} {'py':>6} {'pz':>6} [cm] {'vx':>6} {'vy':>6} {'vz':>6} [cm/s]"
             f" {'roll':>5} {'pitch':>5} [deg]  NEES-in-band %  (pos / vel / att)  mean NEES"]
    for b, r in res.items():
        p = [100 * x for x in r.pos_rmse_m]
        v = [100 * x for x in r.vel_rmse_mps]
        lines.append(
            f"{'':{len(name)}}  {b:<10} {p[0]:6.2f} {p[1]:6.2f} {p[2]:6.2f}      {v[0]:6.2f} {v[1]:6.2f} {v[2]:6.2f}"
            f"        {r.roll_rmse_deg:5.2f} {r.pitch_rmse_deg:5.2f}        {r.nees_in_band_pct:5.1f}"
            f"        ({r.nees_pos_in_band_pct:5.1f} / {r.nees_vel_in_band_pct:5.1f} / {r.nees_att_in_band_pct:5.1f})"
            f"  {r.nees_mean:7.2f}")
        lo, hi = M.chi2_band(6)
        v = r.nees[np.isfinite(r.nees)]
        below, above = 100 * np.mean(v < lo), 100 * np.mean(v > hi)
        z = np.sqrt(np.nanmean((r.error / r.sigma) ** 2, axis=0))
        lines.append(f"{'':{len(name)}}  {'':<10} NEES below band {below:.1f} %, above {above:.1f} %")
        lines.append(f"{'':{len(name)}}  {'':<10} normalised error RMS (e/σ; 1 when consistent): "
                     + " ".join(f"{c}={v:.2f}" for c, v in zip(STATE_COMPONENTS, z)))
    return "\n".join(lines)


def _fmt(v) -> str:
    if isinstance(v, np.ndarray):
        return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
    if isinstance(v, tuple):
        return "(" + ", ".join(_fmt(x) for x in v) + ")"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def print_fitted_coefficients(coef: dict) -> None:
    """One coefficient per line, then the Measurer call that would use them."""
    for k in POSITION_ERROR_PARAMS:
        print(f"  {k:<24} {coef[k]:.4g}")
    print("  Measurer(" + ", ".join(f"{k}={coef[k]:.3g}" for k in POSITION_ERROR_PARAMS) + ")")


def measurer_parameters_used(ap: argparse.ArgumentParser, items: list[str], used: dict, option: str = "--used") -> dict:
    """``used`` with the ``option`` NAME=VALUE items applied; a NAME not in it, or a VALUE that
    is not a number, is a usage error."""
    used = dict(used)
    for item in items:
        k, _, v = item.partition("=")
        if k not in used:
            ap.error(f"{option} {item!r}: NAME must be one of {', '.join(used)}")
        try:
            used[k] = float(v)
        except ValueError:
            ap.error(f"{option} {item!r}: VALUE must be a number")
    return used


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("command", choices=("calibrate", "evaluate", "fit", "disagreement", "rates", "rescale"),
                    help="what to do")
    ap.add_argument("pairs", nargs="+", help="LOG_DIR FE_DIR pairs (flight log, its frontend output)")
    ap.add_argument("--old", action="store_true", help="use the first (synthetic-data) defaults")
    ap.add_argument("--previous", action="store_true",
                    help="use the defaults before the measurement-bias states (white R x 40, undamped rates)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="override one NoiseParams field (exploration only; the defaults are what is reported)")
    ap.add_argument("--backends", default="kf,fixed-lag,batch", help="comma-separated back-ends (default: all)")
    ap.add_argument("--lag", type=float, default=0.5, help="fixed-lag window [s] (default: 0.5, the issue's accuracy setting)")
    ap.add_argument("--used", action="append", default=[], metavar="NAME=VALUE",
                    help="fit, disagreement: a Measurer position-error parameter the frontend run had, when not "
                         "the current default (to recover the geometric covariance from the written one); "
                         "tilt_bz_cov=0 for a run before the tilt term's b_z-noise correction, "
                         "range_disagreement_var_scale=0 for a run before that term")
    ap.add_argument("--measurer", action="append", default=[], metavar="NAME=VALUE",
                    help="calibrate, evaluate, rescale: rebuild every position row's covariance as a Measurer with "
                         "this position-error parameter would have written it (with_measurer_parameters; the run's "
                         "own parameters are the defaults unless --used says otherwise), without running the "
                         "frontend again")
    ap.add_argument("--keep", type=float, default=0.98,
                    help="fit: the trimming keeps |e| below this two-sided Gaussian quantile of the plain fit's σ (default: 0.98)")
    ap.add_argument("--geom-motion", action="store_true",
                    help="fit: add the |v|² C_geom regressor (motion_geom_*_s2; rejected on validation, see the README)")
    ap.add_argument("--weighted", type=int, default=0, metavar="N",
                    help="fit: N passes of the likelihood-weighted fit (rows / their fitted σ², Var(e²) = 2σ⁴), "
                         "so that small-error chunks weigh as much as large ones (default: 0, the unweighted fit)")
    ap.add_argument("--raw-tilt", action="store_true",
                    help="fit: regress on the sin²θ of the measured b_z uncorrected for its noise (the model "
                         "before the correction), for comparison")
    args = ap.parse_args(argv)
    if len(args.pairs) % 2:
        ap.error("give LOG_DIR FE_DIR pairs")
    noise = OLD_NOISE if args.old else PREVIOUS_NOISE if args.previous else factors.NoiseParams()
    noise = noise_params_from_items(args.set, base=noise, option="--set")
    rescaled: dict[str, list[dict]] = {}
    # drag_per_s None: each log's vehicle gives it (NoiseParams.for_vehicle)
    print("NoiseParams:", ", ".join(f"{f.name}={getattr(noise, f.name):g}" if getattr(noise, f.name) is not None
                                    else f"{f.name}=the vehicle's" for f in dataclasses.fields(noise)))
    if args.command == "disagreement":
        used = measurer_parameters_used(
            ap, args.used, {"range_disagreement_var_scale": measurer_defaults()["range_disagreement_var_scale"]})
        rows = [disagreement_rows(load(Path(log_dir), Path(fe_dir)), used["range_disagreement_var_scale"])
                for log_dir, fe_dir in zip(args.pairs[::2], args.pairs[1::2])]
        print(f"range-disagreement scale κ, pooled over {len(rows)} flight(s), {sum(len(r[1]) for r in rows)} position "
              f"rows (the run had κ = {used['range_disagreement_var_scale']:g}, backed out); per-flight columns: "
              + " ".join(r[0] for r in rows))
        print(f"  {'κ':>5} {'loglik/row':>10} {'>χ²99%':>7} {'median NIS':>10}   per flight >χ²99% [%]")
        for r in range_disagreement_scan(rows):
            print(f"  {r['scale']:5.2f} {r['loglik_per_row']:10.3f} {r['tails_pct']:6.1f}% {r['median_nis']:10.2f}   "
                  + " ".join(f"{v:.1f}" for v in r["tails_pct_per_flight"].values()))
        return 0
    if args.command == "fit" or args.measurer:
        used = measurer_parameters_used(ap, args.used, measurer_defaults() | {"tilt_bz_cov": 1.0,
                                                                              "covariance_line_of_sight": 0.0})
    if args.measurer:
        if args.command not in ("calibrate", "evaluate", "rescale"):
            ap.error("--measurer is for calibrate, evaluate and rescale")
        for item in args.measurer:
            name = item.partition("=")[0]
            if name in MEASURER_NOT_REBUILDABLE:
                ap.error(f"--measurer {item!r}: {MEASURER_NOT_REBUILDABLE[name]}; run the frontend with --measure-param instead")
        rebuilt = measurer_parameters_used(ap, args.measurer, used, option="--measurer")
        print("Measurer position-error parameters (rebuilt from the run's): "
              + ", ".join(f"{k}={v:g}" + ("" if v == used[k] else f" (run: {used[k]:g})") for k, v in rebuilt.items()))
    def fit(reg: dict) -> dict:
        return fit_position_error_model(reg["e_cam"], reg["c_geom_diag"], reg["v_m_s"], reg["tilt2_m2"], keep=args.keep,
                                        geom_motion=args.geom_motion, weighted_iterations=args.weighted)

    pooled: list[dict] = []
    for log_dir, fe_dir in zip(args.pairs[::2], args.pairs[1::2]):
        seq = load(Path(log_dir), Path(fe_dir))
        if args.measurer:
            seq, n_rebuilt = with_measurer_parameters(seq, used, rebuilt)
            print(f"{seq.name}: {n_rebuilt} of {int(seq.measurements['pos_valid'].sum())} position covariances rebuilt")
        if args.command == "fit":
            reg = position_error_regressors(seq, used, use_bz_cov=not args.raw_tilt)
            pooled.append(reg)
            coef = fit(reg)
            print(f"{seq.name}: position-error model fitted on {reg['n_pnp']} PnP rows (kept lateral "
                  f"{coef['n_lateral']} of {2 * reg['n_pnp']}, depth {coef['n_depth']}; recovered C_geom "
                  f"non-positive on {reg['n_c_geom_nonpositive']} rows); the run had "
                  + ", ".join(f"{k}={v:g}" for k, v in used.items()))
            print_fitted_coefficients(coef)
            sys.stdout.flush()
            continue
        if args.command == "rates":
            print(f"{seq.name}: the body-rate model against the truth (x, y body axes; rms / τ [s] / white density)")
            for k, v in rate_model_figures(seq, noise).items():
                print(f"  {k:<48} {_fmt(v)}")
            sys.stdout.flush()
            continue
        if args.command == "calibrate":
            print(f"{seq.name}: measurement residuals against the truth")
            for k, v in calibrate(seq, noise).items():
                print(f"  {k:<32} {_fmt(v)}")
        else:
            res = run_all(seq, noise, tuple(args.backends.split(",")), lag_s=args.lag)
            print(format_results(seq.name, res))
            if args.command == "rescale":
                for b, r in res.items():
                    rescaled.setdefault(b, []).append(
                        {(sp, sv): nees_in_band_rescaled(r.error[:, :6], r.pv_cov, [sp] * 3 + [sv] * 3)
                         for sp in RESCALE_POSITION for sv in RESCALE_VELOCITY})
        sys.stdout.flush()
    if len(pooled) > 1:
        reg = {k: np.concatenate([r[k] for r in pooled]) for k in ("e_cam", "c_geom_diag", "v_m_s", "tilt2_m2")}
        coef = fit(reg)
        print(f"pooled over {len(pooled)} flights: position-error model fitted on {len(reg['e_cam'])} PnP rows "
              f"(kept lateral {coef['n_lateral']}, depth {coef['n_depth']})")
        print_fitted_coefficients(coef)
    for b, per_flight in rescaled.items():
        grid = {key: float(np.mean([f[key] for f in per_flight])) for key in per_flight[0]}
        best = max(grid, key=grid.get)
        print(f"{b}: NEES in band [%], mean over {len(per_flight)} flight(s), with every position σ times sp and "
              f"every velocity σ times sv (1, 1: as estimated); best {grid[best]:.1f} % at sp {best[0]:g}, sv {best[1]:g}")
        print("   sp \\ sv " + " ".join(f"{sv:6g}" for sv in RESCALE_VELOCITY))
        for sp in RESCALE_POSITION:
            print(f"  {sp:8g} " + " ".join(f"{grid[(sp, sv)]:6.1f}" for sv in RESCALE_VELOCITY))
        own = [max(f.values()) for f in per_flight]
        print(f"   each flight at its own best (sp, sv) of the grid: {np.mean(own):.1f} % on the mean ("
              + ", ".join(f"{x:.1f}" for x in own) + ")")
    return 0


if __name__ == "__main__":
    run_script(main, "tune_estimators.py")
