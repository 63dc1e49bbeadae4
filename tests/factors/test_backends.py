"""The three back-ends behind one interface: accuracy order, consistency, fixed-lag semantics,
and bad input (gaps, invalid chunks, observer pose gaps, NaN) predicted through, flagged."""

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import synthetic_flight as sf  # noqa: E402

import factors  # noqa: E402
from factors import (  # noqa: E402
    FLAG_PREDICTED, FLAG_RPM_INCOMPLETE, EstimatorInput, GraphModel, empty_measurement, make_estimator,
)
from propsense.records import ESTIMATE_DTYPE, MEASUREMENT_DTYPE, set_cov_upper  # noqa: E402

COLS = ["px", "py", "pz", "vx", "vy", "vz", "roll_deg", "pitch_deg"]
BACKENDS = ["kf", "fixed-lag", "batch"]


def run(backend, vehicle, inputs, lag_s=0.5, model=None, noise=None):
    est = make_estimator(backend, vehicle, noise or sf.synthetic_noise(), lag_s=lag_s, model=model)
    pushed = [est.push(i) for i in inputs]
    return est, pushed, est.finish()


@pytest.fixture(scope="module")
def flight():
    return sf.make_flight(duration_s=6.0, seed=4)


@pytest.fixture(scope="module")
def results(flight):
    return {b: run(b, flight.vehicle, flight.inputs())[2] for b in BACKENDS}


def test_every_backend_returns_one_finite_row_per_state(flight, results):
    for b, out in results.items():
        assert out.dtype == ESTIMATE_DTYPE
        np.testing.assert_array_equal(out["t_s"], flight.t_s, err_msg=b)
        vals = np.column_stack([out[c] for c in COLS] + [out[f"{c}_sigma"] for c in COLS])
        assert np.isfinite(vals).all(), b
        assert (vals[:, 8:] > 0).all(), b


def test_estimates_carry_the_position_velocity_covariance(results):
    """The cov_* columns complete the σ columns to a symmetric positive-definite 6×6 block, and
    they are written: position and velocity are correlated (velocity is observed only through
    position), which a diagonal-only block (zeros there) would hide."""
    from propsense.records import pv_covariance

    for b, out in results.items():
        C = pv_covariance(out)
        assert np.all(np.linalg.eigvalsh(C) > 0), b
        rho = C[:, [0, 1, 2], [3, 4, 5]] / np.sqrt(C[:, [0, 1, 2], [0, 1, 2]] * C[:, [3, 4, 5], [3, 4, 5]])
        assert np.all(np.abs(rho) < 1) and np.max(np.abs(rho)) > 0.1, b


def test_smoothers_beat_the_kf_on_every_axis(flight, results):
    """Same model, same noise: smoothing over a window (and the whole log) must do better."""
    err = {b: sf.estimate_errors(out, flight) for b, out in results.items()}
    for b in ("fixed-lag", "batch"):
        for c in COLS:
            assert err[b][c] < err["kf"][c], (b, c, err[b][c], err["kf"][c])
    for c in COLS:  # the whole log: at least 30% below the KF on every axis
        assert err["batch"][c] < 0.7 * err["kf"][c], (c, err["batch"][c], err["kf"][c])


def white_measurement_inputs(p, bz, sigma_pos, sigma_bz, dt, omega, rng) -> list:
    """Estimator inputs at a constant motor speed ``omega`` with position and b_z measurements of
    the truth ``p``, ``bz`` (N, 3), their errors white with exactly the stated covariance: position
    σ ``sigma_pos`` per world axis (the camera looking straight down from 5 m), b_z ``sigma_bz`` per
    component."""
    N = len(p)
    m = np.zeros(N, MEASUREMENT_DTYPE)
    m["t_s"] = np.arange(N) * dt
    C = np.diag(np.square(sigma_pos))
    zp = p + rng.normal(size=(N, 3)) * np.asarray(sigma_pos)
    m["px"], m["py"], m["pz"] = zp.T
    set_cov_upper(m, "cov_p_", np.broadcast_to(C, (N, 3, 3)))
    zb = bz + rng.normal(0, sigma_bz, (N, 3))
    m["bz_x"], m["bz_y"], m["bz_z"] = zb.T
    m["ray_x"], m["ray_y"], m["ray_z"], m["depth_m"] = 0.0, 0.0, -1.0, 5.0
    m["pos_valid"] = m["bz_valid"] = True
    return [EstimatorInput(float(m["t_s"][k]), omega, m[k]) for k in range(N)]


def test_sigma_is_honest_on_a_linear_gaussian_truth():
    """A truth drawn from the estimators' own model (random-walk velocity with Q, measurements
    with R): the normalised squared error of every component averages 1 (NEES of 8 dof ≈ 8).
    With ~10 independent velocity error episodes in 12 s the sample mean of z² has a spread of
    about ±40%, hence the band."""
    rng = np.random.default_rng(0)
    noise = sf.synthetic_noise(q_pos=1e-4, q_vel=0.2, q_bz=1e-3, sigma_bz=0.05)
    veh = sf.x500_vehicle()
    N, dt = 1200, 0.01
    om = np.full(4, np.sqrt(veh.mass_kg * 9.81 / (4 * veh.thrust_coefficient)))
    x, b = np.zeros(6), np.array([0.0, 0.0, 1.0])
    X, Bz = [], []
    for k in range(N):
        if k:
            x[:3] += x[3:] * dt + rng.normal(0, np.sqrt(noise.q_pos * dt), 3)
            x[3:] += rng.normal(0, np.sqrt(noise.q_vel * dt), 3)
            b = b + rng.normal(0, np.sqrt(noise.q_bz * dt), 3)
        X.append(x.copy())
        Bz.append(b / np.linalg.norm(b))
    X, Bz = np.array(X), np.array(Bz)
    inputs = white_measurement_inputs(X[:, :3], Bz, [0.05, 0.05, 0.5], noise.sigma_bz, dt, om, rng)
    from propsense.frames import roll_pitch_from_bz

    r, p = roll_pitch_from_bz(Bz)
    truth = np.column_stack([X, np.degrees(r), np.degrees(p)])
    for backend in ("batch", "fixed-lag"):
        out = run(backend, veh, inputs, model=GraphModel(rotation="paper"), noise=noise)[2]
        E = np.column_stack([out[c] for c in COLS]) - truth
        S = np.column_stack([out[f"{c}_sigma"] for c in COLS])
        z2 = np.mean((E[100:] / S[100:]) ** 2, axis=0)
        assert np.all((z2 > 0.5) & (z2 < 1.6)), (backend, z2)
        assert 6.0 < z2.sum() < 11.0, (backend, z2.sum())


def test_unmodelled_acceleration_state_keeps_sigma_honest_under_a_correlated_force():
    """A truth whose acceleration has, beside white noise q_vel, a first-order Gauss–Markov
    force per axis (σ_a 0.2 m/s², τ 2 s: a gusting wind on the airframe, which the thrust model
    cannot know). With the graphs' unmodelled-acceleration state at the truth's σ_a and τ, the
    velocity's normalised squared error z² averages 1: with about a dozen independent episodes
    of τ per axis in 24 s, z² of a consistent estimator is ~χ²₁₂/12 per axis (99 % inside
    0.3–2.2) and ~χ²₃₆/36 averaged over the three (99 % inside 0.55–1.6). Without the state, at
    the same q_vel, the velocity σ is too small: with 20 cm lateral position noise the estimate's
    bandwidth is ω ≈ (q_vel / (σ_p² Δt))^¼ ≈ 1.5 rad/s, where the force's density
    2σ_a²τ / (1 + ω²τ²) ≈ 0.016 m²/s³ is eight times q_vel, so the mean z² is above that band."""
    from dataclasses import replace

    rng = np.random.default_rng(1)
    tau, sig_a = 2.0, 0.2
    noise = sf.synthetic_noise(q_pos=1e-4, q_vel=0.002, q_bz=1e-3, sigma_bz=0.05, accel_bias_sigma=sig_a,
                               accel_bias_tau_s=tau)
    veh = sf.x500_vehicle()
    N, dt = 2400, 0.01
    om = np.full(4, np.sqrt(veh.mass_kg * 9.81 / (4 * veh.thrust_coefficient)))
    phi = np.exp(-dt / tau)
    x, a_u = np.zeros(6), rng.normal(0, sig_a, 3)
    X = []
    for k in range(N):
        if k:
            x[:3] += x[3:] * dt + 0.5 * a_u * dt * dt + rng.normal(0, np.sqrt(noise.q_pos * dt), 3)
            x[3:] += a_u * dt + rng.normal(0, np.sqrt(noise.q_vel * dt), 3)
            a_u = phi * a_u + rng.normal(0, sig_a * np.sqrt(1 - phi * phi), 3)
        X.append(x.copy())
    X = np.array(X)
    level = np.tile([0.0, 0.0, 1.0], (N, 1))
    inputs = white_measurement_inputs(X[:, :3], level, [0.2, 0.2, 0.5], noise.sigma_bz, dt, om, rng)
    vel = ["vx", "vy", "vz"]
    for backend in ("batch", "fixed-lag"):
        for carried in (True, False):
            nz = noise if carried else replace(noise, accel_bias_sigma=0.0)
            out = run(backend, veh, inputs, noise=nz)[2]
            E = np.column_stack([out[c] for c in vel]) - X[:, 3:]
            S = np.column_stack([out[f"{c}_sigma"] for c in vel])
            z2 = np.mean((E[100:] / S[100:]) ** 2, axis=0)
            if carried:
                assert np.all((z2 > 0.3) & (z2 < 2.2)) and 0.55 < z2.mean() < 1.6, (backend, z2)
            else:
                assert z2.mean() > 1.6, (backend, z2)


def test_fixed_lag_emits_filtered_now_and_smoothed_after_the_lag(flight):
    lag = 0.5
    est = make_estimator("fixed-lag", flight.vehicle, sf.synthetic_noise(), lag_s=lag)
    seen = []
    for inp in flight.inputs():
        row = est.push(inp)
        assert len(row) == 1 and row["t_s"][0] == inp.t_s  # the filtered estimate of this step
        new = est.pop_smoothed()
        assert np.all(new["t_s"] <= inp.t_s - lag + 1e-9)  # smoothed only once it has aged ≥ lag
        seen.append(new)
    out = est.finish()
    emitted = np.concatenate(seen)
    assert len(emitted) > 0.8 * (len(flight.t_s) - lag / 0.01)
    np.testing.assert_array_equal(out["t_s"], flight.t_s)
    filtered = np.concatenate([np.atleast_1d(r) for r in est.filtered])
    # smoothing shrinks the uncertainty of every state that had data after it
    inside = out["t_s"] < flight.t_s[-1] - lag
    assert np.all(out["pz_sigma"][inside] < filtered["pz_sigma"][inside])


def test_batch_emits_nothing_until_finish(flight):
    est = make_estimator("batch", flight.vehicle, sf.synthetic_noise())
    assert all(len(est.push(i)) == 0 for i in flight.inputs()[:10])
    assert len(est.finish()) == 10


def test_unknown_backend_is_refused(flight):
    with pytest.raises(ValueError, match="unknown backend"):
        make_estimator("ukf", flight.vehicle, sf.synthetic_noise())


# --------------------------------------------------------------------------- bad input


def degraded_inputs(flight):
    """Gaps, an all-invalid chunk, an observer pose gap, NaN in measurements and in RPM."""
    m = flight.measurements.copy()
    gap = (flight.t_s >= 2.0) & (flight.t_s < 3.0)
    m["pos_valid"][gap] = False
    m["bz_valid"][gap] = False
    m["px"][gap] = np.nan
    obs_gap = (flight.t_s >= 4.0) & (flight.t_s < 4.3)  # frontend: no observer pose -> no position
    m["pos_valid"][obs_gap] = False
    m["reason"][obs_gap] = 6
    m["px"][obs_gap] = m["py"][obs_gap] = m["pz"][obs_gap] = np.nan
    m["px"][100] = np.nan  # NaN behind a valid flag
    m["bz_y"][120] = np.nan
    m["cov_p_zz"][140] = np.nan  # unusable covariance: the fallback depth model is used
    inputs = flight.inputs()
    for k in range(len(inputs)):
        inputs[k].measurement = m[k]
    inputs[150] = EstimatorInput(inputs[150].t_s, inputs[150].omega_rad_s, empty_measurement(inputs[150].t_s))
    inputs[151] = EstimatorInput(inputs[151].t_s, inputs[151].omega_rad_s, None)
    om = inputs[160].omega_rad_s.copy()
    om[2] = np.nan
    inputs[160] = EstimatorInput(inputs[160].t_s, om, m[160])
    inputs[161] = EstimatorInput(inputs[161].t_s, np.full(4, np.nan), m[161])
    return inputs, gap, obs_gap


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_input_is_predicted_through_and_flagged(flight, results, backend):
    inputs, gap, obs_gap = degraded_inputs(flight)
    out = run(backend, flight.vehicle, inputs)[2]
    vals = np.column_stack([out[c] for c in COLS] + [out[f"{c}_sigma"] for c in COLS])
    assert np.isfinite(vals).all()
    pred = (out["flag"] & FLAG_PREDICTED) != 0
    assert pred[gap].all() and pred[obs_gap].all()
    assert pred[[100, 120, 150, 151]].all()
    assert not pred[140]  # the fallback covariance keeps the measurement
    rpm = (out["flag"] & FLAG_RPM_INCOMPLETE) != 0
    assert rpm[[160, 161]].all() and not rpm[159]
    # through the 1 s gap the error stays within the (grown) uncertainty ...
    err = np.abs(out["pz"] - flight.p[:, 2])
    assert np.all(err[gap] < 5 * out["pz_sigma"][gap])
    assert np.median(out["pz_sigma"][gap]) > np.median(out["pz_sigma"][~gap])
    # ... and the estimate reconverges: over the last second (1.7 s after the gap, 0.7 s after
    # the observer gap) it is as good as without any bad input (the KF's velocity, with the
    # thrust direction an error it does not model, settles slowest)
    clean = results[backend]
    last = flight.t_s >= 5.0
    slack = 3.0 if backend == "kf" else 1.5
    for c in ("px", "py", "pz", "roll_deg", "pitch_deg"):
        truth = flight.truth_matrix()[last, COLS.index(c)]
        e_bad = np.sqrt(np.mean((out[c][last] - truth) ** 2))
        e_clean = np.sqrt(np.mean((clean[c][last] - truth) ** 2))
        assert e_bad < slack * e_clean + 0.01, (c, e_bad, e_clean)


@pytest.mark.parametrize("backend", BACKENDS)
def test_no_measurement_at_all_still_emits_finite_prior_estimates(flight, backend):
    inputs = [EstimatorInput(i.t_s, i.omega_rad_s, empty_measurement(i.t_s)) for i in flight.inputs()[:50]]
    out = run(backend, flight.vehicle, inputs)[2]
    assert len(out) == 50
    assert np.isfinite(np.column_stack([out[c] for c in COLS])).all()
    assert np.all(out["flag"] & factors.FLAG_UNOBSERVED)
    assert np.all(out["px_sigma"] > 1.0)  # nothing measured: the position is the wide prior


@pytest.mark.parametrize("backend", BACKENDS)
def test_each_backend_starts_at_the_first_position_measurement(flight, backend):
    """Chunks before the first position measurement get the first-state prior, flagged
    unobserved, and leave the estimates after it untouched: a run whose first five chunks have
    no measurement equals, from the sixth on, a run that starts there (the bias states' prior
    is the first measurement's, not the fallback model's)."""
    noise = sf.synthetic_noise(pos_bias_scale=0.5, pos_bias_tau_s=1.0)
    inputs = flight.inputs()[:120]
    blank = [EstimatorInput(i.t_s, i.omega_rad_s, empty_measurement(i.t_s)) for i in inputs[:5]] + inputs[5:]
    out = run(backend, flight.vehicle, blank, noise=noise)[2]
    late = run(backend, flight.vehicle, inputs[5:], noise=noise)[2]
    assert len(out) == len(inputs) and np.all(np.diff(out["t_s"]) > 0)
    assert np.all(out["flag"][:5] & factors.FLAG_UNOBSERVED) and np.all(out["px_sigma"][:5] > 1.0)
    for c in COLS + [f"{c}_sigma" for c in COLS]:
        np.testing.assert_allclose(out[c][5:], late[c], rtol=1e-9, atol=1e-12, err_msg=c)


@pytest.mark.parametrize("backend", BACKENDS)
def test_time_going_backwards_is_refused(flight, backend):
    est = make_estimator(backend, flight.vehicle, sf.synthetic_noise())
    inputs = flight.inputs()
    est.push(inputs[5])
    with pytest.raises(ValueError, match="time order"):
        est.push(inputs[4])
    with pytest.raises(ValueError, match="must be finite"):  # NaN compares false with any time
        est.push(EstimatorInput(float("nan"), inputs[6].omega_rad_s, inputs[6].measurement))


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_step_over_many_chunks_is_taken_chunk_by_chunk(flight, backend):
    """The steps are discretised for one chunk (no Δt³ position term, the thrust integrated
    once), so a push 0.5 s after the last must be predicted through in chunk-long sub-steps.
    It gives the estimates of pushing, at evenly spaced times (a fixed-lag read-out falls on a
    time 0.1 s after the last, to the float), inputs with neither a measurement nor an RPM
    window, whose motor speeds are the nearer push's within 0.1 s of it and unknown further
    from both; and a row only per push."""
    inputs = flight.inputs()[:170]
    before, after = inputs[59], inputs[110]
    dt = after.t_s - before.t_s

    def speeds(t):
        since, until = t - before.t_s, after.t_s - t
        if min(since, until) > 0.1:
            return None
        return before.omega_rad_s if since < until else after.omega_rad_s

    times = [before.t_s + w * dt for w in np.arange(1, 51) / 51]
    between = [replace(after, t_s=t, measurement=None, omega_rad_s=speeds(t), rpm_window_s=0.0) for t in times]
    # about 0.3 s of the 0.51 without speeds, 0.1 s held at each end (the edges to the float)
    assert 29 <= sum(speeds(t) is None for t in times) <= 31
    pushed = inputs[:60] + inputs[110:]
    long_step, long_rows, long_out = run(backend, flight.vehicle, pushed)
    _, chunk_rows, chunk_out = run(backend, flight.vehicle, inputs[:60] + between + inputs[110:])
    assert len(long_step._substeps) == 50
    at_pushes = np.isin(chunk_out["t_s"], [inp.t_s for inp in pushed])
    np.testing.assert_array_equal(long_out["t_s"], chunk_out["t_s"][at_pushes])
    cols = COLS + [f"{c}_sigma" for c in COLS]
    for c in cols:
        np.testing.assert_allclose(long_out[c], chunk_out[c][at_pushes], rtol=1e-7, atol=1e-9, err_msg=c)
    if backend != "batch":  # what push returned at the long step: the filtered estimate there
        long_row, chunk_row = long_rows[60], chunk_rows[110]
        for c in cols:
            np.testing.assert_allclose(long_row[c], chunk_row[c], rtol=1e-7, atol=1e-9, err_msg=c)
    if backend == "fixed-lag":
        assert len(long_step.filtered) == len(pushed)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_one_second_hole_between_pushes_stays_within_its_sigma(flight, backend):
    """The API's form of a measurement gap: no push for 1 s (no measurement; the speeds held
    0.1 s from each end, unknown between).
    Predicted through in sub-steps, the estimates around the hole stay within 5σ of the truth
    (the largest of ~30 correlated samples per axis: a 4σ excursion is already rare for a
    consistent estimator), and the σ just after the hole is wider than just before it, where
    the KF has measurements. The KF with its thrust-direction term (the default τ): the paper's
    (τ = 0) lets the velocity σ ignore the attitude lost in the hole, and ends it 11σ off in px."""
    keep = (flight.t_s < 2.0) | (flight.t_s >= 3.0)
    inputs = [inp for inp, k in zip(flight.inputs(), keep) if k]
    noise = sf.synthetic_noise(thrust_dir_corr_s=factors.NoiseParams().thrust_dir_corr_s)
    out = run(backend, flight.vehicle, inputs, noise=noise)[2]
    np.testing.assert_array_equal(out["t_s"], flight.t_s[keep])
    near = np.abs(out["t_s"] - 3.0) < 0.15
    truth = flight.truth_matrix()[keep]
    for c in ("px", "py", "pz", "vx", "vy", "vz"):
        z = (out[c] - truth[:, COLS.index(c)]) / out[f"{c}_sigma"]
        assert np.all(np.abs(z[near]) < 5), (c, np.abs(z[near]).max())
    if backend == "kf":
        after, before = np.flatnonzero(out["t_s"] >= 3.0)[0], np.flatnonzero(out["t_s"] < 2.0)[-1]
        assert out["pz_sigma"][after] > 2 * out["pz_sigma"][before]


def test_a_step_over_a_minute_is_refused(flight):
    inputs = flight.inputs()[:3]
    est = make_estimator("kf", flight.vehicle, sf.synthetic_noise())
    est.push(inputs[0])
    with pytest.raises(ValueError, match=r"a 60\.0 s step, from t=.* a step over 60 s is taken for a timestamp error"):
        est.push(replace(inputs[1], t_s=inputs[0].t_s + factors.MAX_STEP_S + 0.01))


def test_fixed_lag_restarts_after_a_failed_solve(flight):
    """A solver failure (GTSAM's indeterminate-system error) does not end the run: the
    smoother restarts from its last estimate, flags the step, and carries on finite."""
    est = make_estimator("fixed-lag", flight.vehicle, sf.synthetic_noise(), lag_s=0.5)
    inputs = flight.inputs()[:200]
    for inp in inputs[:100]:
        est.push(inp)

    class FailingOnce:
        def __init__(self, smoother):
            self.smoother = smoother

        def update(self, *args):
            raise RuntimeError("Indeterminate linear system detected")

        def __getattr__(self, name):
            return getattr(self.smoother, name)

    est.smoother = FailingOnce(est.smoother)
    row = est.push(inputs[100])
    assert row["flag"][0] & factors.FLAG_RESET
    assert est.resets == 1 and not isinstance(est.smoother, FailingOnce)
    for inp in inputs[101:]:
        est.push(inp)
    out = est.finish()
    np.testing.assert_array_equal(out["t_s"], flight.t_s[:200])
    assert np.isfinite(np.column_stack([out[c] for c in COLS])).all()
    e = sf.estimate_errors(out[150:], flight)
    assert e["pz"] < 0.2 and e["roll_deg"] < 3.0


class _FailingSmoother:
    """Wraps an IncrementalFixedLagSmoother: its next ``update`` raises GTSAM's indeterminate-
    system error; with ``read_out_fails`` so does every ``calculateEstimateVector``."""

    def __init__(self, smoother, read_out_fails=False):
        self.smoother, self.read_out_fails = smoother, read_out_fails

    def update(self, *args):
        raise RuntimeError("Indeterminate linear system detected")

    def calculateEstimateVector(self, key):
        if self.read_out_fails:
            raise RuntimeError("Requested variable is not in this fixed-lag smoother")
        return self.smoother.calculateEstimateVector(key)

    def __getattr__(self, name):
        return getattr(self.smoother, name)


def test_fixed_lag_restart_on_a_sub_step_flags_the_push_and_loses_no_row(flight):
    """A solver failure on a sub-step (a push 0.6 s after the last), with the window's read-out
    failing too: the push's row carries the restart's flag, and every push still has its row
    (the states in the window read out as filtered, flagged)."""
    est = make_estimator("fixed-lag", flight.vehicle, sf.synthetic_noise(), lag_s=0.5)
    inputs = flight.inputs()[:240]
    pushed = inputs[:100] + inputs[160:]
    for inp in inputs[:100]:
        est.push(inp)
    est.smoother = _FailingSmoother(est.smoother, read_out_fails=True)
    row = est.push(inputs[160])
    assert est.resets == 1 and not isinstance(est.smoother, _FailingSmoother)
    assert row["flag"][0] & factors.FLAG_RESET
    for inp in inputs[161:]:
        est.push(inp)
    out = est.finish()
    np.testing.assert_array_equal(out["t_s"], [inp.t_s for inp in pushed])
    read_as_filtered = (out["flag"] & factors.FLAG_RESET) != 0
    # the states still in the window (the last ≥ 0.5 s of pushes before the hole), then the push
    held = np.flatnonzero(read_as_filtered[:100])
    assert len(held) >= 50 and list(held) == list(range(100 - len(held), 100)) and read_as_filtered[100]
    assert np.isfinite(np.column_stack([out[c] for c in COLS])).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_malformed_late_push_changes_nothing(flight, backend):
    """Refused before any sub-step is taken: the run goes on as if it had never been pushed."""
    inputs = flight.inputs()[:120]
    good = run(backend, flight.vehicle, inputs[:50] + inputs[101:])[2]
    est = make_estimator(backend, flight.vehicle, sf.synthetic_noise(), lag_s=0.5)
    for inp in inputs[:50]:
        est.push(inp)
    with pytest.raises(ValueError, match="one value per motor"):
        est.push(replace(inputs[100], omega_rad_s=np.ones(3)))
    assert not est._substeps
    for inp in inputs[101:]:
        est.push(inp)
    out = est.finish()
    for c in COLS + [f"{c}_sigma" for c in COLS]:
        np.testing.assert_array_equal(out[c], good[c], err_msg=c)


def test_a_near_duplicate_stamp_does_not_shrink_the_sub_steps(flight):
    """A push 10 µs after the last, then one 0.11 s later: the sub-steps stay ≥ 5 ms (21 at
    most), not 0.11 s / 10 µs ≈ 11 000 of them."""
    inputs = flight.inputs()[:3]
    est = make_estimator("kf", flight.vehicle, sf.synthetic_noise())
    est.push(inputs[0])
    est.push(replace(inputs[0], t_s=inputs[0].t_s + 1e-5))
    est.push(replace(inputs[1], t_s=inputs[0].t_s + 0.11 + 1e-5))
    assert 0 < len(est._substeps) <= 21


def test_fixed_lag_relinearisation_pays_with_noisy_normals():
    """With 15° b_z noise the filtered b_z is a poor point to linearise the bilinear b_z–rate
    terms at; relinearising each step's factor 10 chunks later at the smoothed estimate
    gives clearly better attitude and velocity (about 40% here)."""
    fl = sf.make_flight(duration_s=6.0, seed=5, bz_sigma_deg=15.0)
    noise = sf.synthetic_noise(sigma_bz=np.radians(15.0))
    errs = {}
    for n in (0, 10):
        est = factors.FixedLagEstimator(fl.vehicle, noise, lag_s=0.5, relinearize_after=n)
        for inp in fl.inputs():
            est.push(inp)
        errs[n] = sf.estimate_errors(est.finish(), fl)
    for c in ("vx", "vy", "roll_deg", "pitch_deg"):
        assert errs[10][c] < 0.8 * errs[0][c], (c, errs[10][c], errs[0][c])


def test_bias_states_make_sigma_honest_on_correlated_measurement_errors():
    """Position measurements = truth + a Gauss–Markov bias (τ = 0.5 s, stationary σ equal to
    the white part's) + white noise, the error model of the frontend. With the matching bias
    states every back-end's position error is consistent (z² ≈ 1); with white R of the same
    total variance (the paper's model) the same data make the KF over-confident: it averages
    ~50 chunks of a bias that does not average out. The bands allow for the few independent
    error episodes in 30 s (the error is the bias, correlated over τ and through the dynamics:
    per axis the sample mean of z² spreads by about ±40%, the mean over the three axes less)."""
    rng = np.random.default_rng(3)
    veh = sf.x500_vehicle()
    N, dt, tau = 3000, 0.01, 0.5
    C = np.diag([0.03**2, 0.03**2, 0.2**2])
    noise = sf.synthetic_noise(q_pos=1e-4, q_vel=0.2, q_bz=1e-3, sigma_bz=0.05, pos_bias_scale=1.0, pos_bias_tau_s=tau)
    om = np.full(4, np.sqrt(veh.mass_kg * 9.81 / (4 * veh.thrust_coefficient)))
    x = np.zeros(6)
    X = np.zeros((N, 6))
    beta = rng.normal(size=3) * np.sqrt(np.diag(C))
    phi = np.exp(-dt / tau)
    Z = np.zeros((N, 3))
    for k in range(N):
        if k:
            x[:3] += x[3:] * dt + rng.normal(0, np.sqrt(noise.q_pos * dt), 3)
            x[3:] += rng.normal(0, np.sqrt(noise.q_vel * dt), 3)
            beta = phi * beta + rng.normal(size=3) * np.sqrt((1 - phi**2) * np.diag(C))
        X[k] = x
        Z[k] = x[:3] + beta + rng.normal(size=3) * np.sqrt(np.diag(C))
    m = np.zeros(N, MEASUREMENT_DTYPE)
    m["t_s"] = np.arange(N) * dt
    m["px"], m["py"], m["pz"] = Z.T
    set_cov_upper(m, "cov_p_", np.broadcast_to(C, (N, 3, 3)))
    m["bz_x"], m["bz_y"], m["bz_z"] = rng.normal(0, 0.05, N), rng.normal(0, 0.05, N), 1.0
    m["ray_x"], m["ray_y"], m["ray_z"], m["depth_m"] = 0.0, 0.0, -1.0, 5.0
    m["pos_valid"] = m["bz_valid"] = True
    inputs = [EstimatorInput(float(m["t_s"][k]), om, m[k]) for k in range(N)]

    def pos_z2(backend, nz):
        out = run(backend, veh, inputs, model=GraphModel(rotation="paper"), noise=nz)[2]
        E = np.column_stack([out[c] for c in COLS[:3]]) - X[:, :3]
        S = np.column_stack([out[f"{c}_sigma"] for c in COLS[:3]])
        return np.mean((E[100:] / S[100:]) ** 2, axis=0)

    for backend in ("kf", "batch"):
        z2 = pos_z2(backend, noise)
        assert np.all((z2 > 0.5) & (z2 < 1.7)) and 0.7 < z2.mean() < 1.35, (backend, z2)
    white = noise.paper()
    white = type(white)(**{**white.__dict__, "pos_cov_scale": 2.0})  # the same total variance, all white
    assert np.mean(pos_z2("kf", white)) > 3.0


def test_fixed_lag_relinearises_with_the_speeds_that_describe_the_step():
    """Causal RPM describes the instant half an FFT window back. Pushed speeds delayed by
    50 ms with ``rpm_delay_s`` = 0.05 s: when the fixed-lag relinearises a step (8–11 chunks
    later) it re-takes the thrust and torque from the speeds pushed 50 ms after it, so its
    graph becomes the one of undelayed speeds; only the first linearisation points differ.
    Its smoothed estimates are then over five times closer to those of the undelayed speeds
    than the same delayed speeds taken as describing their own chunk (the last 0.3 s, not
    yet relinearised everywhere, left out)."""
    from dataclasses import replace

    fl = sf.make_flight(duration_s=6.0, seed=2)
    noise = sf.synthetic_noise()
    ideal = fl.inputs(window=False)
    delayed = [replace(inp, omega_rad_s=fl.omega_meas[max(k - 5, 0)]) for k, inp in enumerate(ideal)]
    restamped = [replace(inp, rpm_delay_s=0.05) for inp in delayed]

    def smoothed(inputs):
        est = factors.FixedLagEstimator(fl.vehicle, noise, lag_s=0.5, relinearize_after=8)
        for inp in inputs:
            est.push(inp)
        return est.finish()[50:-30]

    want, late, fixed = smoothed(ideal), smoothed(delayed), smoothed(restamped)
    for c in ("pz", "vx", "vz", "roll_deg", "pitch_deg"):
        off = np.sqrt(np.mean((late[c] - want[c]) ** 2))
        left = np.sqrt(np.mean((fixed[c] - want[c]) ** 2))
        assert left < 0.2 * off, (c, left, off)


def test_fixed_lag_second_relinearisation_moves_it_towards_the_converged_solution():
    """The batch relinearises every factor until Gauss–Newton converges; the fixed-lag once at
    8–11 chunks, and with ``relinearize_again_after`` 30 once more at 30–33, at an estimate then
    conditioned on 0.3 s of data. On the 15°-noisy-normals flight (where the bilinear b_z terms
    make the linearisation point matter) the second pass brings its smoothed velocity and attitude
    over 1.5 times closer to the batch's solution of the same model (about 2.5 times here), and
    its errors down with them (the last 0.6 s, not relinearised twice, left out)."""
    fl = sf.make_flight(duration_s=6.0, seed=5, bz_sigma_deg=15.0)
    noise = sf.synthetic_noise(sigma_bz=np.radians(15.0))
    inputs = fl.inputs(window=False)
    batch = factors.BatchEstimator(fl.vehicle, noise)
    for inp in inputs:
        batch.push(inp)
    converged = batch.finish()
    off, errs = {}, {}
    for again in (0, 30):
        est = factors.FixedLagEstimator(fl.vehicle, noise, lag_s=0.5, relinearize_after=8, relinearize_again_after=again)
        for inp in inputs:
            est.push(inp)
        out = est.finish()
        off[again] = {c: np.sqrt(np.mean((out[c] - converged[c])[50:-60] ** 2)) for c in ("vx", "roll_deg", "pitch_deg")}
        errs[again] = sf.estimate_errors(out, fl)
    for c in ("vx", "roll_deg", "pitch_deg"):
        assert off[30][c] < off[0][c] / 1.5, (c, off[30][c], off[0][c])
        assert errs[30][c] < errs[0][c], (c, errs[30][c], errs[0][c])


def test_fixed_lag_restamped_step_takes_the_speeds_and_thrust_noise_that_describe_it():
    """A relinearised step re-takes its thrust, torque and substituted-thrust noise from the
    steps pushed ``rpm_delay_s`` after it (linear in time for the first two; the noise is the
    larger of the two steps', so a hole next to the instant is not dropped)."""
    from dataclasses import replace

    from factors.inputs import InputConditioner

    veh = sf.x500_vehicle()
    noise = factors.NoiseParams()
    est = factors.make_estimator("fixed-lag", veh, noise, lag_s=0.5)
    cond = InputConditioner(veh, noise)
    om = np.full(4, 4850 * 2 * np.pi / 60)
    s = replace(cond(factors.EstimatorInput(t_s=1.0, omega_rad_s=om, rpm_delay_s=0.05)), specific_thrust=9.0)
    # (t, T/m, α_x, α_y, thrust noise density) of the steps pushed after it
    est._rpm_history.extend([(1.04, 9.5, 1.0, -1.0, 0.0), (1.06, 10.5, 3.0, 1.0, 0.01), (1.08, 11.0, 0.0, 0.0, 0.0)])
    got = est._restamped(s)
    np.testing.assert_allclose(got.specific_thrust, 10.0)  # halfway between 1.04 and 1.06
    np.testing.assert_allclose(got.torque_accel, [2.0, 0.0])
    assert got.thrust_noise_density == 0.01
    assert got.flag == s.flag and s.specific_thrust == 9.0  # the step itself is left as it was
    assert est._restamped(replace(s, rpm_delay_s=0.0)).specific_thrust == 9.0  # no delay: as pushed
