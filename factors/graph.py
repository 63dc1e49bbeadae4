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
from .inputs import StepData
from .kf import estimate_row
from .models import bz_rate
from .params import NoiseParams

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
    W_bias_pos: np.ndarray  # (N, 3, 3) square-root information of Σ_βp (the position bias's stationary covariance)
    W_bias_pos_kf: np.ndarray  # (N, 3) the KF's diagonal form of it
    bias_bz_var: np.ndarray  # (N,) Σ_βb / I₃

    @staticmethod
    def from_steps(steps: list[StepData], t_prev: float | None = None) -> "StepArrays":
        t = np.array([s.t_s for s in steps], float)
        prev = np.r_[t[0] if t_prev is None else t_prev, t[:-1]]
        pos_ok = np.array([s.pos_ok for s in steps], bool)
        R = np.stack([s.R_pos if s.pos_ok else np.eye(3) for s in steps])
        W_pos = gf.sqrt_information(R)
        W_pos[~pos_ok] = 0.0
        bz_ok = np.array([s.bz_ok for s in steps], bool)
        W_kf = np.array([[1 / s.sigma_lat, 1 / s.sigma_lat, 1 / s.sigma_depth] if s.pos_ok else [0.0] * 3 for s in steps])
        return StepArrays(
            t_s=t,
            dt=t - prev,
            specific_thrust=np.array([s.specific_thrust for s in steps]),
            paper_rates=np.stack([s.paper_rates for s in steps]),
            torque_accel=np.stack([s.torque_accel for s in steps]),
            yaw=np.array([s.yaw for s in steps]),
            rpm_window_s=np.array([s.rpm_window_s for s in steps], float),
            rpm_centred=np.array([s.rpm_centred for s in steps], bool),
            pos_ok=pos_ok,
            z_pos=np.where(pos_ok[:, None], np.stack([s.z_pos for s in steps]), 0.0),
            W_pos=W_pos,
            W_pos_kf=W_kf,
            bz_ok=bz_ok,
            z_bz=np.where(bz_ok[:, None], np.stack([s.z_bz for s in steps]), 0.0),
            sigma_bz=np.array([s.sigma_bz if s.bz_ok else 1.0 for s in steps], float),
            flag=np.array([s.flag for s in steps], np.int8),
            **_bias_arrays(steps),
        )

    def __len__(self) -> int:
        return len(self.t_s)


def _bias_arrays(steps: list[StepData]) -> dict:
    """The measurement biases' stationary covariances as square-root informations (zeros when
    the biases are not carried: their scale is 0)."""
    n = len(steps)
    out = {"W_bias_pos": np.zeros((n, 3, 3)), "W_bias_pos_kf": np.zeros((n, 3)),
           "bias_bz_var": np.array([s.bias_bz_var for s in steps], float)}
    var_kf = np.stack([s.bias_pos_var_kf for s in steps]) if steps[0].bias_pos_var_kf is not None else None
    if var_kf is not None and np.all(var_kf > 0):
        out["W_bias_pos_kf"] = 1.0 / np.sqrt(var_kf)
        out["W_bias_pos"] = gf.sqrt_information(np.stack([s.bias_pos_cov for s in steps]))
    return out


def kf_orientation_increment(b_prev: np.ndarray, rates: np.ndarray, yaw: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """The paper KF's prediction increment u = normalise(b + ḃ Δt) − b at b (N, 3)."""
    bn = b_prev + bz_rate(b_prev, rates, yaw) * dt[:, None]
    return bn / np.linalg.norm(bn, axis=1, keepdims=True) - b_prev


def measurement_rows(model: GraphModel, noise: NoiseParams, x: np.ndarray, st: StepArrays):
    """Whitened measurement rows at the steps of ``x`` (N, m) and their Jacobians (N, m, D)."""
    lay = gf.state_layout(model, noise)
    rp, Jp = gf.position_measurement(x, st.z_pos, lay.pos_bias)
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


def step_blocks(model: GraphModel, noise: NoiseParams, x_prev: np.ndarray, x_next: np.ndarray, st: StepArrays) -> gf.Block:
    """Whitened blocks of N transitions (st describes the *next* steps; st.dt their Δt)."""
    dt = np.maximum(st.dt, MIN_DT_S)
    q_m, q_r, q_w = _process_noise_density(model, noise)
    windowed = st.rpm_window_s > 0
    inv_sqrt_dt = 1.0 / np.sqrt(dt)[:, None]
    r_m, Jp_m, Jn_m = gf.motion_prior(x_prev, x_next, dt, st.specific_thrust, couple_bz=not model.kf_linear)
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
    w_r = inv_sqrt_dt / np.sqrt(q_rows)
    if model.rotation == "torque" and not model.kf_linear and noise.rate_damping_per_s > 0:
        # the rates' exact discrete variance q (1 − φ²)/(2β) instead of q Δt
        w_r[:, 3:5] = 1.0 / np.sqrt(q_rows[:, 3:5] * gf.rate_transition(dt, noise.rate_damping_per_s)[2][:, None])
    r_r, (Jp_r, Jn_r) = gf.whiten(w_r, r_r, Jp_r, Jn_r)
    rs, Jps, Jns = [r_m, r_r], [Jp_m, Jp_r], [Jn_m, Jn_r]
    lay = gf.state_layout(model, noise)
    if lay.pos_bias is not None:
        phi = np.exp(-dt / noise.pos_bias_tau_s)
        r_b, Jp_b, Jn_b = gf.gauss_markov_prior(x_prev, x_next, lay.pos_bias, phi)
        scale = 1.0 / np.sqrt(1.0 - phi * phi)
        if model.kf_linear:
            Wb = st.W_bias_pos_kf * scale[:, None]
        else:
            Wb = st.W_bias_pos * scale[:, None, None]
        r_b, (Jp_b, Jn_b) = gf.whiten(Wb, r_b, Jp_b, Jn_b)
        rs.append(r_b), Jps.append(Jp_b), Jns.append(Jn_b)
    if lay.bz_bias is not None:
        phi = np.exp(-dt / noise.bz_bias_tau_s)
        r_b, Jp_b, Jn_b = gf.gauss_markov_prior(x_prev, x_next, lay.bz_bias, phi)
        w = 1.0 / np.sqrt((1.0 - phi * phi) * st.bias_bz_var)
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
    r, Js, Je = gf.rate_window(X_start, X_end, span, alpha_mean)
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
    a = st.specific_thrust[:, None] * x_prev[:, B] + GRAVITY_WORLD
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
    lay = gf.state_layout(model, noise)
    if lay.pos_bias is not None:
        x[:, lay.pos_bias] = np.exp(-dt / noise.pos_bias_tau_s)[:, None] * x_prev[:, lay.pos_bias]
    if lay.bz_bias is not None:
        x[:, lay.bz_bias] = np.exp(-dt / noise.bz_bias_tau_s)[:, None] * x_prev[:, lay.bz_bias]
    return x


def rows_from_states(t_s: np.ndarray, X: np.ndarray, covs: np.ndarray, flags: np.ndarray) -> list[np.ndarray]:
    """ESTIMATE_DTYPE rows of states (N, D) with covariances (N, D, D)."""
    return list(estimates_from_states(t_s, X, covs, flags))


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
    for k in range(N):
        if k < K:
            Ap = A_prev[k]
            S += Ap.T @ Ap
            g += Ap.T @ b[k]
        if not _cholesky_lower(S, L[k]):
            return False, delta
        yk = g.reshape(D, 1).copy()
        _forward_substitute(L[k], yk)
        y[k] = yk[:, 0]
        if k < K:
            An = A_next[k]
            Mk = A_prev[k].T @ An
            _forward_substitute(L[k], Mk)
            M[k] = Mk
            S = An.T @ An - Mk.T @ Mk
            g = An.T @ b[k] - Mk.T @ y[k]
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
