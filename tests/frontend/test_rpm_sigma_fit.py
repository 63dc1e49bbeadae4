"""bench/rpm_sigma_fit.py recovers the scale of errors that follow their σ, outliers aside."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np

from propsense.records import RPM_DTYPE

_PATH = Path(__file__).resolve().parents[2] / "bench" / "rpm_sigma_fit.py"
_spec = importlib.util.spec_from_file_location("rpm_sigma_fit_under_test", _PATH)
fit = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = fit
_spec.loader.exec_module(fit)


def _rows(n, rng, scale, true_scale, outliers=0.0):
    rows = np.zeros(n, RPM_DTYPE)
    unit = rng.uniform(3.0, 60.0, n)  # 60 / (B T q) for peak ratios 5 to 100
    truth = np.full(n, 5000.0)
    err = true_scale * unit * rng.standard_normal(n)
    wild = rng.random(n) < outliers
    err[wild] = rng.choice([-1.0, 1.0], wild.sum()) * 2500.0  # a harmonic slip: half or double
    rows["rpm_raw"], rows["rpm_raw_sigma"] = truth + err, scale * unit
    return rows, truth


def test_scale_of_gaussian_errors_recovered_despite_outliers():
    # 20 000 rows: the spread and the inlier RMS each within 2 % (sampling: ~0.7 %), the 1 %
    # of harmonic slips counted as outliers and left out of both.
    rng = np.random.default_rng(7)
    rows, truth = _rows(20_000, rng, scale=2.5, true_scale=2.2, outliers=0.01)
    z, unit, rel = fit.normalised_errors(rows, truth, 2.5)
    f = fit.fit_scale(z)
    assert abs(f.robust_spread / 2.2 - 1) < 0.02
    assert abs(f.inlier_rms / 2.2 - 1) < 0.02
    assert abs(f.outlier_share - 0.01) < 0.003
    np.testing.assert_allclose(unit, rows["rpm_raw_sigma"] / 2.5)


def test_rows_without_a_peak_sigma_or_truth_are_left_out():
    rng = np.random.default_rng(8)
    rows, truth = _rows(10, rng, 2.5, 2.5)
    rows["rpm_raw"][0] = np.nan
    rows["rpm_raw_sigma"][1] = np.nan
    truth[2] = np.nan
    z, unit, rel = fit.normalised_errors(rows, truth, 2.5)
    assert len(z) == len(unit) == len(rel) == 7 and np.isfinite(z).all()


def test_error_grows_across_quantiles_of_sigma():
    rng = np.random.default_rng(9)
    rows, truth = _rows(5000, rng, 2.5, 2.5)
    z, unit, rel = fit.normalised_errors(rows, truth, 2.5)
    q = fit.rms_by_quantile(rel, unit, 4)
    assert [lo for lo, _, _ in q] == sorted(lo for lo, _, _ in q)
    rms = [r for _, _, r in q]
    assert all(b > a for a, b in zip(rms, rms[1:]))
    # errors ∝ σ: each quantile's RMS is 2.5 × its RMS unit σ, within 5 %
    for (lo, hi, r) in q:
        s = (unit >= lo) & (unit <= hi)
        assert abs(r / (2.5 * np.sqrt(np.mean(unit[s] ** 2)) / 5000.0) - 1) < 0.05


def test_missing_log_is_one_line_and_exit_2(tmp_path):
    p = subprocess.run([sys.executable, str(_PATH), str(tmp_path / "nowhere"), str(tmp_path)],
                       capture_output=True, text=True, cwd=_PATH.parents[1])
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [f"rpm_sigma_fit.py: {tmp_path / 'nowhere'}: no such flight-log directory"]
