"""How each back-end comes out of a hole in its input: the frontend's rows over a stretch of a
simulated flight taken away, and the estimates after it scored against the truth.

Usage (a simulated log and its frontend output, as for ``tune_estimators.py``)::

    .venv/bin/python bench/hole_consistency.py LOG FE_DIR [--hole 5.0 9.98] [--after 0.5]
        [--backends kf,fixed-lag,batch] [--lag 0.5]

The measurement rows stamped inside ``--hole`` (start, end [s]) are dropped. Two ways in:

- ``API``: the rows left pushed as they are (``propsense.estimation.run_backend``), so the step
  over the hole is one ``push``, which the back-ends take in sub-steps of a chunk without a
  measurement, the motor speeds held 0.1 s from each end and unknown between
  (``factors.backends._Estimator._push_substeps``);
- ``filled``: the table's holes filled first (``propsense.estimation.fill_chunk_holes``, as
  ``propsense run`` does), one invalid row per chunk whose motor speeds the RPM table still gives.

Printed per back-end and way: the largest |error| / σ per axis of position and velocity over the
``--after`` seconds after the hole (a consistent estimator stays within about 3–4 over a
half-second of correlated samples), and the error and σ of the first estimate after it.
Needs ground truth: simulated logs only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import tune_estimators as T  # noqa: E402

import factors  # noqa: E402
from propsense.errors import run_script  # noqa: E402
from propsense.estimation import fill_chunk_holes, run_backend  # noqa: E402

AXES = ("px", "py", "pz", "vx", "vy", "vz")


def after_hole(estimates: np.ndarray, truth: np.ndarray, hole_end_s: float, after_s: float) -> tuple:
    """(max |e|/σ per axis over ``after_s`` after the hole's last dropped row ``hole_end_s``, e and σ
    of the first estimate after it); ``truth`` (N, 6) aligned with ``estimates``."""
    t = estimates["t_s"].astype(float)
    window = (t > hole_end_s + 1e-9) & (t < hole_end_s + after_s)  # a filled row at the hole's last time is in it
    if not window.any():
        raise ValueError(f"no estimate within {after_s} s after the hole's end ({hole_end_s} s)")
    e = np.column_stack([estimates[c] for c in AXES]) - truth
    s = np.column_stack([estimates[f"{c}_sigma"] for c in AXES])
    first = int(np.flatnonzero(window)[0])
    return np.nanmax(np.abs(e[window] / s[window]), axis=0), e[first], s[first]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", type=Path, help="a simulated flight log (with ground truth)")
    ap.add_argument("fe_dir", type=Path, help="its frontend output (propsense frontend LOG --out FE_DIR)")
    ap.add_argument("--hole", type=float, nargs=2, default=(5.0, 9.98), metavar=("START", "END"),
                    help="the stretch [s] whose measurement rows are dropped (default: 5.0 9.98)")
    ap.add_argument("--after", type=float, default=0.5, help="seconds after the hole to score (default: 0.5)")
    ap.add_argument("--backends", default="kf,fixed-lag,batch", help="comma-separated back-ends (default: all)")
    ap.add_argument("--lag", type=float, default=0.5, help="fixed-lag window [s] (default: 0.5)")
    args = ap.parse_args(argv)
    start, end = args.hole
    if not end > start:
        ap.error(f"--hole: the end ({end}) must come after the start ({start})")
    if not args.after > 0:
        ap.error(f"--after must be > 0, got {args.after}")
    backends = [b.strip() for b in args.backends.split(",")]
    unknown = [b for b in backends if b not in factors.BACKENDS]
    if unknown:
        ap.error(f"--backends: {', '.join(map(repr, unknown))} not among {', '.join(factors.BACKENDS)}")
    seq = T.load(args.log, args.fe_dir)
    t = seq.measurements["t_s"].astype(float)
    inside = (t > start) & (t < end)
    if not inside.any():
        ap.error(f"--hole {start} {end}: no measurement row inside it ({t[0]:g}–{t[-1]:g} s in {args.fe_dir})")
    if not (t >= t[inside][-1] + 1e-9).any():
        ap.error(f"--hole {start} {end}: no measurement row after it to score ({t[0]:g}–{t[-1]:g} s in {args.fe_dir})")
    holed = seq.measurements[~inside]
    ways = {"API": holed, "filled": fill_chunk_holes(holed)}
    observer = seq.log.observer()
    print(f"{seq.name}: {int(inside.sum())} rows dropped, {t[inside][0]:.3f}–{t[inside][-1]:.3f} s; "
          f"max |e|/σ over {args.after:g} s after the hole ({', '.join(AXES)}), then the first estimate's e / σ")
    for backend in backends:
        for way, measurements in ways.items():
            run = run_backend(backend, seq.log.meta, observer, seq.rpm, seq.detections, measurements, lag_s=args.lag)
            est = run.estimates
            truth = seq.gt.state_at(est["t_s"].astype(float))
            zmax, e0, s0 = after_hole(est, np.column_stack([truth.p, truth.v]), float(t[inside][-1]), args.after)
            print(f"  {backend:9s} {way:6s} {len(est):5d} rows | max |e|/σ " + " ".join(f"{z:5.2f}" for z in zmax)
                  + " | first e/σ " + " ".join(f"{a:+.3f}/{b:.3f}" for a, b in zip(e0, s0)), flush=True)
    return 0


if __name__ == "__main__":
    run_script(main, "hole_consistency.py")
