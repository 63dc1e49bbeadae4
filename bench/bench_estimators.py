"""Estimator speed: the three performance targets, with a baseline measured in the same run.

    .venv/bin/python bench/bench_estimators.py [--minutes 10] [--batch-seconds 60] [--lag 1.0]

Targets (issue 6): batch smoothing of a 60 s log at 100 Hz (6000 states) in ≤ 2 s;
fixed-lag with a 1 s lag ≤ 1.5 ms median and ≤ 5 ms p99 per 10 ms chunk, flat over a
10-minute log; KF ≤ 0.1 ms per chunk. The baseline is a plain numpy coupled KF step (the
6-state position KF and the 3-state orientation KF written the obvious way, about 40 µs on an
idle core of this machine class per findings.md); every figure is also given as a ratio to it,
which is what to compare across loaded machines. CPU time (``time.process_time``) is
reported beside wall time: on a shared machine it leaves out the turns other processes take.
BLAS is pinned to one thread for both. The default ``NoiseParams`` carry the measurement-bias
states (KF 12 + 6 states with the slow position bias; graph 25 per step with the
unmodelled-acceleration state); the KF is also timed on the paper's model (``NoiseParams.paper()``: 6 + 3 states). The KF and the fixed-lag get the
RPM's delay as ``propsense run`` gives it (half the causal FFT window), so the KF's staleness
term and the fixed-lag's re-stamped relinearisation are in the timings. Each back-end runs once on a 2 s flight first, so that
the compiled kernels' one-off loading (or, on a fresh checkout, compilation) is not timed.
The fixed-lag's chunks are also timed by what they did: neither relinearise nor read out, replace
step factors (relinearise; every 4th chunk), or read smoothed states out (every 10th). The
batch's memory is its peak resident set over the one before it (Linux: the peak is reset through
``/proc/self/clear_refs`` first; where that is refused, the line says so), per state.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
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


def baseline_kf_steps(flight, noise: NoiseParams, n: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-step wall and CPU time [s] of a plain numpy coupled KF (predict + both updates)."""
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
    n = len(flight.t_s) if n is None else min(n, len(flight.t_s))
    out = np.empty(n)
    cpu = np.empty(n)
    for k in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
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
        cpu[k] = time.process_time() - c0
    return out, cpu


def online_inputs(flight) -> list:
    """The flight's inputs as ``propsense run`` gives the causal back-ends: the RPM's delay
    (half its causal FFT window) set, so that the KF's staleness term and the fixed-lag's
    re-stamped relinearisation are timed too."""
    delay = 0.0 if flight.centre_stamped else 0.5 * flight.rpm_window_s
    return [dataclasses.replace(inp, rpm_delay_s=delay) for inp in flight.inputs()]


def ms(a) -> str:
    return f"{1e3 * np.median(a):.3f} ms median, {1e3 * np.percentile(a, 99):.3f} ms p99"


def _resident_mb(field: str) -> float:
    """``VmRSS`` (now) or ``VmHWM`` (peak) of this process [MB], from /proc/self/status (NaN elsewhere)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def _reset_peak_rss() -> bool:
    """Reset this process's peak resident set to the current one (Linux ≥ 4.0); False if refused."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return np.isfinite(_resident_mb("VmHWM"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0, help="fixed-lag log length [min] (default: 10)")
    ap.add_argument("--batch-seconds", type=float, default=60.0, help="batch log length [s] (default: 60)")
    ap.add_argument("--lag", type=float, default=1.0, help="fixed-lag window [s] (default: 1.0)")
    args = ap.parse_args(argv)
    noise = NoiseParams()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

    # Warm-up: the compiled (numba) kernels are loaded from their cache, or compiled on a fresh
    # checkout, at their first call; that one-off cost is not what the targets are about.
    warm = sf.make_flight(duration_s=2.0, seed=1)
    for backend in factors.BACKENDS:
        est = factors.make_estimator(backend, warm.vehicle, noise, lag_s=0.2)
        for inp in (warm.inputs() if backend == "batch" else online_inputs(warm)):
            est.push(inp)
        est.finish()

    short = sf.make_flight(duration_s=args.batch_seconds, seed=11)
    base, base_cpu = baseline_kf_steps(short, noise)
    base_med, base_cpu_med = float(np.median(base)), float(np.median(base_cpu))
    print(f"baseline numpy KF step: wall {ms(base)}; cpu {ms(base_cpu)}")

    for label, kf_noise in (("kf push", noise), ("kf push, paper model (no bias states)", noise.paper())):
        est = factors.make_estimator("kf", short.vehicle, kf_noise)
        for inp in online_inputs(short):
            est.push(inp)
        kf, kf_cpu = np.array(est.timing.push_s), np.array(est.timing.push_cpu_s)
        print(f"{label}:   wall {ms(kf)}; cpu {ms(kf_cpu)}  = {np.median(kf_cpu) / base_cpu_med:.2f}x baseline (cpu)"
              f"   [target 0.1 ms median: {'met' if np.median(kf_cpu) <= 1e-4 else 'NOT met'} (cpu)]")

    est = factors.make_estimator("batch", short.vehicle, noise)
    rss_before, peak_reset = _resident_mb("VmRSS"), _reset_peak_rss()
    t0, c0 = time.perf_counter(), time.process_time()
    for inp in short.inputs():
        est.push(inp)
    est.finish()
    total, total_cpu = time.perf_counter() - t0, time.process_time() - c0
    n = len(short.t_s)
    print(f"batch {n} states: wall {total:.2f} s, cpu {total_cpu:.2f} s ({est.iterations} Gauss-Newton iterations)"
          f" = {total_cpu / (base_cpu_med * n):.1f}x {n} baseline steps (cpu)   "
          f"[target 2 s: {'met' if total_cpu <= 2.0 else 'NOT met'} (cpu)]")
    if peak_reset:
        grown = _resident_mb("VmHWM") - rss_before
        print(f"batch memory: peak resident set {grown:.0f} MB above the one before it, {grown * 1024 / n:.1f} KB per state")
    else:
        print("batch memory: not measured (this system refuses to reset the peak resident set)")

    long = sf.make_flight(duration_s=60.0 * args.minutes, seed=12)
    inputs = online_inputs(long)
    est = factors.make_estimator("fixed-lag", long.vehicle, noise, lag_s=args.lag)
    kinds = _record_chunk_kinds(est)
    per_min = int(round(60.0 / 0.01))
    t_start = time.perf_counter()
    minute_base = []
    for m0 in range(0, len(inputs), per_min):
        for inp in inputs[m0:m0 + per_min]:
            est.push(inp)
        minute_base.append(float(np.median(baseline_kf_steps(short, noise, 300)[1])))
    est.finish()
    wall, cpu = np.array(est.timing.push_s), np.array(est.timing.push_cpu_s)
    ok = np.median(cpu) <= 1.5e-3 and np.percentile(cpu, 99) <= 5e-3
    print(f"fixed-lag (lag {args.lag:g} s, {args.minutes:g} min of log, {time.perf_counter() - t_start:.0f} s wall):")
    print(f"  all:   wall {ms(wall)}; cpu {ms(cpu)}   [target 1.5 / 5 ms: {'met' if ok else 'NOT met'} (cpu)]")
    for name, sl, b in (("first minute", slice(0, per_min), minute_base[0]),
                        ("last minute", slice(len(cpu) - per_min, len(cpu)), minute_base[-1])):
        print(f"  {name}: wall {ms(wall[sl])}; cpu {ms(cpu[sl])}; "
              f"median = {np.median(cpu[sl]) / b:.1f}x that minute's baseline (cpu)")
    print(f"  last/first minute median cpu: {np.median(cpu[-per_min:]) / np.median(cpu[:per_min]):.2f}")
    relin, emitted = np.array(kinds["relinearized"]), np.array(kinds["emitted"])
    for name, sel in (("neither relinearising nor reading out", (relin == 0) & (emitted == 0)),
                      ("relinearising", (relin > 0) & (emitted == 0)), ("reading out", emitted > 0)):
        if sel.any():
            print(f"  chunks {name} ({100 * sel.mean():.0f} %): cpu {ms(cpu[sel])}"
                  + (f", {relin[sel].mean():.1f} factors replaced on average" if name == "relinearising" else ""))
    return 0


def _record_chunk_kinds(est) -> dict:
    """Per push of the fixed-lag ``est``: how many step factors it replaced (relinearised) and
    how many smoothed states it read out, by wrapping its two methods that do so; for the
    bench's split of the per-chunk time by what the chunk did."""
    kinds = {"relinearized": [], "emitted": []}
    relinearize, emit, push = est._relinearize, est._emit, est.push
    current = {}

    def counted_relinearize(graph):
        remove, steps = relinearize(graph)
        current["relinearized"] = current.get("relinearized", 0) + len(remove)
        return remove, steps

    def counted_emit(until_t):
        n = len(est.smoothed)
        emit(until_t)
        current["emitted"] = current.get("emitted", 0) + len(est.smoothed) - n

    def counted_push(inp):
        current.clear()
        out = push(inp)
        kinds["relinearized"].append(current.get("relinearized", 0))
        kinds["emitted"].append(current.get("emitted", 0))
        return out

    est._relinearize, est._emit, est.push = counted_relinearize, counted_emit, counted_push
    return kinds


if __name__ == "__main__":
    sys.exit(main())
