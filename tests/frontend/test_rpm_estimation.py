"""Frequency of an event-count signal, the harmonic check, and the RPM Kalman filter."""

import numpy as np
import pytest

from frontend.rpm import (RpmBank, RpmKalman, dominant_frequency, parabolic_offset, quadrant_combined_spectrum,
                          sub_quadrant_roi, sub_quadrant_rois)
from propsense.records import DETECTION_DTYPE

BIN_S = 250e-6
N = 400  # 100 ms


def tone(f_hz, n=N, bin_s=BIN_S, depth=0.5, level=100.0, phase=0.7):
    t = (np.arange(n) + 0.5) * bin_s
    return level * (1 + depth * np.cos(2 * np.pi * f_hz * t + phase))


@pytest.mark.parametrize("f_hz", [143.0, 166.6, 197.3, 311.1])
def test_tone_frequency_within_0p1_hz(f_hz):
    # The FFT bin is 10 Hz wide; zero-padding x8 and a parabola on the log magnitude put a pure
    # tone's peak within 1e-3 Hz, so 0.1 Hz leaves room for numerical noise only.
    pk = dominant_frequency(tone(f_hz), BIN_S, 50.0, 1000.0, zero_pad=8, log_parabola=True, harmonic_check=True)
    assert abs(pk.f_hz - f_hz) < 0.1


def test_poisson_tone_frequency_within_0p1_hz():
    # Counts ~ Poisson(2000 (1 + 0.5 cos)): the Cramér-Rao bound of the frequency is ~0.01 Hz here.
    rng = np.random.default_rng(0)
    f = 181.7
    pk = dominant_frequency(rng.poisson(tone(f, level=2000.0)), BIN_S, 50, 1000, 8, True, True)
    assert abs(pk.f_hz - f) < 0.1


def test_paper_method_is_within_its_bin():
    # Plain Hann FFT + parabola on the magnitude: biased by up to a few tenths of a 10 Hz bin.
    for f in (150.0, 173.3, 201.7):
        pk = dominant_frequency(tone(f), BIN_S, 50, 1000, zero_pad=1, log_parabola=False)
        assert abs(pk.f_hz - f) < 1.5


def test_harmonic_check_prefers_the_fundamental():
    f = 160.0
    c = tone(f, depth=0.15) + 0.35 * 100 * np.cos(2 * np.pi * 2 * f * (np.arange(N) + 0.5) * BIN_S)
    plain = dominant_frequency(c, BIN_S, 50, 1000, 8, True, harmonic_check=False)
    checked = dominant_frequency(c, BIN_S, 50, 1000, 8, True, harmonic_check=True)
    assert abs(plain.f_hz - 2 * f) < 1.0  # the second harmonic is the strongest line
    assert abs(checked.f_hz - f) < 0.1


def test_harmonic_check_keeps_a_true_fundamental_with_noise():
    rng = np.random.default_rng(1)
    for f in (150.0, 230.0):
        pk = dominant_frequency(rng.poisson(tone(f, level=50)), BIN_S, 50, 1000, 8, True, True)
        assert abs(pk.f_hz - f) < 0.5


def test_parabolic_offset_vertex():
    # y = -(x - 0.3)^2 sampled at -1, 0, 1 has its vertex at 0.3.
    y = [-(x - 0.3) ** 2 for x in (-1, 0, 1)]
    assert parabolic_offset(*y) == pytest.approx(0.3)


def test_kalman_initialises_from_first_measurement_and_rejects_one_outlier():
    kf = RpmKalman(q_rpm_per_sqrt_s=300.0, r_sigma_rpm=10.0, gate_sigma=5.0, reset_after=5)
    assert not kf.initialised
    assert kf.update(0.0, 5000.0) and kf.x == 5000.0
    for k in range(1, 20):
        kf.update(0.01 * k, 5000.0 + (k % 2) * 4.0)
    before = kf.x
    assert not kf.update(0.20, 5600.0)  # a harmonic slip / outlier: rejected
    assert kf.x == before and kf.n_rejected == 1
    assert kf.update(0.21, 5003.0)
    assert abs(kf.x - 5002.0) < 5.0


def test_kalman_reinitialises_after_persistent_rejections():
    kf = RpmKalman(300.0, 10.0, 5.0, reset_after=3)
    kf.update(0.0, 5000.0)
    for k in range(1, 4):
        kf.update(0.01 * k, 7000.0)
    assert kf.x == 7000.0


def test_bank_stamps_window_centre_and_recovers_rpm():
    # A 2-blade propeller at 5100 RPM: blade passage 170 Hz, as event counts in bins.
    bank = RpmBank(blades=2, bin_us=250, window_ms=100.0, method="refined", roi="outer_quadrant")
    rng = np.random.default_rng(2)
    f = 5100 * 2 / 60
    roi = (0, 0, 9, 9)
    for k in range(15):  # 15 chunks of 10 ms
        t0, t1 = k * 10_000, (k + 1) * 10_000
        n = rng.poisson(4000)
        t = np.sort(rng.integers(t0, t1, n))
        keep = rng.random(n) < 0.5 * (1 + np.cos(2 * np.pi * f * t * 1e-6))
        ev = np.zeros(int(keep.sum()), dtype=[("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "u1")])
        ev["t"] = t[keep]
        ev["x"] = rng.integers(0, 10, len(ev))
        ev["y"] = rng.integers(0, 10, len(ev))
        bank.add_chunk(t0, t1, ev, {0: roi})
        t_c, t_avail, raw = bank.measure(0, t1)
        assert t_avail == pytest.approx(t1 * 1e-6)
        assert t_avail - t_c == pytest.approx(0.05)
        if k < 9:
            assert np.isnan(raw)  # the window is not yet covered
        else:
            assert raw == pytest.approx(5100, rel=2e-3)


def test_sub_quadrant_roi_points_away_from_centre():
    d = np.zeros((), dtype=DETECTION_DTYPE)
    d["u_px"], d["v_px"] = 100, 50
    d["bbox_x0"], d["bbox_y0"], d["bbox_x1"], d["bbox_y1"] = 80, 30, 120, 70
    assert sub_quadrant_roi(d, np.array([60.0, 90.0]), 1) == (100, 30, 120, 49)  # up-right
    assert sub_quadrant_roi(d, np.array([140.0, 10.0]), 1) == (80, 50, 99, 70)  # down-left
    assert sub_quadrant_roi(d, np.array([np.nan, np.nan]), 2) == (80, 30, 99, 49)  # ID 2: top-left
    boxes = sub_quadrant_rois(d, np.array([60.0, 90.0]), 1)
    assert boxes[0] == (100, 30, 120, 49)  # the outer one first
    # The four boxes tile the bounding box without overlap.
    area = sum((b[2] - b[0] + 1) * (b[3] - b[1] + 1) for b in boxes)
    assert area == 41 * 41


@pytest.mark.parametrize("blades", [2, 3])
def test_quadrants_combine_in_phase_where_the_whole_disk_cancels(blades):
    # Quadrant q sees the blade pattern a quarter turn later: a phase of pi*B/2 per quadrant at f_b.
    f = 170.0
    t = (np.arange(N) + 0.5) * BIN_S
    q = np.arange(4)[:, None]
    sig = 50 + 20 * np.cos(2 * np.pi * f * t[None, :] - np.pi * blades * q / 2)
    X = np.fft.rfft((sig - sig.mean(axis=1, keepdims=True)) * np.hanning(N), n=8 * N, axis=1)
    k = int(round(f * 8 * N * BIN_S))
    combined = quadrant_combined_spectrum(X, blades)
    assert combined[k] == pytest.approx(4 * np.abs(X[0, k]), rel=1e-3)
    assert np.abs(X.sum(axis=0))[k] < 1e-6 * combined[k]  # the whole disk: no line left


def test_refined_sees_a_tone_through_a_drifting_count_level():
    # The region of interest grows as the target approaches: counts ramp 50 -> 250 per bin over
    # the window. Mean removal leaves a sawtooth whose leakage swamps a weak 166 Hz line near
    # the band's low edge in the plain spectrum; the linear detrend removes it.
    f = 166.0
    t = (np.arange(N) + 0.5) * BIN_S
    c = np.linspace(50, 250, N) + 0.5 * np.cos(2 * np.pi * f * t)
    plain = dominant_frequency(c, BIN_S, 50.0, 1000.0, zero_pad=8, log_parabola=False)
    pk = dominant_frequency(c, BIN_S, 50.0, 1000.0, zero_pad=8, log_parabola=True, harmonic_check=True)
    assert plain.f_hz < 60.0  # the paper's way: the ramp's leakage at the band edge wins
    assert abs(pk.f_hz - f) < 0.1


def test_band_edge_maximum_is_no_peak():
    from frontend.rpm import peak_of_magnitude

    mag = np.linspace(10.0, 1.0, 500)  # falling from DC: the band's largest value is its first bin
    pk = peak_of_magnitude(mag, BIN_S, 998, 50.0, 1000.0, require_local_max=True)
    assert np.isnan(pk.f_hz)
    assert np.isfinite(peak_of_magnitude(mag, BIN_S, 998, 50.0, 1000.0).f_hz)  # the paper's pick takes it


def test_roi_binning_counts_each_event_in_its_own_bin():
    # The compiled binning (four ROIs per pass, counts in registers per bin) against a direct
    # count: overlapping and empty ROIs, events outside every ROI, a few out of time order.
    from frontend.rpm import _bin_roi_events

    rng = np.random.default_rng(8)
    n, bin_us, L, b0, t0 = 20_000, 250, 64, 13, 1_000_000
    ev = np.zeros(n, dtype=[("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "u1")])
    ev["t"] = np.sort(rng.integers(t0, t0 + 10_000, n))
    late = rng.choice(n, 50, replace=False)
    ev["t"][late] -= rng.integers(0, 3000, 50)  # out of order, some before the chunk's first bin
    ev["x"], ev["y"] = rng.integers(0, 200, n), rng.integers(0, 150, n)
    rois = np.array([(10, 10, 80, 60), (50, 40, 120, 100), (130, 0, 199, 149), (1, 1, -1, -1), (0, 0, 0, 0),
                     (60, 20, 70, 140)], dtype=np.int64)
    ring = np.zeros((len(rois), L))
    _bin_roi_events(ev, rois, len(rois), np.int64(t0), np.int64(b0), 1.0 / bin_us, ring)
    expected = np.zeros_like(ring)
    col = (b0 + (ev["t"] - t0) // bin_us) % L
    for r, (x0, y0, x1, y1) in enumerate(rois):
        inside = (ev["x"] >= x0) & (ev["x"] <= x1) & (ev["y"] >= y0) & (ev["y"] <= y1)
        np.add.at(expected[r], col[inside], 1)
    np.testing.assert_array_equal(ring, expected)


@pytest.mark.parametrize("case", ["in_order", "first_before_t0", "empty_bins", "one_event"])
def test_roi_binning_of_events_in_time_order_equals_a_direct_count(case):
    # The in-order path (bin ranges by binary search, no time test per event) against a direct
    # count, with gaps of empty bins and the ring's wrap-around; events starting before t0 go
    # to the any-order path and must still count right.
    from frontend.rpm import _bin_roi_events

    rng = np.random.default_rng(9)
    n, bin_us, L, b0, t0 = 15_000, 250, 48, 40, 2_000_000
    ev = np.zeros(n, dtype=[("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "u1")])
    ev["t"] = np.sort(rng.integers(t0, t0 + 10_000, n))
    if case == "first_before_t0":
        ev["t"][0] = t0 - 600
    if case == "empty_bins":
        ev = ev[(ev["t"] - t0) % 2000 < 700]  # runs of empty bins
    if case == "one_event":
        ev = ev[:1]
    ev["x"], ev["y"] = rng.integers(0, 200, len(ev)), rng.integers(0, 150, len(ev))
    rois = np.array([(10, 10, 80, 60), (50, 40, 120, 100), (130, 0, 199, 149), (1, 1, -1, -1), (60, 20, 70, 140)],
                    dtype=np.int64)
    ring = np.zeros((len(rois), L))
    ring[:, 5] = 3.0  # counts already there stay and are added to
    _bin_roi_events(ev, rois, len(rois), np.int64(t0), np.int64(b0), 1.0 / bin_us, ring)
    expected = np.zeros_like(ring)
    expected[:, 5] = 3.0
    col = (b0 + (ev["t"] - t0) // bin_us) % L
    for r, (x0, y0, x1, y1) in enumerate(rois):
        inside = (ev["x"] >= x0) & (ev["x"] <= x1) & (ev["y"] >= y0) & (ev["y"] <= y1)
        np.add.at(expected[r], col[inside], 1)
    np.testing.assert_array_equal(ring, expected)
    assert ring.sum() > 9.0 * len(rois) or case == "one_event"


def test_peak_sigma_follows_the_spread_of_the_peak_frequency():
    # Tones in Poisson noise at two depths of modulation (peak ratios ~13 and ~26, the range of
    # the flights' rows; below the frontend's minimum ratio of 5 the peak is lost altogether):
    # the raw RPM's spread over noise draws falls with the peak ratio as peak_rpm_sigma says
    # (σ ∝ 1 / q), whatever its scale. The spreads are estimated from 300 draws each (relative
    # sampling error ~4 %) and the ratio of the two (~6 %) must match the predicted one within 20 %.
    from frontend.rpm import peak_rpm_sigma
    rng = np.random.default_rng(3)
    f = 5100 * 2 / 60
    spread, predicted = [], []
    for depth in (0.3, 0.6):
        rpm, q = [], []
        for _ in range(300):
            pk = dominant_frequency(rng.poisson(tone(f, depth=depth, level=20.0, phase=rng.uniform(0, 6.28))),
                                    BIN_S, 50, 1000, 8, True, True)
            rpm.append(60 * pk.f_hz / 2)
            q.append(pk.peak_ratio)
        spread.append(np.std(rpm))
        predicted.append(np.sqrt(np.mean(peak_rpm_sigma(np.array(q), N * BIN_S, 2, 1.0) ** 2)))
    assert spread[0] > 1.5 * spread[1]  # the weaker tone is less certain
    assert spread[0] / spread[1] == pytest.approx(predicted[0] / predicted[1], rel=0.2)
    assert np.isnan(peak_rpm_sigma(np.array([0.0, np.nan]), 0.1, 2, 2.5)).all()


def test_bank_gives_each_raw_rpm_its_sigma():
    bank = RpmBank(blades=2, bin_us=250, window_ms=100.0, method="refined", roi="outer_quadrant", peak_sigma_scale=2.5)
    rng = np.random.default_rng(5)
    f = 5100 * 2 / 60
    for k in range(12):
        t0, t1 = k * 10_000, (k + 1) * 10_000
        n = rng.poisson(4000)
        t = np.sort(rng.integers(t0, t1, n))
        keep = rng.random(n) < 0.5 * (1 + 0.5 * np.cos(2 * np.pi * f * t * 1e-6))
        ev = np.zeros(int(keep.sum()), dtype=[("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "u1")])
        ev["t"], ev["x"], ev["y"] = t[keep], rng.integers(0, 10, len(ev)), rng.integers(0, 10, len(ev))
        bank.add_chunk(t0, t1, ev, {0: (0, 0, 9, 9)})
        _, _, raw, sigma = bank.measure_all([0, 1], t1)
        assert np.array_equal(np.isfinite(raw), np.isfinite(sigma))  # propeller 1 is never covered
        if k >= 9:
            # 60 / (B T) = 300 RPM per unit of peak ratio; a strong tone's ratio is tens
            assert 0.0 < sigma[0] < 2.5 * 300.0 / bank.min_peak_ratio
            assert abs(raw[0] - 5100) < 5 * sigma[0]
