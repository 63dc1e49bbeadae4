"""Assembling the factors of :mod:`factors.graph_factors` step by step, vectorised.

One step k (k ≥ 1) contributes one whitened block over (x_{k−1}, x_k): the motion prior, the
rotational prior, the unit-norm constraint on b_k and the measurements at k (rows of an
unusable measurement are zero, so the block's shape is fixed and a whole log linearises in
a handful of numpy calls). Step 0 contributes the prior and its measurements.
"""

from __future__ import annotations

import math

from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np

from propsense.frames import GRAVITY_WORLD

from . import graph_factors as gf
from .graph_factors import TB, B, P, V, W, GraphModel
from .inputs import (_H_BIAS_BZ_VAR, _H_BIAS_POS_COV, _H_BIAS_POS_VAR_KF, _H_SLOW_COV, _H_SLOW_DISTINCT,
                     _H_SLOW_VAR_KF, _O_BZ_OK, _O_FLAG, _O_HOLDS, _O_POS_OK, _O_R_POS, _O_RATES, _O_SIGMA_BZ,
                     _O_SIGMA_DEPTH, _O_SIGMA_LAT, _O_T, _O_THRUST, _O_THRUST_NOISE, _O_TORQUE, _O_WINDOW, _O_YAW,
                     _O_Z_BZ, _O_Z_POS, StepData, step_vector)
from .kf import write_row_values
from .models import bz_rate
from .params import FLAG_RPM_INCOMPLETE, NoiseParams

#: Smallest Δt the graph's process noise uses (equal timestamps would make Q Δt singular).
MIN_DT_S = 1e-6


@dataclass
class StepArrays:
    """The per-step inputs of N steps, stacked."""

    t_s: np.ndarray
    dt: np.ndarray  # (N,) Δt to the previous step (0 for the first)
    specific_thrust: np.ndarray
    paper_rates: np.ndarray  # (N, 2)
    torque_accel: np.ndarray  # (N, 2)
    yaw: np.ndarray
    rpm_window_s: np.ndarray  # (N,) 0 where the RPM is instantaneous
    rpm_centred: np.ndarray
    pos_ok: np.ndarray
    z_pos: np.ndarray  # (N, 3)
    W_pos: np.ndarray  # (N, 3, 3) square-root information of the position measurement
    W_pos_kf: np.ndarray  # (N, 3) the paper KF's diag(1/σ_lat, 1/σ_lat, 1/σ_depth) in world axes
    bz_ok: np.ndarray
    z_bz: np.ndarray  # (N, 3)
    sigma_bz: np.ndarray  # (N,) σ_m of each b_z component (1 where there is no b_z)
    flag: np.ndarray
    thrust_noise_density: np.ndarray  # (N,) StepData.thrust_noise_density [m²/s³]
    W_bias_pos: np.ndarray  # (N, 3, 3) square-root information of Σ_βp (the position bias's stationary covariance)
    W_bias_pos_kf: np.ndarray  # (N, 3) the KF's diagonal form of it
    W_bias_pos_slow: np.ndarray  # (N, 3, 3) the same of the slow bias's shape (StepData.bias_pos_slow_cov)
    W_bias_pos_slow_kf: np.ndarray  # (N, 3)
    bias_bz_var: np.ndarray  # (N,) Σ_βb / I₃
    R_pos: np.ndarray  # (N, 3, 3) the position measurement's world covariance (I where there is none)
    bias_pos_cov: np.ndarray  # (N, 3, 3) Σ_βp (I where not carried)
    bias_pos_slow_cov: np.ndarray  # (N, 3, 3) the slow bias's shape (StepData.slow_bias_cov; I where not carried)

    @staticmethod
    def from_steps(steps: list[StepData], t_prev: float | None = None) -> "StepArrays":
        """The steps stacked (:meth:`from_vectors` of their :func:`~factors.inputs.step_vector`)."""
        return StepArrays.from_vectors(np.stack([step_vector(s) for s in steps]),
                                       np.array([s.rpm_centred for s in steps], bool), t_prev)

    @staticmethod
    def from_vectors(V: np.ndarray, rpm_centred: np.ndarray, t_prev: float | None = None) -> "StepArrays":
        """N conditioned steps' vectors (N, n) (:meth:`factors.inputs.InputConditioner.vector`)
        stacked into the arrays, vectorised; ``rpm_centred`` (N,) their RPM's stamping."""
        V = np.atleast_2d(np.asarray(V, float))
        N, h = len(V), _O_HOLDS
        t = V[:, _O_T].copy()
        prev = np.r_[t[0] if t_prev is None else t_prev, t[:-1]]
        pos_ok, bz_ok = V[:, _O_POS_OK] > 0, V[:, _O_BZ_OK] > 0
        R = np.where(pos_ok[:, None, None], V[:, _O_R_POS:_O_R_POS + 9].reshape(N, 3, 3), np.eye(3))
        W_pos = gf.sqrt_information(R)
        W_pos[~pos_ok] = 0.0
        sig_lat, sig_depth = V[:, _O_SIGMA_LAT], V[:, _O_SIGMA_DEPTH]
        with np.errstate(divide="ignore", invalid="ignore"):
            W_kf = np.where(pos_ok[:, None], 1.0 / np.column_stack([sig_lat, sig_lat, sig_depth]), 0.0)
        var_kf = V[:, h + _H_BIAS_POS_VAR_KF:h + _H_BIAS_POS_VAR_KF + 3]
        slow_var_kf = V[:, h + _H_SLOW_VAR_KF:h + _H_SLOW_VAR_KF + 3]
        bias_cov = V[:, h + _H_BIAS_POS_COV:h + _H_BIAS_POS_COV + 9].reshape(N, 3, 3)
        slow_cov = V[:, h + _H_SLOW_COV:h + _H_SLOW_COV + 9].reshape(N, 3, 3)
        return StepArrays(
            t_s=t,
            dt=t - prev,
            specific_thrust=V[:, _O_THRUST].copy(),
            paper_rates=V[:, _O_RATES:_O_RATES + 2].copy(),
            torque_accel=V[:, _O_TORQUE:_O_TORQUE + 2].copy(),
            yaw=V[:, _O_YAW].copy(),
            rpm_window_s=V[:, _O_WINDOW].copy(),
            rpm_centred=np.asarray(rpm_centred, bool).reshape(N),
            pos_ok=pos_ok,
            z_pos=np.where(pos_ok[:, None], V[:, _O_Z_POS:_O_Z_POS + 3], 0.0),
            W_pos=W_pos,
            W_pos_kf=W_kf,
            bz_ok=bz_ok,
            z_bz=np.where(bz_ok[:, None], V[:, _O_Z_BZ:_O_Z_BZ + 3], 0.0),
            sigma_bz=np.where(bz_ok, V[:, _O_SIGMA_BZ], 1.0),
            flag=V[:, _O_FLAG].astype(np.int8),
            thrust_noise_density=V[:, _O_THRUST_NOISE].copy(),
            R_pos=R,
            bias_pos_cov=bias_cov.copy(),
            bias_pos_slow_cov=slow_cov.copy(),
            **_bias_arrays(var_kf, bias_cov, slow_var_kf, slow_cov, bool(np.any(V[:, h + _H_SLOW_DISTINCT] > 0)),
                           V[:, h + _H_BIAS_BZ_VAR].copy()),
        )

    def __len__(self) -> int:
        return len(self.t_s)


def _bias_arrays(var_kf: np.ndarray, cov: np.ndarray, slow_var_kf: np.ndarray, slow_cov: np.ndarray,
                 slow_distinct: bool, bias_bz_var: np.ndarray) -> dict:
    """The measurement biases' stationary covariances as square-root informations (zeros when
    the biases are not carried: their variance is 0); the slow bias's the fast one's unless
    its shape differs at some step (``slow_distinct``)."""
    n = len(var_kf)
    out = {"W_bias_pos": np.zeros((n, 3, 3)), "W_bias_pos_kf": np.zeros((n, 3)),
           "W_bias_pos_slow": np.zeros((n, 3, 3)), "W_bias_pos_slow_kf": np.zeros((n, 3)), "bias_bz_var": bias_bz_var}
    if np.all(var_kf > 0):
        out["W_bias_pos_kf"] = 1.0 / np.sqrt(var_kf)
        out["W_bias_pos"] = gf.sqrt_information(cov)
        if not slow_distinct:
            out["W_bias_pos_slow"], out["W_bias_pos_slow_kf"] = out["W_bias_pos"], out["W_bias_pos_kf"]
        else:
            out["W_bias_pos_slow_kf"] = 1.0 / np.sqrt(slow_var_kf)
            out["W_bias_pos_slow"] = gf.sqrt_information(slow_cov)
    return out


def kf_orientation_increment(b_prev: np.ndarray, rates: np.ndarray, yaw: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """The paper KF's prediction increment u = normalise(b + ḃ Δt) − b at b (N, 3)."""
    bn = b_prev + bz_rate(b_prev, rates, yaw) * dt[:, None]
    return bn / np.linalg.norm(bn, axis=1, keepdims=True) - b_prev


def measurement_rows(model: GraphModel, noise: NoiseParams, x: np.ndarray, st: StepArrays):
    """Whitened measurement rows at the steps of ``x`` (N, m) and their Jacobians (N, m, D)."""
    lay = gf.state_layout(model, noise)
    rp, Jp = gf.position_measurement(x, st.z_pos, lay.pos_bias, lay.pos_bias_slow)
    rp, (Jp,) = gf.whiten(st.W_pos_kf if model.kf_linear else st.W_pos, rp, Jp)
    rb, Jb = gf.unit_normal_measurement(x, st.z_bz, lay.bz_bias)
    wb = np.where(st.bz_ok, 1.0 / st.sigma_bz, 0.0)[:, None] * np.ones(3)
    rb, (Jb,) = gf.whiten(wb, rb, Jb)
    if not model.kf_linear and noise.robust_huber_k > 0:  # Huber IRLS (smoothers only, see graph_factors)
        wp, wb_ = gf.huber_sqrt_weights(rp, noise.robust_huber_k), gf.huber_sqrt_weights(rb, noise.robust_huber_k)
        rp, Jp, rb, Jb = rp * wp[:, None], Jp * wp[:, None, None], rb * wb_[:, None], Jb * wb_[:, None, None]
    rows_r, rows_J = [rp, rb], [Jp, Jb]
    if not model.kf_linear:
        ru, Ju = gf.unit_norm(x)
        ru, (Ju,) = gf.whiten(np.full(1, 1.0 / noise.sigma_unit_norm), ru, Ju)
        rows_r.append(ru)
        rows_J.append(Ju)
    return np.concatenate(rows_r, axis=1), np.concatenate(rows_J, axis=1)


def rate_noise_density(noise: NoiseParams, flag):
    """The body rates' angular-acceleration density of a step (or of each, ``flag`` an array):
    ``q_rate_blind`` where a substituted speed zeroed the torque (``FLAG_RPM_INCOMPLETE``), else
    ``q_rate``."""
    if isinstance(flag, (int, np.integer)):  # one step: the fixed-lag's per-chunk path, without numpy's overhead
        return noise.q_rate_blind if int(flag) & FLAG_RPM_INCOMPLETE else noise.q_rate
    return np.where((np.asarray(flag) & FLAG_RPM_INCOMPLETE) != 0, noise.q_rate_blind, noise.q_rate)


@lru_cache(maxsize=16)
def _process_noise_density(model: GraphModel, noise: NoiseParams) -> tuple[np.ndarray, np.ndarray]:
    """Per-row noise densities q of the motion prior and of the rotational prior (Σ = q Δt)."""
    q_m = np.r_[np.full(3, noise.q_pos), np.full(3, noise.q_vel)]
    if model.rotation == "torque" and not model.kf_linear:
        q_r = np.r_[np.full(3, noise.q_bz_torque), np.full(2, noise.q_rate), np.full(2, noise.q_torque_bias)]
        q_w = q_r.copy()
        q_w[3:5] = noise.q_rate_windowed
    else:
        q_r = q_w = np.full(3, noise.q_bz)
    return q_m, q_r, q_w


def step_blocks(model: GraphModel, noise: NoiseParams, x_prev: np.ndarray, x_next: np.ndarray, st: StepArrays,
                compiled: bool = True) -> gf.Block:
    """Whitened blocks of N transitions (st describes the *next* steps; st.dt their Δt).

    For the torque model without RPM windows (the batch's default) the blocks come from the
    fixed-lag's compiled one-step kernel run over every step (:func:`torque_blocks`; the same
    expressions, equal to rounding, tests/factors/test_estimator_fast_paths.py); ``compiled``
    False forces the vectorised expressions below, which every other model takes."""
    if compiled and len(st) and model.rotation == "torque" and not model.kf_linear and not np.any(st.rpm_window_s > 0):
        return torque_blocks(model, noise, x_prev, x_next, st)
    dt = np.maximum(st.dt, MIN_DT_S)
    q_m, q_r, q_w = _process_noise_density(model, noise)
    windowed = st.rpm_window_s > 0
    inv_sqrt_dt = 1.0 / np.sqrt(dt)[:, None]
    lay = gf.state_layout(model, noise)
    r_m, Jp_m, Jn_m = gf.motion_prior(x_prev, x_next, dt, st.specific_thrust, couple_bz=not model.kf_linear,
                                      drag_per_s=noise.drag, accel_bias=lay.accel_bias)
    q_hole = st.thrust_noise_density
    if np.any(q_hole > 0):
        W_m = gf.motion_prior_sqrt_information(x_prev, dt, q_m[0], q_m[3], q_hole)
        r_m, (Jp_m, Jn_m) = gf.whiten(W_m, r_m, Jp_m, Jn_m)
    else:
        r_m, (Jp_m, Jn_m) = gf.whiten(inv_sqrt_dt / np.sqrt(q_m), r_m, Jp_m, Jn_m)
    if model.kf_linear:
        u = kf_orientation_increment(x_prev[:, B], st.paper_rates, st.yaw, dt)
        r_r, Jp_r, Jn_r = gf.rotation_prior_kf_linear(x_prev, x_next, u)
    elif model.rotation == "paper":
        r_r, Jp_r, Jn_r = gf.rotation_prior_paper(x_prev, x_next, dt, st.paper_rates, st.yaw)
    else:
        # with a windowed RPM the torque enters through the window factors instead
        alpha = np.where(windowed[:, None], 0.0, st.torque_accel)
        r_r, Jp_r, Jn_r = gf.rotation_prior_torque(x_prev, x_next, dt, alpha, st.yaw, noise.rate_damping_per_s)
    q_rows = np.where(windowed[:, None], q_w[None, :], q_r[None, :])
    if model.rotation == "torque" and not model.kf_linear:
        q_rows[~windowed, 3:5] = rate_noise_density(noise, st.flag[~windowed])[:, None]
    w_r = inv_sqrt_dt / np.sqrt(q_rows)
    if model.rotation == "torque" and not model.kf_linear and noise.rate_damping_per_s > 0:
        # the rates' exact discrete variance q (1 − φ²)/(2β) instead of q Δt
        w_r[:, 3:5] = 1.0 / np.sqrt(q_rows[:, 3:5] * gf.rate_transition(dt, noise.rate_damping_per_s)[2][:, None])
    r_r, (Jp_r, Jn_r) = gf.whiten(w_r, r_r, Jp_r, Jn_r)
    rs, Jps, Jns = [r_m, r_r], [Jp_m, Jp_r], [Jn_m, Jn_r]

    def position_bias_block(sl: slice, tau_s: float, ratio: float, W: np.ndarray, W_kf: np.ndarray) -> None:
        # Σ = ratio × the shape whose square-root information is W (W_kf in the KF's form)
        phi = np.exp(-dt / tau_s)
        r_b, Jp_b, Jn_b = gf.gauss_markov_prior(x_prev, x_next, sl, phi)
        scale = 1.0 / np.sqrt((1.0 - phi * phi) * ratio)
        Wb = (W_kf * scale[:, None]) if model.kf_linear else (W * scale[:, None, None])
        r_b, (Jp_b, Jn_b) = gf.whiten(Wb, r_b, Jp_b, Jn_b)
        rs.append(r_b), Jps.append(Jp_b), Jns.append(Jn_b)

    if lay.pos_bias is not None:
        position_bias_block(lay.pos_bias, noise.pos_bias_tau_s, 1.0, st.W_bias_pos, st.W_bias_pos_kf)
    if lay.bz_bias is not None:
        phi = np.exp(-dt / noise.bz_bias_tau_s)
        r_b, Jp_b, Jn_b = gf.gauss_markov_prior(x_prev, x_next, lay.bz_bias, phi)
        w = 1.0 / np.sqrt((1.0 - phi * phi) * st.bias_bz_var)
        r_b, (Jp_b, Jn_b) = gf.whiten(w[:, None] * np.ones(3), r_b, Jp_b, Jn_b)
        rs.append(r_b), Jps.append(Jp_b), Jns.append(Jn_b)
    if lay.pos_bias_slow is not None:
        position_bias_block(lay.pos_bias_slow, noise.pos_bias_slow_tau_s, noise.pos_bias_slow_ratio,
                            st.W_bias_pos_slow, st.W_bias_pos_slow_kf)
    if lay.accel_bias is not None:
        phi = np.exp(-dt / noise.accel_bias_tau_s)
        r_b, Jp_b, Jn_b = gf.gauss_markov_prior(x_prev, x_next, lay.accel_bias, phi)
        w = 1.0 / (noise.accel_bias_sigma * np.sqrt(1.0 - phi * phi))
        r_b, (Jp_b, Jn_b) = gf.whiten(w[:, None] * np.ones(3), r_b, Jp_b, Jn_b)
        rs.append(r_b), Jps.append(Jp_b), Jns.append(Jn_b)
    r_z, Jn_z = measurement_rows(model, noise, x_next, st)
    r = np.concatenate(rs + [r_z], axis=1)
    A_prev = np.concatenate(Jps + [np.zeros_like(Jn_z)], axis=1)
    A_next = np.concatenate(Jns + [Jn_z], axis=1)
    return gf.Block(A_prev, A_next, -r)


def window_pairs(t_s: np.ndarray, window_s: np.ndarray, centred: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every step with a windowed RPM, the states nearest the window's start and end.

    Returns (k, start, end) index arrays; steps whose window reaches outside the log, or
    spans fewer than one step, are left out.
    """
    k = np.flatnonzero(window_s > 0)
    half = np.where(centred[k], 0.5 * window_s[k], 0.0)
    t_end = t_s[k] + half
    t_start = t_end - window_s[k]
    start = np.clip(np.searchsorted(t_s, t_start), 0, len(t_s) - 1)
    end = np.clip(np.searchsorted(t_s, t_end), 0, len(t_s) - 1)
    # nearest, not next: step back where the previous sample is closer
    for idx, tq in ((start, t_start), (end, t_end)):
        prev = np.maximum(idx - 1, 0)
        closer = np.abs(t_s[prev] - tq) < np.abs(t_s[idx] - tq)
        idx[closer] = prev[closer]
    inside = (t_start >= t_s[0] - 1e-9) & (t_end <= t_s[-1] + 1e-9) & (end > start)
    return k[inside], start[inside], end[inside]


def window_blocks(noise: NoiseParams, X_start: np.ndarray, X_end: np.ndarray, span: np.ndarray,
                  alpha_mean: np.ndarray) -> gf.Block:
    """Whitened RPM-window factors (see :func:`factors.graph_factors.rate_window`)."""
    r, Js, Je = gf.rate_window(X_start, X_end, span, alpha_mean, noise.rate_damping_per_s)
    r, (Js, Je) = gf.whiten(np.full(2, 1.0 / noise.sigma_window_rate), r, Js, Je)
    return gf.Block(Js, Je, -r)


def prior_rows(model: GraphModel, noise: NoiseParams, x0: np.ndarray, prior_mean: np.ndarray,
               prior_cov: np.ndarray, st0: StepArrays) -> tuple[np.ndarray, np.ndarray]:
    """Whitened unary rows at the first state: its prior and its measurements. (A (m, D), b (m,))."""
    W0 = gf.sqrt_information(prior_cov)
    A = [W0]
    r = [W0 @ (x0 - prior_mean)]
    r_z, J_z = measurement_rows(model, noise, x0[None, :], st0)
    A.append(J_z[0])
    r.append(r_z[0])
    return np.concatenate(A, axis=0), -np.concatenate(r)


def predict_state(model: GraphModel, noise: NoiseParams, x_prev: np.ndarray, st: StepArrays) -> np.ndarray:
    """The models' mean prediction of the next states (N, D), for initial guesses."""
    dt = st.dt
    x = np.empty_like(x_prev)
    lay = gf.state_layout(model, noise)
    a = st.specific_thrust[:, None] * x_prev[:, B] + GRAVITY_WORLD - noise.drag * x_prev[:, V]
    if lay.accel_bias is not None:
        a = a + x_prev[:, lay.accel_bias]
    x[:, P] = x_prev[:, P] + x_prev[:, V] * dt[:, None] + 0.5 * a * (dt * dt)[:, None]
    x[:, V] = x_prev[:, V] + a * dt[:, None]
    if model.rotation == "torque":
        rates = x_prev[:, W]
        alpha = np.where((st.rpm_window_s > 0)[:, None], 0.0, st.torque_accel)
        phi, gain, _ = gf.rate_transition(dt, noise.rate_damping_per_s)
        x[:, W] = phi[:, None] * rates + (alpha + x_prev[:, TB]) * gain[:, None]
        x[:, TB] = x_prev[:, TB]
    else:
        rates = st.paper_rates
    bn = x_prev[:, B] + bz_rate(x_prev[:, B], rates, st.yaw) * dt[:, None]
    x[:, B] = bn / np.linalg.norm(bn, axis=1, keepdims=True)
    for sl, tau_s in ((lay.pos_bias, noise.pos_bias_tau_s), (lay.bz_bias, noise.bz_bias_tau_s),
                      (lay.pos_bias_slow, noise.pos_bias_slow_tau_s), (lay.accel_bias, noise.accel_bias_tau_s)):
        if sl is not None:
            x[:, sl] = np.exp(-dt / tau_s)[:, None] * x_prev[:, sl]
    return x


def estimates_from_states(t_s: np.ndarray, X: np.ndarray, covs: np.ndarray, flags: np.ndarray) -> np.ndarray:
    """ESTIMATE_DTYPE array of states (N, D) with covariances (N, D, D), vectorised.

    Roll and pitch by the yaw-free decomposition, their σ by first-order propagation of the
    b_z covariance (the same as :func:`factors.kf.estimate_row`)."""
    from propsense.records import ESTIMATE_DTYPE, set_pv_covariance

    N = len(t_s)
    out = np.zeros(N, ESTIMATE_DTYPE)
    b = X[:, B]
    bx, by, bz = b[:, 0], b[:, 1], b[:, 2]
    n2 = np.maximum(bx * bx + bz * bz, 1e-24)
    n = np.sqrt(n2)
    r2 = n2 + by * by
    roll = np.arcsin(np.clip(-by / np.sqrt(r2), -1.0, 1.0))
    pitch = np.arctan2(bx, bz)
    k = by / r2
    J = np.zeros((N, 2, 3))
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = k * bx / n, (k * by - 1.0) / n, k * bz / n
    J[:, 1, 0], J[:, 1, 2] = bz / n2, -bx / n2
    Cb = covs[:, B, B]
    var_rp = np.einsum("nij,njk,nik->ni", J, Cb, J)
    var = np.maximum(np.diagonal(covs, axis1=1, axis2=2)[:, 0:6], 0.0)
    out["t_s"] = t_s
    for i, c in enumerate(("px", "py", "pz", "vx", "vy", "vz")):
        out[c] = X[:, i]
        out[f"{c}_sigma"] = np.sqrt(var[:, i])
    out["roll_deg"], out["pitch_deg"] = np.degrees(roll), np.degrees(pitch)
    out["roll_deg_sigma"] = np.degrees(np.sqrt(np.maximum(var_rp[:, 0], 0.0)))
    out["pitch_deg_sigma"] = np.degrees(np.sqrt(np.maximum(var_rp[:, 1], 0.0)))
    out["flag"] = flags
    set_pv_covariance(out, covs)
    return out


# --------------------------------------------------------------------------- chain solver
#
# The batch graph without RPM-window factors is a chain: a unary block on x_0 and one block
# per step over (x_{k−1}, x_k). Its normal equations H δ = g (H = AᵀA, g = Aᵀb of the whitened
# rows ‖A δ − b‖²) are block tridiagonal, and the block Cholesky factorisation H = L Lᵀ along the
# chain is what GTSAM's multifrontal Cholesky does on it (one clique per state), without the
# per-factor Python objects: L has diagonal blocks L_k and sub-diagonal blocks M_kᵀ,
#   S_0 = H_00,  L_k L_kᵀ = S_k,  M_k = L_k⁻¹ H_{k,k+1},  S_{k+1} = H_{k+1,k+1} − M_kᵀ M_k,
#   y_k = L_k⁻¹ (g_k − M_{k−1}ᵀ y_{k−1}),  δ_k = L_k⁻ᵀ (y_k − M_k δ_{k+1}),
# and the marginal covariances (the diagonal blocks of H⁻¹) follow backwards, RTS-like:
#   Σ_{N−1} = L_{N−1}⁻ᵀ L_{N−1}⁻¹,  Σ_k = L_k⁻ᵀ (I + M_k Σ_{k+1} M_kᵀ) L_k⁻¹.


@numba.njit(cache=True)
def _cholesky_lower(S, L):
    """L Lᵀ = S (lower, in ``L``); False when a pivot is not positive (S not positive definite)."""
    n = S.shape[0]
    for j in range(n):
        d = S[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not (d > 0.0) or not math.isfinite(d):
            return False
        ljj = math.sqrt(d)
        L[j, j] = ljj
        for i in range(j + 1, n):
            v = S[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / ljj
        for i in range(j):
            L[i, j] = 0.0
    return True


@numba.njit(cache=True)
def _forward_substitute(L, B):
    """L⁻¹ B for lower-triangular L and B (n, m), in place in B."""
    n, m = B.shape
    for i in range(n):
        inv = 1.0 / L[i, i]
        for c in range(m):
            v = B[i, c]
            for k in range(i):
                v -= L[i, k] * B[k, c]
            B[i, c] = v * inv


@numba.njit(cache=True)
def _backward_substitute_t(L, v):
    """L⁻ᵀ v for lower-triangular L and v (n,), in place."""
    n = v.shape[0]
    for i in range(n - 1, -1, -1):
        s = v[i]
        for k in range(i + 1, n):
            s -= L[k, i] * v[k]
        v[i] = s / L[i, i]


@numba.njit(cache=True)
def _row_nonzeros(A, cols, counts):
    """For each row i of A (m, D): its non-zero columns in ``cols[i, :counts[i]]``."""
    m, D = A.shape
    for i in range(m):
        c = 0
        for j in range(D):
            if A[i, j] != 0.0:
                cols[i, c] = j
                c += 1
        counts[i] = c


@numba.njit(cache=True)
def _add_gram(A, ca, na, B, cb, nb, out):
    """out += Aᵀ B over the rows' non-zero entries (``_row_nonzeros`` of A and B): a step's
    whitened rows each touch a few of the state's columns (a bias prior its own three), so
    this is several times fewer products than the dense Aᵀ B."""
    for i in range(A.shape[0]):
        for p in range(na[i]):
            j = ca[i, p]
            a = A[i, j]
            for q in range(nb[i]):
                k = cb[i, q]
                out[j, k] += a * B[i, k]


@numba.njit(cache=True)
def _add_At_b(A, ca, na, b, out):
    """out += Aᵀ b over the rows' non-zero entries."""
    for i in range(A.shape[0]):
        for p in range(na[i]):
            j = ca[i, p]
            out[j] += A[i, j] * b[i]


@numba.njit(cache=True)
def _step_grams(Ap, An, work):
    """The Gram blocks of one step's whitened rows A_p δ_{k−1} + A_n δ_k, (A_pᵀA_p, A_pᵀA_n,
    A_nᵀA_n), into the buffers of ``work`` (:func:`_gram_work`; overwritten by the next call),
    which also keep each row's non-zero columns for the Aᵀb products that follow."""
    cp, n_p, cn, n_n, PP, PN, NN = work
    _row_nonzeros(Ap, cp, n_p)
    _row_nonzeros(An, cn, n_n)
    PP[:, :] = 0.0
    PN[:, :] = 0.0
    NN[:, :] = 0.0
    _add_gram(Ap, cp, n_p, Ap, cp, n_p, PP)
    _add_gram(Ap, cp, n_p, An, cn, n_n, PN)
    _add_gram(An, cn, n_n, An, cn, n_n, NN)
    return PP, PN, NN


@numba.njit(cache=True)
def _gram_work(m, D):
    """Buffers for :func:`_step_grams` of blocks with m rows over D columns."""
    return (np.empty((m, D), np.int64), np.empty(m, np.int64), np.empty((m, D), np.int64), np.empty(m, np.int64),
            np.empty((D, D)), np.empty((D, D)), np.empty((D, D)))


@numba.njit(cache=True)
def chain_solve(U0, g0, A_prev, A_next, b, L, M):
    """Solve the chain's normal equations by block Cholesky (see the comment above).

    ``U0`` (D, D), ``g0`` (D,): the unary rows' AᵀA and Aᵀb on x_0; ``A_prev``, ``A_next``
    (K, m, D), ``b`` (K, m): the whitened step blocks over (x_k, x_{k+1}), K = N − 1.
    Fills the factorisation ``L`` (N, D, D), ``M`` (K, D, D); returns (ok, δ (N, D)).
    ok is False when a pivot is not positive (then δ is undefined)."""
    K = A_prev.shape[0]
    N = K + 1
    D = U0.shape[0]
    y = np.zeros((N, D))
    delta = np.zeros((N, D))
    S = U0.copy()
    g = g0.copy()
    work = _gram_work(A_prev.shape[1] if K > 0 else 0, D)
    cp, n_p, cn, n_n = work[:4]
    for k in range(N):
        if k < K:
            PP, Mk, NN = _step_grams(A_prev[k], A_next[k], work)
            S += PP
            _add_At_b(A_prev[k], cp, n_p, b[k], g)
        if not _cholesky_lower(S, L[k]):
            return False, delta
        yk = g.reshape(D, 1).copy()
        _forward_substitute(L[k], yk)
        y[k] = yk[:, 0]
        if k < K:
            _forward_substitute(L[k], Mk)
            M[k] = Mk
            S = NN - Mk.T @ Mk
            g = -(Mk.T @ y[k])
            _add_At_b(A_next[k], cn, n_n, b[k], g)
    for k in range(N - 1, -1, -1):
        v = y[k].copy()
        if k < K:
            v -= M[k] @ delta[k + 1]
        _backward_substitute_t(L[k], v)
        delta[k] = v
    return True, delta


@numba.njit(cache=True)
def chain_covariances(L, M):
    """Marginal covariances Σ_k (N, D, D) of the factorised chain (:func:`chain_solve`)."""
    N, D = L.shape[0], L.shape[1]
    covs = np.empty((N, D, D))
    eye = np.eye(D)
    Linv = np.empty((D, D))
    for k in range(N - 1, -1, -1):
        Linv[:, :] = eye
        _forward_substitute(L[k], Linv)
        if k == N - 1:
            inner = eye.copy()
        else:
            inner = eye + M[k] @ covs[k + 1] @ M[k].T
        C = Linv.T @ inner @ Linv
        covs[k] = 0.5 * (C + C.T)
    return covs


# --------------------------------------------------------------------------- one step, compiled
#
# The fixed-lag back-end linearises one step per chunk. :func:`step_blocks` and
# :func:`predict_state` are vectorised for whole logs; called on one step they spend almost
# all their time in numpy's per-call overhead (~150 calls). The kernels below are the same
# expressions for one step of the torque model (the default; any bias states, no RPM window),
# written out; :func:`one_step` falls back to the vectorised functions for the other models.
# tests/factors/test_estimator_fast_paths.py checks them against those functions.

_GRAVITY = GRAVITY_WORLD.copy()


@numba.njit(cache=True)
def _sqrt_information3(C, W):
    """:func:`factors.graph_factors.sqrt_information_3x3` of one 3×3 (into ``W``)."""
    l00 = math.sqrt(C[0, 0])
    l10 = C[1, 0] / l00
    l20 = C[2, 0] / l00
    l11 = math.sqrt(C[1, 1] - l10 * l10)
    l21 = (C[2, 1] - l20 * l10) / l11
    l22 = math.sqrt(C[2, 2] - l20 * l20 - l21 * l21)
    W[:, :] = 0.0
    W[0, 0] = 1.0 / l00
    W[1, 1] = 1.0 / l11
    W[2, 2] = 1.0 / l22
    W[1, 0] = -l10 / (l00 * l11)
    W[2, 1] = -l21 / (l11 * l22)
    W[2, 0] = (l10 * l21 - l20 * l11) / (l00 * l11 * l22)


@numba.njit(cache=True)
def _bz_rate_one(b0, b1, b2, wx, wy, yaw, rate, J_b, J_w):
    """:func:`factors.models.bz_rate_and_jacobians` of one step (into ``rate``, ``J_b``, ``J_w``)."""
    rotate = yaw != 0.0
    c, s = math.cos(yaw), math.sin(yaw)
    if rotate:
        bx, by, bz = c * b0 + s * b1, -s * b0 + c * b1, b2
    else:
        bx, by, bz = b0, b1, b2
    n2 = max(bx * bx + bz * bz, 1e-12)
    n = math.sqrt(n2)
    r = math.sqrt(n2 + by * by)
    u0, u1, u2 = bz, 0.0, -bx
    A0, A1, A2 = (r / n) * u0, (r / n) * u1, (r / n) * u2
    C0, C1, C2 = bx * by / n, -n, bz * by / n
    rp = np.empty(3)
    rp[0], rp[1], rp[2] = wy * A0 + wx * C0, wy * A1 + wx * C1, wy * A2 + wx * C2
    dn0, dn1, dn2 = bx / n, 0.0, bz / n
    rn = r * n
    d0 = bx / rn - (r / n2) * dn0
    d1 = by / rn - (r / n2) * dn1
    d2 = bz / rn - (r / n2) * dn2
    dA = np.empty((3, 3))
    u = (u0, u1, u2)
    d = (d0, d1, d2)
    for i in range(3):
        for j in range(3):
            dA[i, j] = u[i] * d[j]
    dA[0, 2] += r / n
    dA[2, 0] -= r / n
    n3 = n2 * n
    dC = np.empty((3, 3))
    dC[0, 0] = by / n - bx * bx * by / n3
    dC[0, 1] = bx / n
    dC[0, 2] = -bx * by * bz / n3
    dC[1, 0], dC[1, 1], dC[1, 2] = -dn0, -dn1, -dn2
    dC[2, 0] = -bz * by * bx / n3
    dC[2, 1] = bz / n
    dC[2, 2] = by / n - bz * bz * by / n3
    Jbp = wy * dA + wx * dC
    Jwp = np.empty((3, 2))
    Jwp[0, 0], Jwp[1, 0], Jwp[2, 0] = C0, C1, C2
    Jwp[0, 1], Jwp[1, 1], Jwp[2, 1] = A0, A1, A2
    if not rotate:
        rate[:] = rp
        J_b[:, :] = Jbp
        J_w[:, :] = Jwp
        return
    Rz = np.zeros((3, 3))
    Rz[0, 0], Rz[0, 1], Rz[1, 0], Rz[1, 1], Rz[2, 2] = c, -s, s, c, 1.0
    rate[:] = Rz @ rp
    J_b[:, :] = Rz @ Jbp @ Rz.T
    J_w[:, :] = Rz @ Jwp


@numba.njit(cache=True)
def _rate_transition_one(dt, damping):
    if damping <= 0:
        return 1.0, dt, dt
    return math.exp(-damping * dt), -math.expm1(-damping * dt) / damping, -math.expm1(-2.0 * damping * dt) / (2.0 * damping)


@numba.njit(cache=True)
def _torque_predict(x_prev, dt, s_thrust, alpha0, alpha1, yaw, damping, pos_tau, bz_tau, pb, bb, slow_tau, ps, drag,
                    ab, ab_tau):
    """:func:`predict_state` of one step, torque model."""
    x = np.empty_like(x_prev)
    for i in range(3):
        a = s_thrust * x_prev[6 + i] + _GRAVITY[i] - drag * x_prev[3 + i]
        if ab >= 0:
            a += x_prev[ab + i]
        x[i] = x_prev[i] + x_prev[3 + i] * dt + 0.5 * a * (dt * dt)
        x[3 + i] = x_prev[3 + i] + a * dt
    phi, gain, _ = _rate_transition_one(dt, damping)
    x[9] = phi * x_prev[9] + (alpha0 + x_prev[11]) * gain
    x[10] = phi * x_prev[10] + (alpha1 + x_prev[12]) * gain
    x[11], x[12] = x_prev[11], x_prev[12]
    rate = np.empty(3)
    J_b = np.empty((3, 3))
    J_w = np.empty((3, 2))
    _bz_rate_one(x_prev[6], x_prev[7], x_prev[8], x_prev[9], x_prev[10], yaw, rate, J_b, J_w)
    b0 = x_prev[6] + rate[0] * dt
    b1 = x_prev[7] + rate[1] * dt
    b2 = x_prev[8] + rate[2] * dt
    nb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    x[6], x[7], x[8] = b0 / nb, b1 / nb, b2 / nb
    if pb >= 0:
        f = math.exp(-dt / pos_tau)
        for i in range(3):
            x[pb + i] = f * x_prev[pb + i]
    if bb >= 0:
        f = math.exp(-dt / bz_tau)
        for i in range(3):
            x[bb + i] = f * x_prev[bb + i]
    if ps >= 0:
        f = math.exp(-dt / slow_tau)
        for i in range(3):
            x[ps + i] = f * x_prev[ps + i]
    if ab >= 0:
        f = math.exp(-dt / ab_tau)
        for i in range(3):
            x[ab + i] = f * x_prev[ab + i]
    return x


@numba.njit(cache=True)
def _whiten_velocity_rows(x_prev, q_vel, q_hole, isd, r, A_prev, A_next):
    """Whiten the motion prior's velocity rows 3-5 by Σ_v = (q_vel I + q_hole b bᵀ) Δt, b the
    thrust direction at x_prev: (q_vel Δt)^-½ (I − b bᵀ) + ((q_vel + q_hole) Δt)^-½ b bᵀ."""
    b0, b1, b2 = x_prev[6], x_prev[7], x_prev[8]
    nb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    w_perp = isd / math.sqrt(q_vel)
    if not q_hole > 0 or nb < 1e-9:
        for i in range(3, 6):
            r[i] *= w_perp
            for j in range(x_prev.shape[0]):
                A_prev[i, j] *= w_perp
                A_next[i, j] *= w_perp
        return
    u = (b0 / nb, b1 / nb, b2 / nb)
    w_par = isd / math.sqrt(q_vel + q_hole)
    Wv = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            Wv[i, j] = (w_par - w_perp) * u[i] * u[j] + (w_perp if i == j else 0.0)
    rv = np.empty(3)
    for i in range(3):
        rv[i] = Wv[i, 0] * r[3] + Wv[i, 1] * r[4] + Wv[i, 2] * r[5]
    for j in range(x_prev.shape[0]):
        p0, p1, p2 = A_prev[3, j], A_prev[4, j], A_prev[5, j]
        n0, n1, n2 = A_next[3, j], A_next[4, j], A_next[5, j]
        for i in range(3):
            A_prev[3 + i, j] = Wv[i, 0] * p0 + Wv[i, 1] * p1 + Wv[i, 2] * p2
            A_next[3 + i, j] = Wv[i, 0] * n0 + Wv[i, 1] * n1 + Wv[i, 2] * n2
    for i in range(3):
        r[3 + i] = rv[i]


@numba.njit(cache=True)
def _torque_block(x_prev, x_next, dt_raw, s_thrust, alpha0, alpha1, yaw, pos_ok, z_pos, R_pos, bz_ok, z_bz,
                  sigma_bz, bias_pos_cov, bias_pos_ok, bias_bz_var, q_pos, q_vel, q_bz, q_rate, q_tb, damping,
                  pos_tau, bz_tau, sigma_unit, huber_k, pb, bb, slow_tau, ps, slow_ratio, bias_pos_slow_cov, drag,
                  q_hole, ab, ab_tau, ab_sigma, A_prev, A_next, b):
    """:func:`step_blocks` of one step, torque model without an RPM window (into A_prev, A_next
    (m, D) and b (m,)): motion prior, rotational prior, bias priors, measurements, unit norm."""
    A_prev[:, :] = 0.0
    A_next[:, :] = 0.0
    b[:] = 0.0
    dt = max(dt_raw, MIN_DT_S)
    isd = 1.0 / math.sqrt(dt)
    r = np.zeros(b.shape[0])
    # motion prior (rows 0-5)
    for i in range(3):
        a = s_thrust * x_prev[6 + i] + _GRAVITY[i] - drag * x_prev[3 + i]
        if ab >= 0:
            a += x_prev[ab + i]
            A_prev[i, ab + i] = -0.5 * dt * dt
            A_prev[3 + i, ab + i] = -dt
        r[i] = x_next[i] - x_prev[i] - x_prev[3 + i] * dt - 0.5 * a * (dt * dt)
        r[3 + i] = x_next[3 + i] - x_prev[3 + i] - a * dt
        A_prev[i, i] = -1.0
        A_prev[i, 3 + i] = -(dt - 0.5 * drag * dt * dt)
        A_prev[3 + i, 3 + i] = -(1.0 - drag * dt)
        A_prev[i, 6 + i] = -(0.5 * s_thrust * dt * dt)
        A_prev[3 + i, 6 + i] = -(s_thrust * dt)
        A_next[i, i] = 1.0
        A_next[3 + i, 3 + i] = 1.0
    for i in range(3):
        w = isd / math.sqrt(q_pos)
        r[i] *= w
        for j in range(x_prev.shape[0]):
            A_prev[i, j] *= w
            A_next[i, j] *= w
    _whiten_velocity_rows(x_prev, q_vel, q_hole, isd, r, A_prev, A_next)
    # rotational prior (rows 6-12)
    phi, gain, var_c = _rate_transition_one(dt, damping)
    rate = np.empty(3)
    J_b = np.empty((3, 3))
    J_w = np.empty((3, 2))
    _bz_rate_one(x_prev[6], x_prev[7], x_prev[8], x_prev[9], x_prev[10], yaw, rate, J_b, J_w)
    for i in range(3):
        r[6 + i] = x_next[6 + i] - x_prev[6 + i] - rate[i] * dt
        for j in range(3):
            A_prev[6 + i, 6 + j] = (-1.0 if i == j else 0.0) - J_b[i, j] * dt
        A_prev[6 + i, 9] = -J_w[i, 0] * dt
        A_prev[6 + i, 10] = -J_w[i, 1] * dt
        A_next[6 + i, 6 + i] = 1.0
    alpha = (alpha0, alpha1)
    for i in range(2):
        r[9 + i] = x_next[9 + i] - phi * x_prev[9 + i] - (alpha[i] + x_prev[11 + i]) * gain
        r[11 + i] = x_next[11 + i] - x_prev[11 + i]
        A_prev[9 + i, 9 + i] = -phi
        A_prev[9 + i, 11 + i] = -gain
        A_prev[11 + i, 11 + i] = -1.0
        A_next[9 + i, 9 + i] = 1.0
        A_next[11 + i, 11 + i] = 1.0
    for i in range(7):
        if i < 3:
            w = isd / math.sqrt(q_bz)
        elif i < 5:
            w = 1.0 / math.sqrt(q_rate * var_c) if damping > 0 else isd / math.sqrt(q_rate)
        else:
            w = isd / math.sqrt(q_tb)
        r[6 + i] *= w
        for j in range(x_prev.shape[0]):
            A_prev[6 + i, j] *= w
            A_next[6 + i, j] *= w
    row = 13
    Wm = np.empty((3, 3))
    if pb >= 0:
        if bias_pos_ok:
            _position_bias_rows(x_prev, x_next, pb, math.exp(-dt / pos_tau), 1.0, bias_pos_cov, Wm, r, A_prev,
                                A_next, row)
        row += 3
    if bb >= 0:
        f = math.exp(-dt / bz_tau)
        w = 1.0 / math.sqrt((1.0 - f * f) * bias_bz_var)
        for i in range(3):
            r[row + i] = w * (x_next[bb + i] - f * x_prev[bb + i])
            A_prev[row + i, bb + i] = -w * f
            A_next[row + i, bb + i] = w
        row += 3
    if ps >= 0:
        if bias_pos_ok:
            _position_bias_rows(x_prev, x_next, ps, math.exp(-dt / slow_tau), slow_ratio, bias_pos_slow_cov, Wm,
                                r, A_prev, A_next, row)
        row += 3
    if ab >= 0:
        f = math.exp(-dt / ab_tau)
        w = 1.0 / (ab_sigma * math.sqrt(1.0 - f * f))
        for i in range(3):
            r[row + i] = w * (x_next[ab + i] - f * x_prev[ab + i])
            A_prev[row + i, ab + i] = -w * f
            A_next[row + i, ab + i] = w
        row += 3
    # position measurement (whitened by its full square-root information), then b_z
    if pos_ok:
        _sqrt_information3(R_pos, Wm)
        rp = np.empty(3)
        for i in range(3):
            rp[i] = x_next[i] - z_pos[i]
            if pb >= 0:
                rp[i] += x_next[pb + i]
            if ps >= 0:
                rp[i] += x_next[ps + i]
        for i in range(3):
            v = 0.0
            for j in range(3):
                v += Wm[i, j] * rp[j]
                A_next[row + i, j] = Wm[i, j]
                if pb >= 0:
                    A_next[row + i, pb + j] = Wm[i, j]
                if ps >= 0:
                    A_next[row + i, ps + j] = Wm[i, j]
            r[row + i] = v
        _huber_rows(r, A_next, row, huber_k)
    row += 3
    if bz_ok:
        w = 1.0 / sigma_bz
        for i in range(3):
            v = x_next[6 + i] - z_bz[i]
            if bb >= 0:
                v += x_next[bb + i]
                A_next[row + i, bb + i] = w
            r[row + i] = w * v
            A_next[row + i, 6 + i] = w
        _huber_rows(r, A_next, row, huber_k)
    row += 3
    nb = math.sqrt(x_next[6] * x_next[6] + x_next[7] * x_next[7] + x_next[8] * x_next[8])
    w = 1.0 / sigma_unit
    r[row] = w * (nb - 1.0)
    for i in range(3):
        A_next[row, 6 + i] = w * x_next[6 + i] / max(nb, 1e-12)
    for i in range(b.shape[0]):
        b[i] = -r[i]


@numba.njit(cache=True)
def _position_bias_rows(x_prev, x_next, off, f, ratio, bias_pos_cov, Wm, r, A_prev, A_next, row):
    """The whitened Gauss–Markov prior rows β_k − f β_{k−1} of the position bias at ``off``
    (stationary covariance ``ratio`` × Σ_βp) into rows ``row``..``row + 2``."""
    _sqrt_information3(bias_pos_cov, Wm)
    scale = 1.0 / math.sqrt((1.0 - f * f) * ratio)
    for i in range(3):
        for j in range(3):
            w = Wm[i, j] * scale
            r[row + i] += w * (x_next[off + j] - f * x_prev[off + j])
            A_prev[row + i, off + j] = -w * f
            A_next[row + i, off + j] = w


@numba.njit(cache=True)
def _huber_rows(r, A, row, k):
    """Huber IRLS square-root weight on the 3 whitened rows from ``row`` (see
    :func:`factors.graph_factors.huber_sqrt_weights`): √(k/s) where s = ‖r‖ > k."""
    if k <= 0:
        return
    s = math.sqrt(r[row] * r[row] + r[row + 1] * r[row + 1] + r[row + 2] * r[row + 2])
    if math.isfinite(s) and s > k:
        w = math.sqrt(k / s)
        for i in range(row, row + 3):
            r[i] *= w
            for j in range(A.shape[1]):
                A[i, j] *= w



def block_rows(model: GraphModel, noise: NoiseParams) -> int:
    """Rows of one step's block (:func:`step_blocks`)."""
    lay = gf.state_layout(model, noise)
    rot = 7 if (model.rotation == "torque" and not model.kf_linear) else 3
    return 6 + rot + (3 if lay.pos_bias is not None else 0) + (3 if lay.bz_bias is not None else 0) + (
        3 if lay.pos_bias_slow is not None else 0) + (3 if lay.accel_bias is not None else 0) + 6 + (
        0 if model.kf_linear else 1)


@numba.njit(cache=True)
def _torque_step(x_prev, x_next, linearise_at_prediction, sv, z_pos, R_pos, z_bz, bias_pos_cov, bias_pos_slow_cov,
                 cv, A_prev, A_next, b):
    """:func:`_torque_predict` and :func:`_torque_block` in one call, their scalars packed
    (``sv`` per step: Δt, T/m, α_x, α_y, yaw, pos_ok, bz_ok, σ_bz, bias_pos_ok, Σ_βb, the
    substituted thrust's noise density, the rates' noise density (q_rate, or q_rate_blind where
    the differential is unknown);
    ``cv`` per model: q_pos, q_vel, q_bz, q_rate (not read: the step's own rate density is in
    ``sv``), q_δ, β, τ_p, τ_b, σ_unit, Huber k, bias
    offsets (β_p, β_b, β_p,slow), τ_p,slow, Σ_slow / Σ_βp, κ, the unmodelled acceleration's
    offset, τ and σ): a numba call costs per argument."""
    pb, bb, ps, ab = int(cv[10]), int(cv[11]), int(cv[12]), int(cv[16])
    x_pred = _torque_predict(x_prev, sv[0], sv[1], sv[2], sv[3], sv[4], cv[5], cv[6], cv[7], pb, bb, cv[13], ps, cv[15],
                             ab, cv[17])
    x_lin = x_pred if linearise_at_prediction else x_next
    _torque_block(x_prev, x_lin, sv[0], sv[1], sv[2], sv[3], sv[4], sv[5] > 0, z_pos, R_pos, sv[6] > 0, z_bz,
                  sv[7], bias_pos_cov, sv[8] > 0, sv[9], cv[0], cv[1], cv[2], sv[11], cv[4], cv[5], cv[6], cv[7],
                  cv[8], cv[9], pb, bb, cv[13], ps, cv[14], bias_pos_slow_cov, cv[15], sv[10], ab, cv[17], cv[18],
                  A_prev, A_next, b)
    return x_pred


@lru_cache(maxsize=16)
def torque_constants(model: GraphModel, noise: NoiseParams) -> tuple[np.ndarray, int, int]:
    """The compiled torque-model kernels' per-model constants: (``cv`` of :func:`_torque_step`,
    the rows of a step block, the state dimension). Cached; a caller linearising one step per
    chunk keeps the result and passes it to :func:`one_step` (hashing the NoiseParams for the
    cache costs ~10 µs)."""
    lay = gf.state_layout(model, noise)
    pb = lay.pos_bias.start if lay.pos_bias is not None else -1
    bb = lay.bz_bias.start if lay.bz_bias is not None else -1
    ps = lay.pos_bias_slow.start if lay.pos_bias_slow is not None else -1
    ab = lay.accel_bias.start if lay.accel_bias is not None else -1
    cv = np.array([noise.q_pos, noise.q_vel, noise.q_bz_torque, noise.q_rate, noise.q_torque_bias,
                   noise.rate_damping_per_s, noise.pos_bias_tau_s, noise.bz_bias_tau_s, noise.sigma_unit_norm,
                   float(getattr(noise, "robust_huber_k", 0.0)), pb, bb, ps, noise.pos_bias_slow_tau_s,
                   noise.pos_bias_slow_ratio, noise.drag, ab, noise.accel_bias_tau_s, noise.accel_bias_sigma], float)
    cv.setflags(write=False)
    return cv, block_rows(model, noise), lay.dim


_EYE3 = np.eye(3)


def one_step(model: GraphModel, noise: NoiseParams, x_prev: np.ndarray, s: StepData, dt: float,
             x_next: np.ndarray | None = None, constants=None) -> tuple[np.ndarray, gf.Block]:
    """The prediction of step ``s`` from ``x_prev`` and its block (A_prev, A_next (m, D), b (m,))
    linearised at (x_prev, x_next or the prediction). Compiled for the torque model with an
    instantaneous RPM (what the fixed-lag back-end runs); else :func:`predict_state` and
    :func:`step_blocks` on one step. ``constants``: :func:`torque_constants` of (model, noise),
    kept by a caller that calls this every chunk."""
    if model.rotation == "torque" and not model.kf_linear and not s.rpm_window_s > 0:
        cv, m, D = constants if constants is not None else torque_constants(model, noise)
        ta = s.torque_accel
        var_kf = s.bias_pos_var_kf
        bias_ok = var_kf is not None and var_kf[0] > 0 and var_kf[1] > 0 and var_kf[2] > 0
        sv = np.array([dt, s.specific_thrust, ta[0], ta[1], s.yaw, s.pos_ok, s.bz_ok,
                       s.sigma_bz if s.bz_ok else 1.0, bias_ok, s.bias_bz_var, s.thrust_noise_density,
                       rate_noise_density(noise, s.flag)], float)
        A_prev, A_next, b = np.empty((m, D)), np.empty((m, D)), np.empty(m)
        x_pred = _torque_step(x_prev, x_prev if x_next is None else np.ascontiguousarray(x_next, float),
                              x_next is None, sv, s.z_pos, s.R_pos, s.z_bz,
                              s.bias_pos_cov if s.bias_pos_cov is not None else _EYE3,
                              s.slow_bias_cov if s.slow_bias_cov is not None else _EYE3, cv, A_prev, A_next, b)
        return x_pred, gf.Block(A_prev, A_next, b)
    st = StepArrays.from_steps([s], s.t_s - dt)
    x_pred = predict_state(model, noise, x_prev[None], st)[0]
    x_lin = x_pred if x_next is None else x_next
    blk = step_blocks(model, noise, x_prev[None], x_lin[None], st)
    return x_pred, gf.Block(blk.A_prev[0], blk.A_next[0], blk.b[0])


@numba.njit(cache=True)
def _torque_blocks(X_prev, X_next, SV, Z_pos, R_pos, Z_bz, BP, BS, cv, A_prev, A_next, b):
    """:func:`_torque_step` of every step k (its scalars ``SV[k]``, the model's ``cv``),
    linearised at (X_prev[k], X_next[k]) into A_prev[k], A_next[k], b[k]."""
    for k in range(X_prev.shape[0]):
        _torque_step(X_prev[k], X_next[k], False, SV[k], Z_pos[k], R_pos[k], Z_bz[k], BP[k], BS[k], cv, A_prev[k],
                     A_next[k], b[k])


def torque_blocks(model: GraphModel, noise: NoiseParams, x_prev: np.ndarray, x_next: np.ndarray,
                  st: StepArrays) -> gf.Block:
    """:func:`step_blocks` of the torque model without RPM windows, compiled: the fixed-lag's
    one-step kernel over all N steps in one call (the vectorised expressions cost ~25 µs per
    step in numpy's temporaries on a 6000-step log, this a few)."""
    cv, m, D = torque_constants(model, noise)
    N = len(st)
    var_kf = st.W_bias_pos_kf
    SV = np.column_stack([st.dt, st.specific_thrust, st.torque_accel[:, 0], st.torque_accel[:, 1], st.yaw,
                          st.pos_ok, st.bz_ok, st.sigma_bz, np.all(var_kf > 0, axis=1), st.bias_bz_var,
                          st.thrust_noise_density, rate_noise_density(noise, st.flag)]).astype(float)
    A_prev, A_next, b = np.empty((N, m, D)), np.empty((N, m, D)), np.empty((N, m))
    _torque_blocks(np.ascontiguousarray(x_prev, float), np.ascontiguousarray(x_next, float), SV,
                   np.ascontiguousarray(st.z_pos, float), np.ascontiguousarray(st.R_pos, float),
                   np.ascontiguousarray(st.z_bz, float), np.ascontiguousarray(st.bias_pos_cov, float),
                   np.ascontiguousarray(st.bias_pos_slow_cov, float), cv, A_prev, A_next, b)
    return gf.Block(A_prev, A_next, b)


@numba.njit(cache=True)
def _state_row_values(t_s, x, C, out):
    """The float values of :func:`estimates_from_states` for one state (ESTIMATE_DTYPE order
    without ``flag``, see :func:`factors.kf.rows_from_values`): p, v at x[:6], b_z at x[6:9]."""
    write_row_values(t_s, x, C, x[6:9], C[6:9, 6:9], out)


def state_row(t_s: float, x: np.ndarray, C: np.ndarray, flag: int) -> np.ndarray:
    """:func:`state_rows` of one state (a 1-row ESTIMATE_DTYPE array)."""
    from .kf import ROW_VALUES, rows_from_values

    values = np.empty((1, ROW_VALUES))
    _state_row_values(float(t_s), x, C, values[0])
    return rows_from_values(values, np.array([flag]))


def state_rows(t_s, X: np.ndarray, covs: np.ndarray, flags) -> np.ndarray:
    """:func:`estimates_from_states` for a few states, compiled (no per-call numpy overhead)."""
    from .kf import ROW_VALUES, rows_from_values

    X = np.atleast_2d(np.asarray(X, float))
    covs = np.asarray(covs, float).reshape(len(X), X.shape[1], X.shape[1])
    t_s = np.atleast_1d(np.asarray(t_s, float))
    values = np.empty((len(X), ROW_VALUES))
    for i in range(len(X)):
        _state_row_values(float(t_s[i]), np.ascontiguousarray(X[i]), np.ascontiguousarray(covs[i]), values[i])
    return rows_from_values(values, np.atleast_1d(flags))


# --------------------------------------------------------------------------- window marginals


@numba.njit(cache=True)
def _lower_inverse(L, X):
    """X = L⁻¹ for lower-triangular L (into ``X``)."""
    n = L.shape[0]
    X[:, :] = 0.0
    for j in range(n):
        X[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, n):
            s = 0.0
            for k in range(j, i):
                s += L[i, k] * X[k, j]
            X[i, j] = -s / L[i, i]


@numba.njit(cache=True)
def _square_root_gaussian(R, d, x_lin, x, C):
    """x = x_lin + R⁻¹ d and C = R⁻¹ R⁻ᵀ into ``x`` and ``C``; False when R has a zero pivot
    or the result is not finite."""
    n = R.shape[0]
    for i in range(n):
        if not abs(R[i, i]) > 0.0:
            return False
    X = np.empty((n, n))
    _lower_inverse(np.ascontiguousarray(R.T), X)  # X = R⁻ᵀ
    x[:] = x_lin + X.T @ d
    C[:, :] = X.T @ X
    return np.all(np.isfinite(x)) and np.all(np.isfinite(C))


def gaussian_from_conditional(R: np.ndarray, d: np.ndarray, x_lin: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Mean and covariance of the state whose linearised density is the Gaussian conditional
    ``R δ = d`` with a unit noise model (δ = x − x_lin, R upper triangular: GTSAM's square-root
    information form, e.g. ``ISAM2.marginalFactor``): x = x_lin + R⁻¹ d, Σ = R⁻¹ R⁻ᵀ; None when
    R is singular. The covariance is formed from the triangular inverse, without squaring R's
    condition number as (RᵀR)⁻¹ would."""
    n = len(d)
    x, C = np.empty(n), np.empty((n, n))
    ok = _square_root_gaussian(np.asarray(R, float), np.asarray(d, float), np.asarray(x_lin, float), x, C)
    return (x, C) if ok else None


@numba.njit(cache=True)
def _window_covariances(A_prev, A_next, Y, P, G, valid, newest, lo):
    """Forward from ``valid`` to ``newest`` (the chain recursion of :func:`chain_solve` on the
    filtered informations Y_i: S_i = Y_i + A_p,i+1ᵀA_p,i+1 = L_i L_iᵀ, M_i = L_i⁻¹ A_p,i+1ᵀA_n,i+1,
    Y_{i+1} = A_n,i+1ᵀA_n,i+1 − M_iᵀM_i, kept with P_i = S_i⁻¹ and G_i = L_i⁻ᵀ M_i), then the
    marginal covariances backwards from the newest state (Σ = Y⁻¹) down to ``lo``:
    Σ_i = L_i⁻ᵀ (I + M_i Σ_{i+1} M_iᵀ) L_i⁻¹ = P_i + G_i Σ_{i+1} G_iᵀ.
    Returns (ok, Σ_lo..Σ_newest); ok is False when a pivot is not positive."""
    D = Y.shape[1]
    out = np.empty((newest - lo + 1, D, D))
    L = np.empty((D, D))
    X = np.empty((D, D))
    work = _gram_work(A_prev.shape[1], D)
    for i in range(valid, newest):
        PP, PN, NN = _step_grams(A_prev[i + 1], A_next[i + 1], work)
        S = Y[i] + PP
        if not _cholesky_lower(S, L):
            return False, out
        _lower_inverse(L, X)
        Mi = X @ PN
        Y[i + 1] = NN - Mi.T @ Mi
        P[i] = X.T @ X
        G[i] = X.T @ Mi
    if not _cholesky_lower(Y[newest], L):
        return False, out
    _lower_inverse(L, X)
    C = X.T @ X
    out[newest - lo] = C
    for i in range(newest - 1, lo - 1, -1):
        C = P[i] + G[i] @ C @ G[i].T
        out[i - lo] = 0.5 * (C + C.T)
    return True, out


class WindowChain:
    """The fixed-lag window's linear factors as a chain, for its marginal covariances.

    The fixed-lag graph is a chain of linear factors (a unary block where it starts, one block
    per step, each replaced when relinearised), and the marginals of its states are those of the
    block-tridiagonal normal equations (GTSAM's marginalisation of the states that left the
    window is exact for linear factors). iSAM2's ``marginalCovariance`` of a state a lag deep
    walks the Bayes tree from the root down to it after every update (~0.1 ms per clique);
    here the filtered informations are kept per step and the covariances of a whole read-out
    follow from one backward recursion (:func:`_window_covariances`).
    """

    def __init__(self, dim: int, capacity: int = 1024):
        self.dim, self.capacity = dim, capacity
        self.base = 0  # key of index 0
        self.valid = -1  # highest key whose filtered information Y is current
        self.newest = -1
        self._arrays = None

    def _alloc(self, rows: int) -> None:
        C, D = self.capacity, self.dim
        self.A_prev, self.A_next = np.zeros((C, rows, D)), np.zeros((C, rows, D))
        self.Y, self.P, self.G = np.zeros((C, D, D)), np.zeros((C, D, D)), np.zeros((C, D, D))
        self._arrays = (self.A_prev, self.A_next, self.Y, self.P, self.G)

    def reset(self, key: int, information: np.ndarray) -> None:
        """Start at ``key`` with the information of its unary factors."""
        self.base = self.valid = self.newest = key
        if self._arrays is not None:
            self.Y[0] = information

        self._start_information = np.array(information, float)

    def set_factor(self, key: int, A_prev: np.ndarray, A_next: np.ndarray, keep_from: int) -> None:
        """The (new or replacing) block of the step factor over (key − 1, key); ``keep_from``
        is the oldest key whose covariance may still be asked for."""
        if self._arrays is None:
            self._alloc(A_prev.shape[0])
            self.Y[0] = self._start_information
        if key - self.base >= self.capacity:
            self._shift(min(keep_from - 1, self.valid))
        i = key - self.base
        self.A_prev[i], self.A_next[i] = A_prev, A_next
        self.newest = max(self.newest, key)
        self.valid = min(self.valid, key - 1)

    def _shift(self, new_base: int) -> None:
        d = new_base - self.base
        if d <= 0 or self.newest - new_base + 2 > self.capacity:
            # the live span does not fit: grow
            self.capacity *= 2
            for name in ("A_prev", "A_next", "Y", "P", "G"):
                old = getattr(self, name)
                new = np.zeros((self.capacity,) + old.shape[1:])
                new[:len(old)] = old
                setattr(self, name, new)
            self._arrays = (self.A_prev, self.A_next, self.Y, self.P, self.G)
            if d <= 0:
                return
        n = self.newest - self.base + 1
        for a in self._arrays:
            a[:n - d] = a[d:n]
        self.base = new_base

    def covariances(self, lo: int, hi: int) -> np.ndarray | None:
        """Marginal covariances (hi − lo + 1, D, D) of the states lo..hi given every factor so
        far; None when the normal equations are not positive definite (or ``lo`` precedes the
        chain's start)."""
        if lo < self.base or hi > self.newest or self._arrays is None and self.newest > self.base:
            return None
        if self._arrays is None:  # only the unary factor so far
            try:
                return np.linalg.inv(self._start_information)[None]
            except np.linalg.LinAlgError:
                return None
        b = self.base
        ok, covs = _window_covariances(self.A_prev, self.A_next, self.Y, self.P, self.G,
                                       self.valid - b, self.newest - b, lo - b)
        if not ok:
            return None
        self.valid = self.newest
        return covs[:hi - lo + 1]
