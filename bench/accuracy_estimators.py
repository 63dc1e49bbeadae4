"""Estimator accuracy on the simulator's scenarios with synthetic frontend measurements.

The simulator's dynamics (no events rendered) give the truth; the measurements follow the
frontend's error model (tests/factors/synthetic_flight.py): depth-anisotropic position noise
along the camera ray (σ_lat = 0.01 Z, σ_depth = 0.03 Z²), b_z noise 5° per axis, RPM 1%
noise over a 100 ms window (causal for kf and fixed-lag, centre-stamped for batch).

    .venv/bin/python bench/accuracy_estimators.py [--scenarios a,b] [--duration 20] [--lag 0.5]

Variants: ``batch:window`` is told the RPM's 100 ms window (RPM-window factors; the others
take the RPM as instantaneous at the chunk); ``batch:paper-rot`` uses the paper's
ω = k ΔΩ² rate model in the graph instead of the torque model.

Prints RMSE per axis (after the paper's 0.3 s warm-up), the fraction of samples whose
8-dof NEES is inside the 95% χ² band, and each smoother's gain over the KF.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "factors"))

import synthetic_flight as sf  # noqa: E402

import factors  # noqa: E402
from factors import GraphModel, NoiseParams  # noqa: E402

COLS = ["px", "py", "pz", "vx", "vy", "vz", "roll_deg", "pitch_deg"]
TEST_SCENARIOS = ["hover_gusts", "lateral_sweep", "aggressive_lateral", "climb_descent", "yaw_turns"]
VARIANTS = {  # name: (back-end, graph model, tell the estimator the RPM window)
    "kf": ("kf", None, False),
    "fixed-lag": ("fixed-lag", None, False),
    "batch": ("batch", None, False),
    "batch:window": ("batch", None, True),
    "batch:paper-rot": ("batch", GraphModel(rotation="paper"), False),
}


def run(variant: str, causal, centre, lag_s: float, noise: NoiseParams) -> tuple[dict, float]:
    backend, model, window = VARIANTS[variant]
    fl = centre if backend == "batch" else causal
    est = factors.make_estimator(backend, fl.vehicle, noise, lag_s=lag_s, model=model)
    start = time.perf_counter()
    for inp in fl.inputs(window=window):
        est.push(inp)
    out = est.finish()
    wall = time.perf_counter() - start
    assert len(out) == len(fl.t_s) and np.isfinite(np.column_stack([out[c] for c in COLS])).all()
    return sf.estimate_errors(out, causal), wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", default=",".join(TEST_SCENARIOS), help="comma-separated (default: the test set)")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per scenario (default: 20)")
    ap.add_argument("--lag", type=float, default=0.5, help="fixed-lag window [s] (default: 0.5)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated of {', '.join(VARIANTS)}")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    # The synthetic frontend's errors are white with exactly their stated covariance: the noise
    # it was tuned with, not the defaults (tuned through the real frontend, see NoiseParams).
    noise = sf.synthetic_noise(robust_huber_k=0.0)  # white Gaussian errors: no tails for a robust loss to cut
    variants = args.variants.split(",")
    agg = {v: [] for v in variants}
    for sc in args.scenarios.split(","):
        causal, centre = sf.sim_flight(sc, duration_s=args.duration, seed=args.seed)
        print(f"\n== {sc} ({args.duration:g} s)")
        print(f"{'':16s}" + "".join(f"{c:>10s}" for c in COLS) + f"{'NEES%':>8s}{'wall s':>8s}")
        res = {}
        for v in variants:
            e, wall = run(v, causal, centre, args.lag, noise)
            res[v] = e
            agg[v].append(e)
            print(f"{v:16s}" + "".join(f"{e[c]:10.3f}" for c in COLS) + f"{100 * e['nees_in_band']:8.1f}{wall:8.2f}")
        for v in variants:
            if v != "kf" and "kf" in res:
                gain = [100 * (1 - res[v][c] / res["kf"][c]) for c in COLS]
                print(f"{'gain ' + v:16s}" + "".join(f"{g:9.0f}%" for g in gain))
    print("\n== mean over scenarios")
    for v in variants:
        m = {c: np.mean([e[c] for e in agg[v]]) for c in COLS + ["nees_in_band"]}
        print(f"{v:16s}" + "".join(f"{m[c]:10.3f}" for c in COLS) + f"{100 * m['nees_in_band']:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
