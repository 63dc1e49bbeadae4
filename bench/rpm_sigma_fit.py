"""How well ``rpm.csv``'s per-row ``rpm_raw_sigma`` describes the raw FFT errors of a simulated
flight, and the scale ``FrontendConfig.rpm_peak_sigma_scale`` it implies.

Usage (simulated logs and their frontend outputs, ``propsense frontend LOG --out FE_DIR``)::

    .venv/bin/python bench/rpm_sigma_fit.py LOG FE_DIR [LOG FE_DIR ...] [--quantiles 5]

Per flight and over all of them: the raw RPM errors against the true speed of the matched motor
at each row's stamp (the FFT window's centre; ``eval.sequence.truth_rpm_of_rows``) divided by the
unit-scale σ, 60 / (B T q) (``rpm_raw_sigma`` over the scale the run had, ``--scale``): their
robust spread (1.4826 × the median absolute deviation), their RMS within 6 spreads (what the
scale should be for the bulk) and the share beyond (harmonic slips, wrong peaks); then the RMS
relative error per quantile of the unit σ, lowest σ first, against the constant 1σ the RPM filter
assumes (``rpm_kf_measurement_sigma_rpm``). Needs ground truth: simulated logs only.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eval.sequence import truth_rpm_of_rows
from eval.truth import GroundTruth
from frontend.config import FrontendConfig
from propsense.errors import PropsenseError, run_script
from propsense.flightlog import FlightLog
from propsense.io.tables import read_table
from propsense.records import RPM_DTYPE, RPM_LATER_COLUMNS

#: Normalised errors beyond this many robust spreads are outliers (wrong peaks), not noise.
OUTLIER_SPREADS = 6.0


@dataclass
class ScaleFit:
    n: int
    robust_spread: float  # 1.4826 × MAD of the normalised errors
    inlier_rms: float  # RMS of those within OUTLIER_SPREADS spreads
    outlier_share: float


def normalised_errors(rows: np.ndarray, truth_rpm: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(z, unit σ, relative error) of the rows with a raw RPM, a σ and a truth: z the raw error
    over the unit-scale σ (``rpm_raw_sigma`` / ``scale``)."""
    ok = np.isfinite(rows["rpm_raw"]) & np.isfinite(rows["rpm_raw_sigma"]) & np.isfinite(truth_rpm) & (truth_rpm > 0)
    unit = rows["rpm_raw_sigma"][ok] / scale
    err = rows["rpm_raw"][ok] - truth_rpm[ok]
    return err / unit, unit, err / truth_rpm[ok]


def fit_scale(z: np.ndarray) -> ScaleFit:
    """The scale that makes ``z`` unit-variance in its bulk, with the share of outliers."""
    z = np.asarray(z, float)
    if z.size == 0:
        return ScaleFit(0, np.nan, np.nan, np.nan)
    spread = 1.4826 * float(np.median(np.abs(z - np.median(z))))
    inl = np.abs(z) < OUTLIER_SPREADS * spread
    return ScaleFit(int(z.size), spread, float(np.sqrt(np.mean(z[inl] ** 2))), float(np.mean(~inl)))


def rms_by_quantile(rel_err: np.ndarray, unit_sigma: np.ndarray, n: int) -> list[tuple[float, float, float]]:
    """(lowest unit σ, highest unit σ, RMS relative error within 10 %) per quantile of the unit σ."""
    edges = np.quantile(unit_sigma, np.linspace(0, 1, n + 1))
    out = []
    for k in range(n):
        s = (unit_sigma >= edges[k]) & ((unit_sigma <= edges[k + 1]) if k == n - 1 else (unit_sigma < edges[k + 1]))
        e = rel_err[s]
        e = e[np.abs(e) < 0.1]
        out.append((float(edges[k]), float(edges[k + 1]), float(np.sqrt(np.mean(e**2))) if e.size else np.nan))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", help="LOG_DIR FE_DIR pairs (a simulated flight log, its frontend output)")
    ap.add_argument("--scale", type=float, default=FrontendConfig().rpm_peak_sigma_scale,
                    help="rpm_peak_sigma_scale the frontend runs had (default: the current default)")
    ap.add_argument("--quantiles", type=int, default=5, help="quantiles of σ for the error table (default: 5)")
    args = ap.parse_args(argv)
    if len(args.pairs) % 2:
        ap.error("give LOG_DIR FE_DIR pairs")
    if args.scale <= 0 or args.quantiles < 1:
        ap.error("--scale must be > 0 and --quantiles >= 1")
    zs, units, rels = [], [], []
    for log_dir, fe_dir in zip(args.pairs[::2], args.pairs[1::2]):
        log = FlightLog(Path(log_dir))
        rows = read_table(Path(fe_dir) / "rpm.csv", RPM_DTYPE, RPM_LATER_COLUMNS)
        if not np.isfinite(rows["rpm_raw_sigma"]).any():
            raise PropsenseError("no rpm_raw_sigma values (written before the column existed?); "
                                 "run `propsense frontend` on the log again", Path(fe_dir) / "rpm.csv")
        _, truth = truth_rpm_of_rows(rows, GroundTruth(log))
        z, unit, rel = normalised_errors(rows, truth, args.scale)
        f = fit_scale(z)
        print(f"{log.root.name:24s} rows {f.n:6d}  spread {f.robust_spread:.2f}  inlier RMS {f.inlier_rms:.2f}  "
              f"outliers {100 * f.outlier_share:.1f} %")
        zs.append(z), units.append(unit), rels.append(rel)
    z, unit, rel = np.concatenate(zs), np.concatenate(units), np.concatenate(rels)
    f = fit_scale(z)
    print(f"{'all':24s} rows {f.n:6d}  spread {f.robust_spread:.2f}  inlier RMS {f.inlier_rms:.2f}  "
          f"outliers {100 * f.outlier_share:.1f} %")
    const = FrontendConfig().rpm_kf_measurement_sigma_rpm
    print(f"RMS relative error per quantile of the unit σ (the RPM filter assumes {const:g} RPM for every row):")
    for lo, hi, rms in rms_by_quantile(rel, unit, args.quantiles):
        print(f"  unit σ {lo:7.1f} - {hi:7.1f} RPM: {100 * rms:.2f} %")
    return 0


if __name__ == "__main__":
    run_script(main, "rpm_sigma_fit.py")
