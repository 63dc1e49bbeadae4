"""frontend.measure.Measurer on cv2-projected propeller disks (as events) and hub detections."""

import math

import cv2
import numpy as np
import pytest

from frontend import geometry as geo
from frontend.measure import Measurer
from propsense.config import CameraConfig, Motor, VehicleConfig
from propsense.events import EVENT_DTYPE
from propsense.frames import R_FCU_CAMERA_DOWNWARD, RigidTransform, roll_pitch_from_bz, rotmat_from_rpy
from propsense.records import DETECTION_DTYPE, MEASUREMENT_DTYPE, MEASUREMENT_REASONS, RPM_DTYPE, cov_from_upper

CAMERA = CameraConfig(1280, 720, 1030.5, 1029.2, 641.3, 358.4, (-0.085, 0.045, 0.0003, -0.0002, 0.0))
ARM = 0.5 / (2 * math.sqrt(2))
VEHICLE = VehicleConfig(
    2.0, 1.9e-5, 2.7e-7, -0.001, 0.001, 0.5, 0.127, 2,
    (Motor(1, (ARM, -ARM, 0.0), "ccw"), Motor(2, (-ARM, ARM, 0.0), "ccw"),
     Motor(3, (ARM, ARM, 0.0), "cw"), Motor(4, (-ARM, -ARM, 0.0), "cw")),
)
T_FCU_CAMERA = RigidTransform(R_FCU_CAMERA_DOWNWARD, np.array([0.06, 0.0, -0.09]))


def _project(P_cam):
    uv, _ = cv2.projectPoints(np.asarray(P_cam, float), np.zeros(3), np.zeros(3), CAMERA.K, CAMERA.dist_coeffs)
    return uv.reshape(-1, 2)


def render(T_cam_body, rng, density=0.7, noise_events=0, hub_sigma_px=0.0, motors=None):
    """Events of the propeller disks (points sampled uniformly on each 3-D disk, projected with
    the lens, rounded to the pixel whose centre is nearest) and one detection per propeller
    (centre = projected hub + noise, bbox of its events)."""
    R = VEHICLE.propeller_radius_m
    motors = VEHICLE.motors if motors is None else motors
    xy_all, dets = [], np.zeros(len(motors), DETECTION_DTYPE)
    for k, m in enumerate(motors):
        hub_c = T_cam_body.apply(np.array(m.position_m))
        n = int(density * 3 * math.pi * (R * CAMERA.fx / hub_c[2]) ** 2) + 20
        r, s = R * np.sqrt(rng.uniform(0, 1, n)), rng.uniform(0, 2 * np.pi, n)
        P_b = np.array(m.position_m) + np.column_stack([r * np.cos(s), r * np.sin(s), np.zeros(n)])
        xy = np.round(_project(T_cam_body.apply(P_b))).astype(int)
        xy = xy[(xy[:, 0] >= 0) & (xy[:, 0] < CAMERA.width) & (xy[:, 1] >= 0) & (xy[:, 1] < CAMERA.height)]
        d = dets[k]
        d["t_s"] = 0.0
        d["prop_id"] = k + 1
        d["u_px"], d["v_px"] = _project(hub_c[None])[0] + rng.normal(0.0, hub_sigma_px, 2)
        d["n_events"] = len(xy)
        if len(xy):
            d["bbox_x0"], d["bbox_y0"] = xy.min(axis=0)
            d["bbox_x1"], d["bbox_y1"] = xy.max(axis=0)
        d["valid"] = len(xy) > 0
        xy_all.append(xy)
    xy = np.concatenate(xy_all)
    if noise_events:
        noise = np.column_stack([rng.integers(0, CAMERA.width, noise_events), rng.integers(0, CAMERA.height, noise_events)])
        xy = np.concatenate([xy, noise])
    ev = np.zeros(len(xy), EVENT_DTYPE)
    ev["x"], ev["y"] = xy[:, 0], xy[:, 1]
    ev["t"] = np.sort(rng.integers(0, 10_000, len(xy)))
    return ev, dets


def random_scene(rng, max_tilt_deg=40.0):
    """Observer somewhere, target below in the camera's view at 2-10 m, tilted up to max_tilt."""
    T_world_fcu = RigidTransform(rotmat_from_rpy(rng.normal(0, 0.05), rng.normal(0, 0.05), rng.uniform(-3, 3)),
                                 np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), 12.0]))
    T_wc = T_world_fcu.compose(T_FCU_CAMERA)
    Z = rng.uniform(2.0, 10.0)
    p_w = T_wc.apply(np.array([rng.uniform(-0.3, 0.3) * Z, rng.uniform(-0.2, 0.2) * Z, Z]))
    tilt, az = math.radians(rng.uniform(0, max_tilt_deg)), rng.uniform(0, 2 * math.pi)
    R_tilt, _ = cv2.Rodrigues(np.array([math.cos(az), math.sin(az), 0.0]) * tilt)
    R_wb = R_tilt @ rotmat_from_rpy(0, 0, rng.uniform(-math.pi, math.pi))
    T_wb = RigidTransform(R_wb, p_w)
    return T_world_fcu, T_wb, T_wc.inverse().compose(T_wb)


def _vec(rec, names):
    # a record or a one-row array of them: one value per name either way
    return np.asarray([rec[n] for n in names], float).reshape(len(names))


def test_pnp_range_of_a_level_target_with_noisy_hubs_is_unbiased():
    """Hubs with 0.5 px noise on a level target 6 m away, chunk after chunk: IPPE's range is short
    by about 0.6 σ/r (``geometry.pnp_range_bias``); the Measurer, which estimates σ from the PnP
    residuals and the tilt from the outlines, corrects it. Tolerances: 4 standard errors of the
    trials' mean."""
    rng = np.random.default_rng(11)
    T_world_fcu = RigidTransform(np.eye(3), np.array([0.0, 0.0, 12.0]))
    T_wc = T_world_fcu.compose(T_FCU_CAMERA)
    R_cb = np.diag([1.0, -1.0, -1.0]) @ rotmat_from_rpy(0, 0, 0.3)
    T_cb = RigidTransform(R_cb, np.array([0.2, -0.1, 6.0]))
    truth = np.linalg.norm(T_cb.t)
    ev, dets0 = render(T_cb, rng)
    errs = {True: [], False: []}
    for on in (True, False):
        me = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp", hub_source="detection",
                      pnp_bias_window_s=0.2 if on else 0.0, span_blend_weight=0.0)  # the PnP's own range
        for k in range(150):
            dets = dets0.copy()
            dets["u_px"] += rng.normal(0.0, 0.5, len(dets))
            dets["v_px"] += rng.normal(0.0, 0.5, len(dets))
            r = me.measure(0.01 * k, ev, dets, T_world_fcu)[0]
            assert r["pos_valid"]
            errs[on].append(np.linalg.norm(_vec(r, ["px", "py", "pz"]) - T_wc.t) / truth - 1.0)
    raw, corrected = np.array(errs[False]), np.array(errs[True])
    hubs_uv = np.column_stack([dets0["u_px"], dets0["v_px"]])
    r_px = np.mean(np.linalg.norm(hubs_uv - hubs_uv.mean(axis=0), axis=1))
    expected = float(geo.pnp_range_bias(0.0, 0.5 / r_px))
    se = raw.std() / math.sqrt(len(raw))
    assert raw.mean() < -6 * se  # the bias is real, and well resolved by the trials
    assert abs(raw.mean() - expected) < 4 * se
    assert abs(corrected.mean()) < 4 * corrected.std() / math.sqrt(len(corrected))


def test_row_has_the_measurement_dtype_and_roll_pitch_follow_bz():
    rng = np.random.default_rng(0)
    T_world_fcu, T_wb, T_cb = random_scene(rng, 25)
    ev, dets = render(T_cb, rng)
    rec = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA).measure(1.25, ev, dets, T_world_fcu)
    assert rec.dtype == MEASUREMENT_DTYPE and rec.shape == (1,)
    r = rec[0]
    assert r["t_s"] == 1.25 and r["pos_valid"] and r["bz_valid"] and r["reason"] == 0
    bz = _vec(r, ["bz_x", "bz_y", "bz_z"])
    roll, pitch = roll_pitch_from_bz(bz)
    assert r["roll_deg"] == pytest.approx(math.degrees(roll)) and r["pitch_deg"] == pytest.approx(math.degrees(pitch))
    ray = _vec(r, ["ray_x", "ray_y", "ray_z"])
    p = _vec(r, ["px", "py", "pz"])
    cam_origin = T_world_fcu.compose(T_FCU_CAMERA).t
    assert np.allclose(ray, (p - cam_origin) / np.linalg.norm(p - cam_origin), atol=1e-9)


def test_the_line_of_sight_covariance_keeps_the_position_and_moves_the_long_axis_onto_the_ray():
    rng = np.random.default_rng(4)
    T_world_fcu, T_wb, T_cb = random_scene(rng, 25)
    ev, dets = render(T_cb, rng)
    rows = [Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp", covariance_line_of_sight=los)
            .measure(1.0, ev, dets, T_world_fcu)[0] for los in (False, True)]
    ray = _vec(rows[0], ["ray_x", "ray_y", "ray_z"])
    np.testing.assert_array_equal(_vec(rows[0], ["px", "py", "pz"]), _vec(rows[1], ["px", "py", "pz"]))
    names = [f"cov_p_{a}" for a in ("xx", "xy", "xz", "yy", "yz", "zz")]
    offs = []
    for r in rows:
        xx, xy, xz, yy, yz, zz = _vec(r, names)
        w, V = np.linalg.eigh(np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]))
        offs.append(math.degrees(math.acos(min(1.0, abs(V[:, -1] @ ray)))))
    # off the image centre the camera-axis model's range variance lies on the optical axis (12° off
    # the ray here); on the line-of-sight axes only the hubs' own PnP covariance may tilt it (0.01°)
    assert offs[0] > 5.0 and offs[1] < 0.1 * offs[0]


@pytest.mark.parametrize("method", ["span", "pnp"])
def test_noise_free_world_position(method):
    """Exact hub pixels: PnP within 1 cm at any tilt; span exact only for a hub plane facing the camera (its
    depth is the paper's Z = f D / d, which foreshortening biases), within 0.5% in depth. Hubs
    from the fitted event disks: PnP within 0.5% of the depth. The PnP range-bias correction is
    for noisy hubs (``pnp_bias_window_s``, tested below): off here, where the hubs are exact; so
    is the far-range blend towards the span (tested on its own below), which trades the span's
    foreshortening at a tilt for the noisy hubs' PnP range error."""
    rng = np.random.default_rng(1)
    for _ in range(15):
        T_world_fcu, T_wb, T_cb = random_scene(rng, 40 if method == "pnp" else 0.0)
        if method == "span":  # make the hub plane parallel to the image plane
            R_cb = np.diag([1.0, -1.0, -1.0]) @ rotmat_from_rpy(0, 0, rng.uniform(-3, 3))
            T_cb = RigidTransform(R_cb, T_cb.t)
            T_wb = T_world_fcu.compose(T_FCU_CAMERA).compose(T_cb)
        ev, dets = render(T_cb, rng)
        r = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method=method, hub_source="detection",
                     pnp_bias_window_s=0.0, span_blend_weight=0.0).measure(0.0, ev, dets, T_world_fcu)[0]
        assert r["pos_valid"]
        err = np.linalg.norm(_vec(r, ["px", "py", "pz"]) - T_wb.t)
        # hubs from the fitted outlines of the quantised event disks instead of exact centres
        r2 = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method=method, pnp_bias_window_s=0.0,
                      span_blend_weight=0.0).measure(0.0, ev, dets, T_world_fcu)[0]
        err2 = np.linalg.norm(_vec(r2, ["px", "py", "pz"]) - T_wb.t)
        if method == "pnp":
            assert err < 0.01
            assert err2 < 0.005 * T_cb.t[2]
        else:
            assert abs(r["depth_m"] / T_cb.t[2] - 1) < 0.005
            assert err < 0.005 * T_cb.t[2] + 0.002


def test_noisy_covariances_cover_the_errors():
    """Hub noise 0.5 px, rendered disks with background noise: every axis of the position
    (span and PnP) and of b_z inside 3σ in ≥ 99% of 100 independent trials."""
    rng = np.random.default_rng(2)
    methods = ("span", "pnp")
    pos_in = {m: [] for m in methods}
    bz_in, bz_err = [], []
    measurers = {m: Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method=m, sigma_px=0.5) for m in methods}
    for _ in range(100):
        T_world_fcu, T_wb, T_cb = random_scene(rng, 25)
        ev, dets = render(T_cb, rng, noise_events=3000, hub_sigma_px=0.5)
        for m, M in measurers.items():
            M.reset()
            r = M.measure(0.0, ev, dets, T_world_fcu)
            assert r["pos_valid"][0] and r["bz_valid"][0]
            e_p = _vec(r[0], ["px", "py", "pz"]) - T_wb.t
            pos_in[m].append(np.abs(e_p) <= 3 * np.sqrt(np.diag(cov_from_upper(r, "cov_p_")[0])))
            if m == "span":
                bz = _vec(r[0], ["bz_x", "bz_y", "bz_z"])
                bz_in.append(np.abs(bz - T_wb.R[:, 2]) <= 3 * np.sqrt(np.diag(cov_from_upper(r, "cov_bz_")[0])))
                bz_err.append(math.degrees(geo.angle_between(bz, T_wb.R[:, 2])))
    for m in methods:
        assert np.all(np.mean(pos_in[m], axis=0) >= 0.99), m
    assert np.all(np.mean(bz_in, axis=0) >= 0.99)
    assert np.median(bz_err) < 2.5


def test_tracking_a_tilting_target_keeps_the_right_circle_solution():
    """A target rolling ±25° and pitching ±15° below the observer: with the carried
    hypotheses the measurement keeps the circle solution nearer the truth in ≥ 95% of 80
    chunks, and its error is inside 3σ (every axis) in ≥ 95%."""
    rng = np.random.default_rng(3)
    T_world_fcu = RigidTransform(np.eye(3), np.array([0.0, 0.0, 10.0]))
    T_wc = T_world_fcu.compose(T_FCU_CAMERA)
    M = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp")
    right_branch, inside = [], []
    for k in range(80):
        t = 0.05 * k
        R_wb = rotmat_from_rpy(math.radians(25) * math.sin(1.3 * t), math.radians(15) * math.sin(0.9 * t + 1), 0.3 * t)
        T_wb = RigidTransform(R_wb, np.array([0.8 * math.sin(0.5 * t), 0.4, 4.0]))
        ev, dets = render(T_wc.inverse().compose(T_wb), rng, hub_sigma_px=0.3)
        r = M.measure(t, ev, dets, T_world_fcu)
        assert r["bz_valid"][0]
        bz = _vec(r[0], ["bz_x", "bz_y", "bz_z"])
        main = next(f for f in M.last.fits if f.prop_id == M.last.main_prop_id)
        truth_c = T_wc.R.T @ R_wb[:, 2]
        nearer = min((s.normal for s in main.circles), key=lambda n: geo.angle_between(n, truth_c))
        right_branch.append(geo.angle_between(M.last.bz_camera, nearer) < 1e-9)
        inside.append(np.all(np.abs(bz - R_wb[:, 2]) <= 3 * np.sqrt(np.diag(cov_from_upper(r, "cov_bz_")[0]))))
    assert np.mean(right_branch) >= 0.95
    assert np.mean(inside) >= 0.95


# --------------------------------------------------------------------------- bad input


def _scene(seed=4):
    rng = np.random.default_rng(seed)
    T_world_fcu, T_wb, T_cb = random_scene(rng, 20)
    ev, dets = render(T_cb, rng)
    return rng, T_world_fcu, T_cb, ev, dets


def _reason(rec):
    return MEASUREMENT_REASONS[int(rec["reason"][0])]


def test_no_detection():
    _, T_world_fcu, _, ev, dets = _scene()
    M = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA)
    for d in (dets[:0], np.zeros(0, DETECTION_DTYPE), dets.copy()):
        d["valid"] = False
        r = M.measure(0.0, ev, d, T_world_fcu)
        assert not r["pos_valid"][0] and not r["bz_valid"][0] and _reason(r) == "no detection"


def test_two_propellers_without_outlines_are_too_few_for_the_span_but_give_bz():
    """Two hubs whose disks give no outline: no position (the span needs three); with one of
    the two outlines, b_z and a position from its circle."""
    _, T_world_fcu, _, ev, dets = _scene()
    M = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA)
    r = M.measure(0.0, ev[:0], dets[:2], T_world_fcu)
    assert not r["pos_valid"][0] and _reason(r) == "too few propellers for the span"
    d = dets[:2].copy()
    d["u_px"][1] += 300.0  # the second detection far from its disk: no outline there
    r = M.measure(0.0, ev, d, T_world_fcu)
    assert r["bz_valid"][0] and r["pos_valid"][0] and M.last.position_method_used == "circles"


# Which motors of VEHICLE the subsets are: 1 and 2 on a diagonal, 1 and 3 adjacent.
_SUBSETS = {"one": [0], "diagonal": [0, 1], "adjacent": [0, 2]}


def test_one_or_two_propellers_noise_free_position():
    """Noise-free disks, fresh Measurer: the position from the propellers' circles (G1–G3) sits
    at the hub(s) minus the unknown in-plane motor offset. One propeller: the error in the disk
    plane is the ring radius |x_i| = D/2 = 0.25 m (the yaw is unknown); a diagonal pair: the
    midpoint, at the outlines' accuracy (≤ 1.5 % of the depth, the envelope fit's pixel
    quantisation at 10 m); adjacent: the side's midpoint, D/(2√2) from the centre."""
    rng = np.random.default_rng(11)
    ring = {"one": 0.25, "diagonal": 0.0, "adjacent": 0.25 / math.sqrt(2)}
    for _ in range(15):
        T_world_fcu, T_wb, T_cb = random_scene(rng, 25)
        ev, dets = render(T_cb, rng)
        Z = T_cb.t[2]
        for name, idx in _SUBSETS.items():
            M = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA)
            r = M.measure(0.0, ev, dets[idx], T_world_fcu)
            assert r["pos_valid"][0] and _reason(r) == "ok", name
            e = _vec(r[0], ["px", "py", "pz"]) - T_wb.t
            bz = T_wb.R[:, 2]
            in_plane = np.linalg.norm(e - (e @ bz) * bz)
            if name == "one" and M.last.bz_p_ambiguous > 1e-3:
                # one disk alone may leave its circle's reversal ambiguity open (the tilt
                # prior only): the other branch's hub then counts in the covariance
                assert np.all(np.abs(e) <= 3 * np.sqrt(np.diag(cov_from_upper(r, "cov_p_")[0]))), name
                continue
            assert abs(in_plane - ring[name]) < 0.015 * Z, (name, in_plane, Z)
            assert abs(e @ bz) < 0.015 * Z, (name, e @ bz, Z)


def test_one_or_two_propellers_covariance_covers_the_errors():
    """Hub noise 0.5 px, background noise, tilt up to 25°, no history: with one propeller, a
    diagonal or an adjacent pair, every axis of the position inside 3σ in ≥ 99% of 100 trials."""
    rng = np.random.default_rng(12)
    inside = {name: [] for name in _SUBSETS}
    M = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA)
    for _ in range(100):
        T_world_fcu, T_wb, T_cb = random_scene(rng, 25)
        ev, dets = render(T_cb, rng, noise_events=3000, hub_sigma_px=0.5)
        for name, idx in _SUBSETS.items():
            M.reset()
            r = M.measure(0.0, ev, dets[idx], T_world_fcu)
            assert r["pos_valid"][0], name
            e = _vec(r[0], ["px", "py", "pz"]) - T_wb.t
            inside[name].append(np.abs(e) <= 3 * np.sqrt(np.diag(cov_from_upper(r, "cov_p_")[0])))
    for name in _SUBSETS:
        assert np.all(np.mean(inside[name], axis=0) >= 0.99), (name, np.mean(inside[name], axis=0))


def test_one_propeller_at_a_depth_far_from_the_last_is_rejected():
    """A detection covering merged propellers fits an outline too large, so a depth far from
    the last one measured: the row stays 'too few propellers'."""
    _, T_world_fcu, _, ev, dets = _scene()
    M = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA)
    r = M.measure(0.0, ev, dets, T_world_fcu)
    assert r["pos_valid"][0]
    z_true = M.last.position_camera[2]
    r = M.measure(0.01, ev, dets[:1], T_world_fcu)
    assert r["pos_valid"][0] and M.last.position_method_used == "circles"
    M._depth_ref = (2.5 * z_true, 0.01)
    r = M.measure(0.02, ev, dets[:1], T_world_fcu)
    assert not r["pos_valid"][0] and _reason(r) == "too few propellers for the span"


@pytest.mark.parametrize("kind", ["four_events", "line", "empty"])
def test_degenerate_ellipse(kind):
    _, T_world_fcu, _, ev, dets = _scene()
    d = dets[:1].copy()
    d["bbox_x0"], d["bbox_y0"], d["bbox_x1"], d["bbox_y1"] = 600, 300, 660, 360
    if kind == "four_events":
        xy = np.array([[610, 310], [640, 320], [620, 350], [650, 340]])
    elif kind == "line":
        xy = np.column_stack([np.arange(600, 660), np.full(60, 330)])
    else:
        xy = np.zeros((0, 2), int)
    e = np.zeros(len(xy), EVENT_DTYPE)
    e["x"], e["y"] = xy[:, 0], xy[:, 1]
    r = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA).measure(0.0, e, d, T_world_fcu)
    assert not r["bz_valid"][0] and not r["pos_valid"][0]
    assert _reason(r) in ("degenerate ellipse", "too few propellers for the span")
    r = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA).measure(0.0, e, np.concatenate([d] * 3), T_world_fcu)
    assert not r["bz_valid"][0]


def test_propeller_at_the_image_border():
    rng = np.random.default_rng(5)
    T_world_fcu = RigidTransform(np.eye(3), np.array([0.0, 0.0, 10.0]))
    T_wc = T_world_fcu.compose(T_FCU_CAMERA)
    # the target's centre near the image's left edge: two propellers are cut by the border
    p_cam = np.array([-(CAMERA.cx - 5) / CAMERA.fx * 3.0, 0.0, 3.0])
    T_cb = RigidTransform(np.diag([1.0, -1.0, -1.0]) @ rotmat_from_rpy(0, 0, 0.3), p_cam)
    ev, dets = render(T_cb, rng)
    M = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA)
    cut = [f for f in (M.measure(0.0, ev, dets, T_world_fcu), M.last)[1].fits if f.reason == 4]
    assert cut, "expected a propeller flagged at the border"
    r = M.measure(0.0, ev, dets, T_world_fcu)
    assert r["bz_valid"][0]  # the fully visible propellers still give b_z
    only_cut = dets[[next(i for i, d in enumerate(dets) if d["prop_id"] == cut[0].prop_id)]]
    r = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA).measure(0.0, ev, only_cut, T_world_fcu)
    assert not r["bz_valid"][0] and _reason(r) in ("propeller at the image border", "too few propellers for the span")
    M.reset()
    M.measure(0.0, ev, only_cut, T_world_fcu)
    assert M.last.fits[0].reason == 4


def _near_left_edge(seed, u_centre_px):
    """A level target 3 m below whose centre images ``u_centre_px`` from the left edge, with
    each detection at its blob's centroid (as the detector gives it: a cut disk's centroid
    lies inside the image, away from its hub)."""
    rng = np.random.default_rng(seed)
    T_world_fcu = RigidTransform(np.eye(3), np.array([0.0, 0.0, 10.0]))
    p_cam = np.array([(u_centre_px - CAMERA.cx) / CAMERA.fx * 3.0, rng.uniform(-0.3, 0.3), 3.0])
    T_cb = RigidTransform(np.diag([1.0, -1.0, -1.0]) @ rotmat_from_rpy(0.1 * rng.normal(), 0.1 * rng.normal(),
                                                                      rng.uniform(-0.1, 0.1)), p_cam)
    ev, dets = render(T_cb, rng)
    hubs_true = _project(T_cb.apply(np.array([m.position_m for m in VEHICLE.motors])))
    xy = np.column_stack([ev["x"], ev["y"]]).astype(float)
    own = np.argmin(np.linalg.norm(xy[:, None] - hubs_true[None], axis=2), axis=1)
    for k in range(len(dets)):
        dets[k]["u_px"], dets[k]["v_px"] = xy[own == k].mean(axis=0)
    return T_world_fcu, ev, dets, hubs_true


def test_a_disk_cut_by_the_image_edge_gets_its_hub_from_its_visible_rim():
    """Hubs ~35 px inside the left edge, disks of ~44 px radius: the edge cuts some. Each cut
    disk's hub comes from its rim with a neighbour's shape, within 1.5 px (pixel-quantised rim,
    the shape off by the disks' depth differences) and 3σ of the truth, and nearer than the
    blob centroid that stood in for it before (1.7–3.9 px off on these scenes)."""
    n_cut = 0
    for seed in (0, 3, 4, 5, 6):
        T_world_fcu, ev, dets, hubs_true = _near_left_edge(seed, 80.0)
        M = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp")
        r = M.measure(0.0, ev, dets, T_world_fcu)
        assert r["pos_valid"][0], (seed, _reason(r))
        hubs, sigma = M._hub_centres(dets, M.last.fits)
        for k, f in enumerate(M.last.fits):
            if f.cut_outline is None:
                continue
            n_cut += 1
            err = np.linalg.norm(hubs[k] - hubs_true[k])
            assert err < 1.5 and err < 3 * sigma[k], (seed, k, err, sigma[k])
            assert err < np.linalg.norm(np.array([dets[k]["u_px"], dets[k]["v_px"]]) - hubs_true[k]), (seed, k)
    assert n_cut >= 5


def test_a_hub_beyond_the_image_edge_keeps_its_centroid_with_a_radius_of_doubt():
    """Hubs beyond the left edge (target centre 40 px from it): too little of those disks is
    seen to place them, so their blob centroids stand in, with 1σ the disk's expected radius
    (a sliver's centroid lies within a radius of the hub), which covers their error."""
    for seed in range(3):
        T_world_fcu, ev, dets, hubs_true = _near_left_edge(seed, 40.0)
        M = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp")
        M.measure(0.0, ev, dets, T_world_fcu)
        hubs, sigma = M._hub_centres(dets, M.last.fits)
        beyond = hubs_true[:, 0] < 0
        assert beyond.any()
        for k in np.flatnonzero(beyond):
            f = M.last.fits[k]
            assert f.cut_outline is None and f.centroid_sigma_px > M.detection_sigma_px, (seed, k)
            assert np.linalg.norm(hubs[k] - hubs_true[k]) < 2 * sigma[k], (seed, k)


def test_missing_observer_pose():
    _, _, _, ev, dets = _scene()
    r = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA).measure(0.0, ev, dets, None)
    assert not r["pos_valid"][0] and not r["bz_valid"][0]
    assert _reason(r) == "no observer pose at this time"


@pytest.mark.parametrize("bad", ["nan_centre", "wrong_dtype", "none_events", "huge_bbox"])
def test_garbage_never_raises(bad):
    _, T_world_fcu, _, ev, dets = _scene()
    d = dets.copy()
    e = ev
    if bad == "nan_centre":
        d["u_px"] = np.nan
    elif bad == "wrong_dtype":
        d = np.zeros(3)
    elif bad == "none_events":
        e = None
    else:
        d["bbox_x0"], d["bbox_y0"], d["bbox_x1"], d["bbox_y1"] = -30000, -30000, 30000, 30000
    for method in ("span", "pnp"):
        r = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method=method).measure(0.0, e, d, T_world_fcu)
        assert r.shape == (1,) and int(r["reason"][0]) in MEASUREMENT_REASONS
        for flag, names in (("pos_valid", ["px", "py", "pz"]), ("bz_valid", ["bz_x", "bz_y", "bz_z"])):
            if r[flag][0]:
                assert np.all(np.isfinite(_vec(r[0], names)))


def test_constructor_rejects_unknown_methods():
    with pytest.raises(ValueError):
        Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="stereo")


# --------------------------------------------------------------------------- yaw


def render_spinning(T_cam_body, rng, rpm=5000.0, blade_width_rad=0.4, events_per_prop=6000):
    """A 10 ms chunk of the four 2-blade rotors turning by their motors' spin (ccw about body
    z for "ccw"): events on the blade edges at the angles they reach at each event's time (ON
    at the leading edge, OFF at the trailing one), projected with the lens; detections as
    :func:`render`; and the RPM rows the frontend would give."""
    R = VEHICLE.propeller_radius_m
    omega = rpm * 2 * math.pi / 60
    parts, dets = [], np.zeros(4, DETECTION_DTYPE)
    for k, m in enumerate(VEHICLE.motors):
        n = events_per_prop
        t = rng.integers(0, 10_000, n)
        trailing = rng.random(n) < 0.5
        th = rng.uniform(0, 2 * math.pi) + m.spin_sign * omega * t * 1e-6 + math.pi * rng.integers(0, 2, n) \
            - m.spin_sign * trailing * blade_width_rad
        r = R * np.sqrt(rng.uniform(0.05, 1.0, n))
        P_b = np.array(m.position_m) + np.column_stack([r * np.cos(th), r * np.sin(th), np.zeros(n)])
        xy = np.round(_project(T_cam_body.apply(P_b))).astype(int)
        ev = np.zeros(n, EVENT_DTYPE)
        ev["t"], ev["x"], ev["y"], ev["p"] = t, xy[:, 0], xy[:, 1], (~trailing).astype(np.uint8)
        parts.append(ev)
        d = dets[k]
        d["prop_id"] = k + 1
        d["u_px"], d["v_px"] = _project(T_cam_body.apply(np.array(m.position_m))[None])[0]
        d["n_events"] = n
        d["bbox_x0"], d["bbox_y0"] = xy.min(axis=0)
        d["bbox_x1"], d["bbox_y1"] = xy.max(axis=0)
        d["valid"] = True
    ev = np.concatenate(parts)
    ev = ev[np.argsort(ev["t"], kind="stable")]
    rpm_rows = np.zeros(4, RPM_DTYPE)
    rpm_rows["prop_id"] = np.arange(1, 5)
    rpm_rows["rpm"] = rpm * rng.uniform(0.98, 1.02, 4)
    rpm_rows["valid"] = True
    return ev, dets, rpm_rows


def _yaw_error_deg(rec, T_wb):
    truth = math.atan2(T_wb.R[1, 0], T_wb.R[0, 0])
    return abs(math.degrees(math.remainder(math.radians(float(rec["yaw_deg"][0])) - truth, 2 * math.pi)))


def _scene_with_heading_offset(rng, offset_deg):
    """A random scene whose target heading is ``offset_deg`` from the observer's."""
    T_world_fcu, T_wb, _ = random_scene(rng, 30)
    heading = math.atan2(T_world_fcu.R[1, 0], T_world_fcu.R[0, 0])
    yaw_now = math.atan2(T_wb.R[1, 0], T_wb.R[0, 0])
    Rz = rotmat_from_rpy(0, 0, heading + math.radians(offset_deg) - yaw_now)
    T_wb = RigidTransform(Rz @ T_wb.R, T_wb.t)
    T_cb = T_world_fcu.compose(T_FCU_CAMERA).inverse().compose(T_wb)
    return T_world_fcu, T_wb, T_cb


def test_yaw_from_spin_senses_resolves_the_square_layout():
    """Targets turned up to ±85° from the observer's heading: the PnP yaw is right within 1°
    on the first chunk with the spin senses (the diagonal pairs spin opposite ways), while
    the heading prior alone (no RPM, so no spin) picks the relabelling nearest the observer's
    heading, 90° wrong beyond ±45°; the prior settles only the 180° turn no view from above
    can tell."""
    rng = np.random.default_rng(7)
    for offset in (-85, -60, -20, 0, 30, 55, 85):
        T_world_fcu, T_wb, T_cb = _scene_with_heading_offset(rng, offset)
        ev, dets, rpm = render_spinning(T_cb, rng)
        r = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp").measure(0.0, ev, dets, T_world_fcu, rpm)
        assert r["yaw_valid"][0] and _yaw_error_deg(r, T_wb) < 1.0, offset
        assert 0 < r["yaw_sigma_deg"][0] < 2.0
        r0 = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp").measure(0.0, ev, dets, T_world_fcu)
        if abs(offset) < 45:
            assert _yaw_error_deg(r0, T_wb) < 1.0, offset
        else:  # the layout turned by 90° (about 90° of heading: the target is tilted)
            assert _yaw_error_deg(r0, T_wb) > 60.0, offset


def test_yaw_follows_the_spins_the_vehicle_declares():
    """The same events with the declared spins swapped: the yaw comes out about 90° off, so it is the
    spin senses that choose it (not the prior)."""
    rng = np.random.default_rng(8)
    swapped = VehicleConfig(*[getattr(VEHICLE, f) for f in ("mass_kg", "thrust_coefficient", "torque_coefficient",
                                                           "k_roll", "k_pitch", "hub_diagonal_m", "propeller_radius_m",
                                                           "blades")],
                            tuple(Motor(m.id, m.position_m, "cw" if m.spin == "ccw" else "ccw") for m in VEHICLE.motors))
    T_world_fcu, T_wb, T_cb = _scene_with_heading_offset(rng, 10)
    ev, dets, rpm = render_spinning(T_cb, rng)
    r = Measurer(CAMERA, swapped, T_FCU_CAMERA, position_method="pnp").measure(0.0, ev, dets, T_world_fcu, rpm)
    assert _yaw_error_deg(r, T_wb) > 60.0
    r = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp").measure(0.0, ev, dets, T_world_fcu, rpm)
    assert _yaw_error_deg(r, T_wb) < 1.0


def test_yaw_is_tracked_through_a_full_turn():
    """A target turning 360° at 120°/s under a still observer: every chunk's yaw within 1°
    (tracking carries the relabelling across the layout's 90° symmetry, and past the 180° the
    prior alone would get wrong)."""
    rng = np.random.default_rng(9)
    T_world_fcu = RigidTransform(np.eye(3), np.array([0.0, 0.0, 10.0]))
    T_wc = T_world_fcu.compose(T_FCU_CAMERA)
    M = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="span")
    for k in range(0, 300, 10):  # every 10th chunk of 3 s, so 12° apart
        t = 0.01 * k
        T_wb = RigidTransform(rotmat_from_rpy(0.1, -0.05, math.radians(120.0 * t)), np.array([0.3, -0.2, 5.0]))
        ev, dets, rpm = render_spinning(T_wc.inverse().compose(T_wb), rng, events_per_prop=3000)
        rpm["t_s"] = t
        r = M.measure(t, ev, dets, T_world_fcu, rpm)
        assert r["yaw_valid"][0] and _yaw_error_deg(r, T_wb) < 1.0, t


def test_both_position_methods_are_written_side_by_side():
    """Whichever method fills px, py, pz, the row carries both; each equals what the Measurer
    selecting that method writes (without the far-range blend of the PnP towards the span)."""
    rng = np.random.default_rng(10)
    T_world_fcu, T_wb, T_cb = random_scene(rng, 20)
    ev, dets = render(T_cb, rng)
    rows = {m: Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method=m, span_blend_weight=0.0).measure(
        0.0, ev, dets, T_world_fcu)[0] for m in ("span", "pnp")}
    for m, r in rows.items():
        for other in ("span", "pnp"):
            side = _vec(r, [f"px_{other}", f"py_{other}", f"pz_{other}"])
            assert np.allclose(side, _vec(rows[other], ["px", "py", "pz"]), atol=1e-9), (m, other)


def test_a_hub_on_an_arm_makes_the_position_invalid_not_metres_off():
    """One of the four detections sits on the arm between two other hubs (a re-detection
    window that slid off its disk): PnP on that quadrilateral is metres off, and its depth
    leaves the range a rigid layout's span allows (cos θ to 1 times the span depth, with
    noise), so the row's position is invalid (reason 8) instead; with the check off
    (ratio range unbounded) the same row is accepted with a position error of metres."""
    for seed in (0, 1, 2, 3, 5):
        rng, T_world_fcu, T_cb, ev, dets = _scene(seed)
        d = dets.copy()
        mid = 0.5 * (np.array([d["u_px"][1], d["v_px"][1]]) + np.array([d["u_px"][2], d["v_px"][2]]))
        d["u_px"][3], d["v_px"][3] = mid
        d["bbox_x0"][3], d["bbox_y0"][3], d["bbox_x1"][3], d["bbox_y1"][3] = mid[0] - 4, mid[1] - 4, mid[0] + 4, mid[1] + 4
        r = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp").measure(0.0, ev, d, T_world_fcu)
        M_off = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp", pnp_span_depth_ratio=(0.0, np.inf))
        r_off = M_off.measure(0.0, ev, d, T_world_fcu)
        truth = T_world_fcu.compose(T_FCU_CAMERA).apply(T_cb.t)
        err_off = np.linalg.norm(_vec(r_off, ("px", "py", "pz")) - truth)
        assert r_off["pos_valid"][0] and err_off > 1.0
        assert not r["pos_valid"][0] and int(r["reason"][0]) == 8


def _arm_events(T_cam_body, rng, n_per_arm=600, half_width_m=0.013):
    """Events of the arms just beyond each rim (from 1.0 to 1.12 propeller radii from the hub
    towards the vehicle's centre, within the outline fit's Sampson tolerance), as a moving
    target's arm edges make them."""
    R = VEHICLE.propeller_radius_m
    xy_all = []
    for m in VEHICLE.motors:
        hub = np.array(m.position_m, float)
        inward = -hub / np.linalg.norm(hub)
        side = np.array([-inward[1], inward[0], 0.0])
        s = rng.uniform(1.0 * R, 1.12 * R, n_per_arm)
        w = rng.uniform(-half_width_m, half_width_m, n_per_arm)
        P_b = hub + s[:, None] * inward + w[:, None] * side
        xy_all.append(np.round(_project(T_cam_body.apply(P_b))).astype(int))
    xy = np.concatenate(xy_all)
    ev = np.zeros(len(xy), EVENT_DTYPE)
    ev["x"], ev["y"] = xy[:, 0], xy[:, 1]
    ev["t"] = np.sort(rng.integers(0, 10_000, len(xy)))
    return ev


def test_arm_events_beyond_the_rims_do_not_shrink_the_hub_layout():
    """A moving target's arms make events just beyond each rim, towards the vehicle's centre.
    Fitted into the outlines they pull every hub inwards, the layout shrinks and the PnP depth
    comes out long; with the body sector left out of the fits (30°, here without the image-speed
    gate) the depth stays within the 0.5 % of the arm-free scene (test_noise_free_world_position),
    and without it (``body_sector_deg=0``) it is long by more than that on every scene (0.8–1.1 %
    here). With the defaults and no image motion known the sector is not used. The hubs are
    exact here, so the PnP range-bias correction for noisy hubs is off."""
    for seed in range(5):
        rng, T_world_fcu, T_cb, ev, dets = _scene(seed)
        ev_arms = np.concatenate([ev, _arm_events(T_cb, rng)])
        ev_arms = ev_arms[np.argsort(ev_arms["t"], kind="stable")]
        depth = {}
        # min speed 0: the sector applies without a track history (one call has no image motion)
        for key, kw in (("sector", dict(body_sector_min_speed_px_s=0.0)), ("off", dict(body_sector_deg=0.0)),
                        ("still", {})):
            r = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp", pnp_bias_window_s=0.0,
                         span_blend_weight=0.0, **kw).measure(0.0, ev_arms, dets, T_world_fcu)
            assert r["pos_valid"][0], (seed, key, _reason(r))
            depth[key] = float(r["depth_m"][0]) / T_cb.t[2] - 1.0
        assert abs(depth["sector"]) < 0.005, (seed, depth)
        assert depth["off"] > 0.005, (seed, depth)
        # no image motion known: the sector is not used (a still target's arms make no events)
        assert depth["still"] == depth["off"], (seed, depth)


def test_vehicle_centre_directions_point_at_the_centre_with_three_or_four_hubs():
    """Four hubs: towards their mean; three of a rectangle: towards the midpoint of the diagonal
    pair; fewer: unknown."""
    from frontend.measure import in_body_sector, vehicle_centre_directions

    square = np.array([[10.0, 10.0], [30.0, 10.0], [30.0, 30.0], [10.0, 30.0]])
    for hubs in (square, square[[0, 1, 2]], square[[1, 2, 3]]):
        d = vehicle_centre_directions(hubs)
        expected = np.array([20.0, 20.0]) - hubs
        np.testing.assert_allclose(d, expected / np.linalg.norm(expected, axis=1)[:, None], atol=1e-12)
    assert np.isnan(vehicle_centre_directions(square[:2])).all()
    pix = np.array([[15.0, 15.0], [12.0, 12.0], [15.0, 10.0], [5.0, 5.0]])  # seen from hub (10, 10)
    mask = in_body_sector(pix, square[0], np.array([1.0, 1.0]) / math.sqrt(2), 3.0, math.radians(30))
    assert mask.tolist() == [True, False, False, False]


def test_span_blend_moves_only_the_range_and_the_span_is_long_when_tilted():
    """span_blended_position keeps the PnP direction and moves w of the way to the span's range.
    The span of a square layout tilted by θ, from exact hubs at 7 m, comes out long by about
    (1 − cos θ) / 2 whatever the tilt's azimuth (within a fifth of it up to 30°: the two
    diagonals foreshorten by cos θ and 1 at azimuth 0, both by √((1 + cos² θ)/2) at 45°), which
    is why the blend fades with the tilt."""
    from frontend.measure import span_blended_position
    P, S = np.array([0.5, -0.2, 7.0]), np.array([0.52, -0.21, 7.3])
    u = P / np.linalg.norm(P)
    for w in (0.0, 0.3, 1.0):
        Q = span_blended_position(P, S, w)
        assert np.allclose(np.cross(Q, u), 0.0, atol=1e-12)
        assert np.linalg.norm(Q) == pytest.approx(np.linalg.norm(P) + w * (S @ u - np.linalg.norm(P)))
    D = VEHICLE.hub_diagonal_m
    hubs_b = np.array([m.position_m for m in VEHICLE.motors])
    for tilt_deg in (10.0, 20.0, 30.0):
        for az_deg in (0.0, 30.0, 45.0):
            az, th = math.radians(az_deg), math.radians(tilt_deg)
            R_tilt, _ = cv2.Rodrigues(np.array([math.cos(az), math.sin(az), 0.0]) * th)
            hubs_c = (R_tilt @ hubs_b.T).T + np.array([0.0, 0.0, 7.0])
            uv = (CAMERA.K @ (hubs_c / hubs_c[:, 2:3]).T).T[:, :2]
            long_by = geo.span_position_camera(CAMERA, uv, D)[2] / 7.0 - 1
            assert long_by == pytest.approx((1 - math.cos(th)) / 2, rel=0.2), (tilt_deg, az_deg)


def test_far_pnp_position_is_blended_towards_the_span_near_one_is_not():
    """Beyond the blend's depths the written position moves along the PnP ray (px_pnp keeps the
    PnP's own) by the configured share of the span's (foreshortening-corrected) range; at 4 m
    nothing moves; weight 0 is the PnP alone."""
    rng = np.random.default_rng(3)
    T_world_fcu = RigidTransform(np.eye(3) @ rotmat_from_rpy(0, 0, 0.3), np.array([0.0, 0.0, 12.0]))
    T_wc = T_world_fcu.compose(T_FCU_CAMERA)
    for Z, moved in ((4.0, False), (7.5, True)):
        T_cb = RigidTransform(np.diag([1.0, -1.0, -1.0]) @ rotmat_from_rpy(0.05, -0.04, 0.4), np.array([0.3, -0.2, Z]))
        ev, dets = render(T_cb, rng)
        on = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp").measure(0.0, ev, dets, T_world_fcu)[0]
        off = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp", span_blend_weight=0.0).measure(
            0.0, ev, dets, T_world_fcu)[0]
        assert on["pos_valid"] and off["pos_valid"]
        p_on, p_off = _vec(on, ("px", "py", "pz")), _vec(off, ("px", "py", "pz"))
        assert np.allclose(_vec(on, ("px_pnp", "py_pnp", "pz_pnp")), p_off, atol=1e-12)
        if not moved:
            assert np.allclose(p_on, p_off, atol=1e-12)
            continue
        cam = T_wc.t
        d_on, d_off = p_on - cam, p_off - cam
        assert np.linalg.norm(np.cross(d_on, d_off)) < 1e-9 * np.linalg.norm(d_off) ** 2  # same ray
        span_w = _vec(on, ("px_span", "py_span", "pz_span")) - cam
        u = d_off / np.linalg.norm(d_off)
        step = np.linalg.norm(d_on) - np.linalg.norm(d_off)
        assert abs(step) > 1e-4  # the blend did move it
        # 0.8 of the way to the span's range, the span shortened by (1 + cos θ)/2 ≤ 1
        assert abs(step) <= 0.8 * abs(span_w @ u - np.linalg.norm(d_off)) + 0.8 * 0.01 * Z
        truth = T_wc.apply(T_cb.t)
        assert np.linalg.norm(p_on - truth) < 0.01 * Z  # still within 1 % of the range
    # tilted by 35° to the line of sight, beyond span_blend_max_tilt_deg: the PnP alone
    T_cb = RigidTransform(np.diag([1.0, -1.0, -1.0]) @ rotmat_from_rpy(0.61, 0.0, 0.4), np.array([0.3, -0.2, 7.5]))
    ev, dets = render(T_cb, rng)
    on = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp").measure(0.0, ev, dets, T_world_fcu)[0]
    assert on["pos_valid"]
    assert np.allclose(_vec(on, ("px", "py", "pz")), _vec(on, ("px_pnp", "py_pnp", "pz_pnp")), atol=1e-12)


def test_range_disagreement_widens_the_written_covariance_along_the_ray_by_its_written_ranges():
    """A PnP row with one hub 6 px off (its span range and PnP range disagree): the covariance
    written with κ = 0.25 is the one written with κ = 0 plus κ d² û ûᵀ, d and û from the row's
    own columns (px_pnp − px_span along the written ray), so an evaluation can back it out;
    the position and every other column are the same."""
    rng = np.random.default_rng(5)
    T_world_fcu = RigidTransform(rotmat_from_rpy(0, 0, 0.3), np.array([0.0, 0.0, 12.0]))
    T_cb = RigidTransform(np.diag([1.0, -1.0, -1.0]) @ rotmat_from_rpy(0.05, -0.04, 0.4), np.array([0.3, -0.2, 4.0]))
    ev, dets = render(T_cb, rng)
    dets["u_px"][0] += 6.0
    rows = {k: Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp", hub_source="detection",
                        range_disagreement_var_scale=k).measure(0.0, ev, dets, T_world_fcu)[0] for k in (0.0, 0.25)}
    on, off = rows[0.25], rows[0.0]
    assert on["pos_valid"] and off["pos_valid"]
    u = _vec(on, ("ray_x", "ray_y", "ray_z"))
    d = float((_vec(on, ("px_pnp", "py_pnp", "pz_pnp")) - _vec(on, ("px_span", "py_span", "pz_span"))) @ u)
    assert abs(d) > 2e-3  # the moved hub does make them disagree
    np.testing.assert_allclose(cov_from_upper(on, "cov_p_"), cov_from_upper(off, "cov_p_") + 0.25 * d * d * np.outer(u, u),
                               rtol=1e-9, atol=1e-15)
    for name in MEASUREMENT_DTYPE.names:
        if not name.startswith("cov_p_"):
            np.testing.assert_equal(on[name], off[name], err_msg=name)
    with pytest.raises(ValueError, match="range_disagreement_var_scale"):
        Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, range_disagreement_var_scale=-1.0)


def test_pnp_tilt_sin2_denoised_removes_the_noise_share_face_on_and_little_of_a_real_tilt():
    """sin²θ̂ − α ρ̂ (ρ̂ = rms √(2/ln 2) / r, clipped at 0). On IPPE solves of the hub layout at
    7.5 m with Gaussian hub noise (400 each, refined as the Measurer refines them): face-on with
    1 px the raw sin² exceeds the truth by more than 1.5 ρ (the spurious tilt; ~2.3 ρ) and α =
    1.2 removes at least 40 % of that; a real 25° tilt with 0.3 px loses at most 1.5 ρ of its
    sin² (α ρ̂ ≈ 1.2 ρ; the standard errors of the means are under 0.15 ρ)."""
    from frontend.measure import pnp_tilt_sin2_denoised

    rho = 0.5 * math.sqrt(2.0 / math.log(2.0)) / 20.0
    assert pnp_tilt_sin2_denoised(0.1, 0.5, 20.0, 1.2) == pytest.approx(0.1 - 1.2 * rho, rel=1e-12)
    assert pnp_tilt_sin2_denoised(0.01, 0.5, 20.0, 1.2) == 0.0
    assert pnp_tilt_sin2_denoised(0.1, 0.5, 20.0, 0.0) == 0.1
    rng = np.random.default_rng(2)
    body = np.array([m.position_m for m in VEHICLE.motors])
    for tilt_deg, sigma in ((0.0, 1.0), (25.0, 0.3)):
        raw, den, rhos = [], [], []
        for _ in range(400):
            az = rng.uniform(0.0, 2 * np.pi)
            R = np.diag([1.0, -1.0, -1.0]) @ cv2.Rodrigues(np.array([math.cos(az), math.sin(az), 0.0]) * math.radians(tilt_deg))[0]
            uv = cv2.projectPoints(body, cv2.Rodrigues(R)[0], np.array([0.2, -0.1, 7.5]), CAMERA.K, CAMERA.dist_coeffs)[0]
            uv = uv.reshape(-1, 2) + rng.normal(0.0, sigma, (4, 2))
            sol = max(geo.solve_planar_pnp(CAMERA, uv, body), key=lambda s: float(s.bz_camera @ R[:, 2]))
            sol = geo.refine_pnp_weighted(CAMERA, sol, uv, body, np.full(4, sigma))
            r_px = float(np.mean(np.linalg.norm(uv - uv.mean(axis=0), axis=1)))
            s2 = 1.0 - (float(sol.R[:, 2] @ sol.t) / float(np.linalg.norm(sol.t))) ** 2
            raw.append(s2)
            den.append(pnp_tilt_sin2_denoised(s2, sol.rms_px, r_px, 1.2))
            rhos.append(sigma / r_px)
        truth, rho = math.sin(math.radians(tilt_deg)) ** 2, float(np.mean(rhos))
        if tilt_deg == 0.0:
            assert np.mean(raw) - truth > 1.5 * rho
            assert np.mean(den) - truth < 0.6 * (np.mean(raw) - truth)
        else:
            assert abs(np.mean(raw) - truth) < 0.5 * rho
            assert truth - np.mean(den) < 1.5 * rho


def test_far_face_on_noisy_layout_blends_at_least_as_much_as_without_the_tilt_noise_share():
    """Chunk by chunk on a level target at 7.5 m whose hubs carry 1.5 px of noise: the written
    range with the tilt's noise share removed (default) lies between the PnP's and the span's,
    at least as far towards the span as with α = 0 (session 13's rule), and further on most chunks."""
    rng = np.random.default_rng(9)
    T_world_fcu = RigidTransform(rotmat_from_rpy(0, 0, 0.3), np.array([0.0, 0.0, 12.0]))
    T_wc = T_world_fcu.compose(T_FCU_CAMERA)
    T_cb = RigidTransform(np.diag([1.0, -1.0, -1.0]) @ rotmat_from_rpy(0.0, 0.0, 0.4), np.array([0.3, -0.2, 7.5]))
    ev, dets0 = render(T_cb, rng)
    further = 0
    for _ in range(20):
        dets = dets0.copy()
        dets["u_px"] += rng.normal(0.0, 1.5, len(dets))
        dets["v_px"] += rng.normal(0.0, 1.5, len(dets))
        steps = {}
        for alpha in (0.0, 1.2):
            r = Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, position_method="pnp", hub_source="detection",
                         span_blend_tilt_noise=alpha).measure(0.0, ev, dets, T_world_fcu)[0]
            assert r["pos_valid"]
            cam = T_wc.t
            d_pnp = _vec(r, ("px_pnp", "py_pnp", "pz_pnp")) - cam
            u = d_pnp / np.linalg.norm(d_pnp)
            gap = float((_vec(r, ("px_span", "py_span", "pz_span")) - cam) @ u) - np.linalg.norm(d_pnp)
            steps[alpha] = (float((_vec(r, ("px", "py", "pz")) - cam) @ u) - np.linalg.norm(d_pnp)) / gap
        assert -1e-9 <= steps[0.0] <= steps[1.2] + 1e-9 and steps[1.2] <= 0.8 + 1e-9
        further += steps[1.2] > steps[0.0] + 1e-6
    assert further >= 10
    with pytest.raises(ValueError, match="span_blend_tilt_noise"):
        Measurer(CAMERA, VEHICLE, T_FCU_CAMERA, span_blend_tilt_noise=-0.5)
