"""evaluate_sequence on fabricated run directories whose errors are known by construction."""

import math
import shutil

import numpy as np
import pytest

from eval import evaluate_sequence
from eval.sequence import MATCH_GATE_RADII
from propsense.errors import PropsenseError
from propsense.io.tables import read_table, write_table
from propsense.records import RPM_DTYPE

# CSVs hold 9 significant digits: ~1e-5 on a 5000 RPM value, ~1e-9 on metres.
RPM_TOL = 1e-3


def expected_rpm(fab, fabric):
    offsets = np.array([fabric.RPM_OFFSET[m] for m in fabric.MOTOR_IDS])[fab.rows_motor]
    est = fab.rows_truth + offsets
    return offsets, est


def test_rpm_metrics_match_hand_values(fabricated, fabric):
    res = evaluate_sequence(fabricated.log_dir, fabricated.run_dir)
    offsets, est = expected_rpm(fabricated, fabric)
    for det in ("cc", "hdbscan"):
        r = res.rpm[det]
        # warm-up rows (error 5000), invalid rows and the false track must all be left out
        assert r.n == len(offsets) == 170 * 4
        assert r.n_unmatched == 17  # one false track every 10 chunks after the warm-up
        assert r.mae_rpm == pytest.approx((50 + 100 + 30 + 0) / 4, abs=RPM_TOL)
        assert r.rmse_rpm == pytest.approx(math.sqrt((50**2 + 100**2 + 30**2) / 4), abs=RPM_TOL)
        assert r.mape_pct == pytest.approx(100 * np.mean(np.abs(offsets) / fabricated.rows_truth), rel=1e-6)
        assert r.corr == pytest.approx(np.corrcoef(est, fabricated.rows_truth)[0, 1], abs=1e-6)
        assert r.mae_raw_rpm == pytest.approx(np.mean(np.abs(offsets + 7.0)), abs=RPM_TOL)
        for pid, p in r.per_prop.items():
            motors = set(fabricated.rows_motor[fabricated.rows_prop == pid])
            assert len(motors) == 1
            motor = fabric.MOTOR_IDS[motors.pop()]
            assert p.mae_rpm == pytest.approx(abs(fabric.RPM_OFFSET[motor]), abs=RPM_TOL)
            assert p.motor_share == {motor: 1.0}
            assert p.corr == pytest.approx(1.0, abs=1e-9) or motor == 4
        # windowed error: bins [0,1) and [1,2); the first holds samples from 0.3 s only
        w = r.windowed[1]
        assert len(w.value) == 2 and np.all(w.count > 0)


def test_matching_follows_hubs_not_labels(fabricated, fabric):
    """Relabelled tracks (prop_id rotated) still get each motor's own truth."""
    path = fabricated.run_dir / "frontend_cc" / "rpm.csv"
    rec = read_table(path, RPM_DTYPE)
    rec["prop_id"] = rec["prop_id"] % 4 + 1
    write_table(path, rec)
    res = evaluate_sequence(fabricated.log_dir, fabricated.run_dir)
    r = res.rpm["cc"]
    assert r.mae_rpm == pytest.approx(45.0, abs=RPM_TOL)
    for pid, p in r.per_prop.items():
        old_pid = (pid - 2) % 4 + 1
        motor = fabric.MOTOR_IDS[set(fabricated.rows_motor[fabricated.rows_prop == old_pid]).pop()]
        assert p.mae_rpm == pytest.approx(abs(fabric.RPM_OFFSET[motor]), abs=RPM_TOL)


def test_projection_fallback_without_hub_file(tmp_path, fabric):
    """Without gt_hubs_px.csv, hubs come from the truth poses through the camera model."""
    log = fabric.write_log(tmp_path / "logs" / "seq", with_hubs=False)
    fab = fabric.write_run(tmp_path / "run" / "seq", log)
    res = evaluate_sequence(fab.log_dir, fab.run_dir)
    assert res.rpm["cc"].n == 680 and res.rpm["cc"].mae_rpm == pytest.approx(45.0, abs=RPM_TOL)
    assert res.recall["cc"].recall == pytest.approx(1 - 100 / 680)


def test_state_rmse_and_nees(fabricated, fabric):
    res = evaluate_sequence(fabricated.log_dir, fabricated.run_dir)
    off = fabric.STATE_OFFSET
    for b in ("kf", "fixed_lag"):
        s = res.state[b]
        assert s.n == len(fabricated.state_t)  # rows before 0.3 s (error 50) left out
        np.testing.assert_allclose(s.pos_rmse_m, np.abs(off[:3]), atol=1e-6)
        np.testing.assert_allclose(s.vel_rmse_mps, np.abs(off[3:6]), atol=1e-6)
        assert s.roll_rmse_deg == pytest.approx(abs(off[6]), abs=1e-5)
        assert s.pitch_rmse_deg == pytest.approx(abs(off[7]), abs=1e-5)
    # sigma = |offset| -> NEES = 6 (in band); sigma = |offset|/3 -> NEES = 54 (above)
    assert res.state["kf"].nees_mean == pytest.approx(6.0, rel=1e-5)
    assert res.state["kf"].nees_in_band_pct == 100.0
    assert res.state["fixed_lag"].nees_mean == pytest.approx(54.0, rel=1e-5)
    assert res.state["fixed_lag"].nees_in_band_pct == 0.0
    # sub-blocks: 3 (in χ²(3) band [0.216, 9.35]), 3, and 2 (in χ²(2) band [0.051, 7.38]) for the KF;
    # 27, 27 and 18 for the fixed-lag (σ three times too small)
    kf, fl = res.state["kf"], res.state["fixed_lag"]
    assert (kf.nees_pos_in_band_pct, kf.nees_vel_in_band_pct, kf.nees_att_in_band_pct) == (100.0, 100.0, 100.0)
    assert (fl.nees_pos_in_band_pct, fl.nees_vel_in_band_pct, fl.nees_att_in_band_pct) == (0.0, 0.0, 0.0)
    # which side: the KF's NEES of 6 is inside, the fixed-lag's 54 above; its e/σ is 3 on every axis
    assert (kf.nees_below_band_pct, kf.nees_above_band_pct) == (0.0, 0.0)
    assert (fl.nees_below_band_pct, fl.nees_above_band_pct) == (0.0, 100.0)
    np.testing.assert_allclose(kf.normalised_error_rms, [1.0] * 8, rtol=1e-5)
    np.testing.assert_allclose(fl.normalised_error_rms, [3.0] * 8, rtol=1e-5)
    assert "batch" not in res.state
    assert any("estimates_batch.csv" in n for n in res.notes)


def test_recall_and_timing(fabricated, fabric):
    res = evaluate_sequence(fabricated.log_dir, fabricated.run_dir)
    rec = res.recall["cc"]
    # 170 chunks after the warm-up x 4 motors, motor 2 lost for the 100 chunks from 1 s on
    assert rec.detected.size == 680
    assert rec.recall == pytest.approx(1 - 100 / 680)
    d = rec.distance_m
    # observer at z = 6 m, target from z = 2.0 down to 1.5 m, lateral offset < 1 m
    assert d.min() > 3.9 and d.max() < 4.6
    tm = res.timing
    assert tm.events == 123456 and tm.duration_s == 2.0
    assert tm.frontend_s == {"cc": 1.0, "hdbscan": 3.0}
    assert tm.backend_s == {"kf": 0.5, "fixed_lag": 2.0}
    assert tm.real_time_factor(tm.frontend_s["cc"]) == pytest.approx(0.5)
    assert tm.stages_s["cc"]["detect"] == 0.5
    assert MATCH_GATE_RADII > 1  # a hub one radius away still matches


def test_missing_files_are_omitted_not_fatal(fabricated):
    shutil.rmtree(fabricated.run_dir / "frontend_hdbscan")
    (fabricated.run_dir / "frontend_cc" / "rpm.csv").unlink()
    (fabricated.run_dir / "estimates_fixed_lag.csv").unlink()
    (fabricated.run_dir / "timing.json").unlink()
    res = evaluate_sequence(fabricated.log_dir, fabricated.run_dir)
    assert res.rpm == {}
    assert set(res.recall) == {"cc"}
    assert set(res.state) == {"kf"}
    assert res.timing.backend_s == {}
    summary = res.to_summary()
    assert summary["rpm"] == {} and set(summary["state"]) == {"kf"}


def test_bad_inputs_raise_one_line_errors_naming_the_path(tmp_path, fabric, fabricated):
    missing = tmp_path / "nope"
    with pytest.raises(PropsenseError, match=str(missing)):
        evaluate_sequence(missing, fabricated.run_dir)
    no_truth = fabric.write_log(tmp_path / "logs" / "bare", with_truth=False)
    with pytest.raises(PropsenseError, match="no ground truth"):
        evaluate_sequence(no_truth, fabricated.run_dir)
    with pytest.raises(PropsenseError, match="run directory"):
        evaluate_sequence(fabricated.log_dir, tmp_path / "no_run")
    (fabricated.run_dir / "timing.json").write_text("{not json")
    with pytest.raises(PropsenseError, match="timing.json"):
        evaluate_sequence(fabricated.log_dir, fabricated.run_dir)


def test_measurement_errors_match_construction(fabricated, fabric):
    """b_z, yaw and both position methods' errors are the constant offsets written, the
    warm-up rows excluded; PnP missing on every fifth chunk counts against its valid share."""
    BZ_ERROR_DEG, PNP_OFFSET, SPAN_OFFSET, YAW_ERROR_DEG = (fabric.BZ_ERROR_DEG, fabric.PNP_OFFSET,
                                                           fabric.SPAN_OFFSET, fabric.YAW_ERROR_DEG)

    res = evaluate_sequence(fabricated.log_dir, fabricated.run_dir)
    assert set(res.measurements) == {"cc"}
    m = res.measurements["cc"]
    assert m.n == 170  # chunk centres 0.305 .. 1.995 s
    assert m.bz_err_deg == pytest.approx((BZ_ERROR_DEG, BZ_ERROR_DEG), abs=1e-6)
    assert m.yaw_err_deg == pytest.approx((abs(YAW_ERROR_DEG), abs(YAW_ERROR_DEG)), abs=1e-6)
    assert m.yaw_within_10deg_pct == 100.0
    for method, off in (("selected", SPAN_OFFSET), ("span", SPAN_OFFSET), ("pnp", PNP_OFFSET)):
        pe = m.position[method]
        assert pe.median_m == pytest.approx(np.abs(off), abs=1e-6) and pe.p95_m == pytest.approx(np.abs(off), abs=1e-6)
    assert m.position["span"].valid_pct == 100.0
    assert m.position["pnp"].valid_pct == pytest.approx(80.0, abs=1.0)


def test_estimator_params_are_read_and_a_bad_file_is_named(fabricated):
    """A run directory's estimator_params.json reaches the result (absent: None, summary without
    it); one that is not JSON, or whose changed parameter is not a number, is refused naming it."""
    import json

    res = evaluate_sequence(fabricated.log_dir, fabricated.run_dir)
    assert res.estimator_params is None and "estimator_params" not in res.to_summary()
    path = fabricated.run_dir / "estimator_params.json"
    path.write_text(json.dumps({"lag_s": 0.5, "noise": {"q_vel": 0.01}, "changed_from_defaults": {"q_vel": 0.01}}))
    res = evaluate_sequence(fabricated.log_dir, fabricated.run_dir)
    assert res.to_summary()["estimator_params"] == {"lag_s": 0.5, "changed_from_defaults": {"q_vel": 0.01}}
    for bad in ("{not json", json.dumps({"lag_s": 0.5, "changed_from_defaults": {"q_vel": "fast"}}),
                json.dumps({"lag_s": 0.5, "changed_from_defaults": [1]})):
        path.write_text(bad)
        with pytest.raises(PropsenseError, match="estimator_params.json"):
            evaluate_sequence(fabricated.log_dir, fabricated.run_dir)
