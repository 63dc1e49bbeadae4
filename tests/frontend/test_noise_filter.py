"""STC and background-activity filters against a slow reference, with state across chunks."""

import numpy as np
import pytest

from frontend.noise_filter import NoiseFilter
from propsense.events import EVENT_DTYPE


def reference_filter(events, width, height, mode, window_us, min_support=1):
    """Per-event Python transcription of the module docstring's rule (slow, obviously right)."""
    last = {}  # (pol or None, x, y) -> t
    keep = np.zeros(len(events), dtype=bool)
    for i, e in enumerate(events):
        t, x, y, p = int(e["t"]), int(e["x"]), int(e["y"]), int(e["p"])
        key = p if mode == "stc" else None
        support = 0
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                if (dx or dy) and t - last.get((key, x + dx, y + dy), -(10**18)) <= window_us:
                    support += 1
        keep[i] = support >= (min_support if mode == "stc" else 1)
        last[(key, x, y)] = t
    return keep


def random_events(rng, n, width, height, t_span_us):
    ev = np.zeros(n, dtype=EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(0, t_span_us, n))
    # A small sensor so that neighbours do fire within the window.
    ev["x"] = rng.integers(0, width, n)
    ev["y"] = rng.integers(0, height, n)
    ev["p"] = rng.integers(0, 2, n)
    return ev


@pytest.mark.parametrize("map_bits", [16, 32])
@pytest.mark.parametrize("mode,min_support", [("stc", 1), ("stc", 2), ("baf", 1)])
def test_filter_matches_slow_reference_across_chunks(mode, min_support, map_bits):
    # 200 ms of events: the int16 offsets (32.7 ms span) are rebased several times, inside
    # chunks and between them.
    rng = np.random.default_rng(7)
    w, h = 24, 16
    ev = random_events(rng, 6000, w, h, 200_000)
    expected = reference_filter(ev, w, h, mode, 2000, min_support)
    f = NoiseFilter(w, h, mode, window_us=2000, min_support=min_support, map_bits=map_bits)
    cuts = [0, 1, 999, 1000, 3500, 6000]  # uneven chunks, one empty
    got = np.concatenate([f.keep_mask(ev[a:b]) for a, b in zip(cuts[:-1], cuts[1:])])
    assert 0.05 < expected.mean() < 0.95  # the test exercises both outcomes
    np.testing.assert_array_equal(got, expected)
    assert f.n_kept == expected.sum() and f.n_in == len(ev)


def test_isolated_noise_is_removed_and_edges_kept(synth):
    rng = np.random.default_rng(3)
    rotor = synth.rotor_events(rng, (100, 100), 20, 5000, 2, 0, 100_000)
    noise = synth.noise_events(rng, 5000, 640, 480, 0, 100_000)  # 0.016 ev/s/px: isolated
    f = NoiseFilter(640, 480, "stc", 2000, 1)
    ev = synth.merge(rotor, noise)
    keep = f.keep_mask(ev)
    in_disk = (ev["x"].astype(int) - 100) ** 2 + (ev["y"].astype(int) - 100) ** 2 <= 21**2
    # Noise outside the disk: its neighbours fire by chance with probability ~ 8 * 0.016/s * 2 ms / 2.
    assert keep[~in_disk].mean() < 0.01
    assert keep[in_disk].mean() > 0.9


def test_out_of_sensor_events_are_dropped_not_written():
    f = NoiseFilter(10, 10, "baf", 2000)
    ev = np.zeros(3, dtype=EVENT_DTYPE)
    ev["t"] = [0, 1, 2]
    ev["x"] = [5, 50, 6]
    ev["y"] = [5, 5, 5]
    keep = f.keep_mask(ev)
    assert keep.tolist() == [False, False, True]
    assert f.n_out_of_sensor == 1


@pytest.mark.parametrize("map_bits", [16, 32])
def test_state_survives_hours_of_clock(map_bits):
    # The maps store int16 (or int32) offsets from a moving base; bursts 40 min and 80 min
    # later, and one starting 10 ms after the previous burst's end (within a window of the
    # int16 span), must filter exactly as the reference does (no wrap, no stale support across
    # the gaps).
    rng = np.random.default_rng(5)
    w, h = 16, 12
    bursts = []
    for t0 in (0, 2_400_000_000, 2_400_040_000, 4_800_000_000):
        ev = random_events(rng, 1500, w, h, 30_000)
        ev["t"] += t0
        bursts.append(ev)
    ev = np.concatenate(bursts)
    expected = reference_filter(ev, w, h, "stc", 2000)
    f = NoiseFilter(w, h, "stc", 2000, map_bits=map_bits)
    got = np.concatenate([f.keep_mask(b) for b in bursts])
    np.testing.assert_array_equal(got, expected)
    kept = NoiseFilter(w, h, "stc", 2000, map_bits=map_bits)(ev)
    np.testing.assert_array_equal(kept, ev[expected])


def test_long_window_falls_back_to_int32_offsets():
    rng = np.random.default_rng(9)
    w, h = 16, 12
    ev = random_events(rng, 3000, w, h, 400_000)
    expected = reference_filter(ev, w, h, "stc", 20_000)
    f = NoiseFilter(w, h, "stc", 20_000)
    assert f._last.dtype == np.int32
    np.testing.assert_array_equal(np.concatenate([f.keep_mask(ev[:1700]), f.keep_mask(ev[1700:])]), expected)


def test_frame_and_window_sums_of_the_filter():
    # The filter also counts the kept events in the CC frame or sums them into the
    # re-detection windows: the same as counting / summing the kept events afterwards.
    from frontend.detection import redetect_windows
    from frontend.event_frame import _luts, accumulate_frame, frame_shape
    from propsense.records import DETECTION_DTYPE

    rng = np.random.default_rng(11)
    w, h = 64, 48
    ev = random_events(rng, 20_000, w, h, 50_000)
    kept = NoiseFilter(w, h, "stc", 2000)(ev)
    counts = np.zeros(frame_shape(w, h, 2), dtype=np.uint16)
    got, _ = NoiseFilter(w, h, "stc", 2000).filter(ev, (counts,) + _luts(w, h, 2), None, want_mask=False)
    np.testing.assert_array_equal(got, kept)
    np.testing.assert_array_equal(counts, accumulate_frame(kept, w, h, 2))
    rows = np.zeros(2, dtype=DETECTION_DTYPE)
    rows["u_px"], rows["v_px"], rows["semi_major_px"], rows["semi_minor_px"] = (20, 40), (15, 30), (8, 6), (5, 6)
    win = redetect_windows(rows, sensor=(w, h))
    NoiseFilter(w, h, "stc", 2000).filter(ev, None, win, want_mask=False)
    inside = np.zeros(len(kept), dtype=np.int64)
    xx, yy = kept["x"].astype(np.int64) - win.ox, kept["y"].astype(np.int64) - win.oy
    ok = (xx >= 0) & (yy >= 0) & (xx < win.owner.shape[1]) & (yy < win.owner.shape[0])
    inside[ok] = win.owner[yy[ok], xx[ok]]
    for j in range(2):
        x, y = kept["x"][inside == j + 1].astype(float), kept["y"][inside == j + 1].astype(float)
        assert len(x) > 50
        np.testing.assert_array_equal(win.mom[j], [len(x), x.sum(), y.sum(), (x * x).sum(), (x * y).sum(), (y * y).sum()])
        np.testing.assert_array_equal(win.bbox[j], [x.min(), y.min(), x.max(), y.max()])


@pytest.mark.parametrize("map_bits", [16, 32])
def test_chunks_overlapping_by_less_than_the_window(map_bits):
    # A chunk may start up to Δt before the previous one ended (the frontend warns, the
    # filter must still answer as the reference, which does not care about order).
    rng = np.random.default_rng(13)
    w, h = 20, 14
    a = random_events(rng, 3000, w, h, 100_000)
    b = random_events(rng, 3000, w, h, 100_000)
    b["t"] += 100_000 - 1500
    expected = reference_filter(np.concatenate([a, b]), w, h, "stc", 2000)
    f = NoiseFilter(w, h, "stc", 2000, map_bits=map_bits)
    np.testing.assert_array_equal(np.concatenate([f.keep_mask(a), f.keep_mask(b)]), expected)


def test_window_sums_from_pixel_counts_equal_event_sums_for_overlapping_clipped_and_empty_windows():
    # The per-pixel counts folded row by row into each window's integer sums give the same
    # integers as summing the kept events one by one: windows that overlap (a pixel belongs to
    # its first window), one clipped by the sensor's edge, one far from every event.
    from frontend.detection import _sum_windows, redetect_windows
    from propsense.records import DETECTION_DTYPE

    rng = np.random.default_rng(12)
    w, h = 96, 64
    ev = random_events(rng, 40_000, w, h, 60_000)
    rows = np.zeros(4, dtype=DETECTION_DTYPE)
    rows["u_px"], rows["v_px"] = (30, 38, 2, 90), (30, 34, 60, 5)
    rows["semi_major_px"], rows["semi_minor_px"], rows["angle_deg"] = (12, 9, 8, 3), (6, 9, 5, 3), (30, 0, -60, 0)
    ev = ev[~((ev["x"] > 80) & (ev["y"] < 15))]  # no events around the last window
    got = redetect_windows(rows, sensor=(w, h))
    kept = NoiseFilter(w, h, "stc", 2000).filter(ev, None, got, want_mask=False)[0]
    expected = redetect_windows(rows, sensor=(w, h))
    _sum_windows(kept, expected.owner, expected.ox, expected.oy, expected.acc, expected.box)
    assert (expected.acc[1:4, 0] > 30).all() and expected.acc[4, 0] == 0
    np.testing.assert_array_equal(got.acc[1:], expected.acc[1:])
    np.testing.assert_array_equal(got.box[1:], expected.box[1:])
