"""Error metrics of the paper's Section IV, as pure functions on arrays.

Every function takes the estimate and the ground truth already aligned sample by sample
(ground truth interpolated to the estimate's times, see :mod:`eval.sequence`) and ignores
samples where either is non-finite. An empty input gives NaN, never an exception: a
back-end that produced nothing evaluable is reported as missing, not as zero error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

#: Samples before ``t_start + WARMUP_S`` are not evaluated: the RPM Kalman filter is seeded
#: from its first measurement and the sliding window needs to fill (paper, Section IV-E).
WARMUP_S = 0.3
#: Width of the windowed-error bins W_k = [k, k+1) (paper, eq. of Section IV-C), seconds.
WINDOW_S = 1.0


def _finite_pair(estimate, truth) -> tuple[np.ndarray, np.ndarray]:
    e = np.asarray(estimate, float).ravel()
    g = np.asarray(truth, float).ravel()
    if e.shape != g.shape:
        raise ValueError(f"estimate and truth differ in length ({e.size} vs {g.size})")
    ok = np.isfinite(e) & np.isfinite(g)
    return e[ok], g[ok]


def mae(estimate, truth) -> float:
    """Mean absolute error (1/N) Σ |x̂_i − x_i|."""
    e, g = _finite_pair(estimate, truth)
    return float(np.mean(np.abs(e - g))) if e.size else float("nan")


def rmse(estimate, truth) -> float:
    """Root mean square error sqrt((1/N) Σ (x̂_i − x_i)²)."""
    e, g = _finite_pair(estimate, truth)
    return float(np.sqrt(np.mean((e - g) ** 2))) if e.size else float("nan")


def mape(estimate, truth) -> float:
    """Mean absolute percentage error 100 · (1/N) Σ |x̂_i − x_i| / |x_i|, in percent.

    Samples whose truth is zero carry no defined relative error and are left out.
    """
    e, g = _finite_pair(estimate, truth)
    nz = g != 0
    if not nz.any():
        return float("nan")
    return float(100.0 * np.mean(np.abs(e[nz] - g[nz]) / np.abs(g[nz])))


def median_p95(abs_error) -> tuple[float, float]:
    """Median and 95th percentile of absolute errors (finite values only; NaN when none)."""
    e = np.asarray(abs_error, float)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return float("nan"), float("nan")
    return float(np.median(e)), float(np.percentile(e, 95))


def pearson(estimate, truth) -> float:
    """Pearson correlation coefficient of estimate and truth; NaN when either is constant."""
    e, g = _finite_pair(estimate, truth)
    if e.size < 2:
        return float("nan")
    de, dg = e - e.mean(), g - g.mean()
    den = np.sqrt(np.sum(de * de) * np.sum(dg * dg))
    if den <= 0 or not np.isfinite(den):
        return float("nan")
    return float(np.clip(np.sum(de * dg) / den, -1.0, 1.0))


def angle_error_deg(estimate_deg, truth_deg) -> np.ndarray:
    """Signed angle difference wrapped to [−180, 180) degrees."""
    d = np.asarray(estimate_deg, float) - np.asarray(truth_deg, float)
    return (d + 180.0) % 360.0 - 180.0


@dataclass
class WindowedError:
    """Mean absolute error per time bin: ``value[k]`` over ``[edges[k], edges[k+1])``."""

    edges_s: np.ndarray  # (K+1,) bin edges relative to the sequence start [s]
    value: np.ndarray  # (K,) mean |error| in each bin, NaN for an empty bin
    count: np.ndarray  # (K,) samples per bin

    @property
    def centres_s(self) -> np.ndarray:
        return 0.5 * (self.edges_s[:-1] + self.edges_s[1:])


def windowed_error(t_s, error, t_start_s: float = 0.0, window_s: float = WINDOW_S,
                   t_end_s: float | None = None) -> WindowedError:
    """The paper's windowed error ē_p(k) = (1/|W_k|) Σ_{t∈W_k} |Ω_est,p(t) − Ω_gt,p(t)|.

    Bins W_k = [k·w, (k+1)·w) on the time since ``t_start_s``; bins run up to the last
    sample (or ``t_end_s``, later samples dropped), the last bin closed. Non-finite errors
    are dropped; an empty bin is NaN.
    """
    t = np.asarray(t_s, float).ravel() - t_start_s
    a = np.abs(np.asarray(error, float).ravel())
    ok = np.isfinite(t) & np.isfinite(a) & (t >= 0)
    t, a = t[ok], a[ok]
    end = (t_end_s - t_start_s) if t_end_s is not None else (t.max() if t.size else 0.0)
    keep = t <= end + 1e-9
    t, a = t[keep], a[keep]
    # The last bin is closed so that a sample exactly at the end does not open a bin of its own.
    n_bins = max(int(np.ceil(end / window_s - 1e-9)), 1)
    edges = np.arange(n_bins + 1) * window_s
    k = np.minimum((t // window_s).astype(int), n_bins - 1)
    count = np.bincount(k, minlength=n_bins)
    total = np.bincount(k, weights=a, minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        value = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return WindowedError(edges, value, count)


def chi2_band(dof: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided ``confidence`` interval of a χ² variable with ``dof`` degrees of freedom."""
    alpha = 1.0 - confidence
    return float(stats.chi2.ppf(alpha / 2, dof)), float(stats.chi2.ppf(1 - alpha / 2, dof))


def nees(error: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared with a diagonal covariance.

    ε_i = Σ_j (e_ij / σ_ij)² over the state components j (rows are samples). Rows with a
    non-finite error or a non-positive or non-finite σ are NaN.
    """
    e = np.atleast_2d(np.asarray(error, float))
    s = np.atleast_2d(np.asarray(sigma, float))
    if e.shape != s.shape:
        raise ValueError(f"error and sigma shapes differ ({e.shape} vs {s.shape})")
    bad = ~(np.isfinite(e).all(axis=1) & np.isfinite(s).all(axis=1) & (s > 0).all(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.sum((e / np.where(s > 0, s, 1.0)) ** 2, axis=1)
    out[bad] = np.nan
    return out


def whitened_error(error: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """y_i = L_i⁻¹ e_i with P_i = L_i L_iᵀ (Cholesky) for each sample's full covariance (N, d, d):
    independent N(0, 1) components when the estimator is consistent, and ε_i = |y_i|². Rows
    with a non-finite error or covariance, or a covariance that is not positive definite, are NaN."""
    e = np.atleast_2d(np.asarray(error, float))
    C = np.asarray(cov, float).reshape(len(e), e.shape[1], e.shape[1])
    out = np.full(e.shape, np.nan)
    ok = np.isfinite(e).all(axis=1) & np.isfinite(C).all(axis=(1, 2))
    if not ok.any():
        return out
    Cs = 0.5 * (C[ok] + np.swapaxes(C[ok], 1, 2))
    pd = np.ones(len(Cs), bool)
    try:
        L = np.linalg.cholesky(Cs)
    except np.linalg.LinAlgError:  # some sample is not positive definite: find which, one by one
        L = np.zeros_like(Cs)
        for k, Ck in enumerate(Cs):
            try:
                L[k] = np.linalg.cholesky(Ck)
            except np.linalg.LinAlgError:
                pd[k] = False
    y = np.full((int(ok.sum()), e.shape[1]), np.nan)
    if pd.any():
        y[pd] = np.linalg.solve(L[pd], e[ok][pd][..., None])[..., 0]
    out[ok] = y
    return out


def nees_full(error: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared ε_i = e_iᵀ P_i⁻¹ e_i with the full covariance
    (N, d, d) of each sample. Rows with a non-finite error or covariance, or a covariance that
    is not positive definite, are NaN."""
    return nees_of_whitened(whitened_error(error, cov))


def nees_of_whitened(whitened: np.ndarray) -> np.ndarray:
    """ε_i = |y_i|² of :func:`whitened_error` rows; NaN where the row is."""
    y = np.atleast_2d(np.asarray(whitened, float))
    out = np.sum(y * y, axis=1)
    out[~np.isfinite(y).all(axis=1)] = np.nan
    return out


def consistent_in_band_shares(whitened: np.ndarray, n_draws: int = 1000, confidence: float = 0.95,
                              rng: np.random.Generator | None = None) -> np.ndarray:
    """In-band shares [%] that a *consistent* estimator with the same error correlation in time
    would score over the same number of samples: the spread to expect of :func:`nees_in_band`
    on one flight.

    Each whitened component (a column of :func:`whitened_error`, its finite rows in order) is
    scaled to unit RMS and its periodogram |Y_k|² taken as the power spectrum of a stationary
    Gaussian process; ``n_draws`` realisations are drawn (complex Gaussian Fourier coefficients
    of variance |Y_k|², so each realisation's variance is 1 on average, not exactly), their
    NEES Σ_j s_j² summed over the independent components, and the share inside the two-sided
    χ²(d) band returned per draw. White errors give the binomial spread, √(p(1 − p)/N); errors
    correlated over n samples, about √n times more: an estimator whose errors are right in size
    but slow still scores far from 95 % on a short flight.
    """
    y = np.asarray(whitened, float)
    y = y[np.isfinite(y).all(axis=1)]
    if len(y) < 2:
        return np.full(n_draws, np.nan)
    rng = np.random.default_rng() if rng is None else rng
    n, d = y.shape
    lo, hi = chi2_band(d, confidence)
    shares = np.empty(n_draws)
    for k, s in enumerate(stationary_surrogates(y, n_draws, rng)):
        e = np.sum(s * s, axis=1)
        shares[k] = 100.0 * np.mean((e >= lo) & (e <= hi))
    return shares


def stationary_surrogates(whitened: np.ndarray, n_draws: int, rng: np.random.Generator, keep_cross: bool = False):
    """Yield ``n_draws`` stationary Gaussian series (n, d) with the rows' spectra.

    Default: each column scaled to unit RMS, its periodogram |Y_k|² taken as its spectrum,
    complex Gaussian Fourier coefficients of variance |Y_k|² drawn for each column on its own (the
    DC and, for even n, Nyquist terms real): what a consistent estimator's whitened error with the
    same correlation in time looks like, its axes independent (:func:`consistent_in_band_shares`,
    :func:`window_check`). ``keep_cross``: the rows' own coefficients Y_k, unscaled, times one
    complex Gaussian factor per frequency shared by every column, which keeps each column's size
    and every cross-spectrum (an error's lagged correlation between axes, as a position's and its
    velocity's): the same errors made stationary, their size no longer changing along the flight
    (:func:`window_check`). ``whitened``: finite rows only, in time order."""
    y = np.asarray(whitened, float)
    n, d = y.shape
    if keep_cross:
        # the rows and their mirror image: a periodic series with no jump from its end to its
        # start, whose spectrum is not widened by one (a circular surrogate's would be: faster)
        Y = np.fft.rfft(np.concatenate([y, y[::-1]]), axis=0)  # (n + 1, d)
        for _ in range(n_draws):
            g = (rng.standard_normal(len(Y)) + 1j * rng.standard_normal(len(Y))) / np.sqrt(2.0)
            g[0], g[-1] = rng.standard_normal(), rng.standard_normal()
            yield np.fft.irfft(Y * g[:, None], n=2 * n, axis=0)[:n]
        return
    y = y / np.sqrt(np.mean(y * y, axis=0))
    amp = np.abs(np.fft.rfft(y, axis=0))  # (n//2 + 1, d)
    for _ in range(n_draws):
        coef = amp * (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape)) / np.sqrt(2.0)
        # the DC and (even n) Nyquist terms are real: their variance |Y_k|² in one real part
        coef[0] = amp[0] * rng.standard_normal(d)
        if n % 2 == 0:
            coef[-1] = amp[-1] * rng.standard_normal(d)
        yield np.fft.irfft(coef, n=n, axis=0)


def window_variance_ratios(whitened: np.ndarray, t_s: np.ndarray, window_s: float, min_fill: float = 0.8
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The error's variance against the stated covariance, window by window: λ_w = mean |y|² / d
    over the finite rows of each ``window_s`` window (from the first row's time), so λ_w = 1 where
    the covariance is right in size there.

    Returns ``(label, ratio, full)``: each finite row's window index (−1 for non-finite rows),
    λ_w per window, and which windows hold at least ``min_fill`` of the fullest one's rows (a
    partial window's λ is noisier)."""
    y = np.atleast_2d(np.asarray(whitened, float))
    t = np.asarray(t_s, float).ravel()
    if len(t) != len(y):
        raise ValueError(f"{len(y)} whitened rows but {len(t)} times")
    if not window_s > 0:
        raise ValueError(f"window_s must be positive, got {window_s}")
    ok = np.isfinite(y).all(axis=1) & np.isfinite(t)
    label = np.full(len(y), -1)
    if not ok.any():
        return label, np.zeros(0), np.zeros(0, bool)
    k = np.floor((t[ok] - t[ok].min()) / window_s).astype(int)
    _, label[ok] = np.unique(k, return_inverse=True)
    count = np.bincount(label[ok])
    e = np.sum(y[ok] ** 2, axis=1)
    ratio = np.bincount(label[ok], weights=e) / (count * y.shape[1])
    return label, ratio, count >= min_fill * count.max()


@dataclass(frozen=True)
class WindowCheck:
    """:func:`window_check` of one flight: the error's size against the stated covariance window
    by window, observed and in two kinds of :func:`stationary_surrogates`. Only the windows
    holding at least ``min_fill`` of the fullest one's rows count.

    ``log_ratio`` (K,) log λ_w of the windows; ``in_band`` the share [%] inside the χ² band once
    every window's NEES is divided by its own λ_w (its covariance scaled by one factor fitted on
    it with hindsight). ``consistent_log_ratio`` (n_draws, K) and ``consistent_in_band``
    (n_draws,): the same of a consistent estimator whose errors are as slow (each axis's spectrum,
    unit size, axes independent). A window's own factor flatters slow errors (few independent
    samples per window), so ``in_band`` is read against ``consistent_in_band``, not against 95 %:
    below it, the errors' shape (their axes' balance and correlations) is wrong, not only their
    size. ``stationary_log_ratio`` (n_draws, K): log λ_w of the observed errors made stationary
    (their sizes and cross-spectra kept), the scatter of log λ_w when the size does not change
    along the flight."""

    log_ratio: np.ndarray
    in_band: float
    consistent_log_ratio: np.ndarray
    consistent_in_band: np.ndarray
    stationary_log_ratio: np.ndarray

    @property
    def excess_variance(self) -> float:
        """var(log λ_w) observed less that of the stationary surrogates (each about its own mean,
        averaged over the draws): how much the stated variance strays from the errors' own size
        from window to window beyond the scatter of errors as slow whose size stays put (a
        log-normal factor of that variance; :func:`lognormal_scale_in_band`). NaN with fewer than
        two windows."""
        return pooled_excess_variance([self])

    @property
    def level(self) -> float:
        """mean log λ_w observed less the consistent surrogates' (whose mean is below 0 by
        Jensen's inequality): the log of the typical window's error variance over the stated
        one. NaN without windows."""
        return pooled_level([self])


def pooled_excess_variance(checks: list[WindowCheck]) -> float:
    """:attr:`WindowCheck.excess_variance` of several flights, each flight's weighted by its
    windows: the straying within flights (a level that differs between flights is
    :func:`pooled_level`'s, flight by flight). NaN without a flight of two windows."""
    num = den = 0.0
    for c in checks:
        k = c.log_ratio.size
        if k >= 2 and c.stationary_log_ratio.size:
            num += k * (float(np.var(c.log_ratio)) - float(np.mean(np.var(c.stationary_log_ratio, axis=1))))
            den += k
    return num / den if den else float("nan")


def pooled_level(checks: list[WindowCheck]) -> float:
    """:attr:`WindowCheck.level` of several flights' windows pooled; NaN without windows."""
    obs = np.concatenate([c.log_ratio for c in checks]) if checks else np.zeros(0)
    sur = np.concatenate([c.consistent_log_ratio for c in checks], axis=1) if checks else np.zeros((0, 0))
    if obs.size == 0 or sur.size == 0:
        return float("nan")
    return float(np.mean(obs) - np.mean(sur))


def window_check(whitened: np.ndarray, t_s: np.ndarray, window_s: float, n_draws: int = 20,
                 rng: np.random.Generator | None = None, confidence: float = 0.95, min_fill: float = 0.8) -> WindowCheck:
    """:class:`WindowCheck` of whitened rows (:func:`whitened_error`, in time order) cut into
    ``window_s`` windows (:func:`window_variance_ratios`), with ``n_draws`` surrogates of each
    kind (:func:`stationary_surrogates`) of the finite rows cut into the same windows."""
    y = np.atleast_2d(np.asarray(whitened, float))
    t = np.asarray(t_s, float).ravel()
    ok = window_variance_ratios(y, t, window_s, min_fill)[0] >= 0
    if ok.sum() < 2:
        empty = np.zeros((n_draws, 0))
        return WindowCheck(np.zeros(0), float("nan"), empty, np.full(n_draws, np.nan), empty)
    rng = np.random.default_rng() if rng is None else rng
    lo, hi = chi2_band(y.shape[1], confidence)

    def windows(rows: np.ndarray) -> tuple[np.ndarray, float]:
        label, ratio, full = window_variance_ratios(rows, t[ok], window_s, min_fill)
        keep = full[label]
        scaled = np.sum(rows[keep] ** 2, axis=1) / ratio[label[keep]]
        return np.log(ratio[full]), float(100.0 * np.mean((scaled >= lo) & (scaled <= hi)))

    obs = windows(y[ok])
    consistent = [windows(s) for s in stationary_surrogates(y[ok], n_draws, rng)]
    stationary = [windows(s)[0] for s in stationary_surrogates(y[ok], n_draws, rng, keep_cross=True)]
    k = len(obs[0])
    return WindowCheck(obs[0], obs[1], np.array([r for r, _ in consistent]).reshape(n_draws, k),
                       np.array([b for _, b in consistent]), np.array(stationary).reshape(n_draws, k))


def lognormal_scale_in_band(dof: int, sd_log_variance: float, confidence: float = 0.95, n_nodes: int = 64,
                            mean_log_variance: float = 0.0) -> float:
    """Expected in-band share [%] of an estimator whose errors are Gaussian with the stated
    covariance times a factor λ, log λ ~ N(``mean_log_variance``, ``sd_log_variance``²): at mean 0
    right in size in the median, off by a factor e^{±sd/2} in σ from place to place.
    P(lo/λ ≤ χ²(dof) ≤ hi/λ) averaged over λ by Gauss–Hermite quadrature (``n_nodes``).
    100·confidence at mean and sd 0; about 90 % at sd 0.38 for six degrees of freedom (a σ off
    by ×1.21, 1σ)."""
    if sd_log_variance < 0:
        raise ValueError(f"sd_log_variance must be >= 0, got {sd_log_variance}")
    lo, hi = chi2_band(dof, confidence)
    x, w = np.polynomial.hermite_e.hermegauss(n_nodes)  # ∫ f(x) e^{−x²/2} dx
    lam = np.exp(mean_log_variance + sd_log_variance * x)
    p = stats.chi2.cdf(hi / lam, dof) - stats.chi2.cdf(lo / lam, dof)
    return float(100.0 * np.sum(w * p) / np.sum(w))


def reshaped_in_band(whitened: np.ndarray, confidence: float = 0.95) -> tuple[float, float]:
    """In-band shares [%] after the best *constant* correction of the covariance, fitted with
    hindsight to the flight itself: (one scale, a full d×d shape).

    For whitened rows y (:func:`whitened_error`), one scale divides y by √(mean|y|² / d) (every
    covariance multiplied by the flight's mean NEES over d); the full shape re-whitens by
    A = mean(y yᵀ), y' = chol(A)⁻¹ y (every P_i replaced by L_i A L_iᵀ: a per-flight fix of
    each axis's scale and of the correlations between them). An estimator whose covariance is
    wrong by the same factor all flight scores about 95 % after it; what the shape correction
    does not recover is a mismatch that changes along the flight (errors too large in some
    stretches and too small in others) or a non-Gaussian error. No back-end can apply it online:
    it is a diagnostic of where the shortfall lies, not a calibration. NaN without two finite
    rows."""
    y = np.atleast_2d(np.asarray(whitened, float))
    y = y[np.isfinite(y).all(axis=1)]
    n, d = y.shape
    if n < 2:
        return float("nan"), float("nan")
    lo, hi = chi2_band(d, confidence)
    e = np.sum(y * y, axis=1)
    scaled = e * d / np.mean(e)
    A = y.T @ y / n
    try:
        z = np.linalg.solve(np.linalg.cholesky(A), y.T).T
    except np.linalg.LinAlgError:  # a component identically zero: only the scale is defined
        return float(100.0 * np.mean((scaled >= lo) & (scaled <= hi))), float("nan")
    shaped = np.sum(z * z, axis=1)
    return (float(100.0 * np.mean((scaled >= lo) & (scaled <= hi))),
            float(100.0 * np.mean((shaped >= lo) & (shaped <= hi))))


def nees_in_band(nees_values, dof: int, confidence: float = 0.95) -> float:
    """Percentage of NEES samples inside the two-sided ``confidence`` χ²(dof) interval.

    A consistent filter puts about ``100·confidence`` % of its samples inside the band;
    fewer with most samples above it means over-confident σ, below it under-confident.
    """
    v = np.asarray(nees_values, float).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan")
    lo, hi = chi2_band(dof, confidence)
    return float(100.0 * np.mean((v >= lo) & (v <= hi)))


def nees_band_sides(nees_values, dof: int, confidence: float = 0.95) -> tuple[float, float]:
    """Percentages of the finite NEES samples below and above the two-sided ``confidence`` χ²(dof)
    interval (:func:`chi2_band`), the complement of :func:`nees_in_band` split by side. A
    consistent estimator leaves (1 − confidence) / 2 of its samples on each side; more below
    means its σ are too wide (under-confident), more above too narrow (over-confident)."""
    v = np.asarray(nees_values, float).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan")
    lo, hi = chi2_band(dof, confidence)
    return float(100.0 * np.mean(v < lo)), float(100.0 * np.mean(v > hi))


def normalised_error_rms(error: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Per column, the RMS of error / σ over the rows where both are finite and σ > 0 (NaN for
    a column without such a row): 1 where the stated σ match the errors, below 1 where they are
    too wide, above where too narrow. Rows are samples, columns state components."""
    e = np.atleast_2d(np.asarray(error, float))
    s = np.atleast_2d(np.asarray(sigma, float))
    if e.shape != s.shape:
        raise ValueError(f"error and sigma must have the same shape, got {e.shape} and {s.shape}")
    ok = np.isfinite(e) & np.isfinite(s) & (s > 0)
    z2 = np.where(ok, (np.where(ok, e, 0.0) / np.where(ok, s, 1.0)) ** 2, 0.0)
    n = ok.sum(axis=0)
    return np.where(n > 0, np.sqrt(z2.sum(axis=0) / np.maximum(n, 1)), np.nan)


def mean_std(values) -> tuple[float, float]:
    """Mean and population standard deviation (ddof = 0) of the finite values.

    The paper's "mean ± std over sequences" uses ddof = 0: its Table III rows reproduce
    e.g. 0.30 ± 0.35 m from the five per-sequence x RMSEs only with ddof = 0.
    """
    v = np.asarray(values, float).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std())


def standard_error(values) -> float:
    """Standard error of the mean of the finite values, std (ddof = 1) / √n: how far the mean
    over these sequences may sit from the mean over many more like them (NaN with fewer than
    two). Beside the paper's population std, which says how the sequences differ."""
    v = np.asarray(values, float).ravel()
    v = v[np.isfinite(v)]
    if v.size < 2:
        return float("nan")
    return float(v.std(ddof=1) / np.sqrt(v.size))


#: relative difference under which two RMSEs count as equal in :func:`rmse_ratios`' ``n_below``
RATIO_TIE = 1e-9


@dataclass(frozen=True)
class RatioSummary:
    """Per-axis RMSE ratios of one estimator against a reference over the same sequences.

    ``geo_mean`` the geometric mean over the sequences of RMSE / reference RMSE (a ratio's
    natural mean: 0.5 and 2 average to 1); ``worst`` the largest ratio; ``n_below`` the
    sequences where the ratio is under 1 by more than :data:`RATIO_TIE` (two RMSEs of the same
    errors summed in another order differ in their last bits: a tie, not a gain),
    ``n_below_30pct`` where it is at most 0.7; ``n`` the sequences with both RMSEs finite and
    positive (per axis)."""

    geo_mean: np.ndarray
    worst: np.ndarray
    n_below: np.ndarray
    n_below_30pct: np.ndarray
    n: np.ndarray


def rmse_ratios(rmse: np.ndarray, reference_rmse: np.ndarray) -> RatioSummary:
    """:class:`RatioSummary` of (sequences, axes) RMSEs against the reference's, row for row;
    a pair where either is missing (NaN), infinite or not positive is left out of that axis."""
    a = np.atleast_2d(np.asarray(rmse, float))
    b = np.atleast_2d(np.asarray(reference_rmse, float))
    if a.shape != b.shape:
        raise ValueError(f"rmse_ratios: shapes differ, {a.shape} and {b.shape}")
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = np.isfinite(a) & np.isfinite(b) & (a > 0) & (b > 0)
        r = np.where(ok, a / np.where(ok, b, 1.0), np.nan)
        n = ok.sum(axis=0)
        geo = np.where(n > 0, np.exp(np.nansum(np.log(r), axis=0) / np.maximum(n, 1)), np.nan)
    worst = np.array([np.max(r[ok[:, j], j]) if n[j] else np.nan for j in range(r.shape[1])])
    return RatioSummary(geo_mean=geo, worst=worst, n_below=np.sum(ok & (r < 1.0 - RATIO_TIE), axis=0),
                        n_below_30pct=np.sum(ok & (r <= 0.7), axis=0), n=n)


@dataclass
class RecallCurve:
    """Detection recall per observer–target distance bin."""

    edges_m: np.ndarray  # (K+1,)
    visible: np.ndarray  # (K,) motor-chunks whose hub is in the image
    detected: np.ndarray  # (K,) of those, detected

    @property
    def recall(self) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.visible > 0, self.detected / np.maximum(self.visible, 1), np.nan)

    @property
    def centres_m(self) -> np.ndarray:
        return 0.5 * (self.edges_m[:-1] + self.edges_m[1:])


def recall_by_distance(distance_m, detected, edges_m) -> RecallCurve:
    """Bin per-sample detection outcomes (bool) by distance; samples outside the edges drop."""
    d = np.asarray(distance_m, float).ravel()
    hit = np.asarray(detected, bool).ravel()
    edges = np.asarray(edges_m, float)
    k = np.searchsorted(edges, d, side="right") - 1
    # The last edge is inclusive so that the maximum distance lands in the last bin.
    k[d == edges[-1]] = len(edges) - 2
    ok = np.isfinite(d) & (k >= 0) & (k < len(edges) - 1)
    visible = np.bincount(k[ok], minlength=len(edges) - 1)
    found = np.bincount(k[ok], weights=hit[ok].astype(float), minlength=len(edges) - 1).astype(int)
    return RecallCurve(edges, visible, found)


def distance_bin_edges(distances_m, width_m: float | None = None, n_bins: int = 10) -> np.ndarray:
    """Bin edges covering the finite distances: fixed ``width_m`` or ``n_bins`` equal bins."""
    d = np.asarray(distances_m, float)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return np.array([0.0, 1.0])
    lo, hi = float(d.min()), float(d.max())
    if width_m:
        lo = np.floor(lo / width_m) * width_m
        n = max(int(np.ceil((hi - lo) / width_m)), 1)
        return lo + width_m * np.arange(n + 1)
    if hi - lo < 1e-6:
        return np.array([lo - 0.05, hi + 0.05])
    return np.linspace(lo, hi, n_bins + 1)


__all__ = [
    "WARMUP_S", "WINDOW_S", "mae", "rmse", "mape", "pearson", "angle_error_deg", "WindowedError",
    "standard_error", "RatioSummary", "rmse_ratios",
    "windowed_error", "chi2_band", "nees", "nees_in_band", "nees_band_sides", "normalised_error_rms", "mean_std", "RecallCurve",
    "recall_by_distance", "distance_bin_edges",
]
