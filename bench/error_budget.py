"""What limits each back-end's accuracy on a simulated flight: the same flight run again with one
frontend output at a time replaced by the simulator's truth.

Usage (a simulated log and its frontend output, as for ``tune_estimators.py``)::

    .venv/bin/python bench/error_budget.py LOG FE_DIR [LOG FE_DIR ...] [--backends kf,fixed-lag,batch] [--lag 0.5]

Cases, each printed as RMSE per axis and the NEES in band per back-end:

- ``measured``: the frontend's outputs as they are;
- ``truth position``: every valid position row's ``px, py, pz`` replaced by the true body origin
  at its stamp;
- ``truth b_z``: every valid b_z row's ``bz_x, bz_y, bz_z`` by the true body z-axis;
- ``truth RPM``: every valid RPM row's ``rpm`` (and ``rpm_raw``) by the true motor speed at its
  stamp ``t_s`` (the FFT window's centre), each tracked propeller matched to its motor as the
  RPM evaluation matches it (``eval.sequence.truth_rpm_of_rows``);
- ``all truth``: the three together.

Only the values change: every covariance, validity flag and stamp stays the frontend's, so a case
measures what that input's *error* costs, not what a better covariance would buy. What
``all truth`` keeps is the estimators' own: the motion model (wind, the drag's mismatch, the
discretisation) and the covariances' weighting. Needs ground truth: simulated logs only. Every
back-end is run once per case (about 5 × the time of ``tune_estimators.py evaluate``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import tune_estimators as T  # noqa: E402

import factors  # noqa: E402
from eval.sequence import truth_rpm_of_rows  # noqa: E402
from propsense.errors import run_script  # noqa: E402

CASES = ("measured", "truth position", "truth b_z", "truth RPM", "all truth")


def _with_truth_columns(measurements: np.ndarray, valid: str, columns: tuple[str, ...], truth: np.ndarray) -> np.ndarray:
    """A copy of ``measurements`` whose rows flagged ``valid`` hold ``truth`` (N, len(columns)) in
    ``columns`` where it is finite; nothing else changes."""
    out = measurements.copy()
    rows = out[valid].astype(bool) & np.isfinite(truth).all(axis=1)
    for i, c in enumerate(columns):
        out[c][rows] = truth[rows, i]
    return out


def with_truth_positions(measurements: np.ndarray, p_true: np.ndarray) -> np.ndarray:
    """``measurements`` (``MEASUREMENT_DTYPE``) with the valid positions replaced by ``p_true`` (N, 3)."""
    return _with_truth_columns(measurements, "pos_valid", ("px", "py", "pz"), p_true)


def with_truth_bz(measurements: np.ndarray, bz_true: np.ndarray) -> np.ndarray:
    """``measurements`` with the valid b_z rows replaced by ``bz_true`` (N, 3)."""
    return _with_truth_columns(measurements, "bz_valid", ("bz_x", "bz_y", "bz_z"), bz_true)


def with_truth_rpm(rpm_rows: np.ndarray, rpm_true: np.ndarray) -> np.ndarray:
    """A copy of ``rpm_rows`` (``RPM_DTYPE``) whose valid rows hold ``rpm_true`` (N,) in ``rpm`` and
    ``rpm_raw`` where it is finite (a row matched to no motor has NaN there and stays)."""
    out = rpm_rows.copy()
    rows = out["valid"].astype(bool) & np.isfinite(rpm_true)
    out["rpm"][rows] = rpm_true[rows]
    out["rpm_raw"][rows] = rpm_true[rows]
    return out


def case_sequence(seq: T.Sequence, case: str) -> T.Sequence:
    """``seq`` with the inputs of ``case`` (one of ``CASES``) replaced by the truth."""
    m, rpm = seq.measurements, seq.rpm
    t = m["t_s"].astype(float)
    if case in ("truth position", "all truth"):
        m = with_truth_positions(m, seq.gt.state_at(t).p)
    if case in ("truth b_z", "all truth"):
        m = with_truth_bz(m, T.truth_bz(seq.gt, t))
    if case in ("truth RPM", "all truth"):
        rpm = with_truth_rpm(rpm, truth_rpm_of_rows(rpm, seq.gt)[1])
    return dataclasses.replace(seq, measurements=m, rpm=rpm)


def format_budget(name: str, results: dict) -> str:
    """One line per (case, back-end): RMSE p [cm], v [cm/s], roll / pitch [deg], NEES in band [%]."""
    lines = [f"{name}: {'case':<15} {'backend':<10} {'px':>6} {'py':>6} {'pz':>6} [cm] {'vx':>6} {'vy':>6} {'vz':>6}"
             f" [cm/s] {'roll':>5} {'pitch':>5} [deg]  NEES in band"]
    for case, res in results.items():
        for b, r in res.items():
            p = [100 * x for x in r.pos_rmse_m]
            v = [100 * x for x in r.vel_rmse_mps]
            lines.append(f"{'':{len(name)}}  {case:<15} {b:<10} {p[0]:6.2f} {p[1]:6.2f} {p[2]:6.2f}      "
                         f"{v[0]:6.2f} {v[1]:6.2f} {v[2]:6.2f}        {r.roll_rmse_deg:5.2f} {r.pitch_rmse_deg:5.2f}"
                         f"        {r.nees_in_band_pct:5.1f} %")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", help="LOG_DIR FE_DIR pairs (a simulated flight log, its frontend output)")
    ap.add_argument("--backends", default="kf,fixed-lag,batch", help="comma-separated back-ends (default: all)")
    ap.add_argument("--lag", type=float, default=0.5, help="fixed-lag window [s] (default: 0.5, the issue's accuracy setting)")
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated cases (default: all of {', '.join(CASES)})")
    args = ap.parse_args(argv)
    if len(args.pairs) % 2:
        ap.error("give LOG_DIR FE_DIR pairs")
    cases = [c.strip() for c in args.cases.split(",")]
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        ap.error(f"--cases: {', '.join(map(repr, unknown))} not among {', '.join(CASES)}")
    backends = tuple(args.backends.split(","))
    noise = factors.NoiseParams()
    for log_dir, fe_dir in zip(args.pairs[::2], args.pairs[1::2]):
        seq = T.load(Path(log_dir), Path(fe_dir))
        results = {case: T.run_all(case_sequence(seq, case), noise, backends, lag_s=args.lag) for case in cases}
        print(format_budget(seq.name, results), flush=True)
    return 0


if __name__ == "__main__":
    run_script(main, "error_budget.py")
