"""Is the written position covariance oriented like the position error? A check of
``measurements.csv``'s ``cov_p_*`` against the truth of simulated flights.

Usage (simulated logs and their frontend outputs, ``propsense frontend LOG --out FE_DIR``)::

    .venv/bin/python bench/position_covariance_axes.py LOG FE_DIR [LOG FE_DIR ...]

A range error lies along the line of sight (the measurement's ``ray_*``): with the pixel fixed,
P = Z (x̃, ỹ, 1) moves along it as Z does. The frontend's covariance is several times longer in
depth than across (√(λ_max/λ_min) ~ 7–16 on the simulator's flights), so a long axis a few
degrees off the line of sight puts part of the depth error into the covariance's thinnest
direction, where it counts many σ. Per flight and over all of them, for the valid positions
after the warm-up:

* the angle between the covariance's long axis and the line of sight (median, 90th percentile),
  and √(λ_max/λ_min);
* the RMS and the robust spread (median |z| / 0.674) of the error in each of the covariance's
  principal directions, thinnest first, each over its own σ (1 and 1 when consistent);
* the normalised innovation e' C⁻¹ e: its median (χ²(3): 2.37) and its share beyond the χ²(3)
  99 % point (1 % when consistent), with the written covariance and with the same covariance
  turned about the line of sight (:func:`los_aligned_covariance`: its variance along the line
  of sight kept, the rest spread evenly across it).

Needs ground truth: simulated logs only. The flights are read as ``bench/tune_estimators.py``
reads them (the whole frontend output: ``measurements.csv``, ``rpm.csv``, ``detections.csv``).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import chi2

sys.path.insert(0, str(Path(__file__).resolve().parent))

import tune_estimators as T  # noqa: E402

from eval.metrics import WARMUP_S, nees_full  # noqa: E402
from propsense.errors import PropsenseError, run_script  # noqa: E402

#: χ²(3) 99 % point: the share of normalised innovations beyond it is 1 % when consistent.
NIS_TAIL = float(chi2.ppf(0.99, 3))


def major_axis_angle_deg(C: np.ndarray, ray: np.ndarray, V: np.ndarray | None = None) -> np.ndarray:
    """Angle [deg] (N,) between the long axis of each covariance C (N, 3, 3) and its unit ray (N, 3);
    ``V`` C's eigenvectors (``np.linalg.eigh``) when already at hand."""
    V = np.linalg.eigh(C)[1] if V is None else V
    cos = np.abs(np.einsum("ni,ni->n", V[:, :, 2], ray))
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def los_aligned_covariance(C: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """C (N, 3, 3) turned about the line of sight: σ_r² = rᵀ C r along the unit ray r, and
    (tr C − σ_r²) / 2 in every direction across it (the same trace and depth variance)."""
    r = np.asarray(ray, float)
    s_r = np.einsum("ni,nij,nj->n", r, C, r)
    s_l = 0.5 * (np.trace(C, axis1=1, axis2=2) - s_r)
    rr = np.einsum("ni,nj->nij", r, r)
    return s_l[:, None, None] * (np.eye(3) - rr) + s_r[:, None, None] * rr


def principal_z(e: np.ndarray, w: np.ndarray, V: np.ndarray) -> np.ndarray:
    """The errors (N, 3) in each covariance's principal directions over their σ, thinnest first
    (w, V: the covariances' ``np.linalg.eigh``)."""
    return np.einsum("nij,ni->nj", V, e) / np.sqrt(w)


@dataclass
class AxesReport:
    n: int
    angle_median_deg: float
    angle_p90_deg: float
    elongation_median: float  # √(λ_max / λ_min)
    z_rms: np.ndarray  # (3,) thinnest first
    z_robust: np.ndarray  # (3,)
    nis_median: float
    nis_tail_pct: float
    nis_median_los: float
    nis_tail_pct_los: float


def axes_report(e: np.ndarray, C: np.ndarray, ray: np.ndarray) -> AxesReport:
    """The report of the rows with finite errors, a positive-definite covariance and a ray."""
    ok = np.isfinite(e).all(axis=1) & np.isfinite(C).all(axis=(1, 2)) & np.isfinite(ray).all(axis=1)
    e, C, ray = e[ok], C[ok], ray[ok]
    w, V = np.linalg.eigh(C) if len(C) else (np.zeros((0, 3)), np.zeros((0, 3, 3)))
    pd = w[:, 0] > 0
    e, C, w, V = e[pd], C[pd], w[pd], V[pd]
    ray = ray[pd] / np.linalg.norm(ray[pd], axis=1, keepdims=True)
    if not len(e):
        raise PropsenseError("no valid position measurement with a positive-definite covariance and a ray")
    ang = major_axis_angle_deg(C, ray, V)
    z = principal_z(e, w, V)
    nis = nees_full(e, C)  # of a measurement: its normalised innovation, e'C⁻¹e
    nis_los = nees_full(e, los_aligned_covariance(C, ray))
    return AxesReport(
        n=len(e), angle_median_deg=float(np.median(ang)), angle_p90_deg=float(np.quantile(ang, 0.9)),
        elongation_median=float(np.median(np.sqrt(w[:, 2] / w[:, 0]))),
        z_rms=np.sqrt(np.mean(z**2, axis=0)), z_robust=np.median(np.abs(z), axis=0) / 0.6745,
        nis_median=float(np.median(nis)), nis_tail_pct=100.0 * float(np.mean(nis > NIS_TAIL)),
        nis_median_los=float(np.median(nis_los)), nis_tail_pct_los=100.0 * float(np.mean(nis_los > NIS_TAIL)),
    )


def flight_rows(log_dir: Path, fe_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(e, C, ray) in world axes of a flight's valid positions after the warm-up
    (``tune_estimators.position_residuals``, the residuals its ``calibrate`` reports)."""
    path = fe_dir / "measurements.csv"
    if not path.is_file():
        raise PropsenseError(f"{path}: no such file (run `propsense frontend {log_dir} --out {fe_dir}` first)")
    seq = T.load(log_dir, fe_dir)
    m = seq.measurements
    m = m[m["pos_valid"] & (m["t_s"] >= seq.t_start_s + WARMUP_S)]
    res = T.position_residuals(seq, m)
    return res.e, res.C, res.ray


def format_report(name: str, r: AxesReport) -> str:
    return (f"{name}: {r.n} positions; long axis {r.angle_median_deg:.1f}° off the line of sight (median; "
            f"p90 {r.angle_p90_deg:.1f}°), √(λmax/λmin) {r.elongation_median:.1f}\n"
            f"  e/σ per principal direction, thinnest first: RMS {' '.join(f'{x:.2f}' for x in r.z_rms)}, "
            f"robust {' '.join(f'{x:.2f}' for x in r.z_robust)}\n"
            f"  e'C⁻¹e: median {r.nis_median:.2f}, {r.nis_tail_pct:.1f} % beyond χ²(3) 99 %; turned about the "
            f"line of sight: median {r.nis_median_los:.2f}, {r.nis_tail_pct_los:.1f} %")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", help="LOG_DIR FE_DIR pairs (simulated flight log, its frontend output)")
    args = ap.parse_args(argv)
    if len(args.pairs) % 2:
        ap.error("give LOG_DIR FE_DIR pairs")
    rows = []
    for log_dir, fe_dir in zip(args.pairs[::2], args.pairs[1::2]):
        e, C, ray = flight_rows(Path(log_dir), Path(fe_dir))
        print(format_report(Path(log_dir).name, axes_report(e, C, ray)), flush=True)
        rows.append((e, C, ray))
    if len(rows) > 1:
        print(format_report(f"all {len(rows)} flights", axes_report(*(np.concatenate(x) for x in zip(*rows)))))
    return 0


if __name__ == "__main__":
    run_script(main, "position_covariance_axes.py")
