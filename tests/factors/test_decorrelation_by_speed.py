"""bench/tune_estimators.py's window-variance ratio (how much slower than white a series is) and
its split by the target's relative speed."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import bench_script  # noqa: E402

tune = bench_script.load("tune_estimators")


def ar1(rng: np.random.Generator, n: int, phi: float, k: int = 1) -> np.ndarray:
    """n rows of k independent unit-variance AR(1) series."""
    x = np.empty((n, k))
    x[0] = rng.normal(size=k)
    drive = rng.normal(size=(n, k)) * np.sqrt(1 - phi * phi)
    for i in range(1, n):
        x[i] = phi * x[i - 1] + drive[i]
    return x


def ar1_factor(phi: float, w: int) -> float:
    """1 + 2 Σ_{j<w} (1 − j/w) φ^j: the variance of a w-row mean times w, for a long AR(1) series."""
    return 1 + 2 * sum((1 - j / w) * phi**j for j in range(1, w))


def var_of_mean(phi: float, m: int) -> float:
    """Variance of the mean of m consecutive rows of a unit-variance AR(1) series."""
    return ar1_factor(phi, m) / m


def expected_block_ratio(phi: float, w: int, n: int) -> float:
    """E[A] / E[B] of :func:`_window_variance_terms` on n-row blocks (n a multiple of w) of a
    unit-variance AR(1) series: the windows' means about the block mean have variance
    Var(mean_w) − Var(mean_n), the rows 1 − Var(mean_n)."""
    white = (1 - w / n) / (1 - 1 / n)
    return w * (var_of_mean(phi, w) - var_of_mean(phi, n)) / white / (1 - var_of_mean(phi, n))


def rel_se(n_windows: int) -> float:
    """Relative standard error of a variance from n independent Gaussian means: √(2/n)."""
    return float(np.sqrt(2.0 / n_windows))


def test_white_rows_give_one_even_in_short_blocks():
    rng = np.random.default_rng(4)
    # 2000 blocks of 100 rows: removing each block's mean would take (w − 1)/(n − 1) of the ratio
    # at w = 30 (0.71 uncorrected); the correction makes it 1 whatever the block length.
    for w in (3, 10, 30):
        r = np.array([tune.window_variance_ratio(rng.normal(size=(100, 2)), w) for _ in range(2000)])
        n_windows = 2000 * (100 // w)
        assert np.all(np.abs(r.mean(axis=0) - 1) < 5 * rel_se(n_windows)), (w, r.mean(axis=0))


def test_an_ar1_series_gives_its_analytic_factor():
    rng = np.random.default_rng(5)
    n = 200_000
    for phi, w in ((0.8, 10), (0.5, 3), (0.95, 30)):
        z = ar1(rng, n, phi)
        r = float(tune.window_variance_ratio(z, w)[0])
        # the means of w-row windows are themselves correlated (by about φ^w / their own factor):
        # count them as a quarter as many independent ones
        assert abs(r / ar1_factor(phi, w) - 1) < 5 * rel_se(n // w // 4), (phi, w, r, ar1_factor(phi, w))


def test_too_short_a_series_is_nan():
    assert np.isnan(tune.window_variance_ratio(np.ones((5, 1)), 3)).all()


def test_blocks_are_classed_by_their_median_speed():
    rng = np.random.default_rng(6)
    rows_per_block, blocks = 100, 300
    t = np.arange(2 * blocks * rows_per_block) * 0.01
    slow = ar1(rng, blocks * rows_per_block, 0.8, k=2)  # a hovering target's persisting errors
    fast = rng.normal(size=(blocks * rows_per_block, 2))  # a moving one's white errors
    z = np.vstack([slow, fast])
    speed = np.r_[np.full(len(slow), 0.05), np.full(len(fast), 1.5)]
    # rows without a position are left out of their block (its windows span them): in the white
    # half, where that changes nothing, so that the AR(1) half keeps its exact expectation
    z[len(slow)::7, 0] = np.nan
    out = tune.decorrelation_by_speed(t, z, speed, windows=(10,), min_rows=50)
    assert set(out) == {(0, 10), (2, 10)}
    n_slow, r_slow = out[(0, 10)]
    n_fast, r_fast = out[(2, 10)]
    assert n_slow == blocks and n_fast == blocks
    # pooled over 300 blocks of 8 (white half, a seventh of the rows dropped) or 10 windows each,
    # to 5 standard errors: white, and the AR(1) series' ratio in 100-row blocks
    assert np.all(np.abs(r_fast - 1) < 5 * rel_se(blocks * 8)), r_fast
    expected = expected_block_ratio(0.8, 10, rows_per_block)
    assert np.all(np.abs(r_slow / expected - 1) < 5 * rel_se(blocks * 10)), (r_slow, expected)


def test_blocks_with_too_few_rows_are_skipped():
    t = np.arange(150) * 0.01  # one full block of 100 rows and one of 50
    out = tune.decorrelation_by_speed(t, np.random.default_rng(7).normal(size=(150, 1)), np.full(150, 1.0),
                                      windows=(3,), min_rows=80)
    assert list(out) == [(2, 3)] and out[(2, 3)][0] == 1
