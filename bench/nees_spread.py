"""How far from 95 % a consistent estimator's NEES-in-band share falls on one short flight.

Usage (a simulated log and its frontend output per pair, as for ``tune_estimators.py``)::

    .venv/bin/python bench/nees_spread.py LOG FE_DIR [LOG FE_DIR ...] [--backends kf,fixed-lag,batch]
                                         [--lag 0.5] [--draws 1000] [--threshold 90] [--seed 0]
                                         [--window 1.0]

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

Two more say whether it is the σ's *size* that changes, at the time scale ``--window``:
``win``, every window's covariance scaled by its own factor with hindsight
(``eval.metrics.window_rescaled_in_band``; near 95 % when the errors' shape is right and only
their size strays); ``excess``, how far the stated variance strays from the errors' own size
from window to window beyond the scatter a consistent estimator with errors as slow would show
(``eval.metrics.window_scale_spread``: the sd of log λ_w, λ_w the window's mean NEES over 6,
less the surrogates' in quadrature). At the end, per back-end and pooled over the flights, that
excess as a factor on σ and the in-band share a log-normal factor of that size alone would cost
(``eval.metrics.lognormal_scale_in_band``; 90 % needs an excess of at most about 0.38, a σ
within ×1.21 of the errors' size).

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


def excess_sd(obs: np.ndarray, sur: np.ndarray) -> float:
    """√(sd_obs² − sd_sur²) of two sets of log λ_w (0 when the surrogates scatter more; NaN
    when either has fewer than two)."""
    if len(obs) < 2 or len(sur) < 2:
        return float("nan")
    return float(np.sqrt(max(np.var(obs) - np.var(sur), 0.0)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", help="LOG_DIR FE_DIR pairs (flight log, its frontend output)")
    ap.add_argument("--backends", default="kf,fixed-lag,batch", help="comma-separated back-ends (default: all)")
    ap.add_argument("--lag", type=float, default=0.5, help="fixed-lag window [s] (default: 0.5)")
    ap.add_argument("--draws", type=int, default=1000, help="surrogate flights per back-end (default: 1000)")
    ap.add_argument("--threshold", type=float, default=90.0, help="the in-band share to clear [%%] (default: 90)")
    ap.add_argument("--seed", type=int, default=0, help="random seed of the surrogates (default: 0)")
    ap.add_argument("--window", type=float, default=1.0,
                    help="window [s] of the win and excess columns (default: 1.0)")
    args = ap.parse_args(argv)
    if len(args.pairs) % 2:
        ap.error("give LOG_DIR FE_DIR pairs")
    if args.draws < 10:
        ap.error("--draws must be at least 10")
    if not args.window > 0:
        ap.error(f"--window must be positive, got {args.window:g}")
    rng = np.random.default_rng(args.seed)
    backends = tuple(b.strip() for b in args.backends.split(",") if b.strip())
    unknown = [b for b in backends if b not in factors.BACKENDS]
    if unknown or not backends:
        ap.error(f"--backends: unknown back-end {unknown[0] if unknown else '(none)'!r}; choose from {', '.join(factors.BACKENDS)}")
    noise = factors.NoiseParams()
    print(f"{'flight':<24} {'back-end':<10} {'observed':>8} {'consistent: mean':>17} {'p5':>6} "
          f"{'P(<' + format(args.threshold, 'g') + ' %)':>10} {'scaled':>7} {'shaped':>7} {'win':>7} {'excess':>7}")
    p_clear_all = 1.0
    observed_all, mean_all, shaped_all, window_all = [], [], [], []
    log_ratios = {b: ([], []) for b in backends}  # per back-end: observed, surrogates' log λ_w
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
            win = M.window_rescaled_in_band(r.whitened, r.t_s, args.window)
            window_all.append(win)
            obs, sur = M.window_scale_spread(r.whitened, r.t_s, args.window, rng=rng)
            log_ratios[b][0].append(obs)
            log_ratios[b][1].append(sur)
            print(f"{seq.name:<24} {b:<10} {r.nees_in_band_pct:7.1f}% {np.mean(shares):16.1f}% "
                  f"{np.percentile(shares, 5):5.1f}% {100 * below:9.1f}% {scaled:6.1f}% {shaped:6.1f}% "
                  f"{win:6.1f}% {excess_sd(obs, sur):7.2f}")
            sys.stdout.flush()
    print(f"mean over {len(observed_all)}: observed {np.mean(observed_all):.1f} %, consistent {np.mean(mean_all):.1f} %, "
          f"constant shape fix {np.nanmean(shaped_all):.1f} % ({int(np.sum(np.asarray(shaped_all) < args.threshold))} "
          f"below {args.threshold:g} %), every {args.window:g} s window fixed {np.nanmean(window_all):.1f} %")
    for b, (obs, sur) in log_ratios.items():
        obs, sur = np.concatenate(obs), np.concatenate(sur)
        ex = excess_sd(obs, sur)
        print(f"{b}: over {len(obs)} windows of {args.window:g} s the stated variance strays from the errors' size by "
              f"an sd of {ex:.2f} in log (sigma x{np.exp(ex / 2):.2f}; median {np.exp(np.median(obs)):.2f} of it); "
              f"that alone leaves {M.lognormal_scale_in_band(6, ex):.1f} % in band")
    print(f"probability that a consistent estimator clears {args.threshold:g} % on all {len(observed_all)} at once: "
          f"{100 * p_clear_all:.1f} %")
    return 0


if __name__ == "__main__":
    run_script(main, "nees_spread.py")
