"""How far from 95 % a consistent estimator's NEES-in-band share falls on one short flight.

Usage (a simulated log and its frontend output per pair, as for ``tune_estimators.py``)::

    .venv/bin/python bench/nees_spread.py LOG FE_DIR [LOG FE_DIR ...] [--backends kf,fixed-lag,batch]
                                         [--lag 0.5] [--draws 1000] [--threshold 90] [--seed 0]
                                         [--window 1.0] [--window-draws 20]

A back-end's errors are correlated in time (a smoother's over seconds), so a flight of 20 s
holds far fewer independent NEES samples than its 2000 chunks. For each flight and back-end
this runs the back-end with the current ``NoiseParams()`` defaults, whitens its position–
velocity error by its own full covariance (``eval.metrics.whitened_error``) and draws
``--draws`` Gaussian surrogates with each whitened component's power spectrum but unit
variance (``eval.metrics.consistent_in_band_shares``): errors exactly as slow as the real ones,
from an estimator that is consistent by construction. It prints the observed share, the
surrogates' mean, 5th percentile and the probability that they fall below ``--threshold``, and
at the end the probability that a consistent estimator clears the threshold on every flight
and back-end at once (the draws taken as independent between them).

Two more columns say what a constant fix of the covariance could reach
(``eval.metrics.reshaped_in_band``, fitted on the flight itself with hindsight, so no back-end
can apply it): ``scaled``, every covariance multiplied by one factor; ``shaped``, a full 6×6
correction of each axis's scale and of their correlations. Where even ``shaped`` stays below
the threshold, the mismatch changes along the flight.

Three more say whether it is the σ's *size* that strays, at the time scale ``--window``
(``eval.metrics.window_check``, with ``--window-draws`` surrogates of each kind, drawn from a
generator of their own so the columns above do not move with them): ``win``, the share in band
once every window's covariance is scaled by its own factor with hindsight, and ``win0``, the same
of a consistent estimator's errors as slow (a window's own factor flatters slow errors, so
``win0`` is near 98 % for a smoother's, not 95 %). ``win`` near ``win0``: the errors' shape is
right and what is wrong is their size; ``win`` below it: the shape (the axes' balance, their
correlations) is wrong too. ``excess``, the sd of log λ_w (λ_w the window's mean NEES over 6)
beyond that of the same errors made stationary (their sizes and cross-spectra kept): how far the
stated variance strays from the errors' own size from window to window within the flight. On
consistent errors as slow as a smoother's (17 flights of 20 s, AR(1) with τ 0.5–2 s, with and
without a lagged position–velocity correlation) the pooled excess variance is −0.012 ± 0.002 and
0.000 ± 0.001, so ``excess`` reads 0 there. At the end, per back-end, that excess pooled over the
flights, the level about which it strays (``eval.metrics.pooled_level``: each flight's mean log
λ_w less the consistent surrogates'), and the in-band share a log-normal factor of that sd about
each flight's level would leave (``eval.metrics.lognormal_scale_in_band``; at the right level
90 % needs an excess of at most about 0.38, a σ within ×1.21 of the errors' size).

The spread is an estimate: the periodogram of one flight is a noisy power spectrum, and an
estimator that is inconsistent in places (its errors too large in some stretches, too small in
others) has a whitened error whose slow part the surrogates keep.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import tune_estimators as T  # noqa: E402

import factors  # noqa: E402
from eval import metrics as M  # noqa: E402
from propsense.errors import run_script  # noqa: E402


def sd_of(excess_variance: float) -> float:
    """√ of an excess variance (0 where the surrogates scatter more; NaN stays NaN)."""
    return float(np.sqrt(max(excess_variance, 0.0))) if np.isfinite(excess_variance) else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", help="LOG_DIR FE_DIR pairs (flight log, its frontend output)")
    ap.add_argument("--backends", default="kf,fixed-lag,batch", help="comma-separated back-ends (default: all)")
    ap.add_argument("--lag", type=float, default=0.5, help="fixed-lag window [s] (default: 0.5)")
    ap.add_argument("--draws", type=int, default=1000, help="surrogate flights per back-end (default: 1000)")
    ap.add_argument("--threshold", type=float, default=90.0, help="the in-band share to clear [%%] (default: 90)")
    ap.add_argument("--seed", type=int, default=0, help="random seed of the surrogates (default: 0)")
    ap.add_argument("--window", type=float, default=1.0,
                    help="window [s] of the win, win0 and excess columns (default: 1.0)")
    ap.add_argument("--window-draws", type=int, default=20,
                    help="surrogate flights per back-end for those columns (default: 20)")
    args = ap.parse_args(argv)
    if len(args.pairs) % 2:
        ap.error("give LOG_DIR FE_DIR pairs")
    if args.draws < 10:
        ap.error("--draws must be at least 10")
    if not args.window > 0:
        ap.error(f"--window must be positive, got {args.window:g}")
    if args.window_draws < 2:
        ap.error("--window-draws must be at least 2")
    window_rng = np.random.default_rng([args.seed, 1])
    rng = np.random.default_rng(args.seed)
    backends = tuple(b.strip() for b in args.backends.split(",") if b.strip())
    unknown = [b for b in backends if b not in factors.BACKENDS]
    if unknown or not backends:
        ap.error(f"--backends: unknown back-end {unknown[0] if unknown else '(none)'!r}; choose from {', '.join(factors.BACKENDS)}")
    noise = factors.NoiseParams()
    print(f"{'flight':<24} {'back-end':<10} {'observed':>8} {'consistent: mean':>17} {'p5':>6} "
          f"{'P(<' + format(args.threshold, 'g') + ' %)':>10} {'scaled':>7} {'shaped':>7} {'win':>7} {'win0':>7} "
          f"{'excess':>7}")
    p_clear_all = 1.0
    observed_all, mean_all, shaped_all = [], [], []
    checks = {b: [] for b in backends}  # per back-end, each flight's eval.metrics.WindowCheck
    for log_dir, fe_dir in zip(args.pairs[::2], args.pairs[1::2]):
        seq = T.load(Path(log_dir), Path(fe_dir))
        for b, r in T.run_all(seq, noise, backends, lag_s=args.lag).items():
            shares = M.consistent_in_band_shares(r.whitened, args.draws, rng=rng)
            below = float(np.mean(shares < args.threshold))
            p_clear_all *= 1.0 - below
            observed_all.append(r.nees_in_band_pct)
            mean_all.append(float(np.mean(shares)))
            scaled, shaped = M.reshaped_in_band(r.whitened)
            shaped_all.append(shaped)
            c = M.window_check(r.whitened, r.t_s, args.window, args.window_draws, window_rng)
            checks[b].append(c)
            print(f"{seq.name:<24} {b:<10} {r.nees_in_band_pct:7.1f}% {np.mean(shares):16.1f}% "
                  f"{np.percentile(shares, 5):5.1f}% {100 * below:9.1f}% {scaled:6.1f}% {shaped:6.1f}% "
                  f"{c.in_band:6.1f}% {np.mean(c.consistent_in_band):6.1f}% {sd_of(c.excess_variance):7.2f}")
            sys.stdout.flush()
    all_checks = [c for cs in checks.values() for c in cs]
    print(f"mean over {len(observed_all)}: observed {np.mean(observed_all):.1f} %, consistent {np.mean(mean_all):.1f} %, "
          f"constant shape fix {np.nanmean(shaped_all):.1f} % ({int(np.sum(np.asarray(shaped_all) < args.threshold))} "
          f"below {args.threshold:g} %), every {args.window:g} s window fixed "
          f"{np.nanmean([c.in_band for c in all_checks]):.1f} % (consistent errors as slow: "
          f"{np.nanmean([np.mean(c.consistent_in_band) for c in all_checks]):.1f} %)")
    for b, cs in checks.items():
        n_windows = sum(c.log_ratio.size for c in cs)
        if n_windows < 2:
            continue
        ex = sd_of(M.pooled_excess_variance(cs))
        levels = [c.level for c in cs if np.isfinite(c.level)]
        alone = np.mean([M.lognormal_scale_in_band(6, ex, mean_log_variance=lv) for lv in levels])
        print(f"{b}: over {n_windows} windows of {args.window:g} s the stated variance strays from the errors' size by "
              f"an sd of {ex:.2f} in log within a flight (sigma x{np.exp(ex / 2):.2f}), about a level of "
              f"{np.exp(np.median(levels)):.2f} of it (median flight; {np.exp(min(levels)):.2f}-{np.exp(max(levels)):.2f}); "
              f"that alone leaves {alone:.1f} % in band ({M.lognormal_scale_in_band(6, ex):.1f} % at the right level)")
    print(f"probability that a consistent estimator clears {args.threshold:g} % on all {len(observed_all)} at once: "
          f"{100 * p_clear_all:.1f} %")
    return 0


if __name__ == "__main__":
    run_script(main, "nees_spread.py")
