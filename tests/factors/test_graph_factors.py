"""Analytic Jacobians of every factor against central differences, and the factor plumbing."""

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from factors import graph_factors as gf
from factors.models import bz_rate_and_jacobians, paper_orientation_predict, roll_pitch_and_jacobian

# Central differences with h = 1e-6 on O(1) functions are good to about h² f''' + ε/h ≈ 1e-9;
# 1e-6 leaves room for the larger curvature of the rate terms.
H = 1e-6
TOL = 1e-6


def numeric_jacobian(f, x):
    x = np.asarray(x, float)
    f0 = np.asarray(f(x))
    J = np.zeros(f0.shape + x.shape)
    for idx in np.ndindex(x.shape):
        d = np.zeros_like(x)
        d[idx] = H
        J[(...,) + idx] = (np.asarray(f(x + d)) - np.asarray(f(x - d))) / (2 * H)
    return J


def random_states(rng, n, dim):
    x = rng.normal(size=(n, dim))
    b = np.column_stack([rng.normal(0, 0.3, n), rng.normal(0, 0.3, n), np.ones(n)])
    x[:, 6:9] = b / np.linalg.norm(b, axis=1, keepdims=True) * rng.uniform(0.9, 1.1, (n, 1))
    return x


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def check_pair(fun, xp, xn):
    """fun(xp, xn) -> (r, Jp, Jn) for a batch; compare each Jacobian to central differences."""
    r, Jp, Jn = fun(xp, xn)
    for i in range(len(xp)):
        num_p = numeric_jacobian(lambda z: fun(z[None], xn[i:i + 1])[0][0], xp[i])
        num_n = numeric_jacobian(lambda z: fun(xp[i:i + 1], z[None])[0][0], xn[i])
        np.testing.assert_allclose(Jp[i], num_p, atol=TOL)
        np.testing.assert_allclose(Jn[i], num_n, atol=TOL)


def test_bz_rate_jacobians_match_numerical(rng):
    b = random_states(rng, 5, 9)[:, 6:9]
    w = rng.normal(0, 1.0, (5, 2))
    yaw = rng.uniform(-3, 3, 5)
    rate, J_b, J_w = bz_rate_and_jacobians(b, w, yaw)
    for i in range(5):
        nb = numeric_jacobian(lambda z: bz_rate_and_jacobians(z[None], w[i:i + 1], yaw[i])[0][0], b[i])
        nw = numeric_jacobian(lambda z: bz_rate_and_jacobians(b[i:i + 1], z[None], yaw[i])[0][0], w[i])
        np.testing.assert_allclose(J_b[i], nb, atol=TOL)
        np.testing.assert_allclose(J_w[i], nw, atol=TOL)


def test_bz_rate_is_the_papers_rotated_cross_product(rng):
    """ḃ = ω_w × b with ω_w = R(b) [ω_x, ω_y, 0] (paper eq. ori_predict), for any heading."""
    for _ in range(5):
        b = random_states(rng, 1, 9)[0, 6:9]
        w = rng.normal(0, 1.0, 2)
        yaw = rng.uniform(-3, 3)
        dt = 1e-3
        predicted = paper_orientation_predict(b, w, dt, yaw)
        rate = bz_rate_and_jacobians(b[None], w[None], yaw)[0][0]
        expected = (b + rate * dt) / np.linalg.norm(b + rate * dt)
        np.testing.assert_allclose(predicted, expected, atol=1e-12)
        # a pure roll rate about body x tilts b_z towards −y_body at zero roll and pitch
    rate = bz_rate_and_jacobians(np.array([[0, 0, 1.0]]), np.array([[1.0, 0]]), 0.0)[0][0]
    np.testing.assert_allclose(rate, [0, -1, 0], atol=1e-12)
    rate = bz_rate_and_jacobians(np.array([[0, 0, 1.0]]), np.array([[0, 1.0]]), 0.0)[0][0]
    np.testing.assert_allclose(rate, [1, 0, 0], atol=1e-12)


def test_motion_prior_uncoupled_treats_thrust_direction_as_input(rng):
    """The KF's model: ∂r/∂b_z is zero (b_z an input); every other column is the true one."""
    xp, xn = random_states(rng, 1, 9), random_states(rng, 1, 9)
    r, Jp, _ = gf.motion_prior(xp, xn, [0.02], [9.5], couple_bz=False)
    num = numeric_jacobian(lambda z: gf.motion_prior(z[None], xn, [0.02], [9.5])[0][0], xp[0])
    np.testing.assert_allclose(Jp[0][:, 6:9], 0.0)
    np.testing.assert_allclose(Jp[0][:, :6], num[:, :6], atol=TOL)


@pytest.mark.parametrize("couple", [True])
def test_motion_prior_jacobians(rng, couple):
    xp, xn = random_states(rng, 4, 9), random_states(rng, 4, 9)
    dt, s = rng.uniform(0.005, 0.05, 4), rng.uniform(8, 12, 4)
    for i in range(4):
        check_pair(lambda a, b: gf.motion_prior(a, b, dt[i:i + 1], s[i:i + 1], couple), xp[i:i + 1], xn[i:i + 1])
    # the vectorised call gives the same rows as one call per step
    r, Jp, Jn = gf.motion_prior(xp, xn, dt, s, couple)
    r1, Jp1, _ = gf.motion_prior(xp[2:3], xn[2:3], dt[2:3], s[2:3], couple)
    np.testing.assert_allclose(r[2], r1[0])
    np.testing.assert_allclose(Jp[2], Jp1[0])


def test_motion_prior_jacobians_with_drag(rng):
    """The drag −κ v of the previous state: its Jacobians against numerical derivatives, and a
    zero residual on x_k = F x_{k−1} + u with F's velocity terms Δt − κΔt²/2 and 1 − κΔt."""
    xp, xn = random_states(rng, 3, 9), random_states(rng, 3, 9)
    dt, s = rng.uniform(0.005, 0.05, 3), rng.uniform(8, 12, 3)
    for i in range(3):
        check_pair(lambda a, b: gf.motion_prior(a, b, dt[i:i + 1], s[i:i + 1], True, drag_per_s=0.4),
                   xp[i:i + 1], xn[i:i + 1])
    kappa, d = 0.4, dt[0]
    a0 = s[0] * xp[0, 6:9] + np.array([0, 0, -9.81])
    x = xp[:1].copy()
    x[0, 0:3] = xp[0, 0:3] + xp[0, 3:6] * (d - 0.5 * kappa * d * d) + 0.5 * a0 * d * d
    x[0, 3:6] = xp[0, 3:6] * (1 - kappa * d) + a0 * d
    r, _, _ = gf.motion_prior(xp[:1], x, [d], [s[0]], drag_per_s=kappa)
    np.testing.assert_allclose(r, 0, atol=1e-13)


def test_motion_prior_jacobians_with_unmodelled_acceleration(rng):
    """The unmodelled acceleration a_u of the previous state adds to a: its Jacobians against
    numerical derivatives, and a zero residual on x_k = x_{k−1} + [vΔt + aΔt²/2, aΔt] with
    a = (T/m) b + g + a_u."""
    D, au = 16, slice(13, 16)
    xp, xn = random_states(rng, 3, D), random_states(rng, 3, D)
    dt, s = rng.uniform(0.005, 0.05, 3), rng.uniform(8, 12, 3)
    for i in range(3):
        check_pair(lambda a, b: gf.motion_prior(a, b, dt[i:i + 1], s[i:i + 1], True, drag_per_s=0.2, accel_bias=au),
                   xp[i:i + 1], xn[i:i + 1])
    d = dt[0]
    a0 = s[0] * xp[0, 6:9] + np.array([0, 0, -9.81]) + xp[0, au]
    x = xp[:1].copy()
    x[0, 0:3] = xp[0, 0:3] + xp[0, 3:6] * d + 0.5 * a0 * d * d
    x[0, 3:6] = xp[0, 3:6] + a0 * d
    r, _, _ = gf.motion_prior(xp[:1], x, [d], [s[0]], accel_bias=au)
    np.testing.assert_allclose(r, 0, atol=1e-13)


def test_motion_prior_is_zero_on_the_paper_model(rng):
    """x_k = F x_{k−1} + u with a = (T/m) b + g gives a zero residual."""
    xp = random_states(rng, 1, 9)
    dt, s = 0.01, 9.9
    a = s * xp[0, 6:9] + np.array([0, 0, -9.81])
    xn = xp.copy()
    xn[0, 0:3] = xp[0, 0:3] + xp[0, 3:6] * dt + 0.5 * a * dt**2
    xn[0, 3:6] = xp[0, 3:6] + a * dt
    r, _, _ = gf.motion_prior(xp, xn, [dt], [s])
    np.testing.assert_allclose(r, 0, atol=1e-14)


def test_rotation_prior_paper_jacobians(rng):
    xp, xn = random_states(rng, 3, 9), random_states(rng, 3, 9)
    dt, w, yaw = rng.uniform(0.005, 0.05, 3), rng.normal(0, 1, (3, 2)), rng.uniform(-3, 3, 3)
    for i in range(3):
        check_pair(lambda a, b: gf.rotation_prior_paper(a, b, dt[i:i + 1], w[i:i + 1], yaw[i]), xp[i:i + 1], xn[i:i + 1])


def test_rotation_prior_torque_jacobians(rng):
    xp, xn = random_states(rng, 3, 13), random_states(rng, 3, 13)
    dt, alpha, yaw = rng.uniform(0.005, 0.05, 3), rng.normal(0, 3, (3, 2)), rng.uniform(-3, 3, 3)
    for i in range(3):
        check_pair(lambda a, b: gf.rotation_prior_torque(a, b, dt[i:i + 1], alpha[i:i + 1], yaw[i], 0.2),
                   xp[i:i + 1], xn[i:i + 1])


def test_unary_factor_jacobians(rng):
    x = random_states(rng, 3, 13)
    z = rng.normal(size=(3, 3))
    for fun in (lambda y: gf.unit_normal_measurement(y, z[:len(y)]), lambda y: gf.position_measurement(y, z[:len(y)]),
                gf.unit_norm):
        r, J = fun(x)
        for i in range(3):
            num = numeric_jacobian(lambda y: fun(np.vstack([x[:i], y[None], x[i + 1:]]))[0][i], x[i])
            np.testing.assert_allclose(J[i], num, atol=TOL)


def test_roll_pitch_jacobian(rng):
    for _ in range(5):
        b = random_states(rng, 1, 9)[0, 6:9]
        _, _, J = roll_pitch_and_jacobian(b)
        num = numeric_jacobian(lambda z: np.array(roll_pitch_and_jacobian(z)[:2]), b)
        np.testing.assert_allclose(J, num, atol=TOL)


def test_anisotropic_position_cov_is_rotated_camera_diagonal(rng):
    """R_wc diag(σ_lat², σ_lat², σ_depth²) R_wcᵀ with R_wc's third column the ray."""
    ray = rng.normal(size=3)
    ray /= np.linalg.norm(ray)
    C = gf.anisotropic_position_cov(ray, 0.05, 0.8)
    a = np.cross(ray, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    R_wc = np.column_stack([a, np.cross(ray, a), ray])
    np.testing.assert_allclose(C, R_wc @ np.diag([0.05**2, 0.05**2, 0.8**2]) @ R_wc.T, atol=1e-14)
    np.testing.assert_allclose(ray @ C @ ray, 0.8**2, rtol=1e-12)


def test_sqrt_information_closed_form_matches_cholesky(rng):
    A = rng.normal(size=(20, 3, 3))
    C = A @ np.transpose(A, (0, 2, 1)) + 0.1 * np.eye(3)
    W = gf.sqrt_information_3x3(C)
    np.testing.assert_allclose(np.transpose(W, (0, 2, 1)) @ W, np.linalg.inv(C), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(W, np.linalg.inv(np.linalg.cholesky(C)), rtol=1e-9, atol=1e-12)


def test_jacobian_factor_error_is_half_the_whitened_squared_residual(rng):
    """GTSAM's JacobianFactor error at δ = 0 is ½‖W r‖² (the linearised factor is the true one there)."""
    xp, xn = random_states(rng, 1, 9), random_states(rng, 1, 9)
    r, Jp, Jn = gf.motion_prior(xp, xn, [0.01], [9.8])
    Wd = np.full(6, 3.0)
    rw, (Ap, An) = gf.whiten(Wd, r, Jp, Jn)
    f = gf.jacobian_factor((0, 1), (Ap[0], An[0]), rw[0])
    zero = gtsam.VectorValues()
    zero.insert(0, np.zeros(9))
    zero.insert(1, np.zeros(9))
    assert f.error(zero) == pytest.approx(0.5 * np.sum((Wd * r[0]) ** 2), rel=1e-12)
    # and a step δ changes it as the linear model says
    d = gtsam.VectorValues()
    dp, dn = rng.normal(size=9) * 1e-3, rng.normal(size=9) * 1e-3
    d.insert(0, dp)
    d.insert(1, dn)
    expected = 0.5 * np.sum((rw[0] + Ap[0] @ dp + An[0] @ dn) ** 2)
    assert f.error(d) == pytest.approx(expected, rel=1e-12)


def test_rate_window_factor_jacobians_and_meaning(rng):
    """ω_e − ω_s = W (ᾱ + δ_s): zero residual for a rate that integrated ᾱ + δ over W."""
    xs, xe = random_states(rng, 2, 13), random_states(rng, 2, 13)
    span, alpha = np.array([0.1, 0.05]), rng.normal(0, 5, (2, 2))
    for i in range(2):
        check_pair(lambda a, b: gf.rate_window(a, b, span[i:i + 1], alpha[i:i + 1]), xs[i:i + 1], xe[i:i + 1])
    xe[:, 9:11] = xs[:, 9:11] + span[:, None] * (alpha + xs[:, 11:13])
    r, _, _ = gf.rate_window(xs, xe, span, alpha)
    np.testing.assert_allclose(r, 0, atol=1e-12)


def test_rate_window_factor_with_damping_integrates_the_damped_rate(rng):
    """With the rate damping β, ω̇ = ᾱ + δ − β ω over W: the residual is zero at the rate that
    ODE reaches from ω_s (integrated numerically here, not by the factor's closed form), and
    the Jacobians match central differences; β → 0 gives the undamped factor."""
    from scipy.integrate import solve_ivp

    beta = 1.7
    xs, xe = random_states(rng, 2, 13), random_states(rng, 2, 13)
    span, alpha = np.array([0.1, 0.3]), rng.normal(0, 5, (2, 2))
    for i in range(2):
        check_pair(lambda a, b: gf.rate_window(a, b, span[i:i + 1], alpha[i:i + 1], beta), xs[i:i + 1], xe[i:i + 1])
        drive = alpha[i] + xs[i, 11:13]
        sol = solve_ivp(lambda t, w: drive - beta * w, (0.0, span[i]), xs[i, 9:11], rtol=1e-12, atol=1e-12)
        xe[i, 9:11] = sol.y[:, -1]
    r, _, _ = gf.rate_window(xs, xe, span, alpha, beta)
    np.testing.assert_allclose(r, 0, atol=1e-9)
    np.testing.assert_allclose(gf.rate_window(xs, xe, span, alpha, 1e-9)[0], gf.rate_window(xs, xe, span, alpha)[0],
                               atol=1e-8)


def test_window_pairs_pick_the_states_at_the_window_ends():
    from factors.graph import window_pairs

    t = np.arange(0, 1.0, 0.01)
    w = np.full(len(t), 0.1)
    k, i, j = window_pairs(t, w, np.zeros(len(t), bool))  # causal: [t − W, t]
    assert k[0] == 10 and np.all(j == k) and np.all(i == k - 10)
    k, i, j = window_pairs(t, w, np.ones(len(t), bool))  # centred: [t − W/2, t + W/2]
    assert k[0] == 5 and k[-1] == len(t) - 6 and np.all(i == k - 5) and np.all(j == k + 5)


def test_measurement_bias_factor_jacobians(rng):
    """The Gauss–Markov bias prior r = β_k − φ β_{k−1} and the measurements with a bias
    (p + β_p − z, b + β_b − z) against central differences, on a 19-D state (torque model
    plus both biases)."""
    xp, xn = random_states(rng, 3, 19), random_states(rng, 3, 19)
    pos_bias, bz_bias = slice(13, 16), slice(16, 19)
    phi = rng.uniform(0.5, 1.0, 3)
    for sl in (pos_bias, bz_bias):
        check_pair(lambda a, b: gf.gauss_markov_prior(a, b, sl, np.full(len(a), 0.8)), xp, xn)
    r, Jp, Jn = gf.gauss_markov_prior(xp, xn, pos_bias, phi)
    np.testing.assert_allclose(r, xn[:, pos_bias] - phi[:, None] * xp[:, pos_bias])
    z = rng.normal(size=(3, 3))
    for fun in (lambda y: gf.position_measurement(y, z[:len(y)], pos_bias),
                lambda y: gf.unit_normal_measurement(y, z[:len(y)], bz_bias)):
        r, J = fun(xn)
        for i in range(3):
            num = numeric_jacobian(lambda y: fun(np.vstack([xn[:i], y[None], xn[i + 1:]]))[0][i], xn[i])
            np.testing.assert_allclose(J[i], num, atol=TOL)
    r, _ = gf.position_measurement(xn, z, pos_bias)
    np.testing.assert_allclose(r, xn[:, 0:3] + xn[:, pos_bias] - z)


def test_state_layout_appends_the_biases_the_noise_carries():
    from factors import NoiseParams

    torque, paper = gf.GraphModel(), gf.GraphModel(rotation="paper")
    no_wind = NoiseParams(accel_bias_sigma=0.0)
    both = replace(no_wind, pos_bias_scale=0.5, bz_bias_scale=0.3, pos_bias_slow_scale=0.0)
    lay = gf.state_layout(torque, both)
    assert (lay.dim, lay.pos_bias, lay.bz_bias, lay.pos_bias_slow) == (19, slice(13, 16), slice(16, 19), None)
    lay = gf.state_layout(paper, replace(no_wind, pos_bias_scale=0.5, bz_bias_scale=0.0, pos_bias_slow_scale=0.0))
    assert (lay.dim, lay.pos_bias, lay.bz_bias) == (12, slice(9, 12), None)
    assert gf.state_layout(paper, no_wind.paper()).dim == 9
    # the slow position bias goes after the others, and only beside the first
    lay = gf.state_layout(torque, replace(no_wind, pos_bias_scale=0.5, bz_bias_scale=0.3, pos_bias_slow_scale=0.1))
    assert (lay.dim, lay.pos_bias_slow) == (22, slice(19, 22))
    assert gf.state_layout(paper, replace(no_wind, pos_bias_scale=0.0, bz_bias_scale=0.0, pos_bias_slow_scale=0.1)).dim == 9
    # the unmodelled acceleration goes after every bias, and never into the KF's linear model
    wind = NoiseParams(pos_bias_scale=0.5, bz_bias_scale=0.3, pos_bias_slow_scale=0.1, accel_bias_sigma=0.05)
    assert gf.state_layout(torque, wind).accel_bias == slice(22, 25)
    assert gf.state_layout(torque, wind).dim == 25
    kf_linear = gf.GraphModel(rotation="paper", kf_linear=True)
    assert gf.state_layout(kf_linear, wind).accel_bias is None
    assert gf.state_layout(torque, replace(wind, accel_bias_sigma=0.0)).accel_bias is None


def test_rate_transition_is_the_exact_damped_solution():
    """ω̇ = u − βω with u held: ω(Δt) = e^{−βΔt} ω₀ + (1 − e^{−βΔt}) u/β, and the variance of a
    white acceleration of density q over Δt is q ∫₀^Δt e^{−2βs} ds; stable for any βΔt (Euler's
    1 − βΔt is not beyond 2), and the undamped limit is the random walk (φ = 1, g = c = Δt)."""
    dt = np.array([0.001, 0.01, 0.1, 1.0])
    for beta in (0.5, 30.0, 300.0):
        phi, gain, c = gf.rate_transition(dt, beta)
        w0, u = 0.7, -3.0
        np.testing.assert_allclose(phi * w0 + gain * u, np.exp(-beta * dt) * w0 + (1 - np.exp(-beta * dt)) * u / beta,
                                   rtol=1e-12)
        s = np.linspace(0.0, 1.0, 200001)[None, :] * dt[:, None]
        numeric = np.trapz(np.exp(-2 * beta * s), s, axis=1)
        np.testing.assert_allclose(c, numeric, rtol=1e-6)
        assert np.all((phi > 0) & (phi <= 1))
    phi, gain, c = gf.rate_transition(dt, 0.0)
    np.testing.assert_allclose(phi, 1.0)
    np.testing.assert_allclose(gain, dt)
    np.testing.assert_allclose(c, dt)


def test_motion_prior_noise_adds_the_substituted_thrust_along_the_thrust_direction():
    """W = Σ^-½ of Σ = diag(q_p I, q_v I + q_h b bᵀ) Δt: (Wᵀ W)⁻¹ is Σ for any tilt of b (not
    unit-normalised) and Δt, and with q_h = 0 it is the isotropic prior."""
    from factors.graph_factors import B, motion_prior_sqrt_information

    rng = np.random.default_rng(7)
    N, D = 5, 13
    x = rng.normal(size=(N, D))
    x[:, B] = rng.normal(size=(N, 3)) * 0.3 + [0.0, 0.0, 1.2]
    dt = rng.uniform(0.005, 0.03, N)
    q_p, q_v = 1e-6, 0.003
    q_h = np.array([0.0, 0.01, 0.3, 1.0, 0.05])
    W = motion_prior_sqrt_information(x, dt, q_p, q_v, q_h)
    for k in range(N):
        u = x[k, B] / np.linalg.norm(x[k, B])
        want = np.zeros((6, 6))
        want[:3, :3] = q_p * dt[k] * np.eye(3)
        want[3:, 3:] = (q_v * np.eye(3) + q_h[k] * np.outer(u, u)) * dt[k]
        np.testing.assert_allclose(np.linalg.inv(W[k].T @ W[k]), want, rtol=1e-10, atol=1e-18)
