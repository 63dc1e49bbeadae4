"""bench/tune_estimators.py's window means of a whitened error (how much of it survives averaging)
and the estimators' noise model's claim for them."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

import factors

sys.path.insert(0, str(Path(__file__).parent))
import bench_script  # noqa: E402

tune = bench_script.load("tune_estimators")


def discrete_ar1_mean_var(phi: float, m: int) -> float:
    """Exact variance of the mean of m consecutive rows of a unit-variance AR(1) series."""
    j = np.arange(1, m)
    return float((1 + 2 * np.sum((1 - j / m) * phi**j)) / m)


def test_white_rows_average_down_as_one_over_root_n():
    rng = np.random.default_rng(11)
    t = np.arange(200_000) * 0.01
    z = rng.normal(size=t.size)
    # 2000 one-second windows of 100 rows: the RMS of their means is 0.1, with a relative standard
    # error of about sqrt(2 / 2000) / 2 = 1.6 %; 5 of them
    assert abs(tune.window_mean_rms(t, z, 1.0) / 0.1 - 1) < 5 * math.sqrt(2 / 2000) / 2


def test_a_flight_long_bias_is_not_averaged_away():
    rng = np.random.default_rng(12)
    t = np.arange(2000) * 0.01
    z = 0.5 + rng.normal(size=t.size)
    # 4 windows of 500 rows: each mean is 0.5 ± 0.045
    assert 0.5 - 5 * 0.045 < tune.window_mean_rms(t, z, 5.0) < 0.5 + 5 * 0.045


def test_windows_short_of_rows_and_non_finite_rows_are_left_out():
    t = np.arange(300) * 0.01
    z = np.ones(300)
    z[100:200] = 7.0
    keep = np.ones(300, bool)
    keep[100:170] = False  # the second window keeps 30 % of its rows: not counted
    z_gappy = np.where(keep, z, np.nan)
    assert tune.window_mean_rms(t, z_gappy, 1.0) == 1.0
    assert math.isnan(tune.window_mean_rms(t[:50], z[:50], 1.0))  # no full window


def test_the_gauss_markov_window_variance_matches_the_sampled_process():
    dt = 0.01
    for tau, window in ((0.04, 1.0), (0.5, 1.0), (1.0, 5.0), (5.0, 2.0)):
        phi = math.exp(-dt / tau)
        discrete = discrete_ar1_mean_var(phi, int(round(window / dt)))
        # the continuous-time form against the chunk-sampled one: a sample stands for its whole
        # chunk, a rectangle rule on the exponential kernel, second order in the step: (dt/τ)²/12
        # for a long window (0.5 % at τ = 0.04 s), plus the window's ends, O((dt/T)²); twice that
        tol = (dt / tau) ** 2 / 6 + (dt / window) ** 2
        assert abs(tune.gauss_markov_window_mean_var(1.0, tau, window) / discrete - 1) < tol, (tau, window)
    assert tune.gauss_markov_window_mean_var(2.0, 1e9, 1.0) == 2.0  # a constant is not averaged
    assert abs(tune.gauss_markov_window_mean_var(1.0, 0.01, 100.0) / (2 * 0.01 / 100.0) - 1) < 1e-3
    assert tune.gauss_markov_window_mean_var(1.0, 0.0, 1.0) == 0.0


def test_the_model_adds_its_white_part_and_both_biases():
    noise = factors.NoiseParams()
    w = 2.0
    expected = (noise.pos_cov_scale / (w / 0.01)
                + tune.gauss_markov_window_mean_var(noise.pos_bias_scale, noise.pos_bias_tau_s, w)
                + tune.gauss_markov_window_mean_var(noise.pos_bias_slow_scale, noise.pos_bias_slow_tau_s, w))
    assert math.isclose(tune.model_window_mean_rms(noise, w), math.sqrt(expected), rel_tol=1e-12)
    white_only = factors.NoiseParams(pos_bias_scale=0.0)  # no bias states: the white part alone
    assert math.isclose(tune.model_window_mean_rms(white_only, 1.0), math.sqrt(white_only.pos_cov_scale / 100),
                        rel_tol=1e-12)
