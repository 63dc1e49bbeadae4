"""bench/error_budget.py replaces exactly the values it names by the truth, nothing else."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from propsense.records import MEASUREMENT_DTYPE, RPM_DTYPE

sys.path.insert(0, str(Path(__file__).parent))
import bench_script  # noqa: E402

budget = bench_script.load("error_budget")


def _measurements(n: int, rng) -> np.ndarray:
    m = np.zeros(n, MEASUREMENT_DTYPE)
    for name in m.dtype.names:
        if m.dtype[name].kind == "f":
            m[name] = rng.normal(size=n)
    m["pos_valid"] = rng.random(n) < 0.7
    m["bz_valid"] = rng.random(n) < 0.7
    return m


def test_truth_positions_and_bz_replace_only_valid_rows_with_finite_truth():
    rng = np.random.default_rng(0)
    m = _measurements(200, rng)
    before = m.copy()
    truth = rng.normal(size=(200, 3))
    truth[::7] = np.nan  # outside the truth's time span
    for fn, valid, cols in ((budget.with_truth_positions, "pos_valid", ("px", "py", "pz")),
                            (budget.with_truth_bz, "bz_valid", ("bz_x", "bz_y", "bz_z"))):
        out = fn(m, truth)
        rows = m[valid] & np.isfinite(truth).all(axis=1)
        assert 0 < rows.sum() < len(m)
        got = np.column_stack([out[c] for c in cols])
        assert np.array_equal(got[rows], truth[rows])
        assert np.array_equal(got[~rows], np.column_stack([m[c] for c in cols])[~rows])
        for name in m.dtype.names:  # every other column, covariances and flags included, as it was
            if name not in cols:
                assert np.array_equal(out[name], m[name], equal_nan=m.dtype[name].kind == "f"), name
    assert all(np.array_equal(m[n], before[n]) for n in m.dtype.names)  # the input is not modified


def test_truth_rpm_replaces_valid_matched_rows_only():
    rng = np.random.default_rng(1)
    r = np.zeros(100, RPM_DTYPE)
    r["rpm"] = rng.uniform(4000, 6000, 100)
    r["rpm_raw"] = r["rpm"] + 10
    r["rpm_sigma"] = 20.0
    r["valid"] = rng.random(100) < 0.8
    truth = rng.uniform(4000, 6000, 100)
    truth[::5] = np.nan  # matched to no motor
    out = budget.with_truth_rpm(r, truth)
    rows = r["valid"] & np.isfinite(truth)
    assert np.array_equal(out["rpm"][rows], truth[rows]) and np.array_equal(out["rpm_raw"][rows], truth[rows])
    assert np.array_equal(out["rpm"][~rows], r["rpm"][~rows]) and np.array_equal(out["rpm_raw"][~rows], r["rpm_raw"][~rows])
    assert np.array_equal(out["rpm_sigma"], r["rpm_sigma"]) and np.array_equal(out["valid"], r["valid"])


def test_cli_rejects_an_unknown_case_and_names_a_missing_log(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        budget.main([str(tmp_path), str(tmp_path), "--cases", "measured,truth wind"])
    assert exc.value.code == 2 and "'truth wind'" in capsys.readouterr().err
    from propsense.errors import PropsenseError

    with pytest.raises(PropsenseError, match="nowhere"):
        budget.main([str(tmp_path / "nowhere"), str(tmp_path / "fe")])
