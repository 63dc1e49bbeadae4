"""frontend.spin: the sense of a rotor's rotation in the image from the order of its events."""

import math

import cv2
import numpy as np

from frontend.spin import ellipse_whitening, image_rotation_sense, rotation_sense_powers, sense_evidence

RPM = 5000.0
OMEGA = RPM * 2 * math.pi / 60
CENTRE = np.array([[200.0, 150.0]])


def _mirrored(ev, cy):
    """The same rotor seen in a mirror (y → 2 cy − y): the opposite sense."""
    out = ev.copy()
    out["y"] = np.rint(2 * cy - ev["y"].astype(float)).astype(ev["y"].dtype)
    return out


def _evidence(ev, omega=OMEGA, radius=30.0, a=None, b=None, angle=0.0):
    a = radius if a is None else a
    b = radius if b is None else b
    powers, n = rotation_sense_powers(ev, CENTRE, ellipse_whitening([a], [b], [angle]), [omega], 2, [1.3 * a])
    return float(sense_evidence(powers)[0]), int(n[0])


def test_blade_edges_give_their_sense_at_the_cap(synth):
    """A 10 ms chunk of a 2-blade rotor (0.83 turns) and its mirror image: full evidence (the
    4-nat cap) for the right sense, whatever the blade width, with the RPM known to 3%."""
    rng = np.random.default_rng(0)
    for width in (0.2, math.pi / 2, 1.2):
        ev = synth.rotor_events(rng, CENTRE[0], 30.0, RPM, 2, 0, 10_000, blade_width_rad=width)
        e_pos, n = _evidence(ev, omega=1.03 * OMEGA)
        e_neg, _ = _evidence(_mirrored(ev, CENTRE[0, 1]), omega=1.03 * OMEGA)
        assert n > 1000
        assert e_pos == 4.0 and e_neg == -4.0


def test_an_elliptical_disk_is_whitened_first(synth):
    """The rotor seen tilted (the disk squashed to an ellipse 0.6 as wide, major axis at 30°)
    keeps its sense."""
    rng = np.random.default_rng(1)
    ev = synth.rotor_events(rng, (0.0, 0.0), 30.0, RPM, 2, 0, 10_000)
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    x, y = ev["x"].astype(float), 0.6 * ev["y"].astype(float)
    out = ev.copy()
    out["x"] = np.rint(CENTRE[0, 0] + c * x - s * y)
    out["y"] = np.rint(CENTRE[0, 1] + s * x + c * y)
    assert _evidence(out, a=30.0, b=18.0, angle=math.radians(30))[0] == 4.0


def test_incoherent_events_give_little_evidence(synth):
    """The same disk's events fired in random order: the evidence is of order 1 nat, either way,
    far from the 4-nat cap a blade pattern reaches."""
    rng = np.random.default_rng(2)
    got = []
    for _ in range(60):
        ev = synth.rotor_events(rng, CENTRE[0], 30.0, RPM, 2, 0, 10_000)
        ev["t"] = rng.integers(0, 10_000, len(ev))  # the same places, fired in random order
        ev = ev[np.argsort(ev["t"], kind="stable")]
        got.append(_evidence(ev)[0])
    got = np.array(got)
    # For independent uniform phases 0.5 (c₊ − c₋) has mean |·| ≈ 0.6; the disk's uneven
    # coverage (0.83 turns in 10 ms) leaks into both senses and about doubles it (1.1 over
    # 300 draws): still under 40% of the cap.
    assert np.mean(np.abs(got)) < 0.4 * 4.0
    assert np.mean(np.abs(got) >= 4.0) <= 0.05
    assert abs(np.mean(got)) < 0.5


def test_unknown_rpm_or_no_events_give_no_evidence(synth):
    rng = np.random.default_rng(3)
    ev = synth.rotor_events(rng, CENTRE[0], 30.0, RPM, 2, 0, 10_000)
    assert _evidence(ev, omega=float("nan")) == (0.0, 0)
    assert _evidence(ev[:0]) == (0.0, 0)


def test_image_sense_follows_the_body_axis_in_the_camera():
    """(S4) against cv2.projectPoints: a point turning counter-clockwise about body z, seen by
    a camera above (b_z towards the camera) or below, turns in the image with the predicted sense."""
    rng = np.random.default_rng(4)
    K = np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]])
    for _ in range(40):
        tilt = math.radians(rng.uniform(0, 40))
        axis = np.array([math.cos(rng.uniform(0, 6.3)), math.sin(rng.uniform(0, 6.3)), 0.0])
        R_cb, _ = cv2.Rodrigues(axis * tilt)
        if rng.random() < 0.7:  # seen from above: body z points back at the camera
            R_cb = R_cb @ np.diag([1.0, -1.0, -1.0])
        t = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(3, 8)])
        spin = rng.choice([-1.0, 1.0])
        th = spin * np.array([0.0, 0.05])
        pts = np.column_stack([0.12 * np.cos(th), 0.12 * np.sin(th), np.zeros(2)])
        uv, _ = cv2.projectPoints(pts, cv2.Rodrigues(R_cb)[0], t, K, None)
        centre, _ = cv2.projectPoints(np.zeros((1, 3)), cv2.Rodrigues(R_cb)[0], t, K, None)
        d = uv.reshape(-1, 2) - centre.reshape(2)
        dpsi = math.remainder(math.atan2(d[1, 1], d[1, 0]) - math.atan2(d[0, 1], d[0, 0]), 2 * math.pi)
        assert np.sign(dpsi) == image_rotation_sense([spin], R_cb[:, 2])[0]
