"""bench/tune_estimators.py's fit of the frontend's position-error model recovers known coefficients."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import bench_script  # noqa: E402

tune = bench_script.load("tune_estimators")

TRUE = dict(pnp_lateral_var_scale=0.25, pnp_depth_var_scale=0.1, motion_sigma_s=0.012, motion_depth_sigma_s=0.04,
            tilt_sigma_lat=0.01, tilt_sigma_depth=0.05)


def synthetic(n: int, rng: np.random.Generator, outlier_share: float = 0.0):
    """Errors drawn from the model itself, regressors spread like a validation flight's."""
    Z = rng.uniform(3.0, 7.0, n)
    c_geom = np.column_stack([(rng.uniform(0.002, 0.02, n) * Z / 4) ** 2, (rng.uniform(0.002, 0.02, n) * Z / 4) ** 2,
                              (rng.uniform(0.02, 0.2, n) * (Z / 4) ** 2) ** 2])
    v = rng.normal(0.0, 1.0, (n, 2)) * rng.uniform(0.1, 2.0, (n, 1))
    tilt2 = (Z * np.sin(np.radians(rng.uniform(0.0, 30.0, n)))) ** 2
    var = np.column_stack([
        TRUE["pnp_lateral_var_scale"] * c_geom[:, 0] + (TRUE["motion_sigma_s"] * v[:, 0]) ** 2 + TRUE["tilt_sigma_lat"] ** 2 * tilt2,
        TRUE["pnp_lateral_var_scale"] * c_geom[:, 1] + (TRUE["motion_sigma_s"] * v[:, 1]) ** 2 + TRUE["tilt_sigma_lat"] ** 2 * tilt2,
        TRUE["pnp_depth_var_scale"] * c_geom[:, 2] + TRUE["motion_depth_sigma_s"] ** 2 * np.sum(v**2, axis=1)
        + TRUE["tilt_sigma_depth"] ** 2 * tilt2,
    ])
    e = rng.normal(size=(n, 3)) * np.sqrt(var)
    bad = rng.random(n) < outlier_share
    e[bad] *= 30.0  # mis-fitted outlines: far outside the model
    return e, c_geom, v, tilt2


def assert_recovers_the_model(got, sigma_rel=0.10, scale_rel=0.15):
    """20000 samples (40000 lateral): a variance coefficient's relative standard error is a
    few percent where its regressor carries a fair share of the variance; σ's are square roots
    (half the relative error). By default 10 % on σ's, 15 % on the variance scales."""
    for k in ("motion_sigma_s", "motion_depth_sigma_s", "tilt_sigma_lat", "tilt_sigma_depth"):
        assert got[k] == pytest.approx(TRUE[k], rel=sigma_rel), k
    for k in ("pnp_lateral_var_scale", "pnp_depth_var_scale"):
        assert got[k] == pytest.approx(TRUE[k], rel=scale_rel), k


def test_plain_fit_recovers_known_coefficients():
    rng = np.random.default_rng(3)
    e, c_geom, v, tilt2 = synthetic(20000, rng)
    got = tune.fit_position_error_model(e, c_geom, v, tilt2, keep=1.0)
    assert_recovers_the_model(got)
    assert got["n_lateral"] == 2 * len(e) and got["n_depth"] == len(e)


def test_trimmed_fit_recovers_known_coefficients():
    """The default (trimmed, Gaussian-consistent) fit is unbiased on Gaussian errors of the
    model: the same tolerances as the plain fit; it leaves out the 2 % beyond 2.33σ."""
    rng = np.random.default_rng(4)
    e, c_geom, v, tilt2 = synthetic(20000, rng)
    got = tune.fit_position_error_model(e, c_geom, v, tilt2)
    assert_recovers_the_model(got)
    assert got["n_depth"] == pytest.approx(0.98 * len(e), abs=0.005 * len(e))


def test_trimmed_fit_resists_gross_outliers():
    """1 % gross outliers (30σ) inflate the plain fit several-fold; the trimmed one, whose
    threshold comes from that inflated plain fit, leaves most of them out and stays within
    20 % on the σ's, 35 % on the variance scales (1.1-1.3 in trials: some outliers of the
    small-σ samples stay below the inflated threshold)."""
    rng = np.random.default_rng(4)
    e, c_geom, v, tilt2 = synthetic(20000, rng, 0.01)
    plain = tune.fit_position_error_model(e, c_geom, v, tilt2, keep=1.0)
    trimmed = tune.fit_position_error_model(e, c_geom, v, tilt2)
    variance_ratio = lambda fit, k: fit[k] / TRUE[k] if "scale" in k else (fit[k] / TRUE[k]) ** 2  # noqa: E731
    assert np.mean([variance_ratio(plain, k) for k in TRUE]) > 2.0
    assert_recovers_the_model(trimmed, sigma_rel=0.20, scale_rel=0.35)


def test_trimmed_gaussian_consistency_factor():
    rng = np.random.default_rng(5)
    z = rng.normal(size=400000)
    keep = 0.98
    c = np.quantile(np.abs(z), keep)
    assert tune._trimmed_consistency(keep) == pytest.approx(np.mean(z[np.abs(z) <= c] ** 2), abs=0.005)


def test_fit_rejects_too_few_samples():
    with pytest.raises(ValueError):
        tune.fit_position_error_model(np.zeros((2, 3)), np.ones((2, 3)), np.zeros((2, 2)), np.zeros(2))


def test_fit_recovers_the_geometric_motion_term_and_leaves_it_zero_without_one():
    """Errors whose geometric variance grows by g |v|² C_geom: the fit (``geom_motion=True``)
    finds g within 25 % (lateral and depth; seeds 6-10 gave 0.86-1.11 and 0.77-1.22 of it)
    and the σ's within 20 %; the geometric scales are left unchecked: the g column is nearly
    collinear with C_geom (they came out at 0.77-1.6 of the truth), which is how, on
    validation, it drove the lateral scale to 0. On data without it, g stays near 0; the
    default fit leaves it out (0)."""
    rng = np.random.default_rng(6)
    e, c_geom, v, tilt2 = synthetic(20000, rng)
    none = tune.fit_position_error_model(e, c_geom, v, tilt2, geom_motion=True)
    assert none["motion_geom_lat_s2"] < 0.05 * TRUE["pnp_lateral_var_scale"]
    assert none["motion_geom_depth_s2"] < 0.05 * TRUE["pnp_depth_var_scale"]
    off = tune.fit_position_error_model(e, c_geom, v, tilt2)  # the default: no g term
    assert off["motion_geom_lat_s2"] == 0.0 and off["motion_geom_depth_s2"] == 0.0
    g_lat, g_dep = 0.3, 0.05
    v2 = np.sum(v**2, axis=1)
    # an independent Gaussian of variance g |v|² C_geom,ii added to the model's error
    extra = rng.normal(size=e.shape) * np.sqrt(np.column_stack([g_lat * v2 * c_geom[:, 0], g_lat * v2 * c_geom[:, 1],
                                                                g_dep * v2 * c_geom[:, 2]]))
    got = tune.fit_position_error_model(e + extra, c_geom, v, tilt2, geom_motion=True)
    assert got["motion_geom_lat_s2"] == pytest.approx(g_lat, rel=0.25)
    assert got["motion_geom_depth_s2"] == pytest.approx(g_dep, rel=0.25)
    for k in ("motion_sigma_s", "motion_depth_sigma_s", "tilt_sigma_lat", "tilt_sigma_depth"):
        assert got[k] == pytest.approx(TRUE[k], rel=0.20), k


def test_weighted_fit_recovers_known_coefficients():
    """The likelihood-weighted passes are unbiased on data from the model too: the same
    tolerances as the unweighted fits, with the trimming re-applied on e²/σ̂²."""
    rng = np.random.default_rng(5)
    e, c_geom, v, tilt2 = synthetic(20000, rng)
    got = tune.fit_position_error_model(e, c_geom, v, tilt2, weighted_iterations=3)
    assert_recovers_the_model(got)


def test_commands_print_the_default_noise_and_name_a_missing_log(tmp_path, capsys):
    """Every command first prints the NoiseParams it runs with (drag_per_s None reads "the
    vehicle's", not a format error), then a missing log is a PropsenseError naming the path."""
    from propsense.errors import PropsenseError

    with pytest.raises(PropsenseError, match="nowhere"):
        tune.main(["evaluate", str(tmp_path / "nowhere"), str(tmp_path / "fe")])
    header = capsys.readouterr().out
    assert "drag_per_s=the vehicle's" in header and f"q_vel={tune.factors.NoiseParams().q_vel:g}" in header


def test_information_weighted_window_mean_averages_white_errors_and_keeps_a_bias():
    """White errors with the covariance they are given average down as 1/√n over a window of n
    rows (within the RMS's sampling spread over ~4000 windows); a bias that lasts the window
    stays whole; the weights are the given covariances' information."""
    rng = np.random.default_rng(3)
    n, dt = 4000, 0.01
    t = np.arange(n) * dt
    sig = np.array([0.01, 0.02, 0.10])
    C = np.broadcast_to(np.diag(sig**2), (n, 3, 3)).copy()
    e = rng.normal(size=(n, 3)) * sig
    m = tune.information_weighted_window_mean(t, e, C, 0.5)
    assert np.allclose(np.sqrt(np.mean(m**2, axis=0)), sig / np.sqrt(50), rtol=0.15)
    bias = np.array([0.003, -0.002, 0.0])
    m = tune.information_weighted_window_mean(t, e + bias, C, 0.5)
    assert np.allclose(m[:, :2].mean(axis=0), bias[:2], atol=3 * sig[:2].max() / np.sqrt(50 * 40))
    # half the rows 100× less certain in x: the mean is the certain rows' (their error only)
    C2 = C.copy()
    C2[1::2, 0, 0] *= 1e4
    e2 = e.copy()
    e2[1::2, 0] += 1.0  # a gross error where the covariance says so
    m = tune.information_weighted_window_mean(t, e2, C2, 0.5)
    assert np.sqrt(np.mean(m[:, 0] ** 2)) < 2 * sig[0] / np.sqrt(25)
    assert tune.information_weighted_window_mean(t[:0], e[:0], C[:0], 0.5).shape == (0, 3)


def _rows_with_positions(p_sel, p_pnp, p_span, ray):
    from propsense.records import MEASUREMENT_DTYPE

    m = np.zeros(len(p_sel), MEASUREMENT_DTYPE)
    for name, p in (("", p_sel), ("_pnp", p_pnp), ("_span", p_span)):
        for i, ax in enumerate("xyz"):
            m[f"p{ax}{name}"] = p[:, i]
    m["ray_x"], m["ray_y"], m["ray_z"] = ray.T
    return m


def test_range_disagreement_is_read_back_from_the_written_columns_and_backed_out_exactly():
    """d = (p_pnp − p_span) · û on rows whose position is on the PnP's ray (PnP or blended), 0 on
    a span position and where a range is missing; removing κ d² û ûᵀ restores the covariance."""
    rng = np.random.default_rng(4)
    cam = np.array([0.2, -0.1, 12.0])
    ray = rng.normal(0.0, 0.1, (4, 3)) + np.array([0.0, 0.0, -1.0])
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    p_pnp = cam + 5.0 * ray
    p_span = cam + 5.2 * ray + np.array([0.01, -0.02, 0.0])  # off the PnP ray, 0.2 m long
    p_sel = p_pnp.copy()
    p_sel[1] = cam + 5.15 * ray[1]  # blended along the PnP ray
    p_sel[2] = p_span[2]  # a span position
    p_span[3] = np.nan  # no span range
    m = _rows_with_positions(p_sel, p_pnp, p_span, ray)
    d = tune.range_disagreement_m(m, ray)
    expected = np.einsum("ni,ni->n", p_pnp - np.nan_to_num(p_span), ray)
    np.testing.assert_allclose(d[:2], expected[:2], rtol=1e-12)
    assert d[2] == 0.0 and d[3] == 0.0
    C0 = np.stack([np.diag(rng.uniform(1e-4, 1e-3, 3)) for _ in range(4)])
    C = C0 + 0.25 * (d**2)[:, None, None] * ray[:, :, None] * ray[:, None, :]
    np.testing.assert_allclose(tune.without_range_disagreement(C, d, ray, 0.25), C0, rtol=0, atol=1e-15)


def test_disagreement_scan_peaks_at_the_scale_the_errors_were_drawn_with():
    """Errors drawn from C₀ + κ d² û ûᵀ with κ = 1: the log-likelihood is highest at 1 among 0.25 /
    1 / 4 (per row where the term dominates, 1 beats 4 by ½(ln 4 − 3/4) = 0.32 and 0.25 by
    ½(3 − ln 4) = 0.81 nats: 4000 rows resolve both), and its χ² tails there are those of a
    Gaussian (1 % beyond the 99 % point, within 4 binomial standard errors)."""
    rng = np.random.default_rng(8)
    n = 4000
    ray = rng.normal(0.0, 0.1, (n, 3)) + np.array([0.0, 0.0, -1.0])
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    C0 = np.stack([np.diag(s) for s in rng.uniform(1e-4, 4e-4, (n, 3))])
    d = rng.normal(0.0, 0.1, n) * (rng.random(n) < 0.5)
    C = C0 + (d**2)[:, None, None] * ray[:, :, None] * ray[:, None, :]
    e = np.einsum("nij,nj->ni", np.linalg.cholesky(C), rng.normal(size=(n, 3)))
    scan = tune.range_disagreement_scan([("synthetic", e, C0, ray, d)], scales=(0.25, 1.0, 4.0))
    best = max(scan, key=lambda r: r["loglik_per_row"])
    assert best["scale"] == 1.0
    se = 100 * np.sqrt(0.01 * 0.99 / n)
    assert abs(best["tails_pct"] - 1.0) < 4 * se
    assert scan[0]["tails_pct"] > best["tails_pct"] + 4 * se  # too small a κ leaves the tails


def test_rescaled_nees_share_finds_the_covariance_scale():
    """Errors drawn from C, reported with the velocity σ's twice too large: in band on ~95 % of
    the samples at a velocity factor of 0.5 (sampling spread at n = 20000: ±0.3 points), fewer
    at 1 (σ too large: NEES too small) and at 0.35 (too small), and a non-finite sample is left out."""
    rng = np.random.default_rng(3)
    n = 20000
    A = rng.normal(size=(n, 6, 6)) * 0.3
    C = A @ A.transpose(0, 2, 1) + np.eye(6)[None] * 0.5
    e = np.einsum("nij,nj->ni", np.linalg.cholesky(C), rng.normal(size=(n, 6)))
    D = np.array([1, 1, 1, 2, 2, 2.0])
    reported = C * np.outer(D, D)[None]
    e[0] = np.nan
    share = {sv: tune.nees_in_band_rescaled(e, reported, [1, 1, 1, sv, sv, sv]) for sv in (0.35, 0.5, 1.0)}
    assert abs(share[0.5] - 95.0) < 1.0
    assert share[1.0] < share[0.5] - 2.0 and share[0.35] < share[0.5] - 2.0


def test_on_line_of_sight_axes_undoes_the_measurers_line_of_sight_model():
    """A covariance the Measurer built on the line-of-sight axes, taken onto them by the fit's
    helper, is diagonal in the added variances and scales C_geom there per axis: what
    ``position_error_regressors`` divides by to recover C_geom's diagonal in that frame."""
    from frontend.measure import line_of_sight_axes, position_error_added_variance, position_error_covariance

    rng = np.random.default_rng(9)
    P = np.array([[1.2, -0.7, 3.5], [-2.0, 0.4, 4.0], [0.1, 0.1, 6.0]])
    scale = np.array([0.45, 0.45, 1.25])
    fx = fy = 515.0
    for p in P:
        A = rng.normal(size=(3, 3))
        C_geom = A @ A.T * 1e-5
        v_px = rng.normal(0.0, 60.0, 2)
        C = position_error_covariance(C_geom, p, None, v_px, fx, fy, scale, 0.01, 0.03, 0.0, 0.0, line_of_sight=True)
        v = v_px * p[2] / fx
        e = rng.normal(size=3)
        e_l, C_l, v_l = tune.on_line_of_sight_axes(p[None], e[None], C[None], v[None])
        R = line_of_sight_axes(p)
        np.testing.assert_allclose(e_l[0], R @ e, rtol=1e-12)
        added = position_error_added_variance(p[2], v_l[0], 0.0, np.zeros(3), 0.01, 0.03, 0.0, 0.0)
        c_geom_l = (np.diag(C_l[0]) - added) / scale
        np.testing.assert_allclose(c_geom_l, np.diag(R @ C_geom @ R.T), rtol=1e-9)
