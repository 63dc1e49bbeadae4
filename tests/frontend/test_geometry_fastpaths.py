"""The compiled fast paths of frontend.geometry give the reference computations' results.

Each fast path (polynomial sector index, compiled Brown–Conrady projection and its Jacobian,
compiled outline border check, envelope passes skipping points that cannot be kept, compiled
Gauss–Newton PnP refinement) is checked against the computation it replaced: bit for bit where
the arithmetic is the same, to rounding where it is not.
"""

import math

import cv2
import numba
import numpy as np
import pytest

from frontend import geometry as geo
from propsense.config import CameraConfig

DISTORTIONS = [(0.0, 0.0, 0.0, 0.0, 0.0), (-0.085, 0.045, 0.0003, -0.0002, 0.0), (0.1, -0.2, 0.001, 0.002, 0.05)]


def _camera(dist):
    return CameraConfig(1280, 720, 1030.5, 1029.2, 641.3, 358.4, tuple(dist))


@numba.njit(cache=False)
def _sector_mismatches(xs, ys, n_bins):
    bad = 0
    for i in range(len(xs)):
        ang = math.atan2(ys[i], xs[i])
        b = np.int64((ang + np.pi) / (2 * np.pi) * n_bins)
        if b >= n_bins:
            b -= n_bins
        if geo._angle_sector(xs[i], ys[i], n_bins) != b:
            bad += 1
    return bad


@pytest.mark.parametrize("n_bins", [5, 36, 72, 120, 360])
def test_angle_sector_equals_atan2_formula(n_bins):
    rng = np.random.default_rng(n_bins)
    xs, ys = rng.normal(size=200_000) * 100, rng.normal(size=200_000) * 100
    # offsets within 1e-9 rad of every sector boundary, the axes, and an integer lattice
    th = -np.pi + 2 * np.pi * rng.integers(0, n_bins, 100_000) / n_bins + rng.normal(size=100_000) * 1e-9
    r = rng.uniform(0.1, 200, 100_000)
    g = np.arange(-40.0, 41.0)
    X, Y = np.meshgrid(g, g)
    xs = np.r_[xs, r * np.cos(th), 0.0, 0.0, 1.0, -1.0, 0.0, X.ravel()]
    ys = np.r_[ys, r * np.sin(th), 0.0, 1.0, 0.0, 0.0, -1.0, Y.ravel()]
    assert _sector_mismatches(xs, ys, n_bins) == 0


@pytest.mark.parametrize("dist", DISTORTIONS)
def test_projection_and_jacobian_bitwise_equal_to_opencv(dist):
    cam = _camera(dist)
    rng = np.random.default_rng(1)
    P = np.column_stack([rng.uniform(-3, 3, 5000), rng.uniform(-2, 2, 5000), rng.uniform(0.5, 10, 5000)])
    ref, jac = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cam.K, cam.dist_coeffs)
    assert np.array_equal(geo.project_points(cam, P), ref.reshape(-1, 2))
    uv, J = geo._project_translation_jacobian_kernel(P, cam.fx, cam.fy, cam.cx, cam.cy,
                                                     geo._camera_constants(cam).brown5)
    assert np.array_equal(uv, ref.reshape(-1, 2))
    assert np.array_equal(J, jac[:, 3:6].reshape(-1, 2, 3))
    ideal = np.column_stack([rng.uniform(-100, 1400, 5000), rng.uniform(-100, 800, 5000)])
    xy = geo.normalized_from_ideal(cam, ideal)
    ref2 = cv2.projectPoints(np.column_stack([xy, np.ones(len(xy))]), np.zeros(3), np.zeros(3), cam.K, cam.dist_coeffs)[0]
    assert np.array_equal(geo.distort_ideal(cam, ideal), ref2.reshape(-1, 2))


def test_outline_in_image_equals_point_check():
    cam = _camera(DISTORTIONS[1])
    rng = np.random.default_rng(2)
    n_border = 0
    for _ in range(3000):
        a = rng.uniform(5, 150)
        e = geo.Ellipse(rng.uniform(-50, 1330), rng.uniform(-50, 770), a, a * rng.uniform(0.3, 1), rng.uniform(0, 180))
        ref = bool(np.all(geo.point_in_image(cam, geo.distort_ideal(cam, e.boundary(72)), margin_px=1.5)))
        assert geo.outline_in_image(cam, e, 1.5, 72) == ref
        n_border += not ref
    assert 300 < n_border < 2700  # both outcomes exercised


def test_envelope_kernel_equals_numpy_passes():
    """The compiled envelope skips points that cannot be kept; the numpy passes consider all."""
    rng = np.random.default_rng(4)
    for trial in range(60):
        a = rng.uniform(20, 60)
        e = geo.Ellipse(640 + rng.normal() * 50, 360 + rng.normal() * 50, a, a * rng.uniform(0.5, 1), rng.uniform(0, 180))
        # a disk seen in patches: random pixels of the filled ellipse in a few angular wedges
        pts = np.column_stack([rng.uniform(e.u - a, e.u + a, 8000), rng.uniform(e.v - a, e.v + a, 8000)])
        inside = geo.sampson_distances(e, pts) < 0
        wedge = np.cos(5 * np.arctan2(pts[:, 1] - e.v, pts[:, 0] - e.u) + trial) > -0.3
        pts = np.round(pts[inside & wedge]) + rng.normal(size=(int((inside & wedge).sum()), 2)) * 0.1
        centre0 = np.array([e.u, e.v]) + rng.normal(size=2) * 2
        fast = geo.fit_ellipse_envelope(pts, centre0, a)
        ref = geo._fit_ellipse_envelope_numpy(pts, centre0, a, 36, 4, 1.0, 0.06, 8)
        assert (fast is None) == (ref is None)
        if fast is None:
            continue
        assert np.array_equal(fast[1], ref[1])  # the same rim points
        np.testing.assert_allclose(fast[0].params(), ref[0].params(), rtol=1e-9, atol=1e-9)


def test_compiled_pnp_refinement_matches_numpy_gauss_newton():
    cam = _camera(DISTORTIONS[1])
    X = np.array([[0.2, 0.2, 0.03], [-0.2, 0.2, 0.03], [-0.2, -0.2, 0.03], [0.2, -0.2, 0.03]])
    rng = np.random.default_rng(5)
    for _ in range(20):
        rvec = rng.normal(size=3) * 0.3 + np.array([math.pi, 0.0, 0.0])
        R_true, _ = cv2.Rodrigues(rvec)
        t_true = np.array([rng.normal() * 0.5, rng.normal() * 0.5, rng.uniform(2, 8)])
        uv = geo.project_points(cam, X @ R_true.T + t_true) + rng.normal(size=(4, 2)) * 0.5
        sigma = rng.uniform(0.5, 3, 4)
        start = geo.solve_planar_pnp(cam, uv, X)[0]
        fast = geo.refine_pnp_weighted(cam, start, uv, X, sigma)
        # the numpy iterations, with the lens model through cv2: a rational-model camera (eight
        # coefficients, the last 1e-300, no effect on the projection) takes that path
        cam_cv = CameraConfig(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.distortion + (0.0, 0.0, 1e-300))
        ref = geo.refine_pnp_weighted(cam_cv, start, uv, X, sigma)
        np.testing.assert_allclose(fast.t, ref.t, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(fast.R, ref.R, atol=1e-7)
        assert fast.rms_px == pytest.approx(ref.rms_px, rel=1e-6, abs=1e-9)
