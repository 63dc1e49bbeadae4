"""The compiled fast paths of the estimators against the plain computations they replace:
the fused KF step against predict/update/estimate_row, the compiled input conditioning
against the numpy expressions of the conditioning rules."""

import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import synthetic_flight as sf  # noqa: E402

from factors import NoiseParams, empty_measurement  # noqa: E402
from factors.inputs import InputConditioner  # noqa: E402
from factors.kf import PaperKF, estimate_row  # noqa: E402
from factors.models import paper_body_rates, thrust_accel, torque_angular_accel  # noqa: E402
from propsense.records import ESTIMATE_DTYPE  # noqa: E402


@pytest.fixture(scope="module")
def flight():
    fl = sf.make_flight(duration_s=4.0, seed=4, yaw_amp_rad=0.5)
    m = fl.measurements.copy()
    m["pos_valid"][50:80] = False
    m["bz_valid"][100:130] = False
    m["px"][150] = np.nan  # NaN behind a valid flag
    m["cov_p_xx"][160:170] = np.nan  # no usable covariance: the fallback model
    m["ray_x"][175] = np.nan  # no usable ray: straight down
    m["cov_p_xy"][180] = 10.0  # not positive definite
    fl.measurements = m
    inputs = fl.inputs()
    om = fl.omega_meas.copy()
    om[200:230, 1] = np.nan  # one motor unknown: scaled by the others
    om[240:250] = np.nan  # all unknown: held
    for k in range(200, 250):
        inputs[k].omega_rad_s = om[k]
    inputs[260].measurement = None
    inputs[261].measurement = empty_measurement(inputs[261].t_s)
    return fl, inputs


@pytest.mark.parametrize("noise", [NoiseParams(), NoiseParams().paper(), sf.synthetic_noise(),
                                   NoiseParams(pos_bias_slow_tau_s=1.0, pos_bias_slow_scale=0.05),
                                   NoiseParams(rpm_staleness_scale=1.0), NoiseParams(q_thrust_partial=0.05, q_thrust_blind=0.3)],
                         ids=["bias", "paper", "synthetic", "slow-bias", "staleness", "thrust-hole"])
def test_compiled_kf_step_is_predict_update_and_estimate_row(flight, noise):
    fl, inputs = flight
    inputs = [replace(inp, rpm_delay_s=0.05) for inp in inputs]  # causal RPM, as propsense run gives the KF
    cond = InputConditioner(fl.vehicle, noise)
    fast, ref = PaperKF(fl.vehicle, noise), PaperKF(fl.vehicle, noise)
    for k, inp in enumerate(inputs):
        s = cond(inp)
        got = fast.step(s)
        if ref.t is None:
            ref._initialise(s)
        else:
            ref.predict(s, s.t_s - ref.t)
        ref.t = s.t_s
        ref.update(s)
        want = estimate_row(s.t_s, ref.x[0:3], ref.x[3:6], ref.b, ref.P, ref.Pb, s.flag | (0 if ref.position_seen else 4))
        assert got.dtype == ESTIMATE_DTYPE
        assert got["flag"] == want["flag"]
        for c in ESTIMATE_DTYPE.names:
            # the same operations in a different order of summation: rounding only
            np.testing.assert_allclose(got[c], want[c], rtol=1e-12, atol=1e-12, err_msg=f"{c} at step {k}")
        np.testing.assert_allclose(fast.P, ref.P, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(fast.Pb_full, ref.Pb_full, rtol=1e-12, atol=1e-15)


def _reference_scatter_scale(noise, history, t, z, C_base):
    """The local-scatter rule written plainly: a quadratic in time fitted by weighted least
    squares (weights 1/tr C) to each axis of the positions of the last window, ŝ the mean of
    rᵀ C⁻¹ r over the window divided by 3 (n − 3) / n, then floored and capped."""
    history.append((t, z, C_base))
    inside = [h for h in history if t - h[0] <= noise.pos_scatter_window_s]
    if len(inside) < max(noise.pos_scatter_min_points, 4):
        return 1.0
    tt = np.array([h[0] for h in inside]) - t
    Z = np.array([h[1] for h in inside])
    w = np.array([1.0 / np.trace(h[2]) for h in inside])
    A = np.vander(tt, 3) * np.sqrt(w)[:, None]
    coef, *_ = np.linalg.lstsq(A, Z * np.sqrt(w)[:, None], rcond=None)
    r = Z - np.vander(tt, 3) @ coef
    total = sum(float(r[i] @ np.linalg.solve(inside[i][2], r[i])) for i in range(len(inside)))
    s_hat = total / (3.0 * (len(inside) - 3))
    return min(max(noise.pos_scatter_min_scale, s_hat), 100.0)


def _reference_position(noise, f, names, history=None):
    """The position conditioning rules of factors.inputs written plainly in numpy (``history``
    the list of earlier positions with a frontend covariance, for the local scatter)."""
    g = {n: f[i] for i, n in enumerate(names)}
    if not g["pos_valid"]:
        return None
    z = np.array([g["px"], g["py"], g["pz"]], float)
    if not np.isfinite(z).all():
        return None
    ray = np.array([g["ray_x"], g["ray_y"], g["ray_z"]], float)
    nr = math.sqrt(ray @ ray) if np.isfinite(ray).all() else 0.0
    ray = ray / nr if nr > 1e-9 else np.array([0.0, 0.0, -1.0])
    c = [g[f"cov_p_{k}"] for k in ("xx", "xy", "xz", "yy", "yz", "zz")]
    C = np.array([[c[0], c[1], c[2]], [c[1], c[3], c[4]], [c[2], c[4], c[5]]], float)
    if noise.sigma_lat_floor_m > 0 and np.isfinite(C).all():
        C = C + noise.sigma_lat_floor_m**2 * (np.eye(3) - np.outer(ray, ray))
    if np.isfinite(C).all():
        across = np.eye(3) - np.outer(ray, ray)
        C = C + (noise.pos_cov_lateral_scale - 1.0) * across @ C @ across
    C = C * noise.pos_cov_scale
    if not (np.isfinite(C).all() and np.all(np.linalg.eigvalsh(C) > 1e-12)):
        depth = float(g["depth_m"])
        if not (np.isfinite(depth) and depth > 0):
            return None
        sl, sd = noise.sigma_lat_m, noise.sigma_depth_per_m2 * depth**2
        C = sl**2 * np.eye(3) + (sd**2 - sl**2) * np.outer(ray, ray)
    elif noise.pos_scatter_window_s > 0 and history is not None:
        C = C * _reference_scatter_scale(noise, history, float(g["t_s"]), z, C / noise.pos_cov_scale)
    sd2 = max(float(ray @ C @ ray), 1e-12)
    sl2 = max(0.5 * (np.trace(C) - sd2), 1e-12)
    return z, C, math.sqrt(sl2), math.sqrt(sd2)


@pytest.mark.parametrize("noise", [NoiseParams(), NoiseParams().paper(), sf.synthetic_noise(),
                                   NoiseParams(pos_bias_slow_tau_s=1.0, pos_bias_slow_scale=0.05),
                                   NoiseParams(rpm_staleness_scale=1.0), NoiseParams(q_thrust_partial=0.05, q_thrust_blind=0.3)],
                         ids=["bias", "paper", "synthetic", "slow-bias", "staleness", "thrust-hole"])
def test_kf_step_from_the_conditioned_vector_is_the_step_from_step_data(flight, noise):
    """What the kf back-end runs (the compiled step reading the conditioning's vector) equals
    the step from the StepData built of that vector (packed back by step_vector), row, flag and
    covariances bit for bit."""
    from factors.kf import ROW_VALUES

    fl, inputs = flight
    inputs = [replace(inp, rpm_delay_s=0.05) for inp in inputs]
    cond_a, cond_b = InputConditioner(fl.vehicle, noise), InputConditioner(fl.vehicle, noise)
    from_vector, from_steps = PaperKF(fl.vehicle, noise), PaperKF(fl.vehicle, noise)
    got, want = np.empty(ROW_VALUES), np.empty(ROW_VALUES)
    for inp in inputs:
        flag_got = from_vector.step_from_vector(cond_a.vector(inp), got)
        flag_want = from_steps.step_values(cond_b(inp), want)
        assert flag_got == flag_want
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(from_vector.P, from_steps.P)
    np.testing.assert_array_equal(from_vector.Pb_full, from_steps.Pb_full)


@pytest.mark.parametrize("noise", [NoiseParams(), NoiseParams().paper(),
                                   NoiseParams(pos_bias_slow_tau_s=1.0, pos_bias_slow_scale=0.05)],
                         ids=["bias", "paper", "slow-bias"])
def test_conditioned_vector_and_step_data_are_one_record(flight, noise):
    """StepData views the conditioning's vector and step_vector packs it back exactly (gaps,
    NaN rows, substituted speeds), so the batch's StepArrays from the stacked vectors are those
    of the StepData the other back-ends see."""
    from factors.graph import StepArrays
    from factors.inputs import _H_SCATTER_SCALE, _O_HOLDS, step_data, step_vector

    fl, inputs = flight
    cond = InputConditioner(fl.vehicle, noise)
    vectors = [cond.vector(inp) for inp in inputs]
    step_fields = np.ones(len(vectors[0]), bool)
    step_fields[_O_HOLDS + _H_SCATTER_SCALE] = False  # the conditioner's own state, not the step's
    for v in vectors:
        np.testing.assert_array_equal(step_vector(step_data(v))[step_fields], v[step_fields])
    steps = [step_data(v) for v in vectors]
    a = StepArrays.from_vectors(np.stack(vectors), np.zeros(len(vectors), bool))
    b = StepArrays.from_steps(steps)
    for name in a.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert not a.pos_ok[50:80].any() and not a.bz_ok[100:130].any()  # the fixture's gaps are seen


@pytest.mark.parametrize("noise", [NoiseParams(), sf.synthetic_noise()], ids=["default", "synthetic"])
def test_compiled_conditioning_follows_the_rules(flight, noise):
    fl, inputs = flight
    cond = InputConditioner(fl.vehicle, noise)
    names = fl.measurements.dtype.names
    eye = np.eye(len(fl.vehicle.motors))
    n = len(fl.vehicle.motors)
    last = np.full(n, np.nan)
    peers = np.full((n, n), np.nan)  # every motor's Ω² when motor i was last known
    history = []
    scaled = 0
    for inp in inputs:
        s = cond(inp)
        # RPM: an unknown speed is its last one scaled by the change of the motors known both
        # then and now (held when none is)
        given = np.asarray(inp.omega_rad_s, float) ** 2
        known = np.isfinite(given)
        sq = given.copy()
        latest = known.copy()
        for i in np.flatnonzero(~known):
            common = known & np.isfinite(peers[i])
            common[i] = False
            sq[i] = last[i] * (given[common].sum() / peers[i, common].sum() if common.any() else 1.0)
            latest[i] = common.any() and np.isfinite(last[i])
        last[latest] = sq[latest]
        peers[latest] = given
        np.testing.assert_allclose(s.omega_sq, sq, rtol=1e-13)
        assert s.rpm_substituted == int((~known).sum())
        assert bool(s.flag & 2) == (not known.all())
        np.testing.assert_allclose(s.specific_thrust, thrust_accel(eye, fl.vehicle) @ sq, rtol=1e-13)
        # the differential only from a complete set of speeds (an unknown one: zero)
        diff = sq if known.all() else np.zeros_like(sq)
        np.testing.assert_allclose(s.paper_rates, paper_body_rates(eye, fl.vehicle).T @ diff, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(s.torque_accel, torque_angular_accel(eye, fl.vehicle, noise.inertia_xx_kg_m2,
                                                                        noise.inertia_yy_kg_m2).T @ diff, rtol=1e-12, atol=1e-9)
        ref = None if inp.measurement is None else _reference_position(noise, inp.measurement.item(), names, history)
        assert s.pos_ok == (ref is not None)
        if ref is not None:
            z, C, sl, sd = ref
            np.testing.assert_array_equal(s.z_pos, z)
            # the scatter's normal equations and solve differ from lstsq's in rounding
            np.testing.assert_allclose(s.R_pos, C, rtol=1e-9 if noise.pos_scatter_window_s > 0 else 1e-13, atol=1e-18)
            np.testing.assert_allclose([s.sigma_lat, s.sigma_depth], [sl, sd], rtol=1e-9)
            scaled += cond.last_scatter_scale > 1.0
    # the default noise scales some positions by their scatter (the synthetic turns it off)
    assert (scaled > 0) == (noise.pos_scatter_window_s > 0)


@pytest.mark.parametrize("noise", [NoiseParams(), sf.synthetic_noise()], ids=["bias", "synthetic"])
def test_batch_chain_solver_is_gtsams_elimination(flight, noise):
    """The block-tridiagonal Cholesky and its backward marginal recursion give GTSAM's
    multifrontal solution and marginal covariances (same Gauss–Newton iterations)."""
    from factors import BatchEstimator

    fl, inputs = flight
    fast, ref = BatchEstimator(fl.vehicle, noise), BatchEstimator(fl.vehicle, noise)
    ref._solve_chain = lambda *args: None  # force the GTSAM path
    for inp in inputs[:250]:
        fast.push(inp)
        ref.push(inp)
    a, b = fast.finish(), ref.finish()
    assert fast.iterations == ref.iterations
    for c in ESTIMATE_DTYPE.names:
        if c == "flag":
            np.testing.assert_array_equal(a[c], b[c])
            continue
        # two Cholesky factorisations of normal equations whose whitened rows span ~1e-1..1e4:
        # they agree to ~1e-8 of each column's scale, not bitwise
        scale = max(1.0, float(np.max(np.abs(b[c]))))
        np.testing.assert_allclose(a[c], b[c], rtol=0, atol=1e-6 * scale, err_msg=c)


def test_chain_covariances_are_the_inverse_of_the_normal_equations():
    from factors.graph import chain_covariances, chain_solve

    rng = np.random.default_rng(1)
    N, D, m = 6, 4, 7
    A0 = rng.normal(size=(D + 1, D))
    b0 = rng.normal(size=D + 1)
    Ap, An, b = rng.normal(size=(N - 1, m, D)), rng.normal(size=(N - 1, m, D)), rng.normal(size=(N - 1, m))
    A = np.zeros(((D + 1) + (N - 1) * m, N * D))
    rhs = np.zeros(len(A))
    A[:D + 1, :D], rhs[:D + 1] = A0, b0
    for k in range(N - 1):
        r = slice(D + 1 + k * m, D + 1 + (k + 1) * m)
        A[r, k * D:(k + 1) * D], A[r, (k + 1) * D:(k + 2) * D], rhs[r] = Ap[k], An[k], b[k]
    L, M = np.empty((N, D, D)), np.empty((N - 1, D, D))
    ok, delta = chain_solve(A0.T @ A0, A0.T @ b0, Ap, An, b, L, M)
    assert ok
    np.testing.assert_allclose(delta.ravel(), np.linalg.lstsq(A, rhs, rcond=None)[0], rtol=1e-10, atol=1e-12)
    cov = np.linalg.inv(A.T @ A)
    covs = chain_covariances(L, M)
    for k in range(N):
        np.testing.assert_allclose(covs[k], cov[k * D:(k + 1) * D, k * D:(k + 1) * D], rtol=1e-9, atol=1e-12)
    bad = np.zeros((D, D))  # not positive definite: refused, not garbage
    assert not chain_solve(bad, np.zeros(D), np.zeros((0, m, D)), np.zeros((0, m, D)), np.zeros((0, m)),
                           np.empty((1, D, D)), np.empty((0, D, D)))[0]


def _one_step_noises():
    from dataclasses import fields, replace

    out = [NoiseParams(), NoiseParams().paper(), sf.synthetic_noise(), replace(NoiseParams(), bz_bias_scale=0.0),
           replace(NoiseParams(), pos_bias_slow_tau_s=1.0, pos_bias_slow_scale=0.05),
           replace(NoiseParams(), q_thrust_partial=0.05, q_thrust_blind=0.3),
           replace(NoiseParams(), accel_bias_sigma=0.05, accel_bias_tau_s=0.7),
           replace(NoiseParams(), accel_bias_sigma=0.0)]
    if "robust_huber_k" in {f.name for f in fields(NoiseParams)}:
        out.append(replace(NoiseParams(), robust_huber_k=1.5))
    return out


@pytest.mark.parametrize("noise", _one_step_noises())
def test_compiled_one_step_is_the_vectorised_linearisation(flight, noise):
    """The fixed-lag's compiled prediction and step block equal predict_state / step_blocks on
    that step (torque model, with and without bias states, yaw, gaps, invalid measurements)."""
    from factors import GraphModel
    from factors.graph import StepArrays, one_step, predict_state, step_blocks
    from factors.graph_factors import state_layout

    fl, inputs = flight
    model = GraphModel()
    D = state_layout(model, noise).dim
    cond = InputConditioner(fl.vehicle, noise)
    rng = np.random.default_rng(3)
    steps = [cond(i) for i in inputs]
    for k in list(range(1, 40)) + list(range(45, 300, 7)):
        s, t_prev = steps[k], steps[k - 1].t_s
        x_prev = rng.normal(size=D) * 0.3
        x_prev[6:9] = [0.1, -0.2, 1.0]
        x_next = x_prev + rng.normal(size=D) * 0.05
        dt = s.t_s - t_prev if k % 5 else 0.0  # equal stamps: the Δt floor
        st = StepArrays.from_steps([s], s.t_s - dt)
        x_pred, blk = one_step(model, noise, x_prev, s, dt, x_next)
        np.testing.assert_allclose(x_pred, predict_state(model, noise, x_prev[None], st)[0], rtol=1e-13, atol=1e-14)
        ref = step_blocks(model, noise, x_prev[None], x_next[None], st)
        for got, want in ((blk.A_prev, ref.A_prev[0]), (blk.A_next, ref.A_next[0]), (blk.b, ref.b[0])):
            scale = max(1.0, float(np.max(np.abs(want))))
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * scale, err_msg=f"step {k}")


@pytest.mark.parametrize("noise", _one_step_noises())
def test_compiled_whole_log_blocks_are_the_vectorised_linearisation(flight, noise):
    """The batch's compiled step blocks (the one-step kernel over every step) equal the
    vectorised step_blocks on the whole log, gaps, invalid rows and substituted speeds included;
    a model the kernel does not cover (the paper's rotation) still takes the vectorised path."""
    from factors import GraphModel
    from factors.graph import StepArrays, step_blocks
    from factors.graph_factors import state_layout

    fl, inputs = flight
    model = GraphModel()
    D = state_layout(model, noise).dim
    cond = InputConditioner(fl.vehicle, noise)
    st = StepArrays.from_steps([cond(i) for i in inputs])
    st_next = StepArrays(*(getattr(st, f)[1:] for f in st.__dataclass_fields__))
    X = np.random.default_rng(5).normal(size=(len(st), D)) * 0.3
    X[:, 6:9] += [0.1, -0.2, 1.0]
    got = step_blocks(model, noise, X[:-1], X[1:], st_next)
    want = step_blocks(model, noise, X[:-1], X[1:], st_next, compiled=False)
    for g, w in ((got.A_prev, want.A_prev), (got.A_next, want.A_next), (got.b, want.b)):
        assert g.shape == w.shape
        scale = np.maximum(1.0, np.max(np.abs(w), axis=tuple(range(1, w.ndim)), keepdims=True))
        assert np.all(np.abs(g - w) <= 1e-12 * scale)
    paper = GraphModel(rotation="paper")
    a = step_blocks(paper, noise, X[:-1, :state_layout(paper, noise).dim], X[1:, :state_layout(paper, noise).dim], st_next)
    b = step_blocks(paper, noise, X[:-1, :state_layout(paper, noise).dim], X[1:, :state_layout(paper, noise).dim], st_next,
                    compiled=False)
    np.testing.assert_array_equal(a.A_next, b.A_next)


def test_compiled_state_rows_are_estimates_from_states():
    from factors.graph import estimates_from_states, state_rows

    rng = np.random.default_rng(8)
    N, D = 20, 19
    X = rng.normal(size=(N, D))
    X[:, 6:9] = rng.normal(size=(N, 3)) * 0.3 + [0, 0, 1]
    A = rng.normal(size=(N, D, D))
    covs = A @ np.transpose(A, (0, 2, 1)) * 0.01
    flags = rng.integers(0, 16, N).astype(np.int8)
    t = np.arange(N) * 0.01
    want = estimates_from_states(t, X, covs, flags)
    got = state_rows(t, X, covs, flags)
    np.testing.assert_array_equal(got["flag"], want["flag"])
    for c in ESTIMATE_DTYPE.names:
        np.testing.assert_allclose(got[c], want[c], rtol=1e-12, atol=1e-14, err_msg=c)


@pytest.mark.parametrize("noise", [NoiseParams(), sf.synthetic_noise()], ids=["bias", "synthetic"])
def test_fixed_lag_read_out_covariances_are_isam2_marginals(flight, noise):
    """The smoothed σ and covariances the fixed-lag reads out from its chain recursion equal
    iSAM2's marginalCovariance of the same states (through gaps, relinearisation batches and
    the marginalisation of the states that left the window)."""
    from factors import FixedLagEstimator

    fl, inputs = flight
    fast = FixedLagEstimator(fl.vehicle, noise, lag_s=0.3)
    ref = FixedLagEstimator(fl.vehicle, noise, lag_s=0.3)
    ref._chain.covariances = lambda lo, hi: None  # iSAM2's marginals
    for inp in inputs:
        fast.push(inp)
        ref.push(inp)
    a, b = fast.finish(), ref.finish()
    assert len(a) == len(b) == len(inputs)
    for c in ESTIMATE_DTYPE.names:
        if c == "flag":
            np.testing.assert_array_equal(a[c], b[c])
            continue
        # normal equations (Cholesky) against iSAM2's QR: the information spans ~1e-2..1e8
        scale = max(1e-3, float(np.max(np.abs(b[c]))))
        np.testing.assert_allclose(a[c], b[c], rtol=1e-6, atol=1e-7 * scale, err_msg=c)


@pytest.mark.parametrize("noise", [NoiseParams(), sf.synthetic_noise()], ids=["bias", "synthetic"])
def test_fixed_lag_newest_state_is_isam2s_estimate_and_marginal(flight, noise):
    """The newest state's estimate and covariance, taken from the root clique's conditional
    R δ = d (x_lin + R⁻¹d, R⁻¹R⁻ᵀ), are iSAM2's calculateEstimateVector and
    marginalCovariance of it, chunk by chunk (through gaps, relinearisations and read-outs).
    The two are the same solve up to rounding (iSAM2 back-substitutes the tree and inverts the
    information RᵀR, squaring R's condition number; measured ≤ 1e-12 σ here, held to 1e-7 σ);
    taken from a stale or wrong conditional they would be off by a visible part of σ. Every chunk
    takes the conditional's path (no fallback to iSAM2's calls)."""
    from factors import FixedLagEstimator

    fl, inputs = flight
    est = FixedLagEstimator(fl.vehicle, noise, lag_s=0.3)
    for inp in inputs:
        est.push(inp)
        k = est.k - 1
        assert est.newest_state_fallbacks == 0, k  # the conditional's path, not iSAM2's calls
        x = np.asarray(est.smoother.calculateEstimateVector(k))
        C = np.asarray(est.smoother.marginalCovariance(k))
        sigma = np.sqrt(np.diag(C))
        assert np.all(np.abs(est.x_last - x) <= 1e-7 * sigma), k
        assert np.all(np.abs(est.C_last - C) <= 1e-7 * np.outer(sigma, sigma)), k


@pytest.mark.parametrize("noise", [NoiseParams(), sf.synthetic_noise()], ids=["bias", "synthetic"])
def test_fixed_lag_reads_out_the_windows_exact_solution(flight, noise):
    """The states read out are the exact solution of the window's linear system at the moment
    they are read (its factors solved afresh by QR), although iSAM2 back-substitutes only when
    asked and the chunks in between take the newest state from the root alone: every state
    vector to 1e-8 (rounding is ~1e-12 here) and the rows written from them. A replaced clique
    left out of the back-substitution, or a wildfire threshold that stops it (1e9), fails this;
    GTSAM's default 1e-3 happens to leave this flight's states exact too."""
    import gtsam

    from factors import FixedLagEstimator

    fl, inputs = flight
    est = FixedLagEstimator(fl.vehicle, noise, lag_s=0.3)
    emit = est._emit
    checked = []

    def spy(until_t):
        n = len(est.smoothed)
        lin_point = est.smoother.getLinearizationPoint()
        exact = est.smoother.getFactors().linearize(lin_point).optimize(gtsam.EliminateQR)
        keys = [key for key, t_s, _ in est._pending if t_s <= until_t]
        states = {key: np.asarray(est.smoother.calculateEstimateVector(key)) for key in keys}
        emit(until_t)
        rows = est.smoothed[n:]
        assert len(rows) == len(keys)
        for key, row in zip(keys, rows):
            x = np.asarray(lin_point.atVector(key)) + np.asarray(exact.at(key))
            np.testing.assert_allclose(states[key], x, rtol=0, atol=1e-8, err_msg=str(key))
            for i, c in enumerate(("px", "py", "pz", "vx", "vy", "vz")):
                assert abs(row[c] - x[i]) <= 1e-8, (key, c)
        checked.extend(keys)

    est._emit = spy
    for inp in inputs:
        est.push(inp)
    est.finish()
    assert checked == list(range(est.k))


@pytest.mark.parametrize("every,again", [(1, 0), (4, 0), (5, 0), (1, 30), (4, 30)])
def test_fixed_lag_relinearises_every_step_once(flight, every, again):
    """Every step factor is replaced once, relinearize_after chunks later (in batches every
    ``relinearize_every`` chunks: at an age of relinearize_after to relinearize_after +
    relinearize_every − 1, one more when the batch falls on a read-out chunk), and with
    ``relinearize_again_after`` once more at that age (the same batching)."""
    from factors import FixedLagEstimator

    fl, inputs = flight
    est = FixedLagEstimator(fl.vehicle, NoiseParams(), lag_s=0.5, relinearize_every=every,
                            relinearize_after=8, relinearize_again_after=again)
    ages: dict[int, list[int]] = {}
    relinearize = est._relinearize

    def spy(graph):
        remove, steps = relinearize(graph)
        assert len(remove) == len(steps)
        for j in steps:
            ages.setdefault(j, []).append(est.k - j)
        return remove, steps

    est._relinearize = spy
    n = 300
    for inp in inputs[:n]:
        est.push(inp)
    R, E = est.relinearize_after, est.relinearize_every
    want = [R] + ([again] if again else [])
    last = max(want)
    assert all(len(a) == len(want) for j, a in ages.items() if j < n - last - E)
    assert all(len(a) <= len(want) for a in ages.values())
    for a in ages.values():
        for got, age in zip(a, want):
            assert got == age if E == 1 else age <= got <= age + E
    assert set(range(1, n - R - E)) <= set(ages)


@pytest.mark.parametrize("capacity", [40, 160])
def test_window_chain_keeps_its_covariances_through_shifts_and_growth(flight, capacity):
    """The read-out covariances stay iSAM2's when the chain's buffers slide (160) or have to
    grow (40: fewer slots than states in the window)."""
    from factors import FixedLagEstimator
    from factors.graph import WindowChain

    fl, inputs = flight
    noise = NoiseParams()
    fast = FixedLagEstimator(fl.vehicle, noise, lag_s=0.3)
    fast._chain = WindowChain(fast._chain.dim, capacity=capacity)
    ref = FixedLagEstimator(fl.vehicle, noise, lag_s=0.3)
    ref._chain.covariances = lambda lo, hi: None
    for inp in inputs:
        fast.push(inp)
        ref.push(inp)
    a, b = fast.finish(), ref.finish()
    assert fast._chain.base > 0
    assert (fast._chain.capacity > capacity) == (capacity == 40)
    for c in ("px_sigma", "pz_sigma", "vy_sigma", "roll_deg_sigma", "cov_py_pz", "cov_px_vx"):
        scale = max(1e-3, float(np.max(np.abs(b[c]))))
        np.testing.assert_allclose(a[c], b[c], rtol=1e-6, atol=1e-7 * scale, err_msg=c)
