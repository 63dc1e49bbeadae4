"""bench/tune_estimators.py's calibration curve of a stated σ and its chunk-to-chunk step ratio."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import bench_script  # noqa: E402

tune = bench_script.load("tune_estimators")

# Five stated-σ levels with equal counts, so that each fifth holds exactly one level.
LEVELS_M = np.array([0.002, 0.004, 0.008, 0.016, 0.032])
PER_LEVEL = 8000
# Sampling error of one bin's σ estimates: the median of a χ₂ norm has a relative standard error of
# 0.72/√n, the RMS 0.5/√n (0.8 % and 0.6 % at n = 8000); 4 % is five of the larger.
TOL = 0.04


def stated_levels(rng: np.random.Generator) -> np.ndarray:
    return rng.permutation(np.repeat(LEVELS_M, PER_LEVEL))


def test_a_consistent_sigma_is_matched_in_every_bin():
    rng = np.random.default_rng(1)
    sigma = stated_levels(rng)
    err = sigma[:, None] * rng.normal(size=(len(sigma), 2))
    bins = tune.calibration_by_stated_sigma(err, sigma, dof=2)
    assert [b.n for b in bins] == [PER_LEVEL] * 5
    for b, level in zip(bins, LEVELS_M):
        assert b.stated == level
        assert abs(b.robust / level - 1) < TOL
        assert abs(b.rms / level - 1) < TOL


def test_a_stated_sigma_that_carries_no_information_gives_a_flat_curve():
    rng = np.random.default_rng(2)
    sigma = stated_levels(rng)
    err = 0.006 * rng.normal(size=(len(sigma), 1))  # the same error whatever is stated
    bins = tune.calibration_by_stated_sigma(err, sigma, dof=1)
    for b in bins:
        assert abs(b.robust / 0.006 - 1) < TOL
        assert abs(b.rms / 0.006 - 1) < TOL
    assert bins[0].robust / bins[0].stated > 2.5 and bins[-1].robust / bins[-1].stated < 0.25


def test_heavy_tails_move_the_rms_but_hardly_the_robust_sigma():
    rng = np.random.default_rng(3)
    sigma = stated_levels(rng)
    scale = np.where(rng.random(len(sigma)) < 0.05, 10.0, 1.0)  # 5 % of the rows ten times worse
    err = (sigma * scale)[:, None] * rng.normal(size=(len(sigma), 2))
    bins = tune.calibration_by_stated_sigma(err, sigma, dof=2)
    # Rayleigh median: 0.95 F(x) + 0.05 F(x / 10) = 1/2 at x = 1.220, against 1.177 without the tail
    # (robust 1.036 × stated); the RMS √(0.95 + 0.05 · 100) = 2.44 × stated.
    for b in bins:
        assert abs(b.robust / b.stated - 1.036) < TOL
        assert abs(b.rms / b.stated - 2.44) < 2.44 * 0.1  # the tail's count varies: ± 10 %


def test_rows_without_an_error_or_a_sigma_are_left_out():
    sigma = np.array([0.01, np.nan, 0.01, 0.0, 0.01, 0.01, 0.01, 0.01])
    err = np.array([[0.01], [0.01], [np.nan], [0.01], [0.01], [0.01], [0.01], [0.01]])
    bins = tune.calibration_by_stated_sigma(err, sigma, dof=1, n_bins=5)
    assert sum(b.n for b in bins) == 5
    assert tune.calibration_by_stated_sigma(err[:3], sigma[:3], dof=1, n_bins=5) == []


def test_step_ratio_of_consecutive_chunks():
    t = np.arange(100) * 0.01
    assert tune.sigma_step_ratio(np.full(100, 0.005), t) == (1.0, 1.0)
    alternating = np.where(np.arange(100) % 2, 0.003, 0.009)
    assert np.allclose(tune.sigma_step_ratio(alternating, t), (3.0, 3.0))
    # pairs more than a chunk apart (a gap in the measurements) do not count
    assert np.isnan(tune.sigma_step_ratio(alternating, np.arange(100) * 0.02)[0])
