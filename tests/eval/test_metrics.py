"""Metric functions against values computed by hand."""

import math

import numpy as np
import pytest
from scipy import stats

from eval import metrics as M
from eval.truth import interp_inside, match_to_motors


def test_mae_rmse_by_hand():
    est, gt = [1.0, 2.0, 3.0], [2.0, 2.0, 5.0]  # errors -1, 0, -2
    assert M.mae(est, gt) == pytest.approx(1.0)
    assert M.rmse(est, gt) == pytest.approx(math.sqrt(5.0 / 3.0))


def test_metrics_skip_non_finite_pairs_and_empty_is_nan():
    assert M.mae([1.0, np.nan, 3.0], [0.0, 0.0, np.inf]) == pytest.approx(1.0)
    assert math.isnan(M.mae([], []))
    assert math.isnan(M.rmse([np.nan], [1.0]))
    with pytest.raises(ValueError):
        M.mae([1.0, 2.0], [1.0])


def test_mape_percent_and_zero_truth_left_out():
    assert M.mape([110.0, 90.0, 5.0], [100.0, 100.0, 0.0]) == pytest.approx(10.0)
    assert math.isnan(M.mape([1.0], [0.0]))


def test_pearson_by_hand():
    # dx = dy-permuted: Σdxdy = 4, Σdx² = Σdy² = 5  ->  r = 0.8
    assert M.pearson([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(0.8)
    assert M.pearson([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    assert math.isnan(M.pearson([1, 2, 3], [5, 5, 5]))  # constant truth: undefined, not 0
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=50), rng.normal(size=50)
    assert M.pearson(x, y) == pytest.approx(np.corrcoef(x, y)[0, 1], abs=1e-12)


def test_angle_error_wraps():
    assert M.angle_error_deg(179.0, -179.0) == pytest.approx(-2.0)
    assert M.angle_error_deg(-170.0, 170.0) == pytest.approx(20.0)


def test_windowed_error_bins_of_one_second():
    t = [0.1, 0.5, 1.2, 1.9, 3.5]
    err = [1.0, -3.0, 2.0, 4.0, 10.0]
    w = M.windowed_error(t, err)
    np.testing.assert_allclose(w.edges_s, [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(w.count, [2, 2, 0, 1])
    np.testing.assert_allclose(w.value[[0, 1, 3]], [2.0, 3.0, 10.0])
    assert math.isnan(w.value[2])  # an empty bin is missing, not zero error
    # relative to the sequence start; samples before it dropped
    w2 = M.windowed_error(np.asarray(t) + 100.0, err, t_start_s=100.0)
    np.testing.assert_allclose(w2.value[[0, 1, 3]], w.value[[0, 1, 3]])
    w3 = M.windowed_error([0.5, 1.5], [1.0, 1.0], t_start_s=1.0)
    np.testing.assert_array_equal(w3.count, [1])


def test_chi2_band_and_nees():
    lo, hi = M.chi2_band(6)
    assert lo == pytest.approx(1.2373, abs=1e-4) and hi == pytest.approx(14.4494, abs=1e-4)
    e = np.array([[1.0, 2.0], [2.0, 0.0], [1.0, 1.0]])
    s = np.array([[1.0, 1.0], [0.0, 1.0], [0.5, 2.0]])
    v = M.nees(e, s)
    assert v[0] == pytest.approx(5.0)
    assert math.isnan(v[1])  # zero sigma: no NEES
    assert v[2] == pytest.approx(4.0 + 0.25)
    assert M.nees_in_band([0.5, 5.0, 10.0, 20.0, np.nan], 6) == pytest.approx(50.0)
    assert math.isnan(M.nees_in_band([np.nan], 6))


def test_nees_of_a_consistent_gaussian_is_in_band_95_percent():
    rng = np.random.default_rng(3)
    sigma = rng.uniform(0.1, 2.0, size=(20000, 6))
    err = rng.normal(size=sigma.shape) * sigma
    # binomial sd of the in-band fraction over 20000 samples is 0.15 %; allow 1 %
    assert M.nees_in_band(M.nees(err, sigma), 6) == pytest.approx(95.0, abs=1.0)


def test_mean_std_reproduces_paper_table_iii_rounding():
    # Table III x-position RMSEs of the paper's five sequences -> its "0.30 ± 0.35"
    m, s = M.mean_std([0.363, 0.059, 0.945, 0.044, 0.070])
    assert round(m, 2) == 0.30 and round(s, 2) == 0.35
    m, s = M.mean_std([5.12, 5.78, 6.13, 3.16, 8.43])  # roll: 5.72 ± 1.70
    assert round(m, 2) == 5.72 and round(s, 2) == 1.70
    assert all(math.isnan(x) for x in M.mean_std([np.nan]))


def test_recall_by_distance():
    c = M.recall_by_distance([1.0, 1.5, 2.0, 2.5, 3.0, 7.0], [True, False, True, True, False, True], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(c.visible, [2, 3])  # 7 m is outside the edges; 3 m in the last bin
    np.testing.assert_array_equal(c.detected, [1, 2])
    np.testing.assert_allclose(c.recall, [0.5, 2 / 3])
    np.testing.assert_allclose(M.distance_bin_edges([1.1, 2.9], width_m=0.5), [1.0, 1.5, 2.0, 2.5, 3.0])


def test_interp_inside_is_nan_outside_and_next_to_nan():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    v = np.array([0.0, 10.0, np.nan, 30.0])
    out = interp_inside([-0.1, 0.5, 1.0, 1.5, 3.5], t, v)
    assert math.isnan(out[0]) and math.isnan(out[4])
    assert out[1] == pytest.approx(5.0)
    assert math.isnan(out[3])  # between a sample and a NaN sample


def test_match_to_motors_nearest_hub_with_gate():
    hubs = np.array([[[10.0, 10.0], [50.0, 10.0], [np.nan, np.nan], [10.0, 50.0]]] * 3)
    uv = np.array([[48.0, 12.0], [200.0, 200.0], [11.0, 49.0]])
    idx = match_to_motors(uv, hubs, np.full(3, 10.0))
    np.testing.assert_array_equal(idx, [1, -1, 3])


def test_nees_full_uses_the_correlations():
    """e = (1, 1) with unit variances: 2 when uncorrelated; with correlation ρ the quadratic form
    eᵀP⁻¹e = 2 / (1 + ρ) (e along the correlated direction); a singular covariance gives NaN."""
    e = np.array([[1.0, 1.0], [1.0, 1.0], [1.0, 1.0], [1.0, -1.0]])
    C = np.array([np.eye(2), [[1, 0.5], [0.5, 1]], [[1, 1.0], [1.0, 1]], [[1, 0.5], [0.5, 1]]])
    got = M.nees_full(e, C)
    np.testing.assert_allclose(got[:2], [2.0, 2.0 / 1.5])
    assert np.isnan(got[2])
    assert got[3] == pytest.approx(2.0 / 0.5)
    # the diagonal case agrees with the σ form
    rng = np.random.default_rng(0)
    err, sig = rng.normal(size=(20, 6)), rng.uniform(0.5, 2, (20, 6))
    np.testing.assert_allclose(M.nees_full(err, np.einsum("ni,ij->nij", sig**2, np.eye(6))), M.nees(err, sig))


def test_whitened_error_has_unit_covariance_and_is_nan_where_nees_is():
    """y = L⁻¹ e of errors drawn from their own covariance has identity covariance; its squared
    norm is the NEES, and a singular covariance gives a NaN row."""
    rng = np.random.default_rng(1)
    A = rng.normal(size=(3, 3))
    P = A @ A.T + 0.1 * np.eye(3)
    e = rng.multivariate_normal(np.zeros(3), P, size=20000)
    C = np.broadcast_to(P, (len(e), 3, 3)).copy()
    C[5] = np.ones((3, 3))
    y = M.whitened_error(e, C)
    assert np.isnan(y[5]).all()
    ok = np.isfinite(y).all(axis=1)
    # sample covariance of N(0, I) over 20 000 rows: each entry within 5 / sqrt(N) of I
    np.testing.assert_allclose(np.cov(y[ok].T), np.eye(3), atol=5 / np.sqrt(ok.sum()))
    np.testing.assert_allclose(np.sum(y[ok] ** 2, axis=1), M.nees_full(e, C)[ok])


def test_consistent_in_band_shares_spread_grows_with_the_errors_correlation():
    """White unit errors: the shares centre on 95 % with the binomial spread √(p(1 − p)/N).
    An AR(1) error with φ = 0.99 (correlation time 100 samples) keeps the 95 % mean but spreads
    far wider; the error's own scale does not matter (each component is rescaled to unit RMS)."""
    rng = np.random.default_rng(2)
    n = 2000
    white = rng.standard_normal((n, 6))
    s = M.consistent_in_band_shares(5.0 * white, 400, rng=rng)
    binomial = 100 * math.sqrt(0.95 * 0.05 / n)
    assert abs(s.mean() - 95.0) < 4 * binomial / math.sqrt(len(s)) + 0.05
    assert 0.7 * binomial < s.std() < 1.3 * binomial
    phi = 0.99
    slow = np.zeros((n, 6))
    for i in range(1, n):
        slow[i] = phi * slow[i - 1] + math.sqrt(1 - phi**2) * rng.standard_normal(6)
    s_slow = M.consistent_in_band_shares(slow, 400, rng=rng)
    assert abs(s_slow.mean() - 95.0) < 1.0
    assert s_slow.std() > 3 * s.std()
    assert np.isnan(M.consistent_in_band_shares(np.full((5, 6), np.nan), 10)).all()


def test_reshaped_in_band_recovers_a_constant_covariance_error_but_not_a_changing_one():
    """Errors consistent with B Bᵀ but whitened by I (every axis's scale and their correlation
    wrong by the same factor all flight): the raw share falls far below 95 %, the full-shape
    correction brings it back within the binomial spread (N = 4000: 0.34 %, so 4σ ≈ 1.4 points),
    the single scale only part way. Errors of the right covariance on average but 0.4× in one
    half and 1.9× in the other (the rest of the variance) are not recovered by either: a
    mismatch that changes along the flight is what the diagnostic leaves."""
    rng = np.random.default_rng(5)
    n = 4000
    B = np.diag([3.0, 0.4, 1.0, 0.5, 2.0, 1.0])
    B[0, 2] = 1.5
    y = rng.standard_normal((n, 6)) @ B.T
    raw = M.nees_in_band(M.nees_of_whitened(y), 6)
    scale, shape = M.reshaped_in_band(y)
    binomial = 100 * math.sqrt(0.95 * 0.05 / n)
    assert raw < 80.0
    assert abs(shape - 95.0) < 4 * binomial
    assert raw < scale < shape
    k = np.sqrt(2.0 - 0.4**2)  # halves of variance 0.16 and k² average to 1
    changing = rng.standard_normal((n, 6)) * np.where(np.arange(n) < n // 2, 0.4, k)[:, None]
    scale_c, shape_c = M.reshaped_in_band(changing)
    assert shape_c < 85.0 and scale_c < 85.0
    assert np.isnan(M.reshaped_in_band(np.full((3, 6), np.nan))).all()


def _ar1(n: int, d: int, tau_rows: float, rng: np.random.Generator) -> np.ndarray:
    """Unit-variance AR(1) columns, correlation time ``tau_rows`` rows."""
    phi = math.exp(-1.0 / tau_rows)
    x = np.zeros((n, d))
    x[0] = rng.standard_normal(d)
    w = rng.standard_normal((n, d)) * math.sqrt(1 - phi**2)
    for i in range(1, n):
        x[i] = phi * x[i - 1] + w[i]
    return x


def test_window_variance_ratios_per_window_and_its_bad_input():
    rng = np.random.default_rng(5)
    t = np.arange(4000) * 0.01
    y = rng.standard_normal((4000, 6))
    y[7] = np.nan
    label, ratio, full = M.window_variance_ratios(y, t, 1.0)
    assert label[7] == -1 and len(ratio) == 40 and full.all()
    np.testing.assert_allclose(ratio[0], np.mean(np.sum(np.delete(y[:100], 7, 0) ** 2, 1)) / 6)
    _, _, full_short = M.window_variance_ratios(y[:3950], t[:3950], 1.0)  # the last window half full
    assert full_short.sum() == 39 and not full_short[-1]
    with pytest.raises(ValueError):
        M.window_variance_ratios(y, t[:10], 1.0)
    with pytest.raises(ValueError):
        M.window_variance_ratios(y, t, 0.0)


def test_window_check_against_its_surrogates_tells_size_from_shape():
    """300 windows of 100 rows (1 s at 100 Hz) of errors as slow as a smoother's (AR(1), 50 rows).
    Each window's own factor flatters slow errors (98 % where white errors give 95 %), so the
    observed share is read against the consistent surrogates', whose spread over 20 draws sets
    the tolerance (4 of its σ). Consistent errors: the same share and no excess variance (within
    4 σ of the stationary surrogates' var(log λ) over the draws). Their size strayed by a
    log-normal factor of sd 0.5 per window: the same share still, and that factor's variance in
    excess. Pairs of axes correlated 0.8 (a wrong shape, no straying): the share falls far below."""
    rng = np.random.default_rng(21)
    n_win, per = 300, 100
    t = np.arange(n_win * per) * 0.01

    def check(y):
        c = M.window_check(y, t, 1.0, n_draws=20, rng=rng)
        return c, c.consistent_in_band.std(), np.var(c.stationary_log_ratio, axis=1).std()

    c, sd_share, sd_var = check(_ar1(n_win * per, 6, 50, rng))
    assert c.log_ratio.shape == (n_win,) and c.consistent_log_ratio.shape == c.stationary_log_ratio.shape == (20, n_win)
    assert c.consistent_in_band.mean() > 97.0  # the flattery, for slow errors
    assert abs(c.in_band - c.consistent_in_band.mean()) < 4 * sd_share
    assert abs(c.excess_variance) < 4 * sd_var
    assert abs(c.level) < 4 * np.mean(c.consistent_log_ratio, axis=1).std()
    lam = np.exp(0.5 * rng.standard_normal(n_win))
    c, sd_share, sd_var = check(_ar1(n_win * per, 6, 50, rng) * np.repeat(np.sqrt(lam), per)[:, None])
    assert abs(c.in_band - c.consistent_in_band.mean()) < 4 * sd_share
    assert abs(c.excess_variance - np.var(np.log(lam))) < 4 * sd_var
    x = _ar1(n_win * per, 6, 50, rng)
    x[:, 1] = 0.8 * x[:, 0] + 0.6 * x[:, 1]
    x[:, 3] = 0.8 * x[:, 2] + 0.6 * x[:, 3]
    c, sd_share, _ = check(x)
    assert c.in_band < c.consistent_in_band.mean() - 4 * sd_share


def test_pooled_excess_over_short_flights_is_unbiased_for_consistent_slow_errors():
    """Seventeen flights of 20 windows (20 s), AR(1) errors with τ 0.5–2 s and velocity columns
    that hold their position's lagged difference (a consistent estimator's errors, correlated
    across axes at a lag): the pooled excess variance is 0 within 4 of its standard errors (each
    flight's from the spread of its stationary surrogates' var(log λ) over the draws). A
    log-normal straying of sd 0.5 per window in the same flights: its variance, within the same."""
    rng = np.random.default_rng(8)
    t = np.arange(2000) * 0.01

    def flight():
        x = _ar1(2200, 6, rng.uniform(50, 200), rng)
        for j in range(3):
            v = x[200:, j] - x[190:-10, j]
            x[200:, 3 + j] = 0.7 * x[200:, 3 + j] + 0.7 * v / v.std()
        return x[200:] / x[200:].std(axis=0)

    flights = [flight() for _ in range(17)]
    checks = [M.window_check(y, t, 1.0, n_draws=20, rng=rng) for y in flights]
    se = math.sqrt(sum(np.var(c.stationary_log_ratio, axis=1).var() for c in checks)) / len(checks)
    assert abs(M.pooled_excess_variance(checks)) < 4 * se
    lam = np.exp(0.5 * rng.standard_normal((17, 20)))
    strayed = [M.window_check(y * np.repeat(np.sqrt(lk), 100)[:, None], t, 1.0, n_draws=20, rng=rng)
               for y, lk in zip(flights, lam)]
    se = math.sqrt(sum(np.var(c.stationary_log_ratio, axis=1).var() for c in strayed)) / len(strayed)
    injected = np.mean([np.var(np.log(lk)) for lk in lam])
    assert abs(M.pooled_excess_variance(strayed) - injected) < 4 * se


def test_window_check_of_too_few_rows():
    c = M.window_check(np.full((3, 6), np.nan), np.arange(3) * 0.01, 1.0, n_draws=5, rng=np.random.default_rng(0))
    assert np.isnan(c.in_band) and np.isnan(c.excess_variance) and np.isnan(c.level) and c.log_ratio.size == 0
    assert c.stationary_log_ratio.shape == (5, 0)  # pools with other flights' (5, K) draws
    one = M.window_check(np.ones((50, 6)), np.arange(50) * 0.01, 1.0, rng=np.random.default_rng(0))
    assert np.isnan(one.excess_variance)  # one window: no spread to measure
    assert np.isnan(M.pooled_excess_variance([])) and np.isnan(M.pooled_level([]))


def test_lognormal_scale_in_band_is_the_band_at_zero_spread_and_matches_sampling():
    """sd 0 is the band's own 95 %; any spread loses share (monotone); at sd 0.5 the quadrature
    equals a Monte Carlo over 200 000 draws of λ within five of its standard errors."""
    assert M.lognormal_scale_in_band(6, 0.0) == pytest.approx(95.0, abs=1e-9)
    shares = [M.lognormal_scale_in_band(6, s) for s in (0.1, 0.3, 0.5, 0.8)]
    assert all(a > b for a, b in zip([95.0] + shares, shares))
    rng = np.random.default_rng(4)
    lam = np.exp(0.5 * rng.standard_normal(200_000))
    lo, hi = M.chi2_band(6)
    p = stats.chi2.cdf(hi / lam, 6) - stats.chi2.cdf(lo / lam, 6)
    assert abs(M.lognormal_scale_in_band(6, 0.5) - 100 * p.mean()) < 5 * 100 * p.std() / math.sqrt(len(p))
    # a σ twice too wide everywhere (λ = 1/4, no spread): the χ²(6) mass below 4 × the lower bound
    assert M.lognormal_scale_in_band(6, 0.0, mean_log_variance=math.log(0.25)) == pytest.approx(
        100 * (stats.chi2.cdf(4 * hi, 6) - stats.chi2.cdf(4 * lo, 6)))
    with pytest.raises(ValueError):
        M.lognormal_scale_in_band(6, -0.1)


def test_standard_error_is_the_sample_std_over_root_n():
    # std (ddof 1) of 1..4 is √(5/3); over √4
    assert M.standard_error([1.0, 2.0, 3.0, 4.0, np.nan]) == pytest.approx(math.sqrt(5 / 3) / 2)
    assert math.isnan(M.standard_error([3.0])) and math.isnan(M.standard_error([]))


def test_rmse_ratios_per_axis_against_a_reference():
    ref = np.array([[2.0, 4.0], [2.0, 4.0], [2.0, 4.0], [0.0, 4.0]])
    est = np.array([[1.0, 8.0], [1.0, 2.0], [4.0, 1.0], [1.0, np.nan]])
    r = M.rmse_ratios(est, ref)
    # axis 0: ratios 0.5, 0.5, 2 (the zero reference left out); axis 1: 2, 0.5, 0.25 (the NaN left out)
    assert r.n.tolist() == [3, 3]
    assert r.geo_mean == pytest.approx([0.5 ** (1 / 3), 0.25 ** (1 / 3)])
    assert r.worst.tolist() == [2.0, 2.0]
    assert r.n_below.tolist() == [2, 2] and r.n_below_30pct.tolist() == [2, 2]
    # the same errors' RMSE summed in another order is a tie, not below (last-bit differences)
    x = np.random.default_rng(0).standard_normal(1001)
    a, b = np.sqrt(np.mean(x**2)), np.sqrt(np.sum(np.sort(x) ** 2) / len(x))
    tie = M.rmse_ratios(np.array([[a * (1 - 1e-15)], [0.99 * a]]), np.array([[b], [b]]))
    assert tie.n_below.tolist() == [1] and tie.n.tolist() == [2]
    with pytest.raises(ValueError, match="shapes differ"):
        M.rmse_ratios(est[:2], ref)
    empty = M.rmse_ratios(np.full((2, 1), np.nan), np.ones((2, 1)))
    assert empty.n.tolist() == [0] and np.isnan(empty.geo_mean[0]) and np.isnan(empty.worst[0])


def test_nees_band_sides_split_what_is_outside_the_band():
    lo, hi = M.chi2_band(6)
    v = np.array([lo / 2, lo / 2, 6.0, 6.0, 6.0, hi * 2, np.nan, np.inf])
    below, above = M.nees_band_sides(v, 6)
    # the finite samples: 2 below, 3 in, 1 above (inf is not a sample, as in nees_in_band)
    assert (below, above) == pytest.approx((200 / 6, 100 / 6))
    assert below + above + M.nees_in_band(v, 6) == pytest.approx(100.0)
    assert all(math.isnan(x) for x in M.nees_band_sides([np.nan], 6))


def test_nees_band_sides_of_a_consistent_gaussian_are_two_and_a_half_percent_each():
    rng = np.random.default_rng(3)
    z = rng.normal(size=(40_000, 6))
    below, above = M.nees_band_sides(np.sum(z * z, axis=1), 6)
    # a share p of n independent samples has a standard error √(p (1 − p) / n) = 0.078 points
    se = 100 * math.sqrt(0.025 * 0.975 / 40_000)
    assert abs(below - 2.5) < 5 * se and abs(above - 2.5) < 5 * se
    # σ twice too wide puts the NEES at a quarter: most of it below the band, none above
    below, above = M.nees_band_sides(np.sum(z * z, axis=1) / 4, 6)
    assert below > 40 and above == 0.0


def test_normalised_error_rms_per_column_over_the_usable_rows():
    e = np.array([[1.0, 2.0, 3.0], [-1.0, np.nan, 3.0], [3.0, 2.0, 1.0]])
    s = np.array([[1.0, 1.0, 3.0], [1.0, 1.0, 0.0], [np.nan, 4.0, 1.0]])
    r = M.normalised_error_rms(e, s)
    # column 0: rows 0, 1 (row 2 has no σ); column 1: rows 0, 2 (row 1 no error); column 2: rows 0, 2 (σ 0)
    np.testing.assert_allclose(r, [1.0, math.sqrt((4 + 0.25) / 2), 1.0])
    assert math.isnan(M.normalised_error_rms([[1.0]], [[np.nan]])[0])
    with pytest.raises(ValueError, match="same shape"):
        M.normalised_error_rms(np.zeros((2, 3)), np.ones((2, 2)))
