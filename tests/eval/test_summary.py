"""summary.json: the contract, its validator, and aggregation over sequences."""

import copy
import json
import math

import numpy as np
import pytest

from eval import build_summary, evaluate_sequence, validate_summary
from propsense.io.tables import read_table, write_table
from propsense.records import RPM_DTYPE


@pytest.fixture
def two_sequences(tmp_path, fabric):
    """'validation' and two test sequences; test2's RPM offsets are doubled."""
    results = []
    for name in ("validation", "test1", "test2"):
        log = fabric.write_log(tmp_path / "logs" / name)
        fab = fabric.write_run(tmp_path / "run" / name, log)
        if name == "test2":
            for det in ("cc", "hdbscan"):
                p = fab.run_dir / f"frontend_{det}" / "rpm.csv"
                rec = read_table(p, RPM_DTYPE)
                # double the error of every evaluated row (not the false track at pixel (2, 2))
                rows = rec["valid"] & (rec["t_s"] >= 0.3) & (rec["u_px"] > 10)
                rec["rpm"][rows] = 2 * rec["rpm"][rows] - _truth_of(rec[rows], fabric)
                write_table(p, rec)
        results.append(evaluate_sequence(fab.log_dir, fab.run_dir))
    return results


def _truth_of(rows, fabric):
    """The fabricated truth RPM of each row (rows sit on the chunk centres of write_run)."""
    t = rows["t_s"]
    gt = fabric.truth_rpm(t)
    # the row's motor is the hub nearest its pixel
    p, v, R = fabric.truth_trajectory(t)
    uv = fabric.hub_pixels(p, R, fabric.make_meta())
    d = np.linalg.norm(uv - np.column_stack([rows["u_px"], rows["v_px"]])[:, None, :], axis=2)
    return gt[np.arange(len(t)), np.argmin(d, axis=1)]


def test_summary_validates_and_survives_json(fabricated):
    res = evaluate_sequence(fabricated.log_dir, fabricated.run_dir)
    s = build_summary([res])
    validate_summary(s)
    back = json.loads(json.dumps(s, allow_nan=False))
    validate_summary(back)
    e = back["sequences"]["validation"]
    assert e["rpm"]["cc"]["mae_rpm"] == pytest.approx(45.0, abs=1e-3)
    assert set(e["rpm"]["cc"]["per_prop"]) == {"1", "2", "3", "4"}
    assert e["state"]["kf"]["pos_rmse_m"] == pytest.approx([0.1, 0.2, 0.3], abs=1e-6)
    assert e["timing"]["events"] == 123456 and e["timing"]["frontend_s"] == 1.0 and e["timing"]["kf_s"] == 0.5
    # one sequence only: the aggregate is that sequence, std 0
    assert back["aggregate"]["sequences"] == ["validation"]
    assert back["aggregate"]["rpm"]["cc"]["mae_rpm"] == {"mean": pytest.approx(45.0, abs=1e-3), "std": 0.0, "sem": None}
    assert back["aggregate"]["state"]["kf"]["pos_rmse_m"]["mean"] == pytest.approx([0.1, 0.2, 0.3], abs=1e-6)


def test_aggregate_leaves_out_validation_and_uses_population_std(two_sequences):
    s = build_summary(two_sequences)
    validate_summary(s)
    assert s["aggregate"]["sequences"] == ["test1", "test2"]
    m1 = s["sequences"]["test1"]["rpm"]["cc"]["mae_rpm"]
    m2 = s["sequences"]["test2"]["rpm"]["cc"]["mae_rpm"]
    assert m1 == pytest.approx(45.0, abs=1e-3) and m2 == pytest.approx(90.0, abs=1e-3)
    agg = s["aggregate"]["rpm"]["cc"]["mae_rpm"]
    assert agg["mean"] == pytest.approx(67.5, abs=1e-3)
    assert agg["std"] == pytest.approx(22.5, abs=1e-3)  # ddof 0: |90 - 45| / 2
    assert s["aggregate"]["rpm"]["cc"]["prop_2_mae_rpm"]["mean"] is not None


BREAKAGES = [
    (lambda s: s["sequences"]["validation"]["rpm"]["cc"].pop("mae_rpm"), "sequences.validation.rpm.cc.mae_rpm"),
    (lambda s: s["sequences"]["validation"]["state"]["kf"].__setitem__("pos_rmse_m", [1.0, 2.0]),
     "sequences.validation.state.kf.pos_rmse_m"),
    (lambda s: s["sequences"]["validation"]["state"].__setitem__("ekf", {}), "sequences.validation.state.ekf"),
    (lambda s: s["sequences"]["validation"]["rpm"]["cc"].__setitem__("corr", float("nan")),
     "sequences.validation.rpm.cc.corr"),
    (lambda s: s["sequences"]["validation"]["rpm"]["cc"]["per_prop"]["3"].pop("corr"),
     "sequences.validation.rpm.cc.per_prop.3.corr"),
    (lambda s: s["sequences"]["validation"]["timing"].__setitem__("events", 1.5), "sequences.validation.timing.events"),
    (lambda s: s["sequences"]["validation"]["state"]["kf"]["vel_rmse_mps"].__setitem__(2, "x"),
     "sequences.validation.state.kf.vel_rmse_mps[2]"),
    (lambda s: s["aggregate"]["rpm"]["cc"]["rmse_rpm"].pop("std"), "aggregate.rpm.cc.rmse_rpm.std"),
    (lambda s: s["aggregate"].pop("state"), "aggregate.state"),
    (lambda s: s.pop("sequences"), "summary.sequences"),
]


@pytest.mark.parametrize("breakage,key", BREAKAGES, ids=[k for _, k in BREAKAGES])
def test_validator_names_the_first_bad_key(fabricated, breakage, key):
    good = build_summary([evaluate_sequence(fabricated.log_dir, fabricated.run_dir)])
    bad = copy.deepcopy(good)
    breakage(bad)
    with pytest.raises(ValueError) as exc:
        validate_summary(bad)
    assert str(exc.value).startswith(key + ":") or str(exc.value).startswith(key + ".")


def test_undefined_numbers_are_null_not_nan(fabricated, fabric):
    """A correlation against a constant truth is undefined: null in JSON, and still valid."""
    res = evaluate_sequence(fabricated.log_dir, fabricated.run_dir)
    res.rpm["cc"].corr = float("nan")
    s = build_summary([res])
    assert s["sequences"]["validation"]["rpm"]["cc"]["corr"] is None
    validate_summary(json.loads(json.dumps(s, allow_nan=False)))
    assert not math.isnan(s["aggregate"]["rpm"]["hdbscan"]["corr"]["mean"])


def test_duplicate_sequence_names_are_a_user_error(fabricated):
    from propsense.errors import PropsenseError

    res = evaluate_sequence(fabricated.log_dir, fabricated.run_dir)
    with pytest.raises(PropsenseError, match="two sequences are named 'validation'"):
        build_summary([res, res])


def _state(pos, vel, roll, pitch, nees=90.0):
    return {"pos_rmse_m": pos, "vel_rmse_mps": vel, "roll_rmse_deg": roll, "pitch_rmse_deg": pitch,
            "nees_in_band_pct": nees}


def test_against_kf_compares_each_smoother_with_the_kf_axis_by_axis():
    from eval.summary import STATE_AXES, against_kf_entry

    kf = _state([1.0, 1.0, 1.0], [1.0, 1.0, 1.0], 10.0, 10.0)
    seqs = {
        "a": {"state": {"kf": kf, "fixed_lag": _state([0.5, 0.5, 2.0], [0.5, 0.5, 0.5], 1.0, 1.0),
                        "batch": _state([0.75, 0.5, 0.5], [0.5, 0.5, 0.5], 1.0, 1.0)}},
        "b": {"state": {"kf": kf, "fixed_lag": _state([0.5, 0.8, 0.5], [0.5, 0.5, 0.5], 8.0, 5.0)}},
        "c": {"state": {"fixed_lag": kf}},  # no KF: not compared
    }
    e = against_kf_entry(seqs)
    assert set(e) == {"fixed_lag", "batch"}
    fl = e["fixed_lag"]
    assert fl["axes"] == list(STATE_AXES) and fl["n"] == [2] * 8
    assert fl["rmse_ratio_geo_mean"][:3] == pytest.approx([0.5, math.sqrt(0.4), 1.0])
    assert fl["rmse_ratio_worst"][2] == pytest.approx(2.0) and fl["rmse_ratio_worst"][6] == pytest.approx(0.8)
    assert fl["n_below"] == [2, 2, 1, 2, 2, 2, 2, 2]
    assert fl["n_below_30pct"] == [2, 1, 1, 2, 2, 2, 1, 2]
    assert e["batch"]["n"] == [1] * 8 and e["batch"]["n_below"][0] == 1 and e["batch"]["n_below_30pct"][0] == 0
    assert against_kf_entry({"a": {"state": {"fixed_lag": kf}}}) == {}


def test_summary_carries_the_comparison_and_the_standard_error(two_sequences):
    s = build_summary(two_sequences)
    validate_summary(s)
    vs = s["aggregate"]["state_against_kf"]
    # the fabricated fixed-lag has the KF's offsets (its σ differs): ratio 1, never below
    assert set(vs) == {"fixed_lag"}
    assert vs["fixed_lag"]["rmse_ratio_geo_mean"] == pytest.approx([1.0] * 8)
    assert vs["fixed_lag"]["n_below"] == [0] * 8 and vs["fixed_lag"]["n"] == [2] * 8
    # two sequences: sem = std(ddof 1) / √2 = |x1 − x2| / 2
    m1 = s["sequences"]["test1"]["rpm"]["cc"]["mae_rpm"]
    m2 = s["sequences"]["test2"]["rpm"]["cc"]["mae_rpm"]
    assert s["aggregate"]["rpm"]["cc"]["mae_rpm"]["sem"] == pytest.approx(abs(m1 - m2) / 2)
    bad = copy.deepcopy(s)
    bad["aggregate"]["state_against_kf"]["fixed_lag"]["n_below"] = [0] * 7
    with pytest.raises(ValueError, match=r"aggregate\.state_against_kf\.fixed_lag\.n_below"):
        validate_summary(bad)
    bad["aggregate"]["state_against_kf"] = {"kf": {}}
    with pytest.raises(ValueError, match=r"aggregate\.state_against_kf\.kf"):
        validate_summary(bad)


def test_summary_carries_each_back_ends_consistency_by_side_and_axis(two_sequences):
    s = build_summary(two_sequences)
    validate_summary(s)
    for name in ("test1", "test2"):
        fl = s["sequences"][name]["state"]["fixed_lag"]
        assert fl["nees_above_band_pct"] == 100.0 and fl["normalised_error_rms"] == pytest.approx([3.0] * 8)
    agg = s["aggregate"]["state"]["kf"]
    assert agg["nees_below_band_pct"]["mean"] == 0.0
    assert agg["normalised_error_rms"]["mean"] == pytest.approx([1.0] * 8)
    bad = copy.deepcopy(s)
    bad["sequences"]["test1"]["state"]["kf"]["normalised_error_rms"] = [1.0] * 7
    with pytest.raises(ValueError, match=r"sequences\.test1\.state\.kf\.normalised_error_rms"):
        validate_summary(bad)
    bad = copy.deepcopy(s)
    bad["sequences"]["test2"]["state"]["fixed_lag"]["nees_below_band_pct"] = "none"
    with pytest.raises(ValueError, match=r"sequences\.test2\.state\.fixed_lag\.nees_below_band_pct"):
        validate_summary(bad)
