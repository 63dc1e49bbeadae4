"""The smoothers' robust (Huber) measurement loss: its IRLS weights, that it resists gross
outliers the Gaussian loss follows, and that it never touches the KF or the graph run as the KF."""

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import synthetic_flight as sf  # noqa: E402

from factors import BatchEstimator, FixedLagEstimator, GraphModel, KFEstimator  # noqa: E402
from factors.graph_factors import huber_sqrt_weights  # noqa: E402


def test_huber_weights_are_one_inside_and_sqrt_k_over_s_outside():
    r = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [3.0, 4.0, 0.0], [0.0, 0.0, 20.0], [np.nan, 0.0, 0.0]])
    w = huber_sqrt_weights(r, 2.5)
    np.testing.assert_allclose(w[:2], 1.0)  # ‖r‖ = 0, √2 ≤ k
    np.testing.assert_allclose(w[2], np.sqrt(2.5 / 5.0))
    np.testing.assert_allclose(w[3], np.sqrt(2.5 / 20.0))
    assert w[4] == 1.0  # a missing (NaN) row keeps its (zero) information untouched
    # the reweighted squared norm is the Huber loss's linear growth: (√w s)² = k s beyond k
    s = np.linalg.norm(r[2:4], axis=1)
    np.testing.assert_allclose((w[2:4] * s) ** 2, 2.5 * s)
    np.testing.assert_array_equal(huber_sqrt_weights(r[:4], 0.0), np.ones(4))


@pytest.fixture(scope="module")
def outlier_flight():
    fl = sf.make_flight(duration_s=4.0, seed=3)
    m = fl.measurements.copy()
    rng = np.random.default_rng(0)
    bad = rng.choice(np.arange(50, len(m) - 20), size=12, replace=False)
    for k in bad:  # a mis-fitted outline: the position off by 1.5 m (the σ is centimetres)
        m["px"][k] += 1.5
        m["pz"][k] -= 1.5
    fl.measurements = m
    fl.bad = np.sort(bad)
    return fl


def test_robust_batch_resists_gross_position_outliers(outlier_flight):
    """Twelve outliers 1.5 m off across the ray (15 σ_lat) among 400 chunks: the Gaussian batch
    follows them, the Huber batch's x error is less than half of it and close to the clean
    flight's (along the ray, σ_depth = 0.03 Z² = 3 m makes 1.5 m no outlier: not checked)."""
    fl = outlier_flight
    noise = sf.synthetic_noise()
    errs = {}
    for k in (0.0, 2.5):
        est = BatchEstimator(fl.vehicle, dataclasses.replace(noise, robust_huber_k=k))
        for inp in fl.inputs():
            est.push(inp)
        e = sf.estimate_errors(est.finish(), fl)
        errs[k] = e
    assert errs[2.5]["px"] < 0.5 * errs[0.0]["px"]
    clean = sf.make_flight(duration_s=4.0, seed=3)
    est = BatchEstimator(clean.vehicle, noise)
    for inp in clean.inputs():
        est.push(inp)
    e_clean = sf.estimate_errors(est.finish(), clean)
    assert errs[2.5]["px"] < 2.0 * e_clean["px"] + 0.01  # the outliers barely show


def test_robust_loss_leaves_the_kf_and_the_graph_as_filter_alone():
    fl = sf.make_flight(duration_s=3.0, seed=2, yaw_amp_rad=0.5)  # the equivalence test's flight
    noise = sf.synthetic_noise()
    robust = dataclasses.replace(noise, robust_huber_k=1.0)
    inputs = fl.inputs()
    kf, kf_robust = KFEstimator(fl.vehicle, noise), KFEstimator(fl.vehicle, robust)
    a = np.concatenate([kf.push(i) for i in inputs])
    b = np.concatenate([kf_robust.push(i) for i in inputs])
    g = FixedLagEstimator(fl.vehicle, robust, lag_s=0.2, model=GraphModel(rotation="paper", kf_linear=True))
    c = np.concatenate([g.push(i) for i in inputs])
    for name in a.dtype.names:
        if name == "flag":
            continue
        np.testing.assert_array_equal(b[name], a[name], err_msg=name)
        scale = max(1.0, float(np.max(np.abs(a[name]))))
        np.testing.assert_allclose(c[name], a[name], rtol=0, atol=1e-8 * scale, err_msg=name)
    assert noise.paper().robust_huber_k == 0.0 and robust.paper().robust_huber_k == 0.0
