"""The position covariance the measurer writes: the image motion and tilt terms
(frontend.measure.position_error_covariance), the range-disagreement term
(frontend.measure.range_disagreement_covariance) and the track-based image velocity."""

import math

import numpy as np
import pytest

from frontend.measure import (image_velocity_px_s, line_of_sight_axes, position_error_covariance,
                              range_disagreement_covariance)

FX, FY = 515.0, 514.0


def test_image_velocity_is_the_tracks_slope_and_robust_to_one_bad_track():
    t = np.arange(0.0, 0.2, 0.01)
    tracks = {pid: [(tt, 100.0 + 30.0 * tt + pid, 50.0 - 12.0 * tt) for tt in t] for pid in (1, 2, 3)}
    tracks[4] = [(tt, 100.0 + 900.0 * tt, 50.0) for tt in t]  # a track jumping between blobs
    v = image_velocity_px_s(tracks, t[-1], 0.1)
    np.testing.assert_allclose(v, [30.0, -12.0], atol=1e-9)  # the median over propellers
    few = {1: [(t[-1], 100.0, 50.0), (t[-2], 99.0, 50.0)]}
    np.testing.assert_array_equal(image_velocity_px_s(few, t[-1], 0.1), [0.0, 0.0])  # too few chunks: unknown
    np.testing.assert_array_equal(image_velocity_px_s({}, 1.0, 0.1), [0.0, 0.0])


def test_covariance_at_rest_and_level_is_the_scaled_geometric_one():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(3, 3))
    C = A @ A.T * 1e-4 + np.eye(3) * 1e-6
    P = np.array([0.0, 0.0, 4.0])
    scale = np.array([0.2, 0.2, 0.09])
    out = position_error_covariance(C, P, np.array([0.0, 0.0, -1.0]), np.zeros(2), FX, FY, scale, 0.011, 0.036, 0.0095, 0.048)
    s = np.sqrt(scale)
    np.testing.assert_allclose(out, C * np.outer(s, s), rtol=1e-12)


def test_motion_and_tilt_add_their_variance_per_camera_axis():
    P = np.array([0.3, -0.2, 4.0])
    Z = P[2]
    v_px = np.array([120.0, -60.0])  # px/s
    tilt = math.radians(15.0)
    ray = P / np.linalg.norm(P)
    # a body axis at 15° from the line of sight
    perp = np.cross(ray, [1.0, 0.0, 0.0])
    perp /= np.linalg.norm(perp)
    bz = -(math.cos(tilt) * ray + math.sin(tilt) * perp)
    out = position_error_covariance(np.zeros((3, 3)), P, bz, v_px, FX, FY, np.ones(3), 0.011, 0.036, 0.0095, 0.048)
    v = v_px * np.array([Z / FX, Z / FY])  # m/s at the target's depth
    tilt2 = (Z * math.sin(tilt)) ** 2
    expected = np.diag([(0.011 * v[0]) ** 2 + 0.0095**2 * tilt2, (0.011 * v[1]) ** 2 + 0.0095**2 * tilt2,
                        0.036**2 * (v @ v) + 0.048**2 * tilt2])
    np.testing.assert_allclose(out, expected, rtol=1e-10)
    # 1 m/s across the image at 4 m adds 11 mm of lateral σ: the ~10 ms the outline leads its stamp
    one = position_error_covariance(np.zeros((3, 3)), np.array([0.0, 0.0, 4.0]), None, np.array([FX / 4.0, 0.0]),
                                    FX, FY, np.ones(3), 0.011, 0.036, 0.0095, 0.048)
    assert math.isclose(math.sqrt(one[0, 0]), 0.011, rel_tol=1e-12) and one[1, 1] == 0.0


def test_nonfinite_velocity_adds_nothing_and_the_result_stays_positive_definite():
    C = np.eye(3) * 1e-4
    out = position_error_covariance(C, np.array([0.0, 0.0, 5.0]), np.array([np.nan] * 3), np.array([np.nan, 1.0]),
                                    FX, FY, np.ones(3), 0.011, 0.036, 0.0095, 0.048)
    np.testing.assert_allclose(out, C)
    assert np.all(np.linalg.eigvalsh(out) > 0)


def test_tilt_sin2_is_unbiased_for_a_noisy_measured_axis():
    """A body axis tilted 8° from the ray, measured with 0.2 rad of tangent noise per axis:
    the raw sin²θ of the measurement is mostly noise (≈ sin²θ + 2σ²), the corrected one
    averages to the true sin²θ (second order in σ: within a few percent of 2σ²)."""
    from frontend.measure import tilt_sin2

    rng = np.random.default_rng(7)
    ray = np.array([0.1, -0.05, 1.0])
    ray /= np.linalg.norm(ray)
    perp = np.cross(ray, [1.0, 0.0, 0.0])
    perp /= np.linalg.norm(perp)
    theta = math.radians(8.0)
    b_true = -(math.cos(theta) * ray + math.sin(theta) * perp)
    t1 = np.cross(b_true, perp)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(b_true, t1)
    sigma = 0.2
    n = 200000
    d = rng.normal(0.0, sigma, (n, 2))
    b = b_true + d[:, :1] * t1 + d[:, 1:] * t2
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    C = sigma**2 * (np.outer(t1, t1) + np.outer(t2, t2))
    raw = tilt_sin2(b, ray)
    fixed = tilt_sin2(b, np.broadcast_to(ray, b.shape), np.broadcast_to(C, (n, 3, 3)))
    true = math.sin(theta) ** 2
    assert raw.mean() > true + 1.5 * sigma**2  # the bias the correction removes
    # The floor at 0 only adds (E[max(0, x)] ≥ E[x], here by up to a third of 2σ²); below
    # the truth only by the second-order remainder of the expansion (≪ 0.15·2σ² at σ = 0.2).
    assert -0.15 * 2 * sigma**2 < fixed.mean() - true < 0.35 * 2 * sigma**2
    assert np.all(fixed >= 0) and np.all(fixed <= raw + 1e-12)
    # exact without noise, and in any frame
    assert math.isclose(float(tilt_sin2(b_true, ray, np.zeros((3, 3)))), true, rel_tol=1e-12)
    assert float(tilt_sin2(np.array([np.nan, 0.0, 1.0]), ray)) == 0.0


def test_added_variance_geometric_motion_term_scales_the_geometric_diagonal_by_speed_squared():
    from frontend.measure import position_error_added_variance

    cg = np.array([4e-4, 9e-4, 1e-2])
    v = np.array([0.6, -0.8])  # |v| = 1 m/s
    add = position_error_added_variance(5.0, v, 0.0, cg, 0.0, 0.0, 0.0, 0.0, 0.4, 0.02)
    np.testing.assert_allclose(add, [0.4 * 4e-4, 0.4 * 9e-4, 0.02 * 1e-2], rtol=1e-12)
    out = position_error_covariance(np.diag(cg), np.array([0.0, 0.0, 5.0]), None, v * np.array([FX, FY]) / 5.0, FX, FY,
                                    np.array([0.2, 0.2, 0.1]), 0.0, 0.0, 0.0, 0.0, motion_geom_lat_s2=0.4,
                                    motion_geom_depth_s2=0.02)
    np.testing.assert_allclose(np.diag(out), [0.6 * 4e-4, 0.6 * 9e-4, 0.12 * 1e-2], rtol=1e-12)
    # with the b_z covariance given, a level target's noise-only tilt adds nothing
    bz = np.array([0.0, 0.05, -1.0])
    bz /= np.linalg.norm(bz)
    level = position_error_covariance(np.zeros((3, 3)), np.array([0.0, 0.0, 5.0]), bz, np.zeros(2), FX, FY, np.ones(3),
                                      0.0, 0.0, 0.01, 0.08, cov_bz_c=np.diag([0.01, 0.01, 0.0]))
    np.testing.assert_array_equal(level, np.zeros((3, 3)))


def test_range_disagreement_adds_kappa_d_squared_along_the_ray_and_nothing_across():
    """κ d² û ûᵀ: û an eigenvector with κ d², d the PnP range less the span's along the written
    ray; nothing across the ray; zero when the two ranges agree, whatever their lateral offset."""
    P = np.array([0.4, -0.3, 5.0])
    u = P / np.linalg.norm(P)
    across = np.cross(u, [1.0, 0.0, 0.0])
    across /= np.linalg.norm(across)
    P_pnp = P * 1.01
    P_span = P * 0.98 + 0.05 * across
    d = 0.03 * np.linalg.norm(P)
    C = range_disagreement_covariance(P, P_pnp, P_span, 0.25)
    np.testing.assert_allclose(C @ u, 0.25 * d * d * u, rtol=1e-12)
    np.testing.assert_allclose(C @ across, 0.0, atol=1e-15)
    np.testing.assert_allclose(C, C.T, atol=0)
    np.testing.assert_allclose(range_disagreement_covariance(P, P_pnp, P_pnp + 0.1 * across, 0.25), 0.0, atol=1e-15)
    np.testing.assert_array_equal(range_disagreement_covariance(P, P_pnp, P_span, 0.0), np.zeros((3, 3)))


def _tilted_bz(P: np.ndarray, deg: float) -> np.ndarray:
    ray = P / np.linalg.norm(P)
    perp = np.cross(ray, [1.0, 0.0, 0.0])
    perp /= np.linalg.norm(perp)
    return -(math.cos(math.radians(deg)) * ray + math.sin(math.radians(deg)) * perp)


def test_line_of_sight_axes_are_a_rotation_ending_in_the_ray():
    for P in (np.array([0.0, 0.0, 4.0]), np.array([1.5, -0.8, 3.0]), np.array([-2.0, 1.2, 2.5])):
        R = line_of_sight_axes(P)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R[2], P / np.linalg.norm(P), atol=1e-12)
    np.testing.assert_allclose(line_of_sight_axes(np.array([0.0, 0.0, 4.0])), np.eye(3), atol=1e-12)


def test_on_the_line_of_sight_axes_the_added_range_variance_lies_along_the_ray():
    """Off the image centre (here 32° off the optical axis) the camera-axis model puts the tilt's
    range variance on the optical axis, turning the covariance's long axis off the line of sight;
    on the line-of-sight axes it lies along the ray, and on the optical axis both are the same."""
    P = np.array([1.5, -0.8, 3.0])
    ray = P / np.linalg.norm(P)
    bz = _tilted_bz(P, 20.0)
    C = np.eye(3) * 1e-8  # hub noise negligible: the added variances alone
    args = (P, bz, np.zeros(2), FX, FY, np.ones(3), 0.011, 0.036, 0.0095, 0.048)
    cam = position_error_covariance(C, *args)
    los = position_error_covariance(C, *args, line_of_sight=True)

    def long_axis_off_ray_deg(cov):
        w, V = np.linalg.eigh(cov)
        return math.degrees(math.acos(min(1.0, abs(V[:, -1] @ ray))))

    assert long_axis_off_ray_deg(los) < 0.01
    assert long_axis_off_ray_deg(cam) > 5.0
    # the same variances, on other axes: along the ray the depth one, the lateral ones across it
    tilt2 = (P[2] * math.sin(math.radians(20.0))) ** 2
    assert ray @ los @ ray == pytest.approx(0.048**2 * tilt2 + 1e-8, rel=1e-9)
    assert np.trace(los) == pytest.approx(np.trace(cam), rel=1e-12)
    on_axis = np.array([0.0, 0.0, 4.0])
    rng = np.random.default_rng(2)
    A = rng.normal(size=(3, 3))
    C2 = A @ A.T * 1e-4
    args2 = (on_axis, _tilted_bz(on_axis, 10.0), np.array([80.0, -30.0]), FX, FY, np.array([0.6, 0.6, 0.3]),
             0.011, 0.036, 0.0095, 0.048)
    np.testing.assert_allclose(position_error_covariance(C2, *args2, line_of_sight=True),
                               position_error_covariance(C2, *args2), rtol=1e-12, atol=1e-20)


def test_the_line_of_sight_scales_act_on_the_geometric_covariance_in_that_frame():
    P = np.array([-2.0, 1.2, 2.5])
    R = line_of_sight_axes(P)
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3))
    C = A @ A.T * 1e-4
    scale = np.array([0.5, 0.5, 2.0])
    out = position_error_covariance(C, P, None, np.zeros(2), FX, FY, scale, 0.0, 0.0, 0.0, 0.0, line_of_sight=True)
    s = np.sqrt(scale)
    # in the line-of-sight frame the geometric covariance is scaled per axis, as the camera model does per camera axis
    np.testing.assert_allclose(R @ out @ R.T, (R @ C @ R.T) * np.outer(s, s), rtol=1e-10)
