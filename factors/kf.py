"""The paper's baseline: two coupled linear Kalman filters (Section III-E), exactly.

Position KF on x = [p, v] (6 states):
    a = (T/m) b̂_z + g,   F = [[I, I Δt], [0, I]],   u = [½ a Δt², a Δt]
    x ← F x + u,         P ← F P Fᵀ + Q Δt,          Q = diag(q_p I₃, q_v I₃)
    (beyond the paper, a linear drag −κ v, κ = ``NoiseParams.drag_per_s``, shared with the
    graphs: F = [[I, (Δt − κΔt²/2) I], [0, (1 − κΔt) I]]; 0 is the paper's F)
    (plus, beyond the paper, P_vv += (T/m)² P_b τ Δt: the thrust direction is the uncertain
    estimate b̂_z, whose error persists for about τ = ``thrust_dir_corr_s``; 0 is the paper's.
    P_b is the whole 3×3, whose variance along b̂_z (as large as across it: P ← P + Q Δt with an
    isotropic Q, and the re-normalisation leaves P_b alone) makes it a thrust-magnitude noise
    too, by far the largest part of the KF's vertical velocity noise; see
    ``NoiseParams.thrust_dir_corr_s``;
    and P_vv += c δa δaᵀ d Δt, δa = a_k − a(t_k − d): causal RPM describes the instant d =
    ``StepData.rpm_delay_s`` earlier, so while the acceleration changes the one used is wrong
    by about δa, for about d; c = ``rpm_staleness_scale``, off when d is 0; and P_vv += q_h Δt b̂ b̂ᵀ
    where motor speeds were substituted, q_h = ``StepData.thrust_noise_density``: the thrust is
    then wrong along its own direction, the same term as the graphs' motion prior)
    update with H = [I 0], R = diag(σ_lat², σ_lat², σ_depth²).
Orientation KF on b̂_z (3 states):
    ω_b = [k_roll (Σ_right Ω² − Σ_left Ω²), k_pitch (Σ_front Ω² − Σ_rear Ω²), 0]
    b̂ ← normalise(b̂ + (R(b̂) ω_b × b̂) Δt),   P ← P + Q_ori Δt
    update with H = I, R = σ_m² I (the ellipse normal; σ_m per measurement, see inputs).
Measurement biases (beyond the paper, on when ``NoiseParams.pos_bias_scale`` /
``bz_bias_scale`` > 0; ``NoiseParams.paper()`` turns them off): the frontend's errors are
correlated over many chunks, so each filter is augmented with a first-order Gauss–Markov
bias on its measurement, the same model the graph back-ends carry:
    x = [p, v, β_p],  β_p ← φ_p β_p,  P_ββ += (1 − φ_p²) Σ_βp,  H = [I 0 I]
    x_b = [b̂_z, β_b], β_b ← φ_b β_b,  P_ββ += (1 − φ_b²) Σ_βb,  H = [I I]
with φ = exp(−Δt/τ) and Σ_β the bias's stationary covariance (diag(σ_lat², σ_lat², σ_depth²)
of the held base covariance times ``pos_bias_scale``; ``bz_bias_scale`` σ_m² I₃).
Coupling: the thrust direction of the position prediction over (t_{k−1}, t_k] is the
orientation estimate at t_{k−1}; thrust and rates come from the RPM given at t_k (the newest
known online). b̂_z starts at hover [0, 0, 1].
"""

from __future__ import annotations

import math

import numba
import numpy as np

from propsense.config import VehicleConfig
from propsense.records import ESTIMATE_DTYPE, ESTIMATE_PV_PAIRS

from .inputs import (_H_BIAS_BZ_VAR, _H_BIAS_POS_VAR_KF, _H_SLOW_VAR_KF, _O_BZ_OK, _O_DELAY, _O_FLAG, _O_HOLDS,
                     _O_POS_OK, _O_RATES, _O_SIGMA_BZ, _O_SIGMA_DEPTH, _O_SIGMA_LAT, _O_T, _O_THRUST,
                     _O_THRUST_NOISE, _O_YAW, _O_Z_BZ, _O_Z_POS, StepData, step_data, step_vector)
from .models import (E_Z, gravity, orientation_predict_scalar, paper_orientation_predict, roll_pitch_and_jacobian,
                     roll_pitch_jacobian_scalar)
from .params import FLAG_UNOBSERVED, NoiseParams


_G = gravity()
_I3 = np.eye(3)
_POS = slice(0, 3)
_ALL3 = slice(0, 3)
_ZERO3 = np.zeros(3)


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


@numba.njit(cache=True)
def _update3(x, P, z, R, a, b, c):
    """In place: the update of :func:`kalman_update_block` (b < 0: H x = x[a:a+3]) or of
    :func:`kalman_update_sum` (H x = x[a:a+3] + x[b:b+3], and + x[c:c+3] when c ≥ 0: the
    slow position bias), with P ← P − K PHtᵀ (= K S Kᵀ),
    symmetrised. Compiled: at 100 Hz numpy's per-call overhead on 3–9-element arrays is most
    of a filter step."""
    n = x.shape[0]
    PHt = np.empty((n, 3))
    for i in range(n):
        for j in range(3):
            v = P[i, a + j]
            if b >= 0:
                v += P[i, b + j]
            if c >= 0:
                v += P[i, c + j]
            PHt[i, j] = v
    S = np.empty((3, 3))
    y = np.empty(3)
    for i in range(3):
        for j in range(3):
            v = PHt[a + i, j] + R[i, j]
            if b >= 0:
                v += PHt[b + i, j]
            if c >= 0:
                v += PHt[c + i, j]
            S[i, j] = v
        yi = z[i] - x[a + i]
        if b >= 0:
            yi -= x[b + i]
        if c >= 0:
            yi -= x[c + i]
        y[i] = yi
    s00, s01, s02 = S[0, 0], 0.5 * (S[0, 1] + S[1, 0]), 0.5 * (S[0, 2] + S[2, 0])
    s11, s12, s22 = S[1, 1], 0.5 * (S[1, 2] + S[2, 1]), S[2, 2]
    A = s11 * s22 - s12 * s12
    B = s02 * s12 - s01 * s22
    C = s01 * s12 - s02 * s11
    det = s00 * A + s01 * B + s02 * C
    Si = np.empty((3, 3))
    Si[0, 0], Si[0, 1], Si[0, 2] = A / det, B / det, C / det
    Si[1, 1], Si[1, 2] = (s00 * s22 - s02 * s02) / det, (s01 * s02 - s00 * s12) / det
    Si[2, 2] = (s00 * s11 - s01 * s01) / det
    Si[1, 0], Si[2, 0], Si[2, 1] = Si[0, 1], Si[0, 2], Si[1, 2]
    K = PHt @ Si
    for i in range(n):
        x[i] += K[i, 0] * y[0] + K[i, 1] * y[1] + K[i, 2] * y[2]
    for i in range(n):
        for j in range(i, n):
            kij = K[i, 0] * PHt[j, 0] + K[i, 1] * PHt[j, 1] + K[i, 2] * PHt[j, 2]
            kji = K[j, 0] * PHt[i, 0] + K[j, 1] * PHt[i, 1] + K[j, 2] * PHt[i, 2]
            v = 0.5 * ((P[i, j] - kij) + (P[j, i] - kji))
            P[i, j] = v
            P[j, i] = v


@numba.njit(cache=True)
def _gauss_markov_predict(x, P, off, phi, ratio, bias_var):
    """In place: the bias block at ``off`` (3 states) β ← φ β, its rows and columns of P × φ, and
    (1 − φ²) × ``ratio`` × ``bias_var`` added to its diagonal."""
    n = x.shape[0]
    for i in range(3):
        x[off + i] *= phi
    for i in range(off, off + 3):
        for j in range(n):
            P[i, j] *= phi
            P[j, i] *= phi
    for i in range(3):
        P[off + i, off + i] += (1.0 - phi * phi) * ratio * bias_var[i]


#: Accelerations the staleness term keeps (0.3 s at 100 Hz; the RPM delay is ~50 ms).
STALENESS_HISTORY = 32


@numba.njit(cache=True)
def _staleness_push(a_hist, t_hist, ring, t_s, accel, delay_s, out):
    """Push (t_s, accel) into the ring (``ring`` = [next slot, count]) and write into ``out``
    δa = accel − the newest pushed acceleration at or before t_s − delay_s (zeros when none is
    that old, or delay_s is 0): the change the causal RPM has not yet shown. Returns whether
    δa is known."""
    cap = a_hist.shape[0]
    found = -1
    if delay_s > 0:
        t_old = t_s - delay_s + 1e-9
        best = -math.inf
        for j in range(ring[1]):
            if t_hist[j] <= t_old and t_hist[j] > best:
                best, found = t_hist[j], j
    for i in range(3):
        out[i] = accel[i] - a_hist[found, i] if found >= 0 else 0.0
    k = ring[0]
    t_hist[k] = t_s
    for i in range(3):
        a_hist[k, i] = accel[i]
    ring[0] = (k + 1) % cap
    ring[1] = min(ring[1] + 1, cap)
    return found >= 0


@numba.njit(cache=True)
def _add_staleness(P, da, scale_dt):
    """P_vv += scale_dt · δa δaᵀ (velocity block of the position filter)."""
    for i in range(3):
        for j in range(3):
            P[3 + i, 3 + j] += scale_dt * da[i] * da[j]


@numba.njit(cache=True)
def _add_thrust_hole(P, b0, b1, b2, var):
    """P_vv += var · b bᵀ, b = b̂_z normalised: the substituted speeds' thrust error acts along
    the thrust direction (var = ``StepData.thrust_noise_density`` Δt)."""
    nb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    if not var > 0 or nb < 1e-9:
        return
    u = (b0 / nb, b1 / nb, b2 / nb)
    for i in range(3):
        for j in range(3):
            P[3 + i, 3 + j] += var * u[i] * u[j]


@numba.njit(cache=True)
def _predict_position(x, P, accel, dt, phi, q_pv, bias_var, Pb, thrust_var, phi_slow, slow_ratio, bias_var_slow, drag):
    """In place: x ← F x + u, P ← F P Fᵀ + diag(Q Δt) (+ thrust_var · P_b on the velocity block)
    for F = [[I, c₁I, 0, 0], [0, c₂I, 0, 0], [0, 0, φI, 0], [0, 0, 0, φ_s I]] (the bias block
    only when x has 9 states, the slow bias's, of variance slow_ratio × bias_var_slow, when 12),
    c₁ = Δt − κΔt²/2, c₂ = 1 − κΔt: the acceleration is ``accel`` (thrust and gravity) − κ v,
    κ = ``drag`` (0: the paper's F)."""
    n = x.shape[0]
    c1 = dt - 0.5 * drag * dt * dt
    c2 = 1.0 - drag * dt
    for i in range(3):
        x[i] += x[3 + i] * c1 + 0.5 * accel[i] * dt * dt
        x[3 + i] = x[3 + i] * c2 + accel[i] * dt
    for i in range(3):
        for j in range(n):
            P[i, j] += c1 * P[3 + i, j]
            P[3 + i, j] *= c2
    for i in range(n):
        for j in range(3):
            P[i, j] += c1 * P[i, 3 + j]
            P[i, 3 + j] *= c2
    if n >= 9:
        _gauss_markov_predict(x, P, 6, phi, 1.0, bias_var)
    if n == 12:
        _gauss_markov_predict(x, P, 9, phi_slow, slow_ratio, bias_var_slow)
    for i in range(6):
        P[i, i] += q_pv[i] * dt
    if thrust_var > 0:
        for i in range(3):
            for j in range(3):
                P[3 + i, 3 + j] += thrust_var * Pb[i, j]


@numba.njit(cache=True)
def _predict_orientation_cov(Pb, phi, q_dt, bias_var):
    """In place: P_b ← F P_b Fᵀ + Q with F = diag(I, φ I) (the bias block only when P_b is 6×6)."""
    n = Pb.shape[0]
    if n == 6:
        for i in range(3, 6):
            for j in range(n):
                Pb[i, j] *= phi
                Pb[j, i] *= phi
        for i in range(3, 6):
            Pb[i, i] += (1.0 - phi * phi) * bias_var
    for i in range(3):
        Pb[i, i] += q_dt


@numba.njit(cache=True)
def _kf_step(x, P, xb, Pb, predict, dt, specific_thrust, rate_x, rate_y, yaw, q_pv, thrust_dir_corr_s, phi,
             bias_pos_var, phi_slow, slow_ratio, bias_pos_var_slow, phi_b, q_bz_dt, bias_bz_var, bz_ok, z_bz, sigma_bz, pos_ok, z_pos,
             sigma_lat, sigma_depth, t_s, a_hist, t_hist, ring, rpm_delay_s, staleness_scale, drag, thrust_hole_var, out):
    """One whole :meth:`PaperKF.step` in place: predict (when ``predict``; the same operations
    as :meth:`PaperKF.predict`), update (:meth:`PaperKF.update`), and the estimate row's
    float values into ``out`` (32: t, the 8 states, their 8 σ, the 15 p–v covariances, in
    ``ESTIMATE_DTYPE`` order without ``flag``; as :func:`estimate_row`). One compiled call:
    at 100 Hz the Python and numpy call overhead of the separate steps was most of the cost."""
    if predict:
        accel = np.empty(3)
        accel[0] = specific_thrust * xb[0] + _G[0]
        accel[1] = specific_thrust * xb[1] + _G[1]
        accel[2] = specific_thrust * xb[2] + _G[2]
        thrust_var = specific_thrust * specific_thrust * thrust_dir_corr_s * dt
        _predict_position(x, P, accel, dt, phi, q_pv, bias_pos_var, Pb[0:3, 0:3].copy(), thrust_var, phi_slow,
                          slow_ratio, bias_pos_var_slow, drag)
        _add_thrust_hole(P, xb[0], xb[1], xb[2], thrust_hole_var)
        if staleness_scale > 0:
            da = np.empty(3)
            if _staleness_push(a_hist, t_hist, ring, t_s, accel, rpm_delay_s, da):
                _add_staleness(P, da, staleness_scale * rpm_delay_s * dt)
        nb0, nb1, nb2 = orientation_predict_scalar(xb[0], xb[1], xb[2], rate_x, rate_y, dt, yaw)
        xb[0], xb[1], xb[2] = nb0, nb1, nb2
        for i in range(3, xb.shape[0]):
            xb[i] *= phi_b
        _predict_orientation_cov(Pb, phi_b, q_bz_dt, bias_bz_var)
    if bz_ok:
        Rb = np.zeros((3, 3))
        for i in range(3):
            Rb[i, i] = sigma_bz * sigma_bz
        _update3(xb, Pb, z_bz, Rb, 0, 3 if xb.shape[0] == 6 else -1, -1)
    if pos_ok:
        R = np.zeros((3, 3))
        R[0, 0] = sigma_lat * sigma_lat
        R[1, 1] = sigma_lat * sigma_lat
        R[2, 2] = sigma_depth * sigma_depth
        _update3(x, P, z_pos, R, 0, 6 if x.shape[0] >= 9 else -1, 9 if x.shape[0] == 12 else -1)
    write_row_values(t_s, x, P, xb, Pb, out)


# The filters' per-model constants as one vector (PaperKF._constants), by index; a τ of 0: the
# state is not carried.
(_K_Q_PV, _K_THRUST_DIR_CORR, _K_POS_TAU, _K_SLOW_TAU, _K_SLOW_RATIO, _K_BZ_TAU, _K_Q_BZ, _K_STALENESS,
 _K_DRAG) = (0, 6, 7, 8, 9, 10, 11, 12, 13)
_N_K = 14


@numba.njit(cache=True)
def _kf_step_vector(x, P, xb, Pb, v, predict, dt, k, a_hist, t_hist, ring, out):
    """:func:`_kf_step` with the step's inputs read from the conditioned step's vector ``v``
    (:meth:`factors.inputs.InputConditioner.vector`) and the model's from ``k`` (``_K_*``):
    the same operations, without a StepData and 37 arguments to box per chunk."""
    h = _O_HOLDS
    pos_bias, slow, bz_bias = x.shape[0] >= 9, x.shape[0] == 12, xb.shape[0] == 6
    phi = math.exp(-dt / k[_K_POS_TAU]) if pos_bias else 1.0
    phi_slow = math.exp(-dt / k[_K_SLOW_TAU]) if slow else 1.0
    phi_b = math.exp(-dt / k[_K_BZ_TAU]) if bz_bias else 1.0
    zero3 = np.zeros(3)
    bias_var = v[h + _H_BIAS_POS_VAR_KF:h + _H_BIAS_POS_VAR_KF + 3] if pos_bias else zero3
    slow_var = v[h + _H_SLOW_VAR_KF:h + _H_SLOW_VAR_KF + 3] if slow else zero3
    bz_ok, pos_ok = v[_O_BZ_OK] > 0, v[_O_POS_OK] > 0
    # (numba takes no conditional expressions among this many arguments)
    sigma_bz = v[_O_SIGMA_BZ] if bz_ok else 1.0
    sigma_lat = v[_O_SIGMA_LAT] if pos_ok else 1.0
    sigma_depth = v[_O_SIGMA_DEPTH] if pos_ok else 1.0
    q_pv = k[_K_Q_PV:_K_Q_PV + 6]
    z_bz, z_pos = v[_O_Z_BZ:_O_Z_BZ + 3], v[_O_Z_POS:_O_Z_POS + 3]
    q_bz_dt, hole_var = k[_K_Q_BZ] * dt, v[_O_THRUST_NOISE] * dt
    _kf_step(x, P, xb, Pb, predict, dt, v[_O_THRUST], v[_O_RATES], v[_O_RATES + 1], v[_O_YAW], q_pv,
             k[_K_THRUST_DIR_CORR], phi, bias_var, phi_slow, k[_K_SLOW_RATIO], slow_var, phi_b, q_bz_dt,
             v[h + _H_BIAS_BZ_VAR], bz_ok, z_bz, sigma_bz, pos_ok, z_pos, sigma_lat, sigma_depth,
             v[_O_T], a_hist, t_hist, ring, v[_O_DELAY], k[_K_STALENESS], k[_K_DRAG], hole_var, out)


@numba.njit(cache=True)
def write_row_values(t_s, x, P, b, Pb, out):
    """An estimate row's float values into ``out`` (``ROW_VALUES``: t, p, v, roll, pitch [°],
    their 8 σ, the 15 p–v covariances, in ``ESTIMATE_DTYPE`` order without ``flag``) from
    x[:6] = [p, v] with covariance P[:6, :6] and the body z-axis b[:3] with covariance
    Pb[:3, :3]: roll and pitch by the paper's yaw-free decomposition, their σ by first-order
    propagation, σ_φ² = J_φ P_b J_φᵀ (:func:`factors.models.roll_pitch_and_jacobian`)."""
    roll, pitch, j00, j01, j02, j10, j11, j12 = roll_pitch_jacobian_scalar(b[0], b[1], b[2])
    J = np.empty((2, 3))
    J[0, 0], J[0, 1], J[0, 2] = j00, j01, j02
    J[1, 0], J[1, 1], J[1, 2] = j10, j11, j12
    deg = 180.0 / np.pi
    out[0] = t_s
    for i in range(6):
        out[1 + i] = x[i]
        out[9 + i] = math.sqrt(max(P[i, i], 0.0))
    out[7], out[8] = roll * deg, pitch * deg
    for a in range(2):
        v = 0.0
        for i in range(3):
            ji = 0.0
            for j in range(3):
                ji += Pb[i, j] * J[a, j]
            v += J[a, i] * ji
        out[15 + a] = math.sqrt(max(v, 0.0)) * deg
    m = 17
    for i in range(6):
        for j in range(i + 1, 6):
            out[m] = P[i, j]
            m += 1


def kalman_update_block(x: np.ndarray, P: np.ndarray, z: np.ndarray, sl: slice, R: np.ndarray):
    """Standard update with H selecting the 3 states ``sl`` (H = [I 0] or I):
    K = P Hᵀ (H P Hᵀ + R)⁻¹, x ← x + K (z − H x), P ← P − K S Kᵀ."""
    PHt = P[:, sl]
    S = PHt[sl, :] + R
    K = PHt @ inv3_sym(S)
    x = x + K @ (z - x[sl])
    P = P - K @ S @ K.T
    return x, 0.5 * (P + P.T)


def initial_prior(s: StepData, noise: NoiseParams, rate_states: bool,
                  kf_axes: bool = True, accel_bias: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """First-state prior [p, v, b_z, (ω_x, ω_y, δ_x, δ_y), (β_p), (β_b), (β_p,slow), (a_u)] and its covariance.

    p at the first position measurement when there is one (else the origin), with the wide
    ``init_sigma_pos_m`` so the first measurement decides it; v at rest; b_z at hover
    [0, 0, 1] (paper); body rates and torque bias (torque model only) at zero; measurement
    biases (when carried) at zero with their stationary covariance (the KF's world-diagonal
    form when ``kf_axes``, else the full one); the graphs' unmodelled acceleration a_u (when
    ``accel_bias``) at zero with its stationary σ² I.
    """
    p0 = s.z_pos if s.pos_ok else np.zeros(3)
    nr = 2 if rate_states else 0
    nbp = 3 if noise.pos_bias else 0
    nbb = 3 if noise.bz_bias else 0
    nbs = 3 if noise.pos_bias_slow else 0
    nab = 3 if accel_bias else 0
    x = np.r_[p0, np.zeros(3), E_Z, np.zeros(2 * nr + nbp + nbb + nbs + nab)]
    sig = np.r_[np.full(3, noise.init_sigma_pos_m), np.full(3, noise.init_sigma_vel), np.full(3, noise.init_sigma_bz),
                np.full(nr, noise.init_sigma_rate), np.full(nr, noise.init_sigma_torque_bias)]
    P = np.zeros((len(x), len(x)))
    n0 = len(sig)
    P[:n0, :n0] = np.diag(sig**2)
    if nbp:
        P[n0:n0 + 3, n0:n0 + 3] = np.diag(s.bias_pos_var_kf) if kf_axes else s.bias_pos_cov
    if nbb:
        P[n0 + nbp:n0 + nbp + 3, n0 + nbp:n0 + nbp + 3] = _I3 * s.bias_bz_var
    if nbs:
        base = np.diag(s.slow_bias_var_kf) if kf_axes else s.slow_bias_cov
        P[n0 + nbp + nbb:n0 + nbp + nbb + 3, n0 + nbp + nbb:n0 + nbp + nbb + 3] = noise.pos_bias_slow_ratio * base
    if nab:
        P[-3:, -3:] = _I3 * noise.accel_bias_sigma**2
    return x, P


def kalman_update_sum(x: np.ndarray, P: np.ndarray, z: np.ndarray, a: slice, b: slice, R: np.ndarray,
                      c: slice | None = None):
    """Update with H x = x[a] + x[b] (+ x[c]) (a state plus its measurement biases), as
    :func:`kalman_update_block`: K = P Hᵀ S⁻¹, S = H P Hᵀ + R."""
    blocks = [a, b] + ([c] if c is not None else [])
    PHt = sum(P[:, sl] for sl in blocks)
    S = sum(PHt[sl, :] for sl in blocks) + R
    K = PHt @ inv3_sym(S)
    x = x + K @ (z - sum(x[sl] for sl in blocks))
    P = P - K @ S @ K.T
    return x, 0.5 * (P + P.T)


def estimate_row(t_s: float, p, v, b, P_pv: np.ndarray, P_b: np.ndarray, flag: int) -> np.ndarray:
    """One ESTIMATE_DTYPE row; roll/pitch σ by first-order propagation of the b_z covariance."""
    roll, pitch, J = roll_pitch_and_jacobian(np.asarray(b, float))
    var_roll = float(J[0] @ P_b @ J[0])
    var_pitch = float(J[1] @ P_b @ J[1])
    sig = np.sqrt(np.maximum(np.diagonal(P_pv)[:6], 0.0))
    deg = 180.0 / np.pi
    values = (float(t_s), *map(float, p), *map(float, v), roll * deg, pitch * deg, *map(float, sig),
              np.sqrt(max(var_roll, 0.0)) * deg, np.sqrt(max(var_pitch, 0.0)) * deg, int(flag),
              *(float(P_pv[i, j]) for i, j, _ in ESTIMATE_PV_PAIRS))
    return np.array(values, ESTIMATE_DTYPE)


class PaperKF:
    """The coupled position and orientation KFs; one :meth:`step` per chunk."""

    def __init__(self, vehicle: VehicleConfig, noise: NoiseParams):
        noise = noise.for_vehicle(vehicle)
        self.vehicle, self.noise = vehicle, noise
        self.t: float | None = None
        self.pos_bias, self.bz_bias, self.pos_bias_slow = noise.pos_bias, noise.bz_bias, noise.pos_bias_slow
        npos = 6 + (3 if self.pos_bias else 0) + (3 if self.pos_bias_slow else 0)
        self.x = np.zeros(npos)
        self.P = np.eye(npos)
        self.xb = np.r_[E_Z, np.zeros(3)] if self.bz_bias else E_Z.copy()  # hover before the first orientation
        self.Pb_full = np.eye(len(self.xb))
        self.position_seen = False
        self._q_pv = np.r_[np.full(3, noise.q_pos), np.full(3, noise.q_vel)]
        # The accelerations of past predictions, for the RPM-staleness term.
        self._a_hist, self._t_hist = np.zeros((STALENESS_HISTORY, 3)), np.zeros(STALENESS_HISTORY)
        self._ring = np.zeros(2, np.int64)
        k = np.zeros(_N_K)
        k[_K_Q_PV:_K_Q_PV + 6] = self._q_pv
        k[_K_THRUST_DIR_CORR], k[_K_SLOW_RATIO] = noise.thrust_dir_corr_s, noise.pos_bias_slow_ratio
        k[_K_POS_TAU] = noise.pos_bias_tau_s if self.pos_bias else 0.0
        k[_K_SLOW_TAU] = noise.pos_bias_slow_tau_s if self.pos_bias_slow else 0.0
        k[_K_BZ_TAU] = noise.bz_bias_tau_s if self.bz_bias else 0.0
        k[_K_Q_BZ], k[_K_STALENESS], k[_K_DRAG] = noise.q_bz, noise.rpm_staleness_scale, noise.drag
        self._constants = k

    @property
    def b(self) -> np.ndarray:
        """The orientation estimate b̂_z."""
        return self.xb[0:3]

    @property
    def Pb(self) -> np.ndarray:
        """Its covariance (3×3)."""
        return self.Pb_full[0:3, 0:3]

    def _initialise(self, s: StepData) -> None:
        """The prior shared with the graph back-ends (:func:`initial_prior`)."""
        x0, P0 = initial_prior(s, self.noise, rate_states=False, kf_axes=True)
        nbp, nbb = (3 if self.pos_bias else 0), (3 if self.bz_bias else 0)
        ip = np.r_[0:6, 9:9 + nbp, 9 + nbp + nbb:len(x0)]
        ib = np.r_[6:9, 9 + nbp:9 + nbp + nbb]
        self.x, self.P = x0[ip], P0[np.ix_(ip, ip)]
        self.xb, self.Pb_full = x0[ib], P0[np.ix_(ib, ib)]

    def predict(self, s: StepData, dt: float) -> None:
        """x ← F x + u, P ← F P Fᵀ + Q Δt (and the biases' β ← φ β) on F's blocks
        (F = [[I, IΔt, 0], [0, I, 0], [0, 0, φI]]), compiled (:func:`_predict_position`)."""
        n = self.noise
        b = self.xb[0:3]
        accel = s.specific_thrust * b + _G
        phi = math.exp(-dt / n.pos_bias_tau_s) if self.pos_bias else 1.0
        bias_var = s.bias_pos_var_kf if self.pos_bias else _ZERO3
        # The thrust direction is the estimate b̂_z, uncertain by P_b; its error persists
        # for ~τ, so it drives v as a random walk of density (T/m)² P_b τ. The whole P_b, its
        # variance along b̂_z included: that part acts as thrust-magnitude noise, which the KF
        # needs (NoiseParams.thrust_dir_corr_s says what taking P_b's tangent part alone costs).
        thrust_var = s.specific_thrust**2 * n.thrust_dir_corr_s * dt
        Pb3 = np.ascontiguousarray(self.Pb_full[0:3, 0:3])
        phi_slow = math.exp(-dt / n.pos_bias_slow_tau_s) if self.pos_bias_slow else 1.0
        _predict_position(self.x, self.P, accel, dt, phi, self._q_pv, bias_var, Pb3, thrust_var, phi_slow,
                          n.pos_bias_slow_ratio, s.slow_bias_var_kf if self.pos_bias_slow else _ZERO3, n.drag)
        _add_thrust_hole(self.P, b[0], b[1], b[2], s.thrust_noise_density * dt)
        if n.rpm_staleness_scale > 0:
            da = np.empty(3)
            if _staleness_push(self._a_hist, self._t_hist, self._ring, float(s.t_s), accel, float(s.rpm_delay_s), da):
                _add_staleness(self.P, da, n.rpm_staleness_scale * s.rpm_delay_s * dt)
        b_next = paper_orientation_predict(b, s.paper_rates, dt, s.yaw)
        if self.bz_bias:
            phi_b = math.exp(-dt / n.bz_bias_tau_s)
            self.xb = np.concatenate([b_next, phi_b * self.xb[3:6]])
        else:
            phi_b = 1.0
            self.xb = b_next
        _predict_orientation_cov(self.Pb_full, phi_b, n.q_bz * dt, s.bias_bz_var)

    def update(self, s: StepData) -> None:
        if s.bz_ok:
            Rb = _I3 * s.sigma_bz**2
            _update3(self.xb, self.Pb_full, s.z_bz, Rb, 0, 3 if self.bz_bias else -1, -1)
        if s.pos_ok:
            R = np.diag([s.sigma_lat**2, s.sigma_lat**2, s.sigma_depth**2])
            _update3(self.x, self.P, s.z_pos, R, 0, 6 if self.pos_bias else -1, 9 if self.pos_bias_slow else -1)
            self.position_seen = True

    def step(self, s: StepData) -> np.ndarray:
        """Predict to ``s.t_s`` (nothing on the first step) then update; returns the estimate row."""
        values = np.empty(ROW_VALUES)
        flag = self.step_values(s, values)
        return rows_from_values(values[None], np.array([flag]))[0]

    def step_values(self, s: StepData, out: np.ndarray) -> int:
        """:meth:`step` in one compiled call (:func:`_kf_step`, the same operations as
        :meth:`predict` then :meth:`update`); writes the row's float values into ``out``
        (``ROW_VALUES``, see :func:`rows_from_values`) and returns its flag. The step is
        :meth:`step_from_vector` of the StepData's vector (:func:`factors.inputs.step_vector`)."""
        return self.step_from_vector(step_vector(s), out)

    def step_from_vector(self, v: np.ndarray, out: np.ndarray) -> int:
        """:meth:`step_values` of a conditioned step's vector (``InputConditioner.vector``): one
        compiled call that reads the step's inputs itself (what the kf back-end runs)."""
        t_s = float(v[_O_T])
        if self.t is None:
            self._initialise(step_data(v))
            dt = 0.0
        else:
            dt = t_s - self.t
            if dt < 0:
                raise ValueError(f"inputs must be in time order: {t_s} after {self.t}")
        _kf_step_vector(self.x, self.P, self.xb, self.Pb_full, v, self.t is not None, dt, self._constants,
                        self._a_hist, self._t_hist, self._ring, out)
        self.t = t_s
        self.position_seen |= bool(v[_O_POS_OK] > 0)
        return int(v[_O_FLAG]) | (0 if self.position_seen else FLAG_UNOBSERVED)


#: Float values of one ESTIMATE_DTYPE row (all fields but ``flag``, in order).
ROW_VALUES = len(ESTIMATE_DTYPE.names) - 1
_FLAG_OFFSET = ESTIMATE_DTYPE.fields["flag"][1]
assert _FLAG_OFFSET == 8 * 17 and ESTIMATE_DTYPE.names[17] == "flag" and ESTIMATE_DTYPE.itemsize == 8 * ROW_VALUES + 1


def rows_from_values(values: np.ndarray, flags: np.ndarray) -> np.ndarray:
    """ESTIMATE_DTYPE rows from (N, ``ROW_VALUES``) floats in field order (flag left out) and
    (N,) flags, by copying bytes (the dtype is packed: 17 float64, the int8 flag, 15 float64)
    into a byte buffer the rows are a view of (creating a structured array of this dtype costs
    more than the copies: ~6 µs for one row)."""
    values = np.ascontiguousarray(values, np.float64)
    N = len(values)
    raw = np.empty((N, ESTIMATE_DTYPE.itemsize), np.uint8)
    src = values.view(np.uint8)
    raw[:, :_FLAG_OFFSET] = src[:, :_FLAG_OFFSET]
    raw[:, _FLAG_OFFSET] = np.asarray(flags).astype(np.int8).view(np.uint8)
    raw[:, _FLAG_OFFSET + 1:] = src[:, _FLAG_OFFSET:]
    return np.frombuffer(raw, ESTIMATE_DTYPE)
