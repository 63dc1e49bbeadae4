"""Both detectors find four propeller disks at known centres and report the same record."""

import numpy as np
import pytest

from frontend.detection import ConnectedComponentsDetector, HdbscanDetector, ellipse_from_moments, redetect_in_windows
from frontend.event_frame import accumulate_frame
from propsense.events import EVENT_DTYPE
from propsense.records import DETECTION_DTYPE

CENTRES = np.array([(420.0, 150.0), (220.0, 160.0), (230.0, 330.0), (410.0, 340.0)])
RADIUS = 22.0


def _chunk(synth, seed=5):
    rng = np.random.default_rng(seed)
    parts = [synth.rotor_events(rng, c, RADIUS, 5000 + 300 * i, 2, 0, 10_000) for i, c in enumerate(CENTRES)]
    parts.append(synth.noise_events(rng, 20_000, 640, 480, 0, 10_000))
    return synth.merge(*parts)


def _match(dets):
    d = np.hypot(dets["u_px"][:, None] - CENTRES[None, :, 0], dets["v_px"][:, None] - CENTRES[None, :, 1])
    return d.min(axis=0)


def test_ellipse_of_a_uniform_disk_has_its_radius():
    rng = np.random.default_rng(0)
    r = 30 * np.sqrt(rng.random(200_000))
    a = rng.uniform(0, 2 * np.pi, 200_000)
    x, y = 5 + 2 * r * np.cos(a), 7 + r * np.sin(a)  # a 60 x 30 ellipse along x
    mx, my, A, B, ang = ellipse_from_moments(len(x), x.sum(), y.sum(), (x * x).sum(), (x * y).sum(), (y * y).sum())
    assert (mx, my) == pytest.approx((5, 7), abs=0.2)
    assert (A, B) == pytest.approx((60, 30), rel=0.01)
    assert min(ang, 180 - ang) < 1.0


@pytest.mark.parametrize("shape", ["ellipse", "rect"])
def test_connected_components_finds_four_disks(synth, shape):
    ev = _chunk(synth)
    frame = accumulate_frame(ev, 640, 480, 2)
    assert frame.sum() == len(ev)
    dets = ConnectedComponentsDetector(2, 2, 1, 150.0, 60000.0, kernel_shape=shape).detect(frame, ev, 0.005)
    assert dets.dtype == DETECTION_DTYPE and len(dets) == 4
    assert np.all(_match(dets) < 1.0)
    # Semi-axes of a 22 px disk (the dilation restores the eroded rim to within a cell).
    assert np.all(np.abs(dets["semi_major_px"] - RADIUS) < 2.5)
    assert np.all(np.abs(dets["semi_minor_px"] - RADIUS) < 2.5)
    for d in dets:
        assert d["bbox_x0"] < d["u_px"] < d["bbox_x1"] and d["bbox_y0"] < d["v_px"] < d["bbox_y1"]
        assert d["bbox_x1"] - d["bbox_x0"] == pytest.approx(2 * RADIUS, abs=3)


def test_hdbscan_finds_four_disks(synth):
    ev = _chunk(synth)
    dets = HdbscanDetector(max_points=1500, min_cluster_size=40, min_samples=10).detect(None, ev, 0.005)
    assert dets.dtype == DETECTION_DTYPE and len(dets) == 4
    assert np.all(_match(dets) < 1.5)
    # HDBSCAN attaches a few nearby noise events to a cluster, which inflates its variance.
    assert np.all(np.abs(dets["semi_major_px"] - RADIUS) < 0.2 * RADIUS)
    # Event counts are the subsample's scaled back to the chunk.
    assert dets["n_events"].sum() == pytest.approx(len(ev), rel=0.15)


def test_detectors_return_nothing_on_empty_and_on_noise(synth):
    rng = np.random.default_rng(1)
    empty = np.zeros(0, dtype=EVENT_DTYPE)
    cc = ConnectedComponentsDetector(2)
    assert len(cc.detect(accumulate_frame(empty, 640, 480, 2), empty, 0.0)) == 0
    assert len(HdbscanDetector().detect(None, empty, 0.0)) == 0
    noise = synth.noise_events(rng, 200_000, 640, 480, 0, 10_000)
    assert len(cc.detect(accumulate_frame(noise, 640, 480, 2), noise, 0.0)) == 0


def test_density_map_keeps_a_patchy_disk_whole(synth):
    # Blades fire only where they contrast with the ground behind them: keep a disk's events on
    # a coarse checkerboard of 6 px squares only. The raw count map breaks each disk into
    # fragments; the density map (mean over 5x5 cells) sees one blob per disk.
    ev = _chunk(synth, seed=8)
    checker = ((ev["x"] // 6 + ev["y"] // 6) % 2 == 0) | (np.random.default_rng(0).random(len(ev)) < 0.05)
    ev = ev[checker]
    frame = accumulate_frame(ev, 640, 480, 2)
    fragments = ConnectedComponentsDetector(2, 1, 1, 30.0, 60000.0).detect(frame, ev, 0.0)
    dense = ConnectedComponentsDetector(2, 1.0, 1, 150.0, 60000.0, density_radius_cells=2).detect(frame, ev, 0.0)
    assert len(fragments) > 4
    assert len(dense) == 4 and np.all(_match(dense) < 1.5)


def test_erosion_follows_the_disk_size():
    det = ConnectedComponentsDetector(2, 1, 1, 150.0, 60000.0, erosion_fraction=0.2, closing_fraction=0.15)
    assert det.erosion_radius_cells() == 1 and det.closing_radius_cells() == 0  # no disk seen yet
    det.disk_radius_px = 40.0  # close: arms ~10 px wide need a 4-cell erosion
    assert det.erosion_radius_cells() == 4 and det.closing_radius_cells() == 3
    det.disk_radius_px = 10.0  # far: never below the fixed radius
    assert det.erosion_radius_cells() == 1


def test_redetection_in_tracked_windows_recovers_moved_disks(synth):
    ev = _chunk(synth)
    # Tracked rows from the "previous" chunk: centres 4 px off (the disks moved), a slightly
    # small radius, plus a fifth track over empty ground that must give no detection.
    tracked = np.zeros(5, dtype=DETECTION_DTYPE)
    tracked["u_px"] = np.append(CENTRES[:, 0] + 4.0, 560.0)
    tracked["v_px"] = np.append(CENTRES[:, 1] - 3.0, 420.0)
    tracked["semi_major_px"] = tracked["semi_minor_px"] = 0.9 * RADIUS
    dets = redetect_in_windows(ev, tracked, 0.005, min_events=200, min_major_px=6.0)
    assert dets.dtype == DETECTION_DTYPE and len(dets) == 4
    # The grown window (1.25 a + 4 px) holds the whole disk, so the centroid and the
    # uniform-disk semi-axes come back to within the noise events' pull.
    assert np.all(_match(dets) < 1.0)
    assert np.all(np.abs(dets["semi_major_px"] - RADIUS) < 0.1 * RADIUS)
    assert np.all(np.abs(dets["semi_minor_px"] - RADIUS) < 0.1 * RADIUS)
    for d in dets:
        assert d["bbox_x1"] - d["bbox_x0"] == pytest.approx(2 * RADIUS, abs=3)
    assert len(redetect_in_windows(ev[:0], tracked, 0.0)) == 0
    assert len(redetect_in_windows(ev, tracked[:0], 0.0)) == 0


def test_compiled_rows_equal_the_numpy_ellipse_bit_for_bit():
    # The detection rows are filled by one compiled call doing ellipse_from_moments' float64
    # operations in its order: the stored float32 fields must be the ones numpy gives, also
    # for degenerate (collinear) blobs, and the area from the axes in float32 as numpy does.
    from frontend.detection import _fill_rows

    rng = np.random.default_rng(4)
    for trial in range(60):
        m = int(rng.integers(1, 6))
        mom = np.zeros((m, 6))
        for j in range(m):
            k = int(rng.integers(3, 20_000))
            x = np.round(rng.normal(rng.uniform(0, 1280), rng.uniform(1, 40), k))
            y = x.copy() if trial % 7 == 0 else np.round(rng.normal(rng.uniform(0, 720), rng.uniform(1, 40), k))
            mom[j] = (k, x.sum(), y.sum(), (x * x).sum(), (x * y).sum(), (y * y).sum())
        area, bbox = rng.uniform(0, 1000, m), rng.integers(0, 700, (m, 4))
        ref = np.zeros(m, dtype=DETECTION_DTYPE)
        mx, my, a, b, ang = ellipse_from_moments(*mom.T)
        ref["t_s"], ref["u_px"], ref["v_px"] = 0.5, mx, my
        ref["semi_major_px"], ref["semi_minor_px"], ref["angle_deg"] = a, b, ang
        ref["area_px"], ref["n_events"], ref["valid"] = area, mom[:, 0], True
        ref["bbox_x0"], ref["bbox_y0"], ref["bbox_x1"], ref["bbox_y1"] = bbox.T
        got = np.zeros(m, dtype=DETECTION_DTYPE)
        _fill_rows(got, 0.5, mom, area, bbox, False)
        assert got.tobytes() == ref.tobytes()
        ref["area_px"] = np.pi * ref["semi_major_px"] * ref["semi_minor_px"]
        _fill_rows(got, 0.5, mom, area, bbox, True)
        assert got.tobytes() == ref.tobytes()


def test_window_rows_compiled_equal_the_numpy_path(synth):
    # The frontend's compiled rows from the window sums against rows_from_window_moments on
    # the same sums: same rows, same order, same gates (events, semi-major axis).
    from frontend.detection import _sum_windows, redetect_windows, rows_from_window_moments, rows_from_windows

    ev = _chunk(synth)
    tracked = np.zeros(5, dtype=DETECTION_DTYPE)
    tracked["u_px"], tracked["v_px"] = [*CENTRES[:, 0], 600.0], [*CENTRES[:, 1], 30.0]
    tracked["semi_major_px"], tracked["semi_minor_px"] = [RADIUS, RADIUS, 4.0, RADIUS, 3.0], [RADIUS, RADIUS, 2.0, 20.0, 3.0]
    w = redetect_windows(tracked, sensor=(640, 480))
    _sum_windows(ev, w.owner, w.ox, w.oy, w.acc, w.box)
    for min_events, min_major in ((0, 0.0), (200, 6.0), (5000, 6.0), (0, 23.7)):
        a = rows_from_windows(w, 0.25, min_events, min_major)
        b = rows_from_window_moments(w.mom, w.bbox, 0.25, min_events, min_major)
        assert a.tobytes() == b.tobytes()


def test_window_painting_by_row_intervals_equals_the_per_pixel_test():
    # _paint_windows tests only the pixels near each row's interval of the ellipse; the owner
    # image must equal testing every pixel of every window's box (the first window wins),
    # for thin, round, tilted, overlapping and sensor-clipped windows.
    from frontend.detection import _paint_windows, _window_params

    rng = np.random.default_rng(21)
    for trial in range(40):
        n = int(rng.integers(1, 6))
        u, v = rng.uniform(-20, 220, n), rng.uniform(-20, 160, n)
        major = rng.uniform(0.5, 60, n)
        minor = major * rng.uniform(0.02, 1.0, n)
        angle = rng.uniform(-180, 180, n)
        win = _window_params(u, v, major, minor, angle, 1.25, 4.0)
        ox, oy, w, h = 0, 0, 200, 140
        got = np.empty((h, w), dtype=np.uint8)
        _paint_windows(win, ox, oy, got)
        expected = np.zeros((h, w), dtype=np.uint8)
        yy, xx = np.mgrid[0:h, 0:w].astype(float)
        for j in range(len(win) - 1, -1, -1):
            du, dv = xx - win[j, 0], yy - win[j, 1]
            inside = (win[j, 2] * du * du + 2.0 * win[j, 3] * du * dv + win[j, 4] * dv * dv <= 1.0)
            inside &= (xx >= np.ceil(win[j, 5])) & (xx <= np.floor(win[j, 7]))
            inside &= (yy >= np.ceil(win[j, 6])) & (yy <= np.floor(win[j, 8]))
            expected[inside] = j + 1
        np.testing.assert_array_equal(got, expected, err_msg=f"trial {trial}")
