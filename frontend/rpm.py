"""Per-propeller blade-passage frequency and RPM (paper Sec. III-D and its RPM pipeline figure).

For each tracked propeller the events inside its region of interest (ROI) are counted in time
bins of Δ_b = ``bin_us``; a sliding window of N bins (``window_ms``, several blade passages)
ending at the current chunk's end is the event-count signal c[n]. Its spectrum

    X[k] = Σ_n w[n] (c[n] − c̄) e^{−2πi k n / M},     w = Hann, M = N (paper) or N·zero_pad

peaks at the blade-passage frequency f_b = B·Ω/(2π) with B blades, so RPM = 60 f_b / B.
The peak bin k* in the band [RPM_min, RPM_max]·B/60 is refined by fitting a parabola through
the three bins around it: δ = ½ (y₋ − y₊) / (y₋ − 2y₀ + y₊), f = (k* + δ) / (M Δ_b), with y the
magnitude (paper) or its logarithm ("refined": exact for a Gaussian peak, and a Hann main lobe
is nearly Gaussian, so the bias drops well below a bin).

ROI: a region covering a whole disk averages the blade phase away — with B edges sweeping it
the count of events stays nearly constant, and what modulation survives sits at 2f_b — so, as
the paper does, the ROI is a sub-quadrant of the propeller's bounding box: here the quadrant
on the side away from the quadrotor centre (the body and arms stay out of it).

"refined" adds, beyond the paper: zero-padding (M = N·zero_pad, an interpolated spectrum),
linear detrending of the counts, a band-edge maximum rejected (the spectrum still rising
beyond the band is drift, not a blade line), and a harmonic check — when the strongest line
f₀ has a sub-harmonic f₀/2 or f₀/3 inside the band
holding a spectral peak of at least 0.3 |X(f₀)|, that sub-harmonic is the fundamental (a pulse
train whose second harmonic outgrew its first is not read at twice its rate). A propeller's
shaft line (f_b / B, from unequal blades) is normally far weaker than that.

Stamping: an estimate describes the window's centre, ``t_s = t_end − N Δ_b / 2``; it is
available online at the window's end ``t_avail_s = t_end``; the latency is N Δ_b / 2 (50 ms for
the 100 ms default). Only past events are used.

The scalar RPM Kalman filter (random walk, state Ω in RPM) is initialised from the first valid
measurement (P₀ = R), predicts P ← P + q² Δt, and rejects a measurement whose innovation ν has
ν² > g² (P + R) (outlier gate); after ``reset_after`` rejections in a row it re-initialises on
the measurement (the propeller really changed, or the filter locked on a harmonic).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

# ------------------------------------------------------------------ spectrum and peak

SUBHARMONIC_RATIO = 0.3  # a line at f0/2 or f0/3 this strong (relative to f0) is the fundamental


def parabolic_offset(y_minus: float, y0: float, y_plus: float) -> float:
    """Vertex offset δ ∈ [−½, ½] (in bins) of the parabola through three equally spaced samples."""
    den = y_minus - 2.0 * y0 + y_plus
    if den >= 0.0 or not math.isfinite(den):
        return 0.0
    return min(max(0.5 * (y_minus - y_plus) / den, -0.5), 0.5)


@dataclass
class Peak:
    f_hz: float  # NaN when there is no usable peak
    magnitude: float
    peak_ratio: float  # peak magnitude over the median magnitude in the band


_HANN: dict[int, np.ndarray] = {}


def _hann(n: int) -> np.ndarray:
    if n not in _HANN:
        _HANN[n] = np.hanning(n) if n > 1 else np.ones(n)
    return _HANN[n]


def detrend(c: np.ndarray) -> np.ndarray:
    """Counts minus their least-squares line (last axis): a drifting count level (the region
    of interest growing as the target approaches) leaks less into the band than with the mean."""
    n = c.shape[-1]
    t = np.arange(n) - 0.5 * (n - 1)
    slope = (c * t).sum(axis=-1, keepdims=True) / (t * t).sum()
    return c - c.mean(axis=-1, keepdims=True) - slope * t


def spectrum(counts: np.ndarray, zero_pad: int = 1, linear_detrend: bool = False) -> np.ndarray:
    """|X[k]| of the mean-removed (or detrended), Hann-windowed counts (last axis), FFT length N · zero_pad."""
    c = np.asarray(counts, float)
    n = c.shape[-1]
    x = (detrend(c) if linear_detrend else c - c.mean(axis=-1, keepdims=True)) * _hann(n)
    return np.abs(np.fft.rfft(x, n=n * max(int(zero_pad), 1), axis=-1))


def _local_max(mag, k: int, half_width: int) -> int:
    lo, hi = max(k - half_width, 1), min(k + half_width + 1, len(mag) - 1)
    if hi <= lo:
        return k
    seg = mag[lo:hi].tolist()
    return lo + seg.index(max(seg))  # the first maximum, as np.argmax


def peak_of_magnitude(mag: np.ndarray, bin_s: float, n_fft: int, f_lo: float, f_hi: float, zero_pad: int = 1,
                      log_parabola: bool = False, harmonic_check: bool = False, require_local_max: bool = False) -> Peak:
    """Peak of a magnitude spectrum (rfft of length ``n_fft``) in [f_lo, f_hi], refined by a parabola.

    ``require_local_max``: a maximum on the band's edge (the spectrum still rising beyond it,
    e.g. leakage from a slow drift of the count level) is no blade-passage line: NaN.
    """
    df = 1.0 / (n_fft * bin_s)
    k_lo = max(int(np.ceil(f_lo / df)), 1)
    k_hi = min(int(np.floor(f_hi / df)), len(mag) - 2)
    if k_hi <= k_lo:
        return Peak(np.nan, 0.0, 0.0)
    band = mag[k_lo : k_hi + 1]
    return _refine_peak(mag, k_lo + int(np.argmax(band)), float(np.median(band)), df, k_lo, zero_pad, log_parabola,
                        harmonic_check, require_local_max)


def _refine_peak(mag: np.ndarray, k: int, floor: float, df: float, k_lo: int, zero_pad: int, log_parabola: bool,
                 harmonic_check: bool, require_local_max: bool) -> Peak:
    """:func:`peak_of_magnitude` after the band's maximum ``k`` and median ``floor`` are known."""
    # Python floats from here: a handful of scalar reads, cheaper than numpy calls on scalars.
    if mag[k] <= 0:
        return Peak(np.nan, 0.0, 0.0)
    if require_local_max and not (mag[k] > mag[k - 1] and mag[k] >= mag[k + 1]):
        return Peak(np.nan, float(mag[k]), 0.0)
    if harmonic_check:
        k = _harmonic_fundamental(mag, k, k_lo, max(int(zero_pad), 1))
    peak_mag = float(mag[k])
    ratio = peak_mag / floor if floor > 0 else np.inf
    y = [float(v) for v in mag[k - 1 : k + 2]]
    if log_parabola:
        y = [math.log(max(v, 1e-300)) for v in y]
    delta = parabolic_offset(y[0], y[1], y[2])
    return Peak((k + delta) * df, peak_mag, ratio)


@numba.njit(cache=True, nogil=True)
def _detrended_hann(counts, hann, linear):
    """Rows of ``counts`` minus their mean or least-squares line (:func:`detrend`), times ``hann``."""
    rows, n = counts.shape
    out = np.empty((rows, n))
    tt = 0.0
    for j in range(n):
        t = j - 0.5 * (n - 1)
        tt += t * t
    for r in range(rows):
        mean = 0.0
        ct = 0.0
        for j in range(n):
            mean += counts[r, j]
            ct += counts[r, j] * (j - 0.5 * (n - 1))
        mean /= n
        slope = ct / tt if linear else 0.0
        for j in range(n):
            out[r, j] = (counts[r, j] - mean - slope * (j - 0.5 * (n - 1))) * hann[j]
    return out


@numba.njit(cache=True, nogil=True)
def _band_peaks(X, k_lo, k_hi, zp, log_parabola, harmonic_check, min_ratio):
    """Per row of the complex spectrum ``X``: (peak bin with its parabolic offset, peak magnitude,
    peak over the band's median magnitude), as :func:`_refine_peak` (NaN bin: no usable peak)."""
    rows = X.shape[0]
    nb = X.shape[1]
    k_out = np.full(rows, np.nan)
    mag_out = np.zeros(rows)
    ratio_out = np.zeros(rows)
    # Only the bins the search reads get a magnitude: the band, its neighbours and the
    # sub-harmonic searches' ± zp (|X| is a hypot per bin, most of the spectrum lies above the band).
    a = max(k_lo - zp - 1, 0)
    b = min(k_hi + zp + 2, nb)
    mag = np.zeros(nb)
    for r in range(rows):
        for j in range(a, b):
            mag[j] = np.abs(X[r, j])
        band = mag[k_lo : k_hi + 1]
        k = k_lo + np.argmax(band)
        floor = np.median(band)
        if mag[k] <= 0:
            continue
        if log_parabola and not (mag[k] > mag[k - 1] and mag[k] >= mag[k + 1]):
            mag_out[r] = mag[k]
            continue
        if harmonic_check:
            k0 = k
            for h in (3, 2):
                kc = k0 / h
                if kc < k_lo:
                    continue
                kr = np.int64(np.round(kc))
                lo, hi = max(kr - zp, 1), min(kr + zp + 1, nb - 1)
                kl = kr
                if hi > lo:
                    kl = lo + np.argmax(mag[lo:hi])
                if mag[kl] >= mag[kl - 1] and mag[kl] >= mag[kl + 1] and mag[kl] >= min_ratio * mag[k0]:
                    k = kl
                    break
        y0, y1, y2 = mag[k - 1], mag[k], mag[k + 1]
        if log_parabola:
            y0, y1, y2 = np.log(max(y0, 1e-300)), np.log(max(y1, 1e-300)), np.log(max(y2, 1e-300))
        den = y0 - 2.0 * y1 + y2
        delta = 0.0
        if den < 0.0 and np.isfinite(den):
            delta = min(max(0.5 * (y0 - y2) / den, -0.5), 0.5)
        k_out[r] = k + delta
        mag_out[r] = mag[k]
        ratio_out[r] = mag[k] / floor if floor > 0 else np.inf
    return k_out, mag_out, ratio_out


def dominant_frequencies(counts: np.ndarray, bin_s: float, f_lo: float, f_hi: float, zero_pad: int = 1,
                         log_parabola: bool = False, harmonic_check: bool = False) -> list[Peak]:
    """Blade-passage frequency [Hz] of each row of event counts (one FFT call for all rows; the
    windowing and the peak search of :func:`spectrum` and :func:`peak_of_magnitude` compiled)."""
    counts = np.atleast_2d(np.asarray(counts, float))
    n = counts.shape[1]
    if n < 8:
        return [Peak(np.nan, 0.0, 0.0) for _ in counts]
    zp = max(int(zero_pad), 1)
    # "refined" (log-parabola) also detrends and wants a true local maximum; the paper's way does not.
    X = np.fft.rfft(_detrended_hann(np.ascontiguousarray(counts), _hann(n), log_parabola), n=n * zp, axis=-1)
    n_fft = n * zp
    df = 1.0 / (n_fft * bin_s)
    k_lo = max(int(np.ceil(f_lo / df)), 1)
    k_hi = min(int(np.floor(f_hi / df)), X.shape[1] - 2)
    if k_hi <= k_lo:
        return [Peak(np.nan, 0.0, 0.0) for _ in counts]
    ks, mags, ratios = _band_peaks(X, k_lo, k_hi, zp, log_parabola, harmonic_check, SUBHARMONIC_RATIO)
    return [Peak(k * df, m, q) for k, m, q in zip(ks.tolist(), mags.tolist(), ratios.tolist())]


def dominant_frequency(counts: np.ndarray, bin_s: float, f_lo: float, f_hi: float, zero_pad: int = 1,
                       log_parabola: bool = False, harmonic_check: bool = False) -> Peak:
    """Blade-passage frequency [Hz] of one event-count signal (see the module docstring)."""
    return dominant_frequencies(np.asarray(counts, float)[None, :], bin_s, f_lo, f_hi, zero_pad,
                                log_parabola, harmonic_check)[0]


def _harmonic_fundamental(mag: np.ndarray, k0: int, k_lo: int, zp: int, min_ratio: float = SUBHARMONIC_RATIO) -> int:
    """Bin of the fundamental: the lowest k0/h (h = 3, 2) in the band holding a spectral peak of at
    least ``min_ratio`` times the strongest line, else k0 itself."""
    for h in (3, 2):
        kc = k0 / h
        if kc < k_lo:
            continue
        k = _local_max(mag, int(round(kc)), zp)
        is_peak = mag[k] >= mag[k - 1] and mag[k] >= mag[k + 1]
        if is_peak and mag[k] >= min_ratio * mag[k0]:
            return k
    return k0


# ------------------------------------------------------------------ Kalman filter


class RpmKalman:
    """Scalar random-walk Kalman filter on RPM with outlier gating (see the module docstring)."""

    def __init__(self, q_rpm_per_sqrt_s: float, r_sigma_rpm: float, gate_sigma: float, reset_after: int):
        self.q2 = float(q_rpm_per_sqrt_s) ** 2
        self.r = float(r_sigma_rpm) ** 2
        self.gate2 = float(gate_sigma) ** 2
        self.reset_after = int(reset_after)
        self.x = np.nan
        self.P = np.inf
        self.t = np.nan
        self.n_rejected_in_row = 0
        self.n_rejected = 0
        self.t_last_accept = -np.inf

    @property
    def initialised(self) -> bool:
        return math.isfinite(self.x)

    def predict(self, t: float) -> None:
        if self.initialised and math.isfinite(self.t) and t > self.t:
            self.P += self.q2 * (t - self.t)
        self.t = t

    def update(self, t: float, z: float) -> bool:
        """Predict to ``t`` and fuse ``z`` (NaN: predict only). Returns True when accepted."""
        self.predict(t)
        if not math.isfinite(z):
            return False
        if not self.initialised:
            self.x, self.P = float(z), self.r
            self.t_last_accept = t
            return True
        nu = z - self.x
        s = self.P + self.r
        if nu * nu > self.gate2 * s:
            self.n_rejected += 1
            self.n_rejected_in_row += 1
            if self.n_rejected_in_row >= self.reset_after:
                self.x, self.P = float(z), self.r
                self.n_rejected_in_row = 0
                self.t_last_accept = t
                return True
            return False
        k = self.P / s
        self.x += k * nu
        self.P *= 1.0 - k
        self.n_rejected_in_row = 0
        self.t_last_accept = t
        return True

    @property
    def sigma(self) -> float:
        return math.sqrt(self.P) if self.initialised else np.nan


def peak_rpm_sigma(peak_ratio, window_s: float, blades: int, scale: float):
    """1σ [RPM] of one FFT peak's RPM from its peak ratio q (peak magnitude over the band's
    median magnitude, the spectrum's amplitude signal-to-noise).

    A sinusoid's frequency estimated over a window of length T has an error of order the
    resolution 1/T divided by its amplitude SNR (Rife & Boorstyn: σ_f ∝ 1 / (T √(N·SNR)),
    and the peak over the noise floor is q ∝ √(N·SNR)), so

        σ_RPM = scale · 60 / (B · T · q),

    B the blades (RPM = 60 f_b / B). ``scale`` carries the window's and the peak search's
    constants and what else scales with 1/q in the events (``FrontendConfig.rpm_peak_sigma_scale``,
    fitted to the raw FFT errors on the tuning flights). NaN where q is not positive and finite."""
    q = np.asarray(peak_ratio, float)
    out = np.full(q.shape, np.nan)
    good = (q > 0) & (q < np.inf)  # NaN compares False
    out[good] = float(scale) * 60.0 / (int(blades) * float(window_s)) / q[good]
    return out


# ------------------------------------------------------------------ ROI binning


@numba.njit(cache=True, nogil=True)
def roi_tests(rois, n_rois):
    """(x0, y0, wx, wy, union box) of the inclusive ROI boxes ``rois[r] = (x0, y0, x1, y1)`` for
    :func:`_bin_roi_events`: box tests as unsigned offsets (x − x0 <= x1 − x0). Empty boxes
    (x0 > x1) get an x0 no coordinate's offset stays within its span from."""
    ux = np.array([1 << 30, 1 << 30, -1, -1], dtype=np.int64)
    x0 = np.empty(n_rois, np.uint64)
    y0 = np.empty(n_rois, np.uint64)
    wx = np.zeros(n_rois, np.uint64)
    wy = np.zeros(n_rois, np.uint64)
    for r in range(n_rois):
        if rois[r, 0] <= rois[r, 2] and rois[r, 1] <= rois[r, 3]:
            ux[0], ux[1] = min(ux[0], rois[r, 0]), min(ux[1], rois[r, 1])
            ux[2], ux[3] = max(ux[2], rois[r, 2]), max(ux[3], rois[r, 3])
            x0[r], y0[r] = np.uint64(rois[r, 0]), np.uint64(rois[r, 1])
            wx[r], wy[r] = np.uint64(rois[r, 2] - rois[r, 0]), np.uint64(rois[r, 3] - rois[r, 1])
        else:
            x0[r] = np.uint64(1 << 40)
            y0[r] = np.uint64(0)
    return x0, y0, wx, wy, ux


@numba.njit(cache=True, nogil=True)
def _bin_roi_events(ev, rois, n_rois, t0_us, b0, inv_bin_us, ring):
    """ring[r, (b0 + ⌊(t − t0)/Δ_b⌋) mod L] += 1 for every event inside ROI r = (x0, y0, x1, y1)
    (inclusive); ``t0_us`` is the start of ring bin ``b0``.

    Events in time order from ``t0_us`` on (a chunk's, as the frontend passes them): the bins'
    event ranges are found first (a binary search per bin), then four ROIs per pass count each
    range in registers with no test of time per event, added to the ring once per bin (the same
    integers as :func:`_bin_roi_events_any_order`, which takes any other input: 5.5 -> 4.8 ns
    per event in a replay of `validation`, the order check included)."""
    n = ev.shape[0]
    in_order = n == 0 or ev[0].t >= t0_us
    for i in range(1, n):
        if ev[i].t < ev[i - 1].t:
            in_order = False
            break
    if not in_order:
        _bin_roi_events_any_order(ev, rois, n_rois, t0_us, b0, inv_bin_us, ring)
        return
    x0, y0, wx, wy, _ = roi_tests(rois, n_rois)
    L = ring.shape[1]
    bin_us = np.int64(round(1.0 / inv_bin_us))
    # (first event, end, ring column) of each non-empty bin
    seg = np.empty((min(n, (ev[n - 1].t - t0_us) // bin_us + 1) if n else 0, 3), dtype=np.int64)
    n_seg = 0
    i = 0
    while i < n:
        k = (ev[i].t - t0_us) // bin_us
        edge = t0_us + (k + 1) * bin_us
        lo, hi = i + 1, n  # first index at or after edge
        while lo < hi:
            mid = (lo + hi) >> 1
            if ev[mid].t < edge:
                lo = mid + 1
            else:
                hi = mid
        seg[n_seg, 0], seg[n_seg, 1], seg[n_seg, 2] = i, lo, (b0 + k) % L
        n_seg += 1
        i = lo
    for g in range(0, n_rois, 4):
        r0, r1, r2, r3 = g, min(g + 1, n_rois - 1), min(g + 2, n_rois - 1), min(g + 3, n_rois - 1)
        # a group of fewer than four repeats its last ROI; the repeats are not written back
        ax0, ax1, ax2, ax3 = x0[r0], x0[r1], x0[r2], x0[r3]
        ay0, ay1, ay2, ay3 = y0[r0], y0[r1], y0[r2], y0[r3]
        wx0, wx1, wx2, wx3 = wx[r0], wx[r1], wx[r2], wx[r3]
        wy0, wy1, wy2, wy3 = wy[r0], wy[r1], wy[r2], wy[r3]
        n_g = min(4, n_rois - g)
        for q in range(n_seg):
            c0 = c1 = c2 = c3 = 0
            for i in range(seg[q, 0], seg[q, 1]):
                xu = np.uint64(ev[i].x)
                yu = np.uint64(ev[i].y)
                c0 += ((xu - ax0) <= wx0) & ((yu - ay0) <= wy0)
                c1 += ((xu - ax1) <= wx1) & ((yu - ay1) <= wy1)
                c2 += ((xu - ax2) <= wx2) & ((yu - ay2) <= wy2)
                c3 += ((xu - ax3) <= wx3) & ((yu - ay3) <= wy3)
            b = seg[q, 2]
            ring[r0, b] += c0
            if n_g > 1:
                ring[r1, b] += c1
            if n_g > 2:
                ring[r2, b] += c2
            if n_g > 3:
                ring[r3, b] += c3


@numba.njit(cache=True, nogil=True)
def _bin_roi_events_any_order(ev, rois, n_rois, t0_us, b0, inv_bin_us, ring):
    """ring[r, (b0 + ⌊(t − t0)/Δ_b⌋) mod L] += 1 for every event inside ROI r = (x0, y0, x1, y1)
    (inclusive); ``t0_us`` is the start of ring bin ``b0``.

    Four ROIs per pass over the events, each counted in a register for the current bin (the
    events come in time order; a bin is flushed when an event passes its end) and tested as
    unsigned offsets added as 0 or 1: which propeller an event belongs to is a coin flip for
    the branch predictor, and counts kept in the ring itself serialise on memory. No test of
    the ROIs' union box first (its branch cost more than the four box tests it skipped: 7.7 ->
    6.2 ns per event on validation). An event earlier than the current bin (out of order) is
    counted on its own.
    """
    x0, y0, wx, wy, _ = roi_tests(rois, n_rois)
    L = ring.shape[1]
    bin_us = np.int64(round(1.0 / inv_bin_us))
    for g in range(0, n_rois, 4):
        r0, r1, r2, r3 = g, min(g + 1, n_rois - 1), min(g + 2, n_rois - 1), min(g + 3, n_rois - 1)
        # a group of fewer than four repeats its last ROI; the repeats are not written back
        ax0, ax1, ax2, ax3 = x0[r0], x0[r1], x0[r2], x0[r3]
        ay0, ay1, ay2, ay3 = y0[r0], y0[r1], y0[r2], y0[r3]
        wx0, wx1, wx2, wx3 = wx[r0], wx[r1], wx[r2], wx[r3]
        wy0, wy1, wy2, wy3 = wy[r0], wy[r1], wy[r2], wy[r3]
        n_g = min(4, n_rois - g)
        c0 = c1 = c2 = c3 = 0
        b = b0
        edge = t0_us + bin_us
        for i in range(ev.shape[0]):
            xi = np.int64(ev[i].x)
            yi = np.int64(ev[i].y)
            t = ev[i].t
            xu = np.uint64(xi)
            yu = np.uint64(yi)
            if t < edge - bin_us:  # out of order: its own bin
                bb = b0 + (t - t0_us) // bin_us
                bb = bb % L
                ring[r0, bb] += ((xu - ax0) <= wx0) & ((yu - ay0) <= wy0)
                if n_g > 1:
                    ring[r1, bb] += ((xu - ax1) <= wx1) & ((yu - ay1) <= wy1)
                if n_g > 2:
                    ring[r2, bb] += ((xu - ax2) <= wx2) & ((yu - ay2) <= wy2)
                if n_g > 3:
                    ring[r3, bb] += ((xu - ax3) <= wx3) & ((yu - ay3) <= wy3)
                continue
            if t >= edge:
                ring[r0, b] += c0
                if n_g > 1:
                    ring[r1, b] += c1
                if n_g > 2:
                    ring[r2, b] += c2
                if n_g > 3:
                    ring[r3, b] += c3
                c0 = c1 = c2 = c3 = 0
                k = (t - edge) // bin_us + 1
                edge += k * bin_us
                b = (b + k) % L
            c0 += ((xu - ax0) <= wx0) & ((yu - ay0) <= wy0)
            c1 += ((xu - ax1) <= wx1) & ((yu - ay1) <= wy1)
            c2 += ((xu - ax2) <= wx2) & ((yu - ay2) <= wy2)
            c3 += ((xu - ax3) <= wx3) & ((yu - ay3) <= wy3)
        ring[r0, b] += c0
        if n_g > 1:
            ring[r1, b] += c1
        if n_g > 2:
            ring[r2, b] += c2
        if n_g > 3:
            ring[r3, b] += c3


def sub_quadrant_roi(row, centre_px: np.ndarray, prop_id: int) -> tuple[int, int, int, int]:
    """Inclusive pixel box (x0, y0, x1, y1): the quadrant of the detection's bounding box on the
    side away from the quadrotor centre (the ID's canonical quadrant when the centre is unknown)."""
    return sub_quadrant_rois(row, centre_px, prop_id)[0]


_AROUND = ((1, 1), (0, 1), (0, 0), (1, 0))  # (right, down) of consecutive quadrants around the hub


def sub_quadrant_rois(row, centre_px: np.ndarray, prop_id: int) -> list[tuple[int, int, int, int]]:
    """The four quadrants of the detection's bounding box, split at its middle, as inclusive
    disjoint pixel boxes in order around the hub, starting with the outer one (away from the
    quadrotor centre; the ID's canonical quadrant when the centre is unknown)."""
    x0, y0, x1, y1 = int(row["bbox_x0"]), int(row["bbox_y0"]), int(row["bbox_x1"]), int(row["bbox_y1"])
    # Split at the box's middle, not at the event centroid: a disk whose blades fired only where
    # they contrast with the ground has its centroid off the hub, its extent is still the disk's.
    u, v = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    if np.all(np.isfinite(centre_px)) and (u != centre_px[0] or v != centre_px[1]):
        right, down = u >= centre_px[0], v >= centre_px[1]
    else:
        right, down = prop_id in (1, 4), prop_id in (3, 4)
    ui, vi = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
    start = _AROUND.index((int(right), int(down)))
    boxes = []
    for q in range(4):
        r, d = _AROUND[(start + q) % 4]
        xa, xb = (ui, x1) if r else (x0, ui - 1)
        ya, yb = (vi, y1) if d else (y0, vi - 1)
        boxes.append((xa, ya, xb, yb))
    return boxes


@numba.njit(cache=True, nogil=True)
def roi_boxes(prop_id, x0, y0, x1, y1, cx, cy, rings_per_prop, width, height, n_props):
    """:func:`sub_quadrant_rois` of every tracked row at once, clipped to the ``width`` x
    ``height`` sensor: (boxes (n_props · rings_per_prop, 4) with ring p · k + q the q-th box of
    propeller index p = prop_id − 1 (empty, x0 > x1, for untracked propellers), covered
    (n_props,) bool). Same arithmetic as the Python function."""
    k = rings_per_prop
    box = np.full((n_props * k, 4), -1, dtype=np.int64)
    box[:, 0] = 1
    box[:, 1] = 1
    cover = np.zeros(n_props, dtype=np.bool_)
    centre_known = np.isfinite(cx) and np.isfinite(cy)
    for i in range(prop_id.shape[0]):
        pid = np.int64(prop_id[i])
        p = pid - 1
        bx0, by0, bx1, by1 = np.int64(x0[i]), np.int64(y0[i]), np.int64(x1[i]), np.int64(y1[i])
        u = 0.5 * (bx0 + bx1)
        v = 0.5 * (by0 + by1)
        if centre_known and (u != cx or v != cy):
            right, down = u >= cx, v >= cy
        else:
            right, down = pid == 1 or pid == 4, pid == 3 or pid == 4
        ui = np.int64(np.floor(u + 0.5))
        vi = np.int64(np.floor(v + 0.5))
        # position of (right, down) in _AROUND = ((1, 1), (0, 1), (0, 0), (1, 0))
        start = (0 if down else 3) if right else (1 if down else 2)
        for q in range(k):
            a = (start + q) % 4
            r = a == 0 or a == 3
            d = a == 0 or a == 1
            xa, xb = (ui, bx1) if r else (bx0, ui - 1)
            ya, yb = (vi, by1) if d else (by0, vi - 1)
            box[p * k + q, 0] = max(xa, 0)
            box[p * k + q, 1] = max(ya, 0)
            box[p * k + q, 2] = min(xb, width - 1)
            box[p * k + q, 3] = min(yb, height - 1)
        cover[p] = True
    return box, cover


@numba.njit(cache=True, nogil=True)
def _open_bins(ring, covered, clear_from, clear_to, b_first, b_last, cover, k):
    """Zero the ring columns of absolute bins [clear_from, clear_to) (every column when that
    spans the ring), then mark bins [b_first, b_last] covered for the rings of the propellers
    with ``cover[p]`` (rings p · k .. p · k + k − 1)."""
    n_rings, L = ring.shape
    if clear_to - clear_from >= L:
        ring[:, :] = 0.0
        covered[:, :] = False
    else:
        for b in range(clear_from, clear_to):
            col = b % L
            for r in range(n_rings):
                ring[r, col] = 0.0
                covered[r, col] = False
    for p in range(cover.shape[0]):
        if cover[p]:
            for b in range(b_first, b_last + 1):
                col = b % L
                for q in range(k):
                    covered[p * k + q, col] = True


@numba.njit(cache=True, nogil=True)
def _window_signals(ring, covered, props, e, n_window, min_events, hann, linear):
    """The N = ``n_window`` bins before absolute bin ``e`` of ring ``props[i]`` (one ring per
    propeller), kept when all were covered and they hold at least ``min_events`` events, as
    :func:`_detrended_hann` rows: (signals (m, N), index into ``props`` of each row)."""
    L = ring.shape[1]
    m = props.shape[0]
    counts = np.empty((m, n_window))
    usable = np.empty(m, dtype=np.int64)
    n_use = 0
    for i in range(m):
        r = props[i]
        ok = True
        total = 0.0
        for j in range(n_window):
            col = (e - n_window + j) % L
            ok = ok and covered[r, col]
            counts[n_use, j] = ring[r, col]
            total += ring[r, col]
        if ok and total >= min_events:
            usable[n_use] = i
            n_use += 1
    return _detrended_hann(counts[:n_use], hann, linear), usable[:n_use]


def quadrant_combined_spectrum(X: np.ndarray, blades: int) -> np.ndarray:
    """|X| of four quadrant signals combined coherently at the blade-passage frequency.

    Quadrant q (in order around the hub) sees the blade pattern a quarter turn after quadrant
    q − 1; at the blade-passage frequency f_b = B / T_rot that is a phase of ±πB/2 (sign: the
    spin direction), at harmonic h of it ±hπB/2. So Σ_q X_q e^{±iπBq/2} adds the four lines in
    phase, four times the events of one quadrant, while a whole-disk sum (all weights 1)
    would cancel them. Both spin signs are tried and the larger magnitude kept per frequency.
    With B a multiple of 4 the weights are all 1; the four powers are then summed instead.
    """
    if blades % 4 == 0:
        return np.sqrt((np.abs(X) ** 2).sum(axis=0))
    w = np.exp(1j * np.pi * blades * np.arange(4) / 2.0)
    plus = np.abs((X * w[:, None]).sum(axis=0))
    minus = np.abs((X * np.conj(w)[:, None]).sum(axis=0))
    return np.maximum(plus, minus)


class RpmBank:
    """Count rings, spectra and Kalman filters of propellers 1..4, carried across chunks."""

    def __init__(self, blades: int, bin_us: int, window_ms: float, method: str = "refined", zero_pad: int = 8,
                 rpm_min: float = 1500.0, rpm_max: float = 15000.0, min_window_events: int = 300,
                 min_peak_ratio: float = 4.0, kf_q: float = 3000.0, kf_r: float = 15.0, kf_gate: float = 5.0,
                 kf_reset_after: int = 5, n_props: int = 4, roi: str = "quadrants", peak_sigma_scale: float = 2.5):
        self.blades = int(blades)
        self.peak_sigma_scale = float(peak_sigma_scale)  # σ of a raw RPM from its peak ratio (peak_rpm_sigma)
        self.bin_us = int(bin_us)
        self.n_window = max(int(round(window_ms * 1000.0 / self.bin_us)), 8)
        self.window_s = self.n_window * self.bin_us * 1e-6
        self.method = method
        self.zero_pad = int(zero_pad) if method == "refined" else 1
        self.f_lo = rpm_min * self.blades / 60.0
        self.f_hi = rpm_max * self.blades / 60.0
        self.min_window_events = int(min_window_events)
        self.min_peak_ratio = float(min_peak_ratio)
        self.n_props = int(n_props)
        self.roi = roi
        self.rings_per_prop = 4 if roi == "quadrants" else 1
        self.n_rings = self.n_props * self.rings_per_prop
        self.L = self.n_window + 1024  # room for a chunk of up to 1024 bins beyond the window
        self.ring = np.zeros((self.n_rings, self.L))
        self.covered = np.zeros((self.n_rings, self.L), dtype=bool)
        self._zeroed_upto: int | None = None  # first absolute bin not yet cleared
        self.kf = [RpmKalman(kf_q, kf_r, kf_gate, kf_reset_after) for _ in range(self.n_props)]
        # The zero-padded FFT input, its tail zero for good: rfft of it is rfft(x, n=n_fft) without
        # numpy padding a new array per call.
        self._padded = np.zeros((self.n_props, self.n_window * self.zero_pad))

    @property
    def latency_s(self) -> float:
        """t_avail − t_s of every estimate: half the window."""
        return 0.5 * self.window_s

    def _open(self, t_start_us: int, t_end_us: int, cover: np.ndarray) -> tuple[int, int]:
        """Clear the ring bins a chunk opens and mark them covered for the propellers with
        ``cover[p]``; returns (first, last) absolute bin of the chunk."""
        b_first = t_start_us // self.bin_us
        b_last = max((t_end_us - 1) // self.bin_us, b_first)
        if b_last - b_first + 1 > self.L - self.n_window:
            raise ValueError(f"chunk of {t_end_us - t_start_us} µs is too long for the RPM ring")
        if self._zeroed_upto is None:
            self._zeroed_upto = b_first
        clear_from = clear_to = 0
        if b_last + 1 > self._zeroed_upto:
            clear_from, clear_to = max(self._zeroed_upto, b_last + 1 - self.L), b_last + 1
            self._zeroed_upto = b_last + 1
        _open_bins(self.ring, self.covered, clear_from, clear_to, b_first, b_last, cover, self.rings_per_prop)
        return b_first, b_last

    def begin_chunk(self, t_start_us: int, t_end_us: int, rois: dict[int, list]):
        """Open the bins of a chunk and mark its ROIs' propellers covered (``rois``: prop index
        0.. -> list of ``rings_per_prop`` inclusive boxes, or one box). Returns the arguments
        (boxes, t0_us, b0, 1/Δ_b, ring) with which :func:`_bin_roi_events` counts its events."""
        box = np.full((self.n_rings if rois else 0, 4), -1, dtype=np.int64)
        box[:, 0] = box[:, 1] = 1  # empty: x0 > x1
        cover = np.zeros(self.n_props, dtype=np.bool_)
        k = self.rings_per_prop
        for p, boxes in rois.items():
            boxes = [boxes] if np.ndim(boxes) == 1 else list(boxes)
            for q, b in enumerate(boxes[:k]):
                box[p * k + q] = b
            cover[p] = True
        b_first, _ = self._open(t_start_us, t_end_us, cover)
        return box, np.int64(b_first * self.bin_us), np.int64(b_first % self.L), 1.0 / self.bin_us, self.ring

    def add_chunk(self, t_start_us: int, t_end_us: int, events: np.ndarray, rois: dict[int, list]) -> None:
        """Count this chunk's events in each ROI (``rois`` as :meth:`begin_chunk`)."""
        box, t0_us, b0, inv_bin_us, ring = self.begin_chunk(t_start_us, t_end_us, rois)
        if len(box) and len(events):
            _bin_roi_events(events, box, len(box), t0_us, b0, inv_bin_us, ring)

    def add_chunk_boxes(self, t_start_us: int, t_end_us: int, events: np.ndarray, box: np.ndarray,
                        cover: np.ndarray) -> None:
        """:meth:`add_chunk` with the boxes of every ring and the covered propellers as arrays
        (as :func:`roi_boxes` gives them)."""
        b_first, _ = self._open(t_start_us, t_end_us, cover)
        if cover.any() and len(events):
            _bin_roi_events(events, box, len(box), np.int64(b_first * self.bin_us), np.int64(b_first % self.L),
                            1.0 / self.bin_us, self.ring)

    def window(self, p: int, t_end_us: int) -> tuple[np.ndarray, bool]:
        """Counts (rings_per_prop, N) of the N complete bins before ``t_end_us`` of propeller
        index ``p`` and whether its ROIs covered them all."""
        counts, covered = self.windows([p], t_end_us)
        return counts[0], bool(covered[0])

    def windows(self, props: list[int], t_end_us: int) -> tuple[np.ndarray, np.ndarray]:
        """Counts (len(props), rings_per_prop, N) of the N complete bins before ``t_end_us`` of
        each propeller index in ``props`` and whether its ROIs covered them all (one gather)."""
        e = t_end_us // self.bin_us
        k = self.rings_per_prop
        cols = np.arange(e - self.n_window, e) % self.L
        rings = (np.asarray(props, dtype=np.int64)[:, None] * k + np.arange(k)).ravel()
        counts = self.ring[rings[:, None], cols].reshape(len(props), k, self.n_window)
        covered = self.covered[rings[:, None], cols].reshape(len(props), -1).all(axis=1)
        return counts, covered

    def measure(self, p: int, t_end_us: int) -> tuple[float, float, float]:
        """(t_s window centre, t_avail_s window end, raw RPM or NaN) of propeller index ``p``."""
        t_c, t_a, raw, _ = self.measure_all([p], t_end_us)
        return t_c, t_a, float(raw[0])

    def measure_all(self, props: list[int], t_end_us: int) -> tuple[float, float, np.ndarray, np.ndarray]:
        """Window centre, window end [s], the raw RPM (NaN: no valid peak) of each index in
        ``props`` and its 1σ [RPM] (:func:`peak_rpm_sigma` of the peak ratio; NaN without a peak)."""
        e = t_end_us // self.bin_us
        t_avail = e * self.bin_us * 1e-6
        t_centre = t_avail - 0.5 * self.window_s
        raw = np.full(len(props), np.nan)
        ratio = np.full(len(props), np.nan)
        if props:
            self._peaks(props, e, raw, ratio)
        return t_centre, t_avail, raw, peak_rpm_sigma(ratio, self.window_s, self.blades, self.peak_sigma_scale)

    def _peaks(self, props: list[int], e: int, raw: np.ndarray, ratio: np.ndarray) -> None:
        """Into ``raw`` and ``ratio``: the raw RPM and the peak ratio of each index in ``props``
        for the window ending at bin ``e`` (left NaN without a valid peak)."""
        refined = self.method == "refined"
        bin_s = self.bin_us * 1e-6
        if self.rings_per_prop == 1:
            # One FFT call for every propeller with a usable window (the per-call overhead of
            # numpy's detrend / window / rfft dominates at four rows of a few hundred bins).
            # The same windowing, rfft and peak search as dominant_frequencies, the gather and
            # the detrend in one compiled call.
            x, usable = _window_signals(self.ring, self.covered, np.asarray(props, dtype=np.int64), np.int64(e),
                                        self.n_window, float(self.min_window_events), _hann(self.n_window), refined)
            if len(usable) and self.n_window >= 8:
                n_fft = self.n_window * self.zero_pad
                if len(usable) <= len(self._padded):
                    padded = self._padded[: len(usable)]
                    padded[:, : self.n_window] = x
                    X = np.fft.rfft(padded, axis=-1)
                else:  # more rows than propellers (a caller's repeated indices)
                    X = np.fft.rfft(x, n=n_fft, axis=-1)
                df = 1.0 / (n_fft * bin_s)
                k_lo = max(int(np.ceil(self.f_lo / df)), 1)
                k_hi = min(int(np.floor(self.f_hi / df)), X.shape[1] - 2)
                if k_hi > k_lo:
                    ks, _, ratios = _band_peaks(X, k_lo, k_hi, self.zero_pad, refined, refined, SUBHARMONIC_RATIO)
                    for i, kb, q in zip(usable.tolist(), ks.tolist(), ratios.tolist()):
                        f_hz = kb * df
                        if math.isfinite(f_hz) and q >= self.min_peak_ratio:
                            raw[i] = 60.0 * f_hz / self.blades
                            ratio[i] = q
            return
        for i, p in enumerate(props):
            counts, covered = self.window(p, e * self.bin_us)
            if not covered or counts.sum() < self.min_window_events:
                continue
            c = detrend(counts)
            X = np.fft.rfft(c * _hann(self.n_window), n=self.n_window * self.zero_pad, axis=1)
            pk = peak_of_magnitude(quadrant_combined_spectrum(X, self.blades), bin_s, self.n_window * self.zero_pad,
                                   self.f_lo, self.f_hi, self.zero_pad, refined, refined, refined)
            if np.isfinite(pk.f_hz) and pk.peak_ratio >= self.min_peak_ratio:
                raw[i] = 60.0 * pk.f_hz / self.blades
                ratio[i] = pk.peak_ratio
