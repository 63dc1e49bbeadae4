"""frontend.geometry against cv2.projectPoints of known 3-D circles and hub layouts."""

import math

import cv2
import numpy as np
import pytest

from frontend import geometry as geo
from propsense.config import CameraConfig
from propsense.frames import R_FCU_CAMERA_DOWNWARD, RigidTransform, rotmat_from_rpy

PINHOLE = CameraConfig(1280, 720, 1030.0, 1030.0, 640.0, 360.0)
DISTORTED = CameraConfig(1280, 720, 1030.5, 1029.2, 641.3, 358.4, (-0.085, 0.045, 0.0003, -0.0002, 0.0))
RADIUS = 0.127
HALF = 0.5 / (2 * math.sqrt(2))
HUBS_BODY = np.array([[HALF, -HALF, 0.0], [HALF, HALF, 0.0], [-HALF, HALF, 0.0], [-HALF, -HALF, 0.0]])


def _poses(rng, n):
    """Camera-from-body poses: tilt 0-40° from facing the camera, depth 2-10 m, any yaw,
    anywhere in the central image region."""
    for _ in range(n):
        Z = rng.uniform(2.0, 10.0)
        t = np.array([rng.uniform(-0.3, 0.3) * Z, rng.uniform(-0.2, 0.2) * Z, Z])
        tilt = math.radians(rng.uniform(0.0, 40.0))
        az = rng.uniform(0.0, 2 * math.pi)
        yaw = rng.uniform(-math.pi, math.pi)
        # body facing the camera: body z = −camera z, then tilt about a horizontal axis, yaw about body z
        R_face = np.diag([1.0, -1.0, -1.0])
        axis = np.array([math.cos(az), math.sin(az), 0.0])
        R_tilt, _ = cv2.Rodrigues(axis * tilt)
        R_yaw, _ = cv2.Rodrigues(np.array([0.0, 0.0, yaw]))
        yield R_tilt @ R_face @ R_yaw, t


def _project(camera, P_cam):
    uv, _ = cv2.projectPoints(np.asarray(P_cam, float), np.zeros(3), np.zeros(3), camera.K, camera.dist_coeffs)
    return uv.reshape(-1, 2)


def _circle(R_cb, t_cb, centre_body, n=180):
    s = np.linspace(0, 2 * np.pi, n, endpoint=False)
    P_b = centre_body + RADIUS * np.column_stack([np.cos(s), np.sin(s), np.zeros(n)])
    return P_b @ R_cb.T + t_cb


# --------------------------------------------------------------------------- ellipses


def test_conic_round_trip_and_points_on_the_curve():
    e = geo.Ellipse(412.3, 215.8, 37.0, 21.5, 33.0)
    C = geo.ellipse_to_conic(e)
    pts = e.boundary(50)
    P = np.column_stack([pts, np.ones(len(pts))])
    assert np.max(np.abs(np.sum((P @ C) * P, axis=1))) < 1e-9
    assert np.array([e.u, e.v, 1.0]) @ C @ np.array([e.u, e.v, 1.0]) < 0  # inside is negative
    back = geo.conic_to_ellipse(7.3 * C)
    assert np.allclose([back.u, back.v, back.a, back.b, back.angle_deg], [e.u, e.v, e.a, e.b, e.angle_deg], atol=1e-7)
    assert np.max(np.abs(geo.sampson_distances(e, pts))) < 1e-9
    # a point 2 px outside along the minor axis is 2 px away to first order
    th = math.radians(e.angle_deg + 90)
    out = np.array([[e.u + (e.b + 2) * math.cos(th), e.v + (e.b + 2) * math.sin(th)]])
    assert geo.sampson_distances(e, out)[0] == pytest.approx(2.0, rel=0.05)


def test_direct_fit_and_moments_recover_an_ellipse():
    e = geo.Ellipse(300.0, 200.0, 30.0, 18.0, 120.0)
    fit = geo.fit_ellipse_direct(e.boundary(100))
    assert np.allclose([fit.u, fit.v, fit.a, fit.b], [e.u, e.v, e.a, e.b], atol=1e-3)
    assert abs(math.remainder(fit.angle_deg - e.angle_deg, 180.0)) < 1e-2
    # a uniformly filled ellipse: moments give the same ellipse
    rng = np.random.default_rng(0)
    r, s = np.sqrt(rng.uniform(0, 1, 200000)), rng.uniform(0, 2 * np.pi, 200000)
    th = math.radians(e.angle_deg)
    x, y = e.a * r * np.cos(s), e.b * r * np.sin(s)
    pts = np.column_stack([e.u + math.cos(th) * x - math.sin(th) * y, e.v + math.sin(th) * x + math.cos(th) * y])
    mom = geo.ellipse_from_moments(pts)
    assert np.allclose([mom.u, mom.v, mom.a, mom.b], [e.u, e.v, e.a, e.b], atol=0.1)


@pytest.mark.parametrize(
    "pts",
    [
        np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 9.0]]),  # fewer than 5
        np.column_stack([np.arange(20.0), 2 * np.arange(20.0) + 1]),  # a line
        np.full((10, 2), np.nan),
    ],
)
def test_degenerate_point_sets_give_no_ellipse(pts):
    assert geo.fit_ellipse_direct(pts) is None


def test_edge_on_circle_gives_no_circle():
    c = np.array([0.3, 0.1, 4.0])
    n = np.cross(c, [1.0, 0.0, 0.0])  # the disk's plane contains the camera centre: seen edge-on
    n /= np.linalg.norm(n)
    x = np.cross(n, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R_cb = np.column_stack([x, np.cross(n, x), n])
    uv = _project(PINHOLE, _circle(R_cb, c, np.zeros(3)))
    e = geo.fit_ellipse_direct(uv)
    assert e is None or e.b < 1e-2 * e.a


# --------------------------------------------------------------------------- circle back-projection


@pytest.mark.parametrize("camera", [PINHOLE, DISTORTED], ids=["pinhole", "distorted"])
def test_circle_normal_and_centre_from_projected_disk(camera):
    rng = np.random.default_rng(1)
    worst_angle, worst_depth = 0.0, 0.0
    for R_cb, t_cb in _poses(rng, 40):
        hub = HUBS_BODY[rng.integers(4)]
        uv = _project(camera, _circle(R_cb, t_cb, hub))
        e = geo.fit_ellipse_direct(geo.undistort_pixels(camera, uv))
        sols = geo.circles_from_ellipse(camera, e, RADIUS)
        assert sols is not None and len(sols) == 2
        centre = R_cb @ hub + t_cb
        n_true = R_cb[:, 2]
        best = min(sols, key=lambda s: geo.angle_between(s.normal, n_true))
        for s in sols:  # both solutions face the camera and lie in front of it
            assert s.centre[2] > 0 and s.normal @ s.centre < 0
            assert np.allclose(geo.project_ideal(camera, s.centre[None]), geo.project_ideal(camera, s.centre[None]))
        worst_angle = max(worst_angle, math.degrees(geo.angle_between(best.normal, n_true)))
        worst_depth = max(worst_depth, abs(best.centre[2] / centre[2] - 1))
    assert worst_angle < 0.5
    assert worst_depth < 0.005


def test_both_circle_solutions_reproject_to_the_same_ellipse():
    e = geo.Ellipse(700.0, 300.0, 25.0, 19.0, 40.0)
    for s in geo.circles_from_ellipse(PINHOLE, e, RADIUS):
        u = np.cross(s.normal, [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(s.normal, u)
        ang = np.linspace(0, 2 * np.pi, 60, endpoint=False)
        P = s.centre + RADIUS * (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v)
        assert np.max(np.abs(geo.sampson_distances(e, geo.project_ideal(PINHOLE, P)))) < 1e-6


# --------------------------------------------------------------------------- span, PnP, frames


def test_span_depth_exact_when_the_hub_plane_faces_the_camera():
    rng = np.random.default_rng(2)
    for Z in (2.0, 4.5, 10.0):
        for yaw in (0.0, 0.4, 1.3, 2.9):
            R_cb = np.diag([1.0, -1.0, -1.0]) @ rotmat_from_rpy(0, 0, yaw)
            t = np.array([rng.uniform(-0.3, 0.3) * Z, rng.uniform(-0.2, 0.2) * Z, Z])
            hubs = geo.undistort_pixels(DISTORTED, _project(DISTORTED, HUBS_BODY @ R_cb.T + t))
            P = geo.span_position_camera(DISTORTED, hubs[rng.permutation(4)], 0.5)
            assert P[2] == pytest.approx(Z, rel=0.005)
            assert np.linalg.norm(P - t) < 0.01
    assert geo.span_depth(1000.0, 0.5, 100.0) == pytest.approx(5.0)
    assert geo.span_depth_sigma(5.0, 1000.0, 0.5, 1.0) == pytest.approx(0.05)


def test_span_with_three_hubs_uses_the_diagonal():
    R_cb = np.diag([1.0, -1.0, -1.0])
    t = np.array([0.2, -0.1, 5.0])
    hubs = geo.project_ideal(PINHOLE, HUBS_BODY @ R_cb.T + t)
    P = geo.span_position_camera(PINHOLE, hubs[[0, 1, 2]], 0.5)
    assert np.linalg.norm(P - t) < 1e-6
    assert geo.span_position_camera(PINHOLE, hubs[:2], 0.5) is None


@pytest.mark.parametrize("camera", [PINHOLE, DISTORTED], ids=["pinhole", "distorted"])
def test_planar_pnp_recovers_pose_tilt_and_depth(camera):
    rng = np.random.default_rng(3)
    for R_cb, t_cb in _poses(rng, 40):
        uv = _project(camera, HUBS_BODY @ R_cb.T + t_cb)
        sols = geo.solve_planar_pnp(camera, uv, HUBS_BODY)
        assert 1 <= len(sols) <= 2
        best = min(sols, key=lambda s: geo.angle_between(s.bz_camera, R_cb[:, 2]))
        assert math.degrees(geo.angle_between(best.bz_camera, R_cb[:, 2])) < 0.5
        assert abs(best.t[2] / t_cb[2] - 1) < 0.005
        assert np.linalg.norm(best.t - t_cb) < 0.01


def test_world_chain_through_observer_pose_and_extrinsics():
    T_fcu_camera = RigidTransform(R_FCU_CAMERA_DOWNWARD, np.array([0.06, 0.0, -0.09]))
    T_world_fcu = RigidTransform(rotmat_from_rpy(0.05, -0.08, 1.1), np.array([3.0, -2.0, 12.0]))
    T_wc = geo.world_from_camera(T_world_fcu, T_fcu_camera)
    p_cam = np.array([0.4, -0.3, 6.0])
    expected = T_world_fcu.apply(T_fcu_camera.apply(p_cam))
    assert np.allclose(T_wc.apply(p_cam), expected, atol=1e-12)
    # downward camera, level observer: the optical axis is world down
    T_level = RigidTransform(np.eye(3), np.zeros(3))
    assert np.allclose(geo.world_from_camera(T_level, T_fcu_camera).R @ [0, 0, 1], [0, 0, -1])
    C = np.diag([1.0, 2.0, 3.0])
    Cw = geo.rotate_covariance(T_wc.R, C)
    assert np.allclose(np.linalg.eigvalsh(Cw), [1.0, 2.0, 3.0])


def test_backprojection_and_rays_invert_projection():
    P = np.array([[0.5, -0.4, 3.0], [-1.2, 0.7, 8.0]])
    uv = _project(DISTORTED, P)
    assert np.allclose(geo.backproject(DISTORTED, uv, P[:, 2]), P, atol=1e-6)
    assert np.allclose(geo.pixel_rays(DISTORTED, uv), P / np.linalg.norm(P, axis=1, keepdims=True), atol=1e-7)


# --------------------------------------------------------------------------- covariances with noise


def _coverage(errors, covs):
    sig = np.sqrt(np.stack([np.diag(c) for c in covs]))
    return np.mean(np.abs(np.asarray(errors)) <= 3 * sig, axis=0)


def test_span_covariance_covers_pixel_noise():
    rng = np.random.default_rng(4)
    sigma = 0.5
    errs, covs = [], []
    for _ in range(250):
        Z = rng.uniform(2, 10)
        R_cb = np.diag([1.0, -1.0, -1.0]) @ rotmat_from_rpy(0, 0, rng.uniform(-3, 3))
        t = np.array([rng.uniform(-0.3, 0.3) * Z, rng.uniform(-0.2, 0.2) * Z, Z])
        hubs = geo.project_ideal(PINHOLE, HUBS_BODY @ R_cb.T + t) + rng.normal(0, sigma, (4, 2))
        errs.append(geo.span_position_camera(PINHOLE, hubs, 0.5) - t)
        covs.append(geo.span_position_covariance(PINHOLE, hubs, 0.5, sigma))
        # depth σ follows Z² σ/(f D) (the mean of two diagonals has σ_d = σ)
        assert math.sqrt(covs[-1][2, 2]) == pytest.approx(geo.span_depth_sigma(Z, 1030.0, 0.5, sigma), rel=0.25)
    assert np.all(_coverage(errs, covs) >= 0.99)


def test_pnp_covariance_covers_pixel_noise():
    rng = np.random.default_rng(5)
    sigma = 0.5
    errs_t, covs_t, errs_b, covs_b = [], [], [], []
    for R_cb, t_cb in _poses(rng, 300):
        uv = _project(DISTORTED, HUBS_BODY @ R_cb.T + t_cb) + rng.normal(0, sigma, (4, 2))
        sols = geo.solve_planar_pnp(DISTORTED, uv, HUBS_BODY)
        # the reversal ambiguity is resolved elsewhere (ellipses, tracking): take the nearer
        sol = geo.refine_pnp(DISTORTED, min(sols, key=lambda s: geo.angle_between(s.bz_camera, R_cb[:, 2])), uv, HUBS_BODY)
        ct, cb = geo.pnp_covariance(DISTORTED, sol, HUBS_BODY, sigma)
        errs_t.append(sol.t - t_cb)
        covs_t.append(ct)
        errs_b.append(sol.bz_camera - R_cb[:, 2])
        covs_b.append(cb)
    assert np.all(_coverage(errs_t, covs_t) >= 0.99)
    assert np.all(_coverage(errs_b, covs_b) >= 0.97)  # the nearer of two solutions is a biased pick


@pytest.mark.parametrize("tilt_deg", [0.0, 6.0, 25.0])
def test_pnp_range_bias_is_the_solver_s_mean_range_error(tilt_deg):
    """IPPE's range is short near face-on (a spurious tilt from the hub noise); pnp_range_bias gives
    the mean relative error of 800 noisy solves within 4 standard errors of that mean."""
    rng = np.random.default_rng(int(tilt_deg) + 21)
    sigma = 0.5
    R_cb = cv2.Rodrigues(np.array([0.6, 0.8, 0.0]) * math.radians(tilt_deg))[0] @ np.diag([1.0, -1.0, -1.0])
    t_cb = np.array([0.3, -0.2, 5.0])
    uv0 = _project(DISTORTED, HUBS_BODY @ R_cb.T + t_cb)
    rho = sigma / np.mean(np.linalg.norm(uv0 - uv0.mean(axis=0), axis=1))
    ray = t_cb / np.linalg.norm(t_cb)
    theta = math.acos(abs(float(R_cb[:, 2] @ ray)))
    err = []
    for _ in range(800):
        sols = geo.solve_planar_pnp(DISTORTED, uv0 + rng.normal(0, sigma, uv0.shape), HUBS_BODY)
        sol = max(sols, key=lambda s: float(s.bz_camera @ R_cb[:, 2]))
        err.append(np.linalg.norm(sol.t) / np.linalg.norm(t_cb) - 1.0)
    err = np.array(err)
    se = err.std() / math.sqrt(len(err))
    assert abs(err.mean() - float(geo.pnp_range_bias(theta, rho))) < 4 * se
    if tilt_deg == 0.0:
        assert err.mean() < -10 * se  # face-on the bias is many standard errors, and about one spread
        assert err.mean() == pytest.approx(-err.std(), rel=0.25)


def test_fusion_of_unit_vectors_is_information_weighted():
    a = np.array([0.0, 0.0, 1.0])
    b = np.array([math.sin(0.02), 0.0, math.cos(0.02)])
    P = np.diag([1.0, 1.0, 0.0])
    fused, C = geo.fuse_unit_vectors(a, P * 1e-4, b, P * 1e-4)
    assert math.atan2(fused[0], fused[2]) == pytest.approx(0.01, rel=1e-3)
    assert np.trace(C) == pytest.approx(1e-4, rel=1e-6)


def test_planar_pnp_with_the_layout_off_the_body_origin():
    """Rotors above the body origin (z = 0.045 m): the pose of the body, not of the rotor plane."""
    hubs = HUBS_BODY + np.array([0.0, 0.0, 0.045])
    rng = np.random.default_rng(6)
    for R_cb, t_cb in _poses(rng, 20):
        uv = _project(DISTORTED, hubs @ R_cb.T + t_cb)
        best = min(geo.solve_planar_pnp(DISTORTED, uv, hubs), key=lambda s: geo.angle_between(s.bz_camera, R_cb[:, 2]))
        assert np.linalg.norm(best.t - t_cb) < 1e-3
        assert math.degrees(geo.angle_between(best.bz_camera, R_cb[:, 2])) < 0.1


def test_envelope_fit_of_a_disk_seen_in_patches():
    """A filled ellipse whose events exist only in random blobs (blades over a textured
    background) plus isolated noise inside: the envelope fit recovers the outline to a pixel,
    where the moments of the same points are far off."""
    rng = np.random.default_rng(7)
    e = geo.Ellipse(400.0, 300.0, 40.0, 31.0, 25.0)
    g = np.mgrid[200:400, 300:500].reshape(2, -1).T[:, ::-1].astype(float)  # (x, y) on pixel centres
    inside = geo.sampson_distances(e, g) < 0
    pts = g[inside]
    blobs = rng.uniform([350, 250], [450, 350], (12, 2))
    near_blob = np.min(np.linalg.norm(pts[:, None, :] - blobs[None], axis=2), axis=1) < 14
    seen = pts[near_blob | (rng.uniform(size=len(pts)) < 0.02)]
    env = geo.fit_ellipse_envelope(seen, np.array([395.0, 305.0]), 38.0)
    assert env is not None
    fit, rim = env
    assert abs(fit.u - e.u) < 1.0 and abs(fit.v - e.v) < 1.0
    assert abs(fit.a - e.a) < 1.5 and abs(fit.b - e.b) < 1.5
    mom = geo.ellipse_from_moments(seen)
    assert abs(mom.a - e.a) + abs(mom.b - e.b) > abs(fit.a - e.a) + abs(fit.b - e.b)


def test_centre_of_a_cut_disk_from_its_visible_rim():
    """A disk cut by the image's left edge (the part at x < 0 unseen), seen in patches: the
    known-shape fit places its centre to a pixel, where the centroid of the visible part lies
    several pixels inside; a sliver too small to fix the centre gives None."""
    rng = np.random.default_rng(3)
    e = geo.Ellipse(12.0, 200.0, 30.0, 26.0, 20.0)
    g = np.mgrid[150:250, 0:60].reshape(2, -1).T[:, ::-1].astype(float)  # (x, y), x ≥ 0 only
    pts = g[geo.sampson_distances(e, g) < 0]
    blobs = rng.uniform([0, 170], [45, 230], (10, 2))
    seen = pts[np.min(np.linalg.norm(pts[:, None, :] - blobs[None], axis=2), axis=1) < 12]
    cut = seen[:, 0] <= 1.0
    centroid = seen.mean(axis=0)
    assert np.hypot(centroid[0] - e.u, centroid[1] - e.v) > 5.0
    shape = geo.Ellipse(0.0, 0.0, e.a * 1.01, e.b * 0.99, e.angle_deg + 1.0)  # a neighbour's outline
    res = geo.fit_ellipse_centre(seen, shape, centroid, cut)
    assert res is not None
    fit, rim, JtJ = res
    assert np.hypot(fit.u - e.u, fit.v - e.v) < 1.0
    assert (fit.a, fit.b, fit.angle_deg) == (shape.a, shape.b, shape.angle_deg)
    assert len(rim) >= 12 and np.all(np.linalg.eigvalsh(JtJ) > 0)
    sliver = seen[seen[:, 0] > e.u + 0.8 * e.a]  # only the far tip of the disk
    assert geo.fit_ellipse_centre(sliver, shape, sliver.mean(axis=0), sliver[:, 0] <= 1.0) is None
