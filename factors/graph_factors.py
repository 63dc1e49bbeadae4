"""Factor-graph factors with analytic Jacobians, hand-linearised into whitened GTSAM factors.

Why hand-linearised: a ``gtsam.CustomFactor`` inside GTSAM's optimisers copies the whole
``Values`` into Python at every callback (one LM iteration at 6000 states took 347 s, see
findings.md). Each factor here is a pure numpy function returning its residual r, its
Jacobians ∂r/∂x and a square-root information W (Σ⁻¹ = WᵀW); :func:`jacobian_factor` turns
that into a ``gtsam.JacobianFactor`` ‖W J δ + W r‖² (GTSAM's A = W J, b = −W r). Every
function is vectorised over a leading axis of N steps so a whole log linearises in one call.

State per time step, one GTSAM vector key: x = [p (3), v (3), b_z (3)] and, in the torque
model, the body rates [ω_x, ω_y] and a torque bias [δ_x, δ_y] (angular acceleration the hub
geometry does not explain: centre-of-mass offset, motor and propeller mismatch). b_z is kept as a 3-vector, not a ``Unit3``: the thrust term (T/m) b_z is then linear,
the paper's measurement model is H = I exactly, and the graph shares the KF's state so the
equivalence test compares like with like; a soft ‖b_z‖ = 1 factor keeps it on the sphere.

Factors (per step k−1 → k, Δt = t_k − t_{k−1}):
  * thrust-driven motion prior   r = [p_k − p_{k−1} − v_{k−1}Δt − ½aΔt², v_k − v_{k−1} − aΔt],
    a = s_k b_{k−1} + g − κ v_{k−1} (+ a_u,k−1), s_k = T_k/m; Σ = Q Δt (paper eqs. state/covariance
    propagation; the drag κ and the unmodelled acceleration a_u beyond the paper).
  * rotational prior, paper model   r = b_k − b_{k−1} − Δt ḃ(b_{k−1}, ω(RPM)); Σ = q_bz Δt I.
  * rotational prior, torque model  r = [b_k − b_{k−1} − Δt ḃ(b_{k−1}, ω_{k−1}),
                                         ω_k − φ ω_{k−1} − g (α_k + δ_{k−1}),
                                         δ_k − δ_{k−1}],  α = τ/J from the RPM differential,
    φ = exp(−βΔt), g = (1 − φ)/β: ω̇ = τ/J + δ − βω discretised exactly (:func:`rate_transition`).
  * unit-normal (body z-axis) measurement   r = b_k − z_b; Σ = σ_m² I (paper).
  * depth-anisotropic position measurement  r = p_k − z_p; Σ = R_wc diag(σ_lat², σ_lat², σ_depth²) R_wcᵀ.
  * unit norm   r = ‖b_k‖ − 1; σ_unit.
  * robust measurements (beyond the paper; both smoothers, never the KF or the graph run as
    the KF): the position and b_z rows reweighted by the Huber loss of their whitened norm
    (:func:`huber_sqrt_weights`, threshold ``NoiseParams.robust_huber_k`` σ), recomputed at
    every relinearisation (IRLS).
  * measurement biases (beyond the paper; when ``NoiseParams`` carries them, see
    :func:`state_layout`): first-order Gauss–Markov  r = β_k − φ β_{k−1}, φ = exp(−Δt/τ),
    Σ = (1 − φ²) Σ_β; the measurements then read r = p_k + β_p,k − z_p and r = b_k + β_b,k − z_b.
    A second, slower position bias β_p,slow (its own τ, Σ a fixed multiple of Σ_βp) adds to the
    first: the frontend's position error decorrelates on two time scales.
  * unmodelled acceleration (beyond the paper; the graphs only, when
    ``NoiseParams.accel_bias_sigma`` > 0): a_u, the same Gauss–Markov prior with Σ = σ_a² I, enters
    the motion prior's a (a wind's κ w, and its gusts).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import gtsam
import numpy as np

from propsense.frames import GRAVITY_WORLD

from .models import bz_rate_and_jacobians

P, V, B, W, TB = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 11), slice(11, 13)


@dataclass(frozen=True)
class GraphModel:
    """Which models the graph uses.

    ``rotation``  "torque" (body rates as states, driven by the thrust-differential torque)
                  or "paper" (the paper's ω = k ΔΩ² as an input).
    ``kf_linear`` the paper's KF models exactly, for the equivalence test: thrust direction
                  an input taken at the linearisation point (no ∂/∂b_z in the motion prior),
                  the orientation transition the KF's identity with its own increment as
                  input, the position noise R = diag(σ_lat², σ_lat², σ_depth²) in world axes,
                  no unit-norm factor. Requires ``rotation="paper"``.
    """

    rotation: str = "torque"
    kf_linear: bool = False

    def __post_init__(self):
        if self.rotation not in ("torque", "paper"):
            raise ValueError(f"rotation must be 'torque' or 'paper', got {self.rotation!r}")
        if self.kf_linear and self.rotation != "paper":
            raise ValueError("kf_linear needs rotation='paper'")

    @property
    def dim(self) -> int:
        return 13 if self.rotation == "torque" else 9


@dataclass(frozen=True)
class StateLayout:
    """Where the measurement-bias states sit in the state vector (appended after the model's)."""

    dim: int
    pos_bias: slice | None  # β_p (3), or None when not carried
    bz_bias: slice | None  # β_b (3), or None
    pos_bias_slow: slice | None = None  # β_p,slow (3), the second, slower position bias, or None
    accel_bias: slice | None = None  # a_u (3), the unmodelled acceleration (graphs only), or None


@lru_cache(maxsize=32)
def state_layout(model: GraphModel, noise) -> StateLayout:
    """The state of one step: the model's [p, v, b_z, (ω, δ)] then β_p, β_b and β_p,slow when
    ``noise.pos_bias`` / ``noise.bz_bias`` / ``noise.pos_bias_slow`` (the same bias states the
    KF carries)."""
    d = model.dim
    pb = bb = None
    if noise.pos_bias:
        pb, d = slice(d, d + 3), d + 3
    if noise.bz_bias:
        bb, d = slice(d, d + 3), d + 3
    ps = None
    if getattr(noise, "pos_bias_slow", False):
        ps, d = slice(d, d + 3), d + 3
    ab = None
    if getattr(noise, "accel_bias", False) and not model.kf_linear:
        ab, d = slice(d, d + 3), d + 3
    return StateLayout(d, pb, bb, ps, ab)


@dataclass
class Block:
    """A linearised factor over (k−1, k): whitened rows A_prev δ_{k−1} + A_next δ_k = b."""

    A_prev: np.ndarray  # (N, m, D)
    A_next: np.ndarray  # (N, m, D)
    b: np.ndarray  # (N, m)


# --------------------------------------------------------------------------- factor residuals


def motion_prior(x_prev, x_next, dt, specific_thrust, couple_bz: bool = True, drag_per_s: float = 0.0,
                 accel_bias: slice | None = None):
    """Thrust-driven motion prior: residual (N, 6), ∂r/∂x_prev, ∂r/∂x_next (N, 6, D).

    a = (T/m) b_z + g − κ v (+ a_u) over the step, from the previous state (κ = ``drag_per_s``,
    the linear drag over the mass; 0 is the paper's a = (T/m) b_z + g; a_u the unmodelled
    acceleration state at ``accel_bias``, when carried):
    r_p = p' − p − v Δt − a Δt²/2, r_v = v' − v − a Δt."""
    N, D = x_prev.shape
    dt = np.asarray(dt, float).reshape(N)
    s = np.asarray(specific_thrust, float).reshape(N)
    a = s[:, None] * x_prev[:, B] + GRAVITY_WORLD - drag_per_s * x_prev[:, V]
    if accel_bias is not None:
        a = a + x_prev[:, accel_bias]
    r = np.empty((N, 6))
    r[:, 0:3] = x_next[:, P] - x_prev[:, P] - x_prev[:, V] * dt[:, None] - 0.5 * a * (dt * dt)[:, None]
    r[:, 3:6] = x_next[:, V] - x_prev[:, V] - a * dt[:, None]
    I3 = np.eye(3)
    Jp = np.zeros((N, 6, D))
    Jn = np.zeros((N, 6, D))
    Jp[:, 0:3, P] = -I3
    Jp[:, 0:3, V] = -I3 * (dt - 0.5 * drag_per_s * dt * dt)[:, None, None]
    Jp[:, 3:6, V] = -I3 * (1.0 - drag_per_s * dt)[:, None, None]
    if couple_bz:
        Jp[:, 0:3, B] = -I3 * (0.5 * s * dt * dt)[:, None, None]
        Jp[:, 3:6, B] = -I3 * (s * dt)[:, None, None]
    if accel_bias is not None:
        Jp[:, 0:3, accel_bias] = -I3 * (0.5 * dt * dt)[:, None, None]
        Jp[:, 3:6, accel_bias] = -I3 * dt[:, None, None]
    Jn[:, 0:3, P] = I3
    Jn[:, 3:6, V] = I3
    return r, Jp, Jn


def rotation_prior_paper(x_prev, x_next, dt, body_rates, yaw):
    """Paper-model rotational prior: residual (N, 3) and Jacobians (N, 3, D)."""
    N, D = x_prev.shape
    dt = np.asarray(dt, float).reshape(N)
    rate, J_b, _ = bz_rate_and_jacobians(x_prev[:, B], body_rates, yaw)
    r = x_next[:, B] - x_prev[:, B] - rate * dt[:, None]
    Jp = np.zeros((N, 3, D))
    Jn = np.zeros((N, 3, D))
    Jp[:, :, B] = -np.eye(3) - J_b * dt[:, None, None]
    Jn[:, :, B] = np.eye(3)
    return r, Jp, Jn


def rotation_prior_kf_linear(x_prev, x_next, increment):
    """The KF's orientation transition as a factor: r = b_k − b_{k−1} − u, u fixed (N, 3)."""
    N, D = x_prev.shape
    r = x_next[:, B] - x_prev[:, B] - increment
    Jp = np.zeros((N, 3, D))
    Jn = np.zeros((N, 3, D))
    Jp[:, :, B] = -np.eye(3)
    Jn[:, :, B] = np.eye(3)
    return r, Jp, Jn


def rate_transition(dt, damping: float):
    """Exact discretisation of ω̇ = u − β ω over Δt with u held: ω_k = φ ω_{k−1} + g u,
    φ = exp(−βΔt), g = (1 − φ)/β (= Δt when β = 0), and the variance factor
    c = (1 − φ²)/(2β) (= Δt) of a white angular acceleration of density q (Σ = q c).
    Unlike Euler's 1 − βΔt, φ stays in (0, 1] for any β Δt (stable through gaps)."""
    dt = np.asarray(dt, float)
    if damping <= 0:
        return np.ones_like(dt), dt, dt
    phi = np.exp(-damping * dt)
    return phi, -np.expm1(-damping * dt) / damping, -np.expm1(-2.0 * damping * dt) / (2.0 * damping)


def rotation_prior_torque(x_prev, x_next, dt, angular_accel, yaw, damping: float):
    """Torque-model rotational prior: residual (N, 7) = [b (3), rates (2), torque bias (2)], Jacobians (N, 7, D).

    Rates: ω_k = φ ω_{k−1} + g (α_k + δ_{k−1}) (:func:`rate_transition`; the paper's
    ω̇ = −β ω plus the torque)."""
    N, D = x_prev.shape
    dt = np.asarray(dt, float).reshape(N)
    w_prev = x_prev[:, W]
    phi, gain, _ = rate_transition(dt, damping)
    rate, J_b, J_w = bz_rate_and_jacobians(x_prev[:, B], w_prev, yaw)
    r = np.empty((N, 7))
    r[:, 0:3] = x_next[:, B] - x_prev[:, B] - rate * dt[:, None]
    r[:, 3:5] = x_next[:, W] - phi[:, None] * w_prev - (angular_accel + x_prev[:, TB]) * gain[:, None]
    r[:, 5:7] = x_next[:, TB] - x_prev[:, TB]
    Jp = np.zeros((N, 7, D))
    Jn = np.zeros((N, 7, D))
    Jp[:, 0:3, B] = -np.eye(3) - J_b * dt[:, None, None]
    Jp[:, 0:3, W] = -J_w * dt[:, None, None]
    Jp[:, 3:5, W] = -np.eye(2) * phi[:, None, None]
    Jp[:, 3:5, TB] = -np.eye(2) * gain[:, None, None]
    Jp[:, 5:7, TB] = -np.eye(2)
    Jn[:, 0:3, B] = np.eye(3)
    Jn[:, 3:5, W] = np.eye(2)
    Jn[:, 5:7, TB] = np.eye(2)
    return r, Jp, Jn


def rate_window(x_start, x_end, span, angular_accel_mean, damping_per_s: float = 0.0):
    """RPM window factor: an RPM that is a mean over a window [t_s, t_e] of span W gives the
    mean angular acceleration ᾱ there, so r = ω_e − φ ω_s − c (ᾱ + δ_s) (N, 2), φ = e^(−βW),
    c = (1 − φ)/β (W at β = 0: r = ω_e − ω_s − W (ᾱ + δ_s)); Jacobians (N, 2, D).

    The torque model with the paper's damping, ω̇ = τ/J + δ − β ω (β = ``damping_per_s``,
    ``NoiseParams.rate_damping_per_s``, discretised by :func:`rate_transition`),
    integrated over the window: exact while τ/J is constant there, to first order in its change
    otherwise, with τ linear in Ω². It replaces the instantaneous α of
    :func:`rotation_prior_torque`, which an averaged, delayed RPM only approximates in fast
    manoeuvres.
    """
    N, D = x_start.shape
    span = np.asarray(span, float).reshape(N)
    phi, c, _ = rate_transition(span, damping_per_s)
    r = x_end[:, W] - phi[:, None] * x_start[:, W] - c[:, None] * (angular_accel_mean + x_start[:, TB])
    Js = np.zeros((N, 2, D))
    Je = np.zeros((N, 2, D))
    Js[:, :, W] = -np.eye(2) * phi[:, None, None]
    Js[:, :, TB] = -np.eye(2) * c[:, None, None]
    Je[:, :, W] = np.eye(2)
    return r, Js, Je


def unit_normal_measurement(x, z_bz, bias: slice | None = None):
    """Body z-axis measurement: residual (N, 3) = b_k (+ β_b,k) − z, Jacobian (N, 3, D) (H = I on b_z, and on β_b)."""
    N, D = x.shape
    r = x[:, B] - z_bz
    J = np.zeros((N, 3, D))
    J[:, :, B] = np.eye(3)
    if bias is not None:
        r = r + x[:, bias]
        J[:, :, bias] = np.eye(3)
    return r, J


def position_measurement(x, z_pos, bias: slice | None = None, bias_slow: slice | None = None):
    """Position measurement: residual (N, 3) = p_k (+ β_p,k + β_p,slow,k) − z, Jacobian (N, 3, D)
    (H = [I 0 (I) (I)])."""
    N, D = x.shape
    r = x[:, P] - z_pos
    J = np.zeros((N, 3, D))
    J[:, :, P] = np.eye(3)
    for sl in (bias, bias_slow):
        if sl is not None:
            r = r + x[:, sl]
            J[:, :, sl] = np.eye(3)
    return r, J


def gauss_markov_prior(x_prev, x_next, bias: slice, phi):
    """First-order Gauss–Markov bias between steps: r = β_k − φ β_{k−1} (N, 3), Jacobians (N, 3, D)."""
    N, D = x_prev.shape
    phi = np.asarray(phi, float).reshape(N)
    r = x_next[:, bias] - phi[:, None] * x_prev[:, bias]
    Jp = np.zeros((N, 3, D))
    Jn = np.zeros((N, 3, D))
    Jp[:, :, bias] = -np.eye(3) * phi[:, None, None]
    Jn[:, :, bias] = np.eye(3)
    return r, Jp, Jn


def unit_norm(x):
    """Soft unit-norm constraint: residual (N, 1) = ‖b‖ − 1, Jacobian (N, 1, D)."""
    N, D = x.shape
    nb = np.linalg.norm(x[:, B], axis=1)
    J = np.zeros((N, 1, D))
    J[:, 0, B] = x[:, B] / np.maximum(nb, 1e-12)[:, None]
    return (nb - 1.0)[:, None], J


def anisotropic_position_cov(ray_world: np.ndarray, sigma_lat: float, sigma_depth: float) -> np.ndarray:
    """R_wc diag(σ_lat², σ_lat², σ_depth²) R_wcᵀ for a camera whose optical axis is ``ray_world``.

    Any R_wc whose third column is the unit ray gives the same matrix (the lateral block is
    isotropic), which is σ_lat² I + (σ_depth² − σ_lat²) r rᵀ.
    """
    r = np.asarray(ray_world, float)
    r = r / np.linalg.norm(r)
    return sigma_lat**2 * np.eye(3) + (sigma_depth**2 - sigma_lat**2) * np.outer(r, r)


def sqrt_information(cov: np.ndarray) -> np.ndarray:
    """W with WᵀW = Σ⁻¹ for (..., n, n) covariances: W = L⁻¹ where Σ = L Lᵀ."""
    cov = np.asarray(cov, float)
    if cov.shape[-2:] == (3, 3):
        return sqrt_information_3x3(cov)
    L = np.linalg.cholesky(cov)
    n = cov.shape[-1]
    return np.linalg.solve(L, np.broadcast_to(np.eye(n), cov.shape))


def sqrt_information_3x3(cov: np.ndarray) -> np.ndarray:
    """:func:`sqrt_information` for (..., 3, 3) in closed form (Cholesky and triangular inverse).

    Written out because LAPACK on thousands of 3×3 matrices through a multi-threaded BLAS
    spends milliseconds in thread hand-off on a busy machine.
    """
    c = cov
    l00 = np.sqrt(c[..., 0, 0])
    l10 = c[..., 1, 0] / l00
    l20 = c[..., 2, 0] / l00
    l11 = np.sqrt(c[..., 1, 1] - l10 * l10)
    l21 = (c[..., 2, 1] - l20 * l10) / l11
    l22 = np.sqrt(c[..., 2, 2] - l20 * l20 - l21 * l21)
    W = np.zeros(cov.shape)
    W[..., 0, 0] = 1.0 / l00
    W[..., 1, 1] = 1.0 / l11
    W[..., 2, 2] = 1.0 / l22
    W[..., 1, 0] = -l10 / (l00 * l11)
    W[..., 2, 1] = -l21 / (l11 * l22)
    W[..., 2, 0] = (l10 * l21 - l20 * l11) / (l00 * l11 * l22)
    return W


def whiten(Wsq, r, *jacobians):
    """Apply a square-root information (N, m, m) or diagonal (N, m)/(m,) to r and Jacobians."""
    Wsq = np.asarray(Wsq, float)
    if Wsq.ndim >= 2 and Wsq.shape[-1] == Wsq.shape[-2] and Wsq.ndim == r.ndim + 1:
        rw = np.einsum("nij,nj->ni", Wsq, r)
        Js = [np.einsum("nij,njk->nik", Wsq, J) for J in jacobians]
    else:
        Wd = Wsq if Wsq.ndim == 2 else Wsq[None, :]
        rw = Wd * r
        Js = [Wd[:, :, None] * J for J in jacobians]
    return rw, Js


def motion_prior_sqrt_information(x_prev, dt, q_pos: float, q_vel: float, q_hole) -> np.ndarray:
    """Square-root information (N, 6, 6) of the motion prior's noise Σ = diag(q_p I, Σ_v) Δt,
    Σ_v = q_v I + q_hole b bᵀ with b the thrust direction at x_prev: the thrust of substituted
    motor speeds is wrong along b (``q_hole`` (N,): ``StepData.thrust_noise_density``).
    Σ_v^-½ = q_v^-½ (I − b bᵀ) + (q_v + q_hole)^-½ b bᵀ."""
    dt = np.asarray(dt, float)
    N = len(dt)
    u = x_prev[:, B] / np.maximum(np.linalg.norm(x_prev[:, B], axis=1, keepdims=True), 1e-12)
    w_perp = 1.0 / np.sqrt(q_vel * dt)
    w_par = 1.0 / np.sqrt((q_vel + np.asarray(q_hole, float)) * dt)
    W = np.zeros((N, 6, 6))
    W[:, 0:3, 0:3] = np.eye(3) / np.sqrt(q_pos * dt)[:, None, None]
    W[:, 3:6, 3:6] = w_perp[:, None, None] * np.eye(3) + (w_par - w_perp)[:, None, None] * u[:, :, None] * u[:, None, :]
    return W


def huber_sqrt_weights(r_whitened: np.ndarray, threshold: float) -> np.ndarray:
    """Square roots of the Huber IRLS weights (N,) of whitened measurement residuals (N, m).

    The Huber loss of the Mahalanobis norm s = ‖W r‖ is s²/2 for s ≤ k and k s − k²/2 beyond:
    quadratic (Gaussian) for residuals the measurement's own covariance explains, linear for the
    heavy tail (a mis-fitted outline, a merged blob). Minimised by iteratively reweighted least
    squares, each Gauss–Newton linearisation weighting its rows by w = min(1, k/s) at the current
    estimate, so whitened rows and Jacobians are multiplied by √w. ``threshold`` k is in units of
    the measurement's σ (k ≤ 0: weights 1, the plain Gaussian factor). NaN residuals (rows a
    missing measurement has zeroed) keep weight 1."""
    r = np.asarray(r_whitened, float)
    w = np.ones(r.shape[0])
    if threshold <= 0:
        return w
    s = np.sqrt(np.sum(r * r, axis=1))
    big = np.isfinite(s) & (s > threshold)
    w[big] = np.sqrt(threshold / s[big])
    return w


_UNIT_MODELS: dict = {}


def jacobian_factor(keys, jacobians, residual_whitened) -> gtsam.JacobianFactor:
    """GTSAM factor ‖Σ_i A_i δ_i − b‖² with A_i the whitened Jacobians, b = −W r (one step)."""
    b = -np.asarray(residual_whitened, float)
    model = _UNIT_MODELS.get(len(b))
    if model is None:  # one per dimension, shared (GTSAM's noise models are immutable)
        model = _UNIT_MODELS[len(b)] = gtsam.noiseModel.Unit.Create(len(b))
    if len(keys) == 1:
        return gtsam.JacobianFactor(keys[0], jacobians[0], b, model)
    return gtsam.JacobianFactor(keys[0], jacobians[0], keys[1], jacobians[1], b, model)
