"""From one :class:`EstimatorInput` to the numbers every back-end uses at that step.

The same conditioning runs for every back-end, so they see identical inputs:

* Motor speeds: an unknown Ω_i is its last value rescaled by the change of the motors known
  both then and now (held when none is known now); a motor never seen takes the mean Ω² of the
  known ones; with none ever known, hover (T = m g shared equally). An Ω_i whose
  Ω² is more than ``NoiseParams.rpm_gate_ratio`` times off the median of the four (a spectral
  peak at the band floor, a track on something else) counts as unknown. Any substitution sets
  ``FLAG_RPM_INCOMPLETE``, and then only the collective thrust uses the substituted speeds: the
  differential terms (the paper's body rates, the torque's angular acceleration) are zero, the
  mean of an attitude-controlled vehicle's differential. Held speeds next to fresh ones made a
  differential that was no torque: on validation seed 103, with two propellers out of view for
  0.8 s, the KF's b_z tumbled by up to 170° and its vz error reached 8 m/s. The substituted
  thrust is uncertain along b_z: ``StepData.thrust_noise_density`` (``NoiseParams.q_thrust_partial``
  while some speeds are known, ``q_thrust_blind`` when none is) adds to every back-end's
  velocity noise along the thrust direction, and the graphs' body rates take
  ``NoiseParams.q_rate_blind`` instead of ``q_rate`` (the zeroed torque leaves the vehicle's own
  angular acceleration out).
* Position: the frontend's covariance plus ``sigma_lat_floor_m``² across the camera ray (an
  error source the frontend's covariance does not carry), its block across the ray times
  ``pos_cov_lateral_scale`` (the frontend under-states its lateral error against its depth
  error), times ``pos_cov_scale`` (the
  residuals are correlated over many chunks, see NoiseParams), when finite and positive definite, else the fallback σ_lat, σ_depth = k Z² along the ray. The lateral and depth
  σ (σ_depth² = rayᵀ C ray, σ_lat² = (tr C − σ_depth²)/2) feed the paper's KF as
  R = diag(σ_lat², σ_lat², σ_depth²); the graph uses the full world covariance, i.e. the same
  σ rotated from the camera ray into the world.
* Measurement biases (``NoiseParams.pos_bias_scale``, ``bz_bias_scale``): the stationary
  covariance of each Gauss–Markov bias, Σ_βp = scale × the position's base covariance (the
  frontend's plus the lateral floor, or the fallback model) and Σ_βb = scale × σ_m² I₃, held
  from the last usable measurement through gaps; before the first, the fallback model at
  ``BIAS_HOLD_DEPTH_M`` (position) and ``sigma_bz`` (b_z).
* b_z: any finite measurement with ``bz_valid`` is used, normalised; R = σ_m² I₃ (paper) with
  σ_m = max(``sigma_bz``, √(``bz_cov_scale``·tr C_bz / 2)) from the frontend's own b_z
  covariance C_bz (its error lies in the 2-D tangent plane, hence tr/2); ``sigma_bz`` alone
  when ``bz_cov_scale`` is 0 or the covariance is not finite.

All of it is one compiled call per chunk (:func:`_condition_kernel`), which writes the step as
one float vector (:meth:`InputConditioner.vector`, the ``_O_*`` layout below): the kf reads that
vector in its own compiled step, the batch stacks the vectors, and :func:`step_data` views one as
a :class:`StepData` for the graphs (:func:`step_vector` packs it back).
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import numba
import numpy as np

from propsense.config import VehicleConfig
from propsense.frames import GRAVITY
from propsense.records import MEASUREMENT_DTYPE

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
    rpm_window_s: float  # 0: instantaneous
    rpm_centred: bool
    rpm_delay_s: float
    pos_ok: bool
    z_pos: np.ndarray  # (3,)
    R_pos: np.ndarray  # (3, 3) world covariance
    sigma_lat: float
    sigma_depth: float
    bz_ok: bool
    z_bz: np.ndarray  # (3,) unit
    sigma_bz: float  # σ_m of each b_z component (NaN without a b_z measurement)
    flag: int
    bias_pos_cov: np.ndarray | None = None  # (3, 3) Σ_βp, stationary covariance of the position bias
    bias_pos_var_kf: np.ndarray | None = None  # (3,) the KF's diag(σ_lat², σ_lat², σ_depth²) of Σ_βp
    bias_bz_var: float = 0.0  # Σ_βb / I₃, stationary variance of each b_z-bias component
    #: (3, 3) the slow position bias's shape: Σ_βp,slow = pos_bias_slow_ratio × this; Σ_βp
    #: unless the scatter scale shrank it (ŝ < 1), which the slow bias does not follow. None: Σ_βp.
    bias_pos_slow_cov: np.ndarray | None = None
    bias_pos_slow_var_kf: np.ndarray | None = None  # (3,) the same in the KF's diagonal form
    #: motors whose speed was substituted at this step (unknown or gated; see _condition_rpm_kernel)
    rpm_substituted: int = 0
    #: [m²/s³] white-noise density of the substituted thrust's error along the thrust direction
    #: (NoiseParams.q_thrust_partial / q_thrust_blind; 0 when every speed is known)
    thrust_noise_density: float = 0.0

    @property
    def slow_bias_cov(self) -> np.ndarray | None:
        """The slow position bias's shape: ``bias_pos_slow_cov``, else Σ_βp."""
        return self.bias_pos_slow_cov if self.bias_pos_slow_cov is not None else self.bias_pos_cov

    @property
    def slow_bias_var_kf(self) -> np.ndarray | None:
        """The same in the KF's diagonal form: ``bias_pos_slow_var_kf``, else Σ_βp's."""
        return self.bias_pos_slow_var_kf if self.bias_pos_slow_var_kf is not None else self.bias_pos_var_kf


_F = {name: i for i, name in enumerate(MEASUREMENT_DTYPE.names)}
_NAN3 = np.full(3, np.nan)
_I3 = np.eye(3)
_DOWN = np.array([0.0, 0.0, -1.0])

# The compiled conditioning reads a measurement row as its bytes (``np.frombuffer(row, np.uint8)``:
# numba unboxes a byte array in under a µs, a record in ~14). MEASUREMENT_DTYPE is packed and
# begins with 25 float64 fields, t_s … ray_z, then the two validity bytes; the kernels read the
# floats as ``raw[:_N_LEADING_FLOATS * 8].view(np.float64)`` at these indices.
_N_LEADING_FLOATS = 25
_M_T, _M_PX, _M_PY, _M_PZ = _F["t_s"], _F["px"], _F["py"], _F["pz"]
_M_COV_P = _F["cov_p_xx"]  # xx, xy, xz, yy, yz, zz follow
_M_BZ_X, _M_COV_BZ_XX, _M_COV_BZ_YY, _M_COV_BZ_ZZ = _F["bz_x"], _F["cov_bz_xx"], _F["cov_bz_yy"], _F["cov_bz_zz"]
_M_DEPTH, _M_RAY_X = _F["depth_m"], _F["ray_x"]
_B_POS_VALID = MEASUREMENT_DTYPE.fields["pos_valid"][1]
_B_BZ_VALID = MEASUREMENT_DTYPE.fields["bz_valid"][1]
assert all(MEASUREMENT_DTYPE.fields[name] == (np.dtype("<f8"), 8 * i)
           for i, name in enumerate(MEASUREMENT_DTYPE.names[:_N_LEADING_FLOATS]))
assert MEASUREMENT_DTYPE.names[_M_COV_P:_M_COV_P + 6] == tuple(f"cov_p_{c}" for c in ("xx", "xy", "xz", "yy", "yz", "zz"))
assert MEASUREMENT_DTYPE.names[_M_BZ_X:_M_BZ_X + 3] == ("bz_x", "bz_y", "bz_z")
assert MEASUREMENT_DTYPE.names[_M_RAY_X:_M_RAY_X + 3] == ("ray_x", "ray_y", "ray_z")
assert _B_POS_VALID >= 8 * _N_LEADING_FLOATS and _B_BZ_VALID >= 8 * _N_LEADING_FLOATS
_NO_MEASUREMENT = np.zeros(MEASUREMENT_DTYPE.itemsize, np.uint8)  # both validity bytes 0
_NO_MEASUREMENT.setflags(write=False)  # read-only like np.frombuffer's: one compiled signature

# The conditioner's parameters as one float vector (``InputConditioner._params``), by index.
(_P_FLOOR, _P_COV_SCALE, _P_SIGMA_LAT, _P_DEPTH_K, _P_LATERAL_SCALE, _P_SCATTER_WINDOW, _P_SCATTER_MIN_POINTS,
 _P_SCATTER_MIN_SCALE, _P_POS_BIAS, _P_POS_BIAS_SCALE, _P_SIGMA_BZ, _P_BZ_COV_SCALE, _P_BZ_BIAS_SCALE,
 _P_GATE_RATIO, _P_HOVER_SQ, _P_Q_PARTIAL, _P_Q_BLIND) = range(17)
_N_PARAMS = 17

# The held values (``InputConditioner._holds``): the measurement biases' stationary covariances
# from the last usable measurement, and the last scatter scale.
_H_BIAS_POS_COV = 0  # 9: Σ_βp
_H_BIAS_POS_VAR_KF = 9  # 3: its KF diagonal form
_H_SLOW_COV = 12  # 9: Σ_βp,slow's shape
_H_SLOW_VAR_KF = 21  # 3
_H_BIAS_BZ_VAR = 24
_H_SCATTER_SCALE = 25
_H_SLOW_DISTINCT = 26  # 1 when the slow shape is not Σ_βp itself (the scatter scale shrank Σ_βp)
_N_HOLDS = 27

# One conditioned step as a float vector (what :func:`_condition_kernel` writes, StepData views
# and the KF's compiled step reads): t, T/m, the paper's rates (2), the torque's angular
# acceleration (2), yaw, the RPM window and delay, pos_ok, z (3), its world covariance (9, row
# major), σ_lat, σ_depth, bz_ok, b_z (3), σ_m, the flag, the substituted motors, the substituted
# thrust's noise density, the holds after the step (``_H_*``), then Ω² of each motor.
_O_T, _O_THRUST, _O_RATES, _O_TORQUE, _O_YAW, _O_WINDOW, _O_DELAY = 0, 1, 2, 4, 6, 7, 8
_O_POS_OK, _O_Z_POS, _O_R_POS, _O_SIGMA_LAT, _O_SIGMA_DEPTH = 9, 10, 13, 22, 23
_O_BZ_OK, _O_Z_BZ, _O_SIGMA_BZ, _O_FLAG, _O_MISSING, _O_THRUST_NOISE = 24, 25, 28, 29, 30, 31
_O_HOLDS = 32  # _N_HOLDS values: the holds after this step
_O_OMEGA_SQ = _O_HOLDS + _N_HOLDS  # n motors
#: Range [m] of the fallback position covariance that stands for the bias's before any measurement.
BIAS_HOLD_DEPTH_M = 5.0
#: Positions the local-scatter window can hold (0.3 s at 100 Hz is 30; older ones drop out).
SCATTER_BUFFER_CAPACITY = 256
#: Ceiling on the scatter scale: a guard against one wild position swamping a window, not a tuning.
SCATTER_MAX_SCALE = 100.0


@numba.njit(cache=True)
def _median_finite(a):
    """Median of the finite entries of a short array (NaN when there are none)."""
    vals = np.sort(a[np.isfinite(a)])
    m = vals.shape[0]
    if m == 0:
        return np.nan
    return vals[m // 2] if m % 2 else 0.5 * (vals[m // 2 - 1] + vals[m // 2])


@numba.njit(cache=True)
def _condition_rpm_kernel(om, last_sq, peers_sq, hover_sq, thrust_row, rates_matrix, torque_matrix, gate_ratio):
    """Compiled :meth:`InputConditioner.condition_rpm` plus the three linear maps of Ω²
    (thrust, the paper's rates, the torque's angular acceleration). Updates ``last_sq`` in place.
    Compiled because at 100 Hz numpy's per-call overhead on 4-element arrays dominates.

    With ``gate_ratio`` g > 1, a motor whose Ω² is outside [m/g, g m], m the median Ω² of all
    motors (the given ones, else their held values), is treated as unknown: an attitude-controlled
    quadrotor's motors stay close to each other in Ω² (±10 % on the validation flight's truth),
    so such a value is a wrong spectral peak, not a speed.

    An unknown motor's Ω² is its latest value scaled by how much the motors known both
    then and now have changed since, Σ_j Ω²_j(now) / Σ_j Ω²_j(then) (held as it is when none
    is): the collective follows the manoeuvre, and each motor keeps its offset from the others
    (``peers_sq[i]``, updated in place, holds the given Ω² of every motor when motor i's was last
    known or rescaled; ``last_sq[i]`` that value of motor i).
    On the eleven tuning flights this takes the substituted thrust's error from 0.50 to
    0.21 m/s² RMS (bias −0.22 → −0.02 m/s²) where some motors are known."""
    n = om.shape[0]
    given = np.empty(n)
    for i in range(n):
        given[i] = om[i] * om[i]
    if gate_ratio > 1.0:
        ref = np.empty(n)
        for i in range(n):
            ref[i] = given[i] if math.isfinite(given[i]) else last_sq[i]
        med = _median_finite(ref)
        if math.isfinite(med) and med > 0:
            for i in range(n):
                if math.isfinite(given[i]) and (given[i] > gate_ratio * med or given[i] * gate_ratio < med):
                    given[i] = np.nan
    sq = np.empty(n)
    rescaled = np.zeros(n, np.bool_)
    missing = 0
    for i in range(n):
        v = given[i]
        if not math.isfinite(v):
            missing += 1
            v = last_sq[i]
            now, then = 0.0, 0.0
            for j in range(n):
                if j != i and math.isfinite(given[j]) and math.isfinite(peers_sq[i, j]):
                    now += given[j]
                    then += peers_sq[i, j]
            if math.isfinite(v) and then > 0 and now > 0:
                v *= now / then
                rescaled[i] = True
        sq[i] = v
    # a known speed, or one rescaled by known ones, is the motor's latest value (the rescaled
    # one chains: the next step scales it by the change from this step)
    for i in range(n):
        if math.isfinite(given[i]) or rescaled[i]:
            last_sq[i] = sq[i]
            for j in range(n):
                peers_sq[i, j] = given[j]
    incomplete = missing > 0
    if incomplete:
        total, count = 0.0, 0
        for i in range(n):
            if math.isfinite(sq[i]):
                total += sq[i]
                count += 1
        fill = total / count if count > 0 else hover_sq
        for i in range(n):
            if not math.isfinite(sq[i]):
                sq[i] = fill
    thrust = 0.0
    for i in range(n):
        thrust += thrust_row[i] * sq[i]
    rates = np.zeros(2)
    torque = np.zeros(2)
    if incomplete:
        # An unknown differential is zero, not one made of fresh and held speeds: the held ones
        # are from before the gap, so their difference to the fresh ones is no torque at all.
        return sq, missing, thrust, rates, torque
    for j in range(2):
        for i in range(n):
            rates[j] += rates_matrix[j, i] * sq[i]
            torque[j] += torque_matrix[j, i] * sq[i]
    return sq, missing, thrust, rates, torque


@numba.njit(cache=True)
def _condition_position_kernel(z0, z1, z2, r0, r1, r2, cov6, depth, floor_m, cov_scale, sigma_lat_m, depth_k,
                               lateral_scale):
    """The body of :func:`_position_kernel` after the validity checks: the
    floored, scaled covariance (or the fallback model) and its σ_lat, σ_depth.
    Returns (ok, z, C, σ_lat², σ_depth², white_scale); white_scale is 0 for the fallback model."""
    z = np.empty(3)
    z[0], z[1], z[2] = z0, z1, z2
    C = np.empty((3, 3))
    if not (math.isfinite(z0) and math.isfinite(z1) and math.isfinite(z2)):
        return False, z, C, 0.0, 0.0, 0.0
    ray = np.empty(3)
    ray_norm = 0.0
    if math.isfinite(r0) and math.isfinite(r1) and math.isfinite(r2):
        ray_norm = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    if ray_norm > 1e-9:
        ray[0], ray[1], ray[2] = r0 / ray_norm, r1 / ray_norm, r2 / ray_norm
    else:
        ray[0], ray[1], ray[2] = 0.0, 0.0, -1.0
    xx, xy, xz, yy, yz, zz = cov6[0], cov6[1], cov6[2], cov6[3], cov6[4], cov6[5]
    C[0, 0], C[0, 1], C[0, 2] = xx, xy, xz
    C[1, 0], C[1, 1], C[1, 2] = xy, yy, yz
    C[2, 0], C[2, 1], C[2, 2] = xz, yz, zz
    finite = True
    for i in range(3):
        for j in range(3):
            if not math.isfinite(C[i, j]):
                finite = False
    across = np.empty((3, 3))  # Π = I − r rᵀ, the projection across the camera ray
    for i in range(3):
        for j in range(3):
            across[i, j] = (1.0 if i == j else 0.0) - ray[i] * ray[j]
    if floor_m > 0 and finite:
        f2 = floor_m * floor_m
        for i in range(3):
            for j in range(3):
                C[i, j] = C[i, j] + f2 * across[i, j]
    if lateral_scale != 1.0 and finite:
        # C + (k − 1) Π C Π: the block across the camera ray scaled by k
        PCP = across @ C @ across
        for i in range(3):
            for j in range(3):
                C[i, j] = C[i, j] + (lateral_scale - 1.0) * PCP[i, j]
    white_scale = cov_scale
    for i in range(3):
        for j in range(3):
            C[i, j] = C[i, j] * white_scale
    m1 = C[0, 0]
    m2 = C[0, 0] * C[1, 1] - C[0, 1] * C[1, 0]
    m3 = (C[0, 0] * (C[1, 1] * C[2, 2] - C[1, 2] * C[2, 1]) - C[0, 1] * (C[1, 0] * C[2, 2] - C[1, 2] * C[2, 0])
          + C[0, 2] * (C[1, 0] * C[2, 1] - C[1, 1] * C[2, 0]))
    pd = finite and m1 > 1e-12 and m2 > 1e-24 and m3 > 1e-36
    if not pd:
        if not (math.isfinite(depth) and depth > 0):
            return False, z, C, 0.0, 0.0, 0.0
        s_lat, s_depth = sigma_lat_m, depth_k * depth * depth
        for i in range(3):
            for j in range(3):
                C[i, j] = s_lat * s_lat * (1.0 if i == j else 0.0) + (s_depth * s_depth - s_lat * s_lat) * ray[i] * ray[j]
        white_scale = 0.0
    s_depth2 = 0.0
    for i in range(3):
        for j in range(3):
            s_depth2 += ray[i] * C[i, j] * ray[j]
    s_depth2 = max(s_depth2, 1e-12)
    s_lat2 = max(0.5 * (C[0, 0] + C[1, 1] + C[2, 2] - s_depth2), 1e-12)
    return True, z, C, s_lat2, s_depth2, white_scale


@numba.njit(cache=True)
def _scatter_push_and_scale(t_buf, z_buf, cinv_buf, w_buf, ring, t_now, z, C_base, window_s, min_points):
    """Push one position (its base covariance C) into the ring buffer and return the local
    scatter scale ŝ of the buffered positions no older than ``window_s`` (NaN with fewer than
    ``min_points``, or a degenerate spread of times).

    ŝ = Σ_j r_jᵀ C_j⁻¹ r_j / (3 (n − 3)): r_j the residuals of a quadratic in time fitted to each
    world axis (weights 1/tr C_j; the same weights on every axis, so with a common C the fit
    leaves E Σ r_jᵀ C⁻¹ r_j = 3 (n − 3) exactly and ŝ is 1 on average when C is the error's
    covariance). ``ring`` holds (head, count). A time before the newest buffered one empties
    the buffer first (a restarted or out-of-order stream).
    """
    cap = t_buf.shape[0]
    head, count = ring[0], ring[1]
    if count > 0 and t_now < t_buf[(head - 1) % cap]:
        count = 0
    # store C⁻¹ (adjugate / determinant) and the fit weight
    a, b, c = C_base[0, 0], C_base[0, 1], C_base[0, 2]
    d, e, f = C_base[1, 1], C_base[1, 2], C_base[2, 2]
    A00, A01, A02 = d * f - e * e, c * e - b * f, b * e - c * d
    A11, A12, A22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A00 + b * A01 + c * A02
    if not (det > 0.0):
        return math.nan
    cinv_buf[head, 0, 0], cinv_buf[head, 0, 1], cinv_buf[head, 0, 2] = A00 / det, A01 / det, A02 / det
    cinv_buf[head, 1, 0], cinv_buf[head, 1, 1], cinv_buf[head, 1, 2] = A01 / det, A11 / det, A12 / det
    cinv_buf[head, 2, 0], cinv_buf[head, 2, 1], cinv_buf[head, 2, 2] = A02 / det, A12 / det, A22 / det
    w_buf[head] = 1.0 / (a + d + f)
    t_buf[head] = t_now
    z_buf[head, 0], z_buf[head, 1], z_buf[head, 2] = z[0], z[1], z[2]
    head = (head + 1) % cap
    count = min(count + 1, cap)
    ring[0], ring[1] = head, count
    # the newest n entries inside the window
    n = 0
    while n < count and t_now - t_buf[(head - 1 - n) % cap] <= window_s:
        n += 1
    if n < max(min_points, 4):
        return math.nan
    # weighted least squares of z(τ) = c0 + c1 u + c2 u², u = τ / window (conditioning)
    N = np.zeros((3, 3))
    rhs = np.zeros((3, 3))
    scale = window_s if window_s > 0 else 1.0
    for i in range(n):
        j = (head - 1 - i) % cap
        u = (t_buf[j] - t_now) / scale
        basis = (1.0, u, u * u)
        w = w_buf[j]
        for r in range(3):
            for k in range(3):
                N[r, k] += w * basis[r] * basis[k]
            for ax in range(3):
                rhs[r, ax] += w * basis[r] * z_buf[j, ax]
    if abs(np.linalg.det(N)) < 1e-12 * max(N[0, 0], 1e-300) ** 3:
        return math.nan
    coef = np.linalg.solve(N, rhs)
    total = 0.0
    res = np.empty(3)
    for i in range(n):
        j = (head - 1 - i) % cap
        u = (t_buf[j] - t_now) / scale
        for ax in range(3):
            res[ax] = z_buf[j, ax] - (coef[0, ax] + coef[1, ax] * u + coef[2, ax] * u * u)
        for r in range(3):
            for k in range(3):
                total += res[r] * cinv_buf[j, r, k] * res[k]
    return total / (3.0 * (n - 3))


@numba.njit(cache=True)
def _position_kernel(raw, params, t_buf, z_buf, cinv_buf, w_buf, ring, holds, out):
    """Compiled :meth:`InputConditioner.position` of a measurement row's bytes ``raw``: writes
    z, the world covariance and σ_lat, σ_depth into ``out`` at the ``_O_*`` offsets, updates the
    scatter buffer and the held bias covariances ``holds``; returns whether the position is usable."""
    out[_O_POS_OK] = 0.0
    for i in range(3):
        out[_O_Z_POS + i] = math.nan
        for j in range(3):
            out[_O_R_POS + 3 * i + j] = 1.0 if i == j else 0.0
    out[_O_SIGMA_LAT], out[_O_SIGMA_DEPTH] = math.nan, math.nan
    if raw[_B_POS_VALID] == 0:
        return False
    f = raw[:8 * _N_LEADING_FLOATS].view(np.float64)
    ok, z, C, s_lat2, s_depth2, white_scale = _condition_position_kernel(
        f[_M_PX], f[_M_PY], f[_M_PZ], f[_M_RAY_X], f[_M_RAY_X + 1], f[_M_RAY_X + 2], f[_M_COV_P:_M_COV_P + 6],
        f[_M_DEPTH], params[_P_FLOOR], params[_P_COV_SCALE], params[_P_SIGMA_LAT], params[_P_DEPTH_K],
        params[_P_LATERAL_SCALE])
    if not ok:
        return False
    t_s = f[_M_T]
    window = params[_P_SCATTER_WINDOW]
    if white_scale > 0 and window > 0 and math.isfinite(t_s):
        s_hat = _scatter_push_and_scale(t_buf, z_buf, cinv_buf, w_buf, ring, t_s, z, C / white_scale, window,
                                        int(params[_P_SCATTER_MIN_POINTS]))
        scatter = min(max(params[_P_SCATTER_MIN_SCALE], s_hat), SCATTER_MAX_SCALE) if math.isfinite(s_hat) else 1.0
        holds[_H_SCATTER_SCALE] = scatter
        if scatter != 1.0:
            C = C * scatter
            s_lat2, s_depth2 = s_lat2 * scatter, s_depth2 * scatter
    if params[_P_POS_BIAS] > 0:
        # Σ_βp = pos_bias_scale × base, the same matrix as R up to the ratio of the scales
        k = params[_P_POS_BIAS_SCALE] / (white_scale if white_scale > 0 else 1.0)
        for i in range(3):
            for j in range(3):
                holds[_H_BIAS_POS_COV + 3 * i + j] = k * C[i, j]
        holds[_H_BIAS_POS_VAR_KF], holds[_H_BIAS_POS_VAR_KF + 1] = k * s_lat2, k * s_lat2
        holds[_H_BIAS_POS_VAR_KF + 2] = k * s_depth2
        # the scatter sees only the error above a quadratic over its window, not a bias
        # slower than that: it may widen the slow bias, never shrink it
        shrink = holds[_H_SCATTER_SCALE] if window > 0 else 1.0
        distinct = shrink < 1.0
        holds[_H_SLOW_DISTINCT] = 1.0 if distinct else 0.0
        for i in range(9):
            holds[_H_SLOW_COV + i] = holds[_H_BIAS_POS_COV + i] / shrink if distinct else holds[_H_BIAS_POS_COV + i]
        for i in range(3):
            holds[_H_SLOW_VAR_KF + i] = holds[_H_BIAS_POS_VAR_KF + i] / shrink if distinct else holds[_H_BIAS_POS_VAR_KF + i]
    out[_O_POS_OK] = 1.0
    for i in range(3):
        out[_O_Z_POS + i] = z[i]
        for j in range(3):
            out[_O_R_POS + 3 * i + j] = C[i, j]
    out[_O_SIGMA_LAT], out[_O_SIGMA_DEPTH] = math.sqrt(s_lat2), math.sqrt(s_depth2)
    return True


@numba.njit(cache=True)
def _bz_kernel(raw, params, holds, out):
    """Compiled :meth:`InputConditioner.bz` of a measurement row's bytes: writes the unit b_z
    and σ_m into ``out`` at the ``_O_*`` offsets, updates the held b_z-bias variance; returns
    whether the b_z is usable."""
    out[_O_BZ_OK] = 0.0
    for i in range(3):
        out[_O_Z_BZ + i] = math.nan
    out[_O_SIGMA_BZ] = math.nan
    if raw[_B_BZ_VALID] == 0:
        return False
    f = raw[:8 * _N_LEADING_FLOATS].view(np.float64)
    x, y, z = f[_M_BZ_X], f[_M_BZ_X + 1], f[_M_BZ_X + 2]
    nz = math.sqrt(x * x + y * y + z * z)
    if not (math.isfinite(nz) and nz > 1e-6):
        return False
    sigma = params[_P_SIGMA_BZ]
    if params[_P_BZ_COV_SCALE] > 0:
        trace = f[_M_COV_BZ_XX] + f[_M_COV_BZ_YY] + f[_M_COV_BZ_ZZ]
        if math.isfinite(trace) and trace > 0:
            sigma = max(sigma, math.sqrt(params[_P_BZ_COV_SCALE] * trace / 2.0))
    holds[_H_BIAS_BZ_VAR] = params[_P_BZ_BIAS_SCALE] * sigma * sigma
    out[_O_BZ_OK] = 1.0
    out[_O_Z_BZ], out[_O_Z_BZ + 1], out[_O_Z_BZ + 2] = x / nz, y / nz, z / nz
    out[_O_SIGMA_BZ] = sigma
    return True


@numba.njit(cache=True)
def _condition_kernel(raw, om, t_s, yaw, window, delay, last_sq, peers_sq, thrust_row, rates_matrix, torque_matrix,
                      t_buf, z_buf, cinv_buf, w_buf, ring, holds, params, out):
    """One whole :meth:`InputConditioner.__call__` after its argument checks, compiled into one
    call (at 100 Hz the Python of the separate steps was most of a KF step): the motor speeds
    (:func:`_condition_rpm_kernel`), the position (:func:`_position_kernel`), the b_z
    (:func:`_bz_kernel`), the flag and the substituted thrust's noise density, into ``out``
    at the ``_O_*`` offsets, the holds after the step included."""
    n = om.shape[0]
    sq, missing, thrust, rates, torque = _condition_rpm_kernel(om, last_sq, peers_sq, params[_P_HOVER_SQ], thrust_row,
                                                               rates_matrix, torque_matrix, params[_P_GATE_RATIO])
    pos_ok = _position_kernel(raw, params, t_buf, z_buf, cinv_buf, w_buf, ring, holds, out)
    bz_ok = _bz_kernel(raw, params, holds, out)
    out[_O_T] = t_s
    out[_O_THRUST] = thrust
    out[_O_RATES], out[_O_RATES + 1] = rates[0], rates[1]
    out[_O_TORQUE], out[_O_TORQUE + 1] = torque[0], torque[1]
    out[_O_YAW] = yaw if math.isfinite(yaw) else 0.0
    out[_O_WINDOW] = window if math.isfinite(window) and window > 0 else 0.0
    out[_O_DELAY] = delay if math.isfinite(delay) and delay > 0 else 0.0
    out[_O_FLAG] = (0 if (pos_ok and bz_ok) else FLAG_PREDICTED) | (FLAG_RPM_INCOMPLETE if missing > 0 else 0)
    out[_O_MISSING] = missing
    # the substituted thrust's error density along b_z: q_thrust_partial while some speeds are
    # known (their change scales the held ones), q_thrust_blind when none is
    out[_O_THRUST_NOISE] = 0.0 if missing <= 0 else (params[_P_Q_BLIND] if missing >= n else params[_P_Q_PARTIAL])
    for i in range(_N_HOLDS):
        out[_O_HOLDS + i] = holds[i]
    for i in range(n):
        out[_O_OMEGA_SQ + i] = sq[i]


class InputConditioner:
    """Turns a stream of :class:`EstimatorInput` into :class:`StepData` (carries RPM state)."""

    def __init__(self, vehicle: VehicleConfig, noise: NoiseParams):
        self.vehicle, self.noise = vehicle, noise
        n = len(vehicle.motors)
        self._last_omega_sq = np.full(n, np.nan)
        # the given Ω² of every motor when motor i's was last known or rescaled (row i)
        self._peers_omega_sq = np.full((n, n), np.nan)
        self._hover_omega_sq = vehicle.mass_kg * GRAVITY / (vehicle.thrust_coefficient * n)
        # The three linear maps of Ω² (models.thrust_accel, paper_body_rates, torque_angular_accel)
        # as matrices, evaluated once.
        eye = np.eye(n)
        self._thrust_row = np.ascontiguousarray(thrust_accel(eye, vehicle), float)
        self._paper_rates_matrix = np.ascontiguousarray(paper_body_rates(eye, vehicle).T, float)
        self._torque_matrix = np.ascontiguousarray(
            torque_angular_accel(eye, vehicle, noise.inertia_xx_kg_m2, noise.inertia_yy_kg_m2).T, float)
        params = np.zeros(_N_PARAMS)
        params[_P_FLOOR], params[_P_COV_SCALE] = noise.sigma_lat_floor_m, noise.pos_cov_scale
        params[_P_SIGMA_LAT], params[_P_DEPTH_K] = noise.sigma_lat_m, noise.sigma_depth_per_m2
        params[_P_LATERAL_SCALE], params[_P_SCATTER_WINDOW] = noise.pos_cov_lateral_scale, noise.pos_scatter_window_s
        params[_P_SCATTER_MIN_POINTS], params[_P_SCATTER_MIN_SCALE] = noise.pos_scatter_min_points, noise.pos_scatter_min_scale
        params[_P_POS_BIAS], params[_P_POS_BIAS_SCALE] = float(noise.pos_bias), noise.pos_bias_scale
        params[_P_SIGMA_BZ], params[_P_BZ_COV_SCALE], params[_P_BZ_BIAS_SCALE] = (noise.sigma_bz, noise.bz_cov_scale,
                                                                                  noise.bz_bias_scale)
        params[_P_GATE_RATIO], params[_P_HOVER_SQ] = float(noise.rpm_gate_ratio), self._hover_omega_sq
        params[_P_Q_PARTIAL], params[_P_Q_BLIND] = noise.q_thrust_partial, noise.q_thrust_blind
        self._params = params
        # The measurement biases' stationary covariances, held from the last usable measurement;
        # before the first, the fallback model's at BIAS_HOLD_DEPTH_M.
        base0 = self._fallback_cov(BIAS_HOLD_DEPTH_M, _DOWN)
        holds = np.zeros(_N_HOLDS)
        holds[_H_BIAS_POS_COV:_H_BIAS_POS_COV + 9] = (noise.pos_bias_scale * base0).ravel()
        holds[_H_BIAS_POS_VAR_KF:_H_BIAS_POS_VAR_KF + 3] = noise.pos_bias_scale * np.diag(base0)
        holds[_H_SLOW_COV:_H_SLOW_VAR_KF + 3] = holds[_H_BIAS_POS_COV:_H_BIAS_POS_VAR_KF + 3]
        holds[_H_BIAS_BZ_VAR] = noise.bz_bias_scale * noise.sigma_bz**2
        holds[_H_SCATTER_SCALE] = 1.0
        self._holds = holds
        # The last positions with a frontend covariance, for their local scatter (pos_scatter_*).
        cap = SCATTER_BUFFER_CAPACITY
        self._scatter_t, self._scatter_z = np.zeros(cap), np.zeros((cap, 3))
        self._scatter_cinv, self._scatter_w = np.zeros((cap, 3, 3)), np.zeros(cap)
        self._scatter_ring = np.zeros(2, np.int64)
        self._n_out = _O_OMEGA_SQ + n

    @property
    def last_scatter_scale(self) -> float:
        """The scatter scale applied to the last usable position (1 when off or not yet known)."""
        return float(self._holds[_H_SCATTER_SCALE])

    def _fallback_cov(self, depth: float, ray: np.ndarray) -> np.ndarray:
        """σ_lat constant across the ray, σ_depth = k Z² along it (no usable frontend covariance)."""
        s_lat, s_depth = self.noise.sigma_lat_m, self.noise.sigma_depth_per_m2 * depth**2
        return s_lat**2 * np.eye(3) + (s_depth**2 - s_lat**2) * np.outer(ray, ray)

    def condition_rpm(self, omega_rad_s) -> tuple[np.ndarray, int]:
        """(Ω² with the unknown speeds substituted, how many were substituted)."""
        return _condition_rpm_kernel(self._omega(omega_rad_s), self._last_omega_sq, self._peers_omega_sq,
                                     self._hover_omega_sq, self._thrust_row, self._paper_rates_matrix,
                                     self._torque_matrix, float(self.noise.rpm_gate_ratio))[:2]

    def _omega(self, omega_rad_s) -> np.ndarray:
        n = len(self.vehicle.motors)
        om = np.asarray(omega_rad_s, float).ravel() if omega_rad_s is not None else np.full(n, np.nan)
        if om.shape != (n,):
            raise ValueError(f"omega_rad_s must have one value per motor ({n}), got shape {om.shape}")
        return om

    @staticmethod
    def _raw(m) -> np.ndarray:
        """A measurement row (or its ``item()`` tuple, or None) as the bytes the kernels read."""
        if m is None:
            return _NO_MEASUREMENT
        if isinstance(m, tuple):
            m = np.array(m, MEASUREMENT_DTYPE)[()]
        if getattr(m, "dtype", None) != MEASUREMENT_DTYPE:
            raise ValueError(f"EstimatorInput.measurement must be one MEASUREMENT_DTYPE row "
                             f"(propsense.records), got {getattr(m, 'dtype', type(m).__name__)}")
        return np.frombuffer(m, np.uint8)

    def position(self, m) -> tuple[bool, np.ndarray, np.ndarray, float, float]:
        """(ok, z, world covariance, σ_lat, σ_depth) of a measurement row (or its ``item()`` tuple).

        The frontend's covariance floored, scaled and scaled again by the local scatter (module
        docstring), else the fallback model; updates the held bias covariances."""
        out = np.empty(self._n_out)
        if not _position_kernel(self._raw(m), self._params, self._scatter_t, self._scatter_z, self._scatter_cinv,
                                self._scatter_w, self._scatter_ring, self._holds, out):
            return False, _NAN3, _I3, math.nan, math.nan
        return (True, out[_O_Z_POS:_O_Z_POS + 3], out[_O_R_POS:_O_R_POS + 9].reshape(3, 3),
                float(out[_O_SIGMA_LAT]), float(out[_O_SIGMA_DEPTH]))

    def bz(self, m) -> tuple[bool, np.ndarray, float]:
        """(ok, unit b_z, σ_m of each component) of a measurement row (or its ``item()`` tuple)."""
        out = np.empty(self._n_out)
        if not _bz_kernel(self._raw(m), self._params, self._holds, out):
            return False, _NAN3, math.nan
        return True, out[_O_Z_BZ:_O_Z_BZ + 3], float(out[_O_SIGMA_BZ])

    def check(self, inp: EstimatorInput) -> None:
        """Raise ``ValueError`` for an input :meth:`vector` would refuse (speeds of the wrong
        length, a measurement of another dtype, a non-numeric yaw or window), changing nothing."""
        self._raw(inp.measurement)
        self._omega(inp.omega_rad_s)
        float(inp.yaw_rad), float(inp.rpm_window_s), float(inp.rpm_delay_s)

    def vector(self, inp: EstimatorInput) -> np.ndarray:
        """The conditioned step as its float vector (the ``_O_*`` layout above), one compiled
        call: what :meth:`__call__` wraps in a :class:`StepData`, and what the KF back-end reads
        directly."""
        t_s = float(inp.t_s)
        if not math.isfinite(t_s):
            raise ValueError(f"EstimatorInput.t_s must be finite, got {inp.t_s}")
        v = np.empty(self._n_out)
        _condition_kernel(self._raw(inp.measurement), self._omega(inp.omega_rad_s), t_s, float(inp.yaw_rad),
                          float(inp.rpm_window_s), float(inp.rpm_delay_s), self._last_omega_sq, self._peers_omega_sq,
                          self._thrust_row, self._paper_rates_matrix, self._torque_matrix, self._scatter_t,
                          self._scatter_z, self._scatter_cinv, self._scatter_w, self._scatter_ring, self._holds,
                          self._params, v)
        return v

    def __call__(self, inp: EstimatorInput) -> StepData:
        return step_data(self.vector(inp), bool(inp.rpm_centre_stamped))


def vector_time_and_position_ok(v: np.ndarray) -> tuple[float, bool]:
    """(t, whether it has a usable position) of a conditioned step's vector."""
    return float(v[_O_T]), bool(v[_O_POS_OK] > 0)


def step_vector(s: StepData) -> np.ndarray:
    """A :class:`StepData`'s values in the conditioned-vector layout: the inverse of
    :func:`step_data` (for a StepData not made by the conditioner, or changed since: a bias
    covariance of None counts as not carried, variance 0, shape I)."""
    n = len(s.omega_sq)
    v = np.zeros(_O_OMEGA_SQ + n)
    v[_O_T], v[_O_THRUST], v[_O_YAW] = s.t_s, s.specific_thrust, s.yaw
    v[_O_RATES:_O_RATES + 2], v[_O_TORQUE:_O_TORQUE + 2] = s.paper_rates, s.torque_accel
    v[_O_WINDOW], v[_O_DELAY] = s.rpm_window_s, s.rpm_delay_s
    v[_O_POS_OK], v[_O_BZ_OK] = float(s.pos_ok), float(s.bz_ok)
    v[_O_Z_POS:_O_Z_POS + 3], v[_O_R_POS:_O_R_POS + 9] = s.z_pos, np.asarray(s.R_pos, float).ravel()
    v[_O_SIGMA_LAT], v[_O_SIGMA_DEPTH] = s.sigma_lat, s.sigma_depth
    v[_O_Z_BZ:_O_Z_BZ + 3], v[_O_SIGMA_BZ] = s.z_bz, s.sigma_bz
    v[_O_FLAG], v[_O_MISSING], v[_O_THRUST_NOISE] = s.flag, s.rpm_substituted, s.thrust_noise_density
    h = _O_HOLDS
    v[h + _H_BIAS_POS_COV:h + _H_BIAS_POS_COV + 9] = (s.bias_pos_cov if s.bias_pos_cov is not None else _I3).ravel()
    if s.bias_pos_var_kf is not None:
        v[h + _H_BIAS_POS_VAR_KF:h + _H_BIAS_POS_VAR_KF + 3] = s.bias_pos_var_kf
    slow_cov, slow_var = s.slow_bias_cov, s.slow_bias_var_kf
    v[h + _H_SLOW_COV:h + _H_SLOW_COV + 9] = (slow_cov if slow_cov is not None else _I3).ravel()
    if slow_var is not None:
        v[h + _H_SLOW_VAR_KF:h + _H_SLOW_VAR_KF + 3] = slow_var
    v[h + _H_SLOW_DISTINCT] = float(s.bias_pos_slow_cov is not None and s.bias_pos_slow_cov is not s.bias_pos_cov)
    v[h + _H_BIAS_BZ_VAR] = s.bias_bz_var
    v[_O_OMEGA_SQ:] = s.omega_sq
    return v


def step_data(v: np.ndarray, rpm_centred: bool = False) -> StepData:
    """The :class:`StepData` of a conditioned step's vector (its arrays are views of ``v``)."""
    (t_s, thrust, rate_x, rate_y, torque_x, torque_y, yaw, window, delay, pos_ok, pz0, pz1, pz2, _, _, _, _, _, _, _, _,
     _, s_lat, s_depth, bz_ok, _, _, _, s_bz, flag, missing, q_hole) = v[:_O_HOLDS].tolist()
    pos_ok, bz_ok = pos_ok > 0, bz_ok > 0
    h = _O_HOLDS
    slow_distinct = v[h + _H_SLOW_DISTINCT] > 0
    return StepData(
        t_s=t_s,
        omega_sq=v[_O_OMEGA_SQ:],
        specific_thrust=thrust,
        paper_rates=v[_O_RATES:_O_RATES + 2],
        torque_accel=v[_O_TORQUE:_O_TORQUE + 2],
        yaw=yaw,
        rpm_window_s=window,
        rpm_centred=rpm_centred,
        rpm_delay_s=delay,
        pos_ok=pos_ok,
        z_pos=v[_O_Z_POS:_O_Z_POS + 3] if pos_ok else _NAN3,
        R_pos=v[_O_R_POS:_O_R_POS + 9].reshape(3, 3) if pos_ok else _I3,
        sigma_lat=s_lat,
        sigma_depth=s_depth,
        bz_ok=bz_ok,
        z_bz=v[_O_Z_BZ:_O_Z_BZ + 3] if bz_ok else _NAN3,
        sigma_bz=s_bz,
        flag=int(flag),
        bias_pos_cov=v[h + _H_BIAS_POS_COV:h + _H_BIAS_POS_COV + 9].reshape(3, 3),
        bias_pos_var_kf=v[h + _H_BIAS_POS_VAR_KF:h + _H_BIAS_POS_VAR_KF + 3],
        bias_bz_var=float(v[h + _H_BIAS_BZ_VAR]),
        # None: the slow bias's shape is Σ_βp itself (StepData.slow_bias_cov)
        bias_pos_slow_cov=v[h + _H_SLOW_COV:h + _H_SLOW_COV + 9].reshape(3, 3) if slow_distinct else None,
        bias_pos_slow_var_kf=v[h + _H_SLOW_VAR_KF:h + _H_SLOW_VAR_KF + 3] if slow_distinct else None,
        rpm_substituted=int(missing),
        thrust_noise_density=q_hole,
    )
