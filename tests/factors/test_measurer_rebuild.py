"""bench/tune_estimators.py's ``with_measurer_parameters``: the position covariances a frontend run
would have written with other Measurer position-error parameters, rebuilt from one run's, agree
with a second frontend run made with those parameters."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from propsense.cli import main as propsense_main
from propsense.records import cov_from_upper

sys.path.insert(0, str(Path(__file__).parent))
import bench_script  # noqa: E402

tune = bench_script.load("tune_estimators")

#: every term of the model away from its default: the scales, the motion and tilt σ's, the
#: smear on C_geom and the range disagreement
OTHER = dict(pnp_depth_var_scale=0.9, pnp_lateral_var_scale=0.4, tilt_sigma_lat=0.01, tilt_sigma_depth=0.02,
             motion_sigma_s=0.01, motion_geom_depth_s2=0.02, range_disagreement_var_scale=0.5)

# measurements.csv holds 9 significant digits (5e-9 relative per entry); undoing the added
# variance subtracts it from the written diagonal, which can lose two or three more digits where
# the added part is most of it. 1e-6 of the row's largest entry leaves that room, and is far
# below the differences the parameters make (tens of per cent).
RTOL_OF_ROW = 1e-6


#: a near flight (every position a plain PnP one) and a far one (the PnP range blended with the
#: span's beyond 5.5 m, and a few span positions, which the Measurer does not scale)
FLIGHTS = {"validation": 1.5, "validation_far": 2.0}


@pytest.fixture(scope="module", params=sorted(FLIGHTS))
def two_runs(request, tmp_path_factory):
    root = tmp_path_factory.mktemp("rebuild")
    log = root / "log"
    assert propsense_main(["simulate", str(log), "--scenario", request.param, "--duration", str(FLIGHTS[request.param]),
                           "--seed", "3", "--resolution", "640x360", "--quiet"]) == 0
    assert propsense_main(["frontend", str(log), "--out", str(root / "a"), "--quiet"]) == 0
    params = [a for k, v in OTHER.items() for a in ("--measure-param", f"{k}={v}")]
    assert propsense_main(["frontend", str(log), "--out", str(root / "b"), "--quiet", *params]) == 0
    return request.param, tune.load(log, root / "a"), tune.load(log, root / "b")


def _max_rel_diff(seq_x, seq_y):
    C_x, C_y = (cov_from_upper(s.measurements, "cov_p_") for s in (seq_x, seq_y))
    rows = seq_y.measurements["pos_valid"].astype(bool)
    scale = np.abs(C_y[rows]).max(axis=(1, 2))[:, None, None]
    return float(np.max(np.abs(C_x[rows] - C_y[rows]) / scale))


def test_rebuilt_covariances_match_a_frontend_run_with_those_parameters(two_runs):
    _, a, b = two_runs
    defaults = tune.measurer_defaults() | {"tilt_bz_cov": 1.0, "covariance_line_of_sight": 0.0}
    other = defaults | OTHER
    assert _max_rel_diff(a, b) > 0.1  # the parameters matter
    n_rows = int(a.measurements["pos_valid"].sum())
    assert n_rows > 100
    for x, y, used, new in ((a, b, defaults, other), (b, a, other, defaults)):
        rebuilt, n = tune.with_measurer_parameters(x, used, new)
        assert n == n_rows
        assert _max_rel_diff(rebuilt, y) < RTOL_OF_ROW
        for f in ("px", "py", "pz", "pos_valid"):  # only the covariance changes
            np.testing.assert_array_equal(rebuilt.measurements[f], x.measurements[f])


def test_the_flights_have_the_row_kinds_the_rebuild_treats_apart(two_runs):
    scenario, a, _ = two_runs
    m = a.measurements
    pos = m["pos_valid"].astype(bool)
    on_ray = tune.on_pnp_ray(m, np.column_stack([m["ray_x"], m["ray_y"], m["ray_z"]]).astype(float))
    plain = np.all(np.column_stack([m["px"] == m["px_pnp"], m["py"] == m["py_pnp"], m["pz"] == m["pz_pnp"]]), axis=1)
    if scenario == "validation":
        assert (pos & plain).sum() > 0.9 * pos.sum()
    else:  # blended PnP rows, scaled like PnP ones, and span rows, not scaled
        assert (pos & on_ray & ~plain).sum() > 0.9 * pos.sum() and (pos & ~on_ray).sum() > 0


def test_a_row_without_its_own_b_z_holds_the_last_one_in_camera_axes(two_runs):
    _, a, _ = two_runs
    m = a.measurements.copy()
    rows = np.flatnonzero(m["pos_valid"] & m["bz_valid"])[10:13]
    m["bz_valid"][rows[1:]] = False  # two chunks without a b_z of their own
    seq = tune.Sequence(**{**a.__dict__, "measurements": m})
    idx, _, bz_w, _ = tune.measurer_row_inputs(seq, 0.1)
    R = a.gt.camera_pose_at(m["t_s"].astype(float))[0]
    held = R[rows[0]].T @ np.array([m["bz_x"][rows[0]], m["bz_y"][rows[0]], m["bz_z"][rows[0]]])
    for r in rows[1:]:
        k = int(np.flatnonzero(idx == r)[0])
        np.testing.assert_allclose(R[r].T @ bz_w[k], held, atol=1e-12)


def test_the_run_s_own_parameters_rebuild_its_covariances(two_runs):
    _, a, _ = two_runs
    defaults = tune.measurer_defaults() | {"tilt_bz_cov": 1.0, "covariance_line_of_sight": 0.0}
    same, _ = tune.with_measurer_parameters(a, defaults, defaults)
    assert _max_rel_diff(same, a) < 1e-12


def test_the_line_of_sight_model_is_refused(two_runs):
    _, a, _ = two_runs
    defaults = tune.measurer_defaults() | {"tilt_bz_cov": 1.0, "covariance_line_of_sight": 0.0}
    with pytest.raises(ValueError, match="covariance_line_of_sight"):
        tune.with_measurer_parameters(a, defaults, defaults | {"covariance_line_of_sight": 1.0})


def test_a_bad_measurer_item_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        tune.main(["evaluate", "--measurer", "no_such_parameter=1", "LOG", "FE"])
    assert exc.value.code == 2
    assert "--measurer 'no_such_parameter=1': NAME must be one of" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        tune.main(["fit", "--measurer", "tilt_sigma_lat=0.01", "LOG", "FE"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:  # it moves positions, so it needs a frontend run
        tune.main(["evaluate", "--measurer", "motion_window_s=0.3", "LOG", "FE"])
    assert exc.value.code == 2
    assert "body-sector fit" in capsys.readouterr().err
