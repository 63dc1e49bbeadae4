"""Quadrant IDs 1-4, survival of missed chunks, quadrant-boundary crossings, centre track."""

import numpy as np

from frontend.tracking import PropellerTracker, quadrant_id
from propsense.records import DETECTION_DTYPE


def dets_at(points, r=20.0):
    d = np.zeros(len(points), dtype=DETECTION_DTYPE)
    for k, (u, v) in enumerate(points):
        d[k]["u_px"], d[k]["v_px"] = u, v
        d[k]["semi_major_px"] = d[k]["semi_minor_px"] = r
        d[k]["n_events"] = 1000
        d[k]["bbox_x0"], d[k]["bbox_y0"], d[k]["bbox_x1"], d[k]["bbox_y1"] = u - r, v - r, u + r, v + r
        d[k]["valid"] = True
    return d


def square(centre, half, yaw_rad):
    """Hub positions of an X quadrotor; at yaw 0 they sit on the image diagonals."""
    base = np.array([(1, -1), (-1, -1), (-1, 1), (1, 1)], float) * half  # IDs 1..4 in quadrant order
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.asarray(centre) + base @ np.array([[c, s], [-s, c]])


def ids_by_position(rows):
    return {int(r["prop_id"]): (float(r["u_px"]), float(r["v_px"])) for r in rows}


def test_quadrant_numbering_from_top_right_anticlockwise():
    assert quadrant_id(5, -5) == 1 and quadrant_id(-5, -5) == 2
    assert quadrant_id(-5, 5) == 3 and quadrant_id(5, 5) == 4


def test_ids_follow_quadrants_and_centre_is_tracked():
    tr = PropellerTracker(60.0, 10, 2)
    pts = square((320, 240), 80, 0.0)
    order = [2, 0, 3, 1]  # detections arrive in no particular order
    for k in range(3):
        out = tr.update(dets_at(pts[order]), 0.01 * k)
    got = ids_by_position(out.rows)
    assert sorted(got) == [1, 2, 3, 4]
    for pid, p in zip((1, 2, 3, 4), pts):
        assert np.hypot(*(np.array(got[pid]) - p)) < 1e-3
    np.testing.assert_allclose(out.centre_px, (320, 240), atol=1e-6)
    assert out.rows["valid"].all()


def test_a_three_chunk_miss_is_predicted_not_dropped():
    tr = PropellerTracker(60.0, 10, 2)
    centre = np.array([300.0, 240.0])
    vel = np.array([2.0, 0.0])  # px per chunk
    for k in range(10):
        out = tr.update(dets_at(square(centre + k * vel, 80, 0.0)), 0.01 * k)
    first = ids_by_position(out.rows)
    for k in range(10, 13):  # propeller 3 is missed for three chunks
        pts = square(centre + k * vel, 80, 0.0)
        out = tr.update(dets_at(np.delete(pts, 2, axis=0)), 0.01 * k)
        row = out.rows[out.rows["prop_id"] == 3]
        assert len(row) == 1 and not row["valid"][0]
        # Predicted with the track's velocity: within a pixel of the truth.
        assert np.hypot(row["u_px"][0] - pts[2][0], row["v_px"][0] - pts[2][1]) < 1.5
        assert np.isfinite(out.centre_px).all()
        np.testing.assert_allclose(out.centre_px, centre + k * vel, atol=1.5)
    out = tr.update(dets_at(square(centre + 13 * vel, 80, 0.0)), 0.13)
    assert sorted(ids_by_position(out.rows)) == [1, 2, 3, 4] and out.rows["valid"].all()
    assert set(first) == {1, 2, 3, 4}


def test_ids_survive_a_crossing_of_the_quadrant_boundary():
    tr = PropellerTracker(60.0, 10, 2)
    yaws = np.radians(np.linspace(0.0, 100.0, 60))  # every propeller crosses into the next quadrant
    start = square((320, 240), 90, 0.0)
    for k, yaw in enumerate(yaws):
        pts = square((320, 240), 90, yaw)
        out = tr.update(dets_at(pts[::-1]), 0.01 * k)
    got = ids_by_position(out.rows)
    for pid in (1, 2, 3, 4):
        # Same physical propeller as at the start (rotated), now in another quadrant.
        assert np.hypot(*(np.array(got[pid]) - pts[pid - 1])) < 1e-3
        du, dv = np.array(got[pid]) - (320, 240)
        assert quadrant_id(du, dv) != quadrant_id(*(start[pid - 1] - (320, 240)))
    np.testing.assert_allclose(out.centre_px, (320, 240), atol=1e-3)


def test_spurious_far_blob_takes_no_id():
    tr = PropellerTracker(60.0, 10, 2)
    pts = square((320, 240), 80, 0.0)
    for k in range(5):
        tr.update(dets_at(pts), 0.01 * k)
    for k in range(5, 20):  # prop 4 is lost for good, a blob appears far away
        out = tr.update(dets_at(np.vstack([pts[:3], [[620.0, 20.0]]])), 0.01 * k)
    got = ids_by_position(out.rows)
    assert 4 not in got and sorted(got) == [1, 2, 3]


def test_lean_norfair_tracker_matches_plain_norfair():
    # The frontend's Norfair tracker (vectorised centroid distance, lean hit) must give the
    # tracks, hit counters and Kalman estimates of an unmodified Norfair tracker, through
    # births, misses, deaths and jittered motion.
    from norfair import Detection, Tracker

    from frontend.tracking import lean_norfair_tracker

    kw = dict(distance_threshold=60.0, hit_counter_max=10, initialization_delay=1)
    plain, lean = Tracker(distance_function="euclidean", **kw), lean_norfair_tracker(**kw)
    rng = np.random.default_rng(2)
    base = square((320, 240), 80, 0.0)
    for k in range(120):
        pts = base + k * np.array([1.5, -0.7]) + rng.normal(0, 2.0, base.shape)
        present = [i for i in range(4) if not (30 <= k < 34 and i == 1) and not (k >= 90 and i == 3)]
        if k % 17 == 5:  # a clutter blob far away, born and dropped
            pts = np.vstack([pts, [[40.0, 40.0]]])
            present.append(4)
        rng.shuffle(present)
        out = []
        for tr in (plain, lean):
            active = tr.update([Detection(points=pts[i : i + 1].copy(), data=i) for i in present])
            # exact floats: the lean paths do Norfair's arithmetic in Norfair's order
            out.append(sorted((o.last_detection.data, o.hit_counter, tuple(o.estimate[0].tolist()),
                               tuple(o.estimate_velocity[0].tolist()), tuple(o.point_hit_counter.tolist()))
                              for o in active))
        assert out[0] == out[1], k
    assert len(plain.tracked_objects) == len(lean.tracked_objects)


def test_lean_norfair_tracker_breaks_distance_ties_as_norfair():
    # Detections on an integer grid, some exactly as far from two tracks (and two detections
    # exactly as far from one track): the compiled greedy matching must pick what Norfair's
    # repeated argmin picks, through births and deaths, with the same estimates.
    from norfair import Detection, Tracker

    from frontend.tracking import lean_norfair_tracker

    kw = dict(distance_threshold=60.0, hit_counter_max=6, initialization_delay=1)
    plain, lean = Tracker(distance_function="euclidean", **kw), lean_norfair_tracker(**kw)
    rng = np.random.default_rng(3)
    for k in range(80):
        pts = [(100.0 + 20 * i + (k % 3), 200.0) for i in range(4)]
        pts += [(110.0 + 20 * int(rng.integers(0, 3)), 200.0)]  # midway between two tracks
        if k % 5 == 0:
            pts += [(100.0, 210.0), (100.0, 190.0)]  # equidistant pair around track 0
        keep = [p for p in pts if rng.random() > 0.2]
        out = []
        for tr in (plain, lean):
            active = tr.update([Detection(points=np.array([p]), data=i) for i, p in enumerate(keep)])
            out.append(sorted((o.last_detection.data, o.hit_counter, tuple(o.estimate[0].tolist()),
                               tuple(o.estimate_velocity[0].tolist())) for o in active))
        assert out[0] == out[1], k
    assert len(plain.tracked_objects) == len(lean.tracked_objects)
