"""Estimator speed: the three performance targets, with a baseline measured in the same run.

    .venv/bin/python bench/bench_estimators.py [--minutes 10] [--batch-seconds 60] [--lag 1.0]

Targets (issue 6): batch smoothing of a 60 s log at 100 Hz (6000 states) in ≤ 2 s;
fixed-lag with a 1 s lag ≤ 1.5 ms median and ≤ 5 ms p99 per 10 ms chunk, flat over a
10-minute log; KF ≤ 0.1 ms per chunk. The baseline is a plain numpy coupled KF step (the
6-state position KF and the 3-state orientation KF written the obvious way, about 40 µs on an
idle core of this machine class per findings.md); every figure is also given as a ratio to it,
which is what to compare across loaded machines. BLAS is pinned to one thread for both.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "factors"))

import synthetic_flight as sf  # noqa: E402

import factors  # noqa: E402
from factors import NoiseParams  # noqa: E402


def baseline_kf_steps(flight, noise: NoiseParams) -> np.ndarray:
    """Per-step wall time [s] of a plain numpy coupled KF (predict + both updates)."""
    m = flight.measurements
    Z = np.column_stack([m["px"], m["py"], m["pz"]])
    ZB = np.column_stack([m["bz_x"], m["bz_y"], m["bz_z"]])
    x, P = np.zeros(6), np.eye(6)
    b, Pb = np.array([0.0, 0.0, 1.0]), np.eye(3) * 0.04
    H = np.hstack([np.eye(3), np.zeros((3, 3))])
    Q = np.diag([noise.q_pos] * 3 + [noise.q_vel] * 3)
    R = np.diag([0.05**2, 0.05**2, 0.6**2])
    Rb = np.eye(3) * noise.sigma_bz**2
    g = np.array([0.0, 0.0, -9.81])
    cf_m = flight.vehicle.thrust_coefficient / flight.vehicle.mass_kg
    out = np.empty(len(flight.t_s))
    for k in range(len(flight.t_s)):
        t0 = time.perf_counter()
        dt = 0.01
        a = cf_m * np.sum(flight.omega_meas[k] ** 2) * b + g
        F = np.eye(6)
        F[:3, 3:] = np.eye(3) * dt
        x = F @ x + np.r_[0.5 * a * dt * dt, a * dt]
        P = F @ P @ F.T + Q * dt
        w = np.array([0.1, -0.1, 0.0])
        b = b + np.cross(w, b) * dt
        b /= np.linalg.norm(b)
        Pb = Pb + np.eye(3) * noise.q_bz * dt
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (Z[k] - H @ x)
        P = (np.eye(6) - K @ H) @ P
        Sb = Pb + Rb
        Kb = Pb @ np.linalg.inv(Sb)
        b = b + Kb @ (ZB[k] - b)
        Pb = (np.eye(3) - Kb) @ Pb
        out[k] = time.perf_counter() - t0
    return out


def ms(a) -> str:
    return f"{1e3 * np.median(a):.3f} ms median, {1e3 * np.percentile(a, 99):.3f} ms p99"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0, help="fixed-lag log length [min] (default: 10)")
    ap.add_argument("--batch-seconds", type=float, default=60.0, help="batch log length [s] (default: 60)")
    ap.add_argument("--lag", type=float, default=1.0, help="fixed-lag window [s] (default: 1.0)")
    args = ap.parse_args(argv)
    noise = NoiseParams()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

    short = sf.make_flight(duration_s=args.batch_seconds, seed=11)
    base = baseline_kf_steps(short, noise)
    base_med = float(np.median(base))
    print(f"baseline numpy KF step: {ms(base)}")

    est = factors.make_estimator("kf", short.vehicle, noise)
    for inp in short.inputs():
        est.push(inp)
    kf = np.array(est.timing.push_s)
    print(f"kf push:                {ms(kf)}  = {np.median(kf) / base_med:.1f}x baseline   "
          f"[target 0.1 ms: {'met' if np.median(kf) <= 1e-4 else 'NOT met'}]")

    est = factors.make_estimator("batch", short.vehicle, noise)
    t0 = time.perf_counter()
    for inp in short.inputs():
        est.push(inp)
    est.finish()
    total = time.perf_counter() - t0
    n = len(short.t_s)
    print(f"batch {n} states:      {total:.2f} s total ({est.solve_s:.2f} s solve, {est.iterations} GN iterations)"
          f" = {total / (base_med * n):.1f}x {n} baseline steps   [target 2 s: {'met' if total <= 2.0 else 'NOT met'}]")

    long = sf.make_flight(duration_s=60.0 * args.minutes, seed=12)
    est = factors.make_estimator("fixed-lag", long.vehicle, noise, lag_s=args.lag)
    t_start = time.perf_counter()
    for inp in long.inputs():
        est.push(inp)
    est.finish()
    fl = np.array(est.timing.push_s)
    per_min = int(round(60.0 / 0.01))
    first, last = fl[:per_min], fl[-per_min:]
    ok = np.median(fl) <= 1.5e-3 and np.percentile(fl, 99) <= 5e-3
    print(f"fixed-lag (lag {args.lag:g} s, {args.minutes:g} min, {time.perf_counter() - t_start:.0f} s wall):")
    print(f"  all:          {ms(fl)}  = {np.median(fl) / base_med:.1f}x / {np.percentile(fl, 99) / base_med:.1f}x baseline"
          f"   [target 1.5 / 5 ms: {'met' if ok else 'NOT met'}]")
    print(f"  first minute: {ms(first)}")
    print(f"  last minute:  {ms(last)}   (last/first median {np.median(last) / np.median(first):.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
