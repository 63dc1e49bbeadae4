"""The position covariance the measurer writes: the image motion and tilt terms
(frontend.measure.position_error_covariance) and the track-based image velocity."""

import math

import numpy as np

from frontend.measure import image_velocity_px_s, position_error_covariance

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
