"""The whole job on a short, low-resolution simulated flight: simulate -> frontend (both
detectors) -> all three back-ends -> evaluation report, as `propsense demo` runs it."""

import json

import numpy as np
import pytest

from propsense.cli import main


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    code = main([
        "demo", "--out", str(out), "--duration", "2", "--resolution", "640x360",
        "--scenarios", "validation,lateral_sweep", "--jobs", "1", "--quiet",
    ])
    assert code == 0
    return out


def test_demo_writes_every_report_file(demo_dir):
    import eval as evaluation

    for name in ("report.md", "summary.json", "video.mp4"):
        assert (demo_dir / name).is_file() and (demo_dir / name).stat().st_size > 0, name
    pngs = list((demo_dir / "figures").glob("*.png"))
    assert len(pngs) >= 6
    summary = json.loads((demo_dir / "summary.json").read_text())
    evaluation.validate_summary(summary)
    assert set(summary["sequences"]) == {"validation", "lateral_sweep"}
    for seq in ("validation", "lateral_sweep"):
        run = demo_dir / "runs" / seq
        for f in ("estimates_kf.csv", "estimates_fixed_lag.csv", "estimates_batch.csv", "estimates_kf.tum"):
            assert (run / f).is_file(), f
        for det in ("cc", "hdbscan"):
            for f in ("rpm.csv", "detections.csv", "measurements.csv", "timing.json"):
                assert (run / f"frontend_{det}" / f).is_file(), (det, f)


def test_demo_results_are_physically_sensible(demo_dir):
    """Loose bounds that any working pipeline meets on a 2 s flight and a broken one fails:
    RPM within 10 % (the paper's pipeline reaches 2.75 %), position within a metre."""
    summary = json.loads((demo_dir / "summary.json").read_text())
    seq = summary["sequences"]["lateral_sweep"]
    assert seq["rpm"]["cc"]["mape_pct"] < 10.0
    for backend in ("kf", "fixed_lag", "batch"):
        pos = np.asarray(seq["state"][backend]["pos_rmse_m"])
        assert np.all(np.isfinite(pos)) and np.all(pos < 1.0), (backend, pos)


def test_run_refuses_to_overwrite_estimates(demo_dir, capsys):
    log = demo_dir / "logs" / "lateral_sweep"
    out = demo_dir / "runs" / "lateral_sweep"
    code = main(["run", str(log), "--out", str(out), "--backend", "kf", "--quiet"])
    assert code == 2
    assert "--force" in capsys.readouterr().err


def test_run_takes_noise_parameters_and_records_them(demo_dir, tmp_path):
    """``--noise-param`` reaches the back-end's model and ``estimator_params.json`` records what
    was used; without it the run reproduces the demo's estimates. The rows before the first
    position measurement (flagged unobserved) carry the first-state prior, whose velocity σ is
    ``init_sigma_vel`` itself."""
    from factors import FLAG_UNOBSERVED, NoiseParams
    from propsense.io.tables import read_table
    from propsense.records import ESTIMATE_DTYPE, ESTIMATE_LATER_COLUMNS

    log = demo_dir / "logs" / "lateral_sweep"
    fe = demo_dir / "runs" / "lateral_sweep" / "frontend_cc"
    same, wider = tmp_path / "same", tmp_path / "wider"
    base = ["run", str(log), "--backend", "kf", "--frontend-dir", str(fe), "--quiet"]
    assert main(base + ["--out", str(same)]) == 0
    assert main(base + ["--out", str(wider), "--noise-param", "init_sigma_vel=2.5", "--noise-param", "q_vel=0.01"]) == 0

    def estimates(d):
        return read_table(d / "estimates_kf.csv", ESTIMATE_DTYPE, ESTIMATE_LATER_COLUMNS)

    ref, a, b = estimates(demo_dir / "runs" / "lateral_sweep"), estimates(same), estimates(wider)
    for c in ("px", "vx", "roll_deg", "vx_sigma"):
        np.testing.assert_array_equal(a[c], ref[c])
    prior = (a["flag"] & FLAG_UNOBSERVED) > 0
    assert prior.any() and np.array_equal(prior, (b["flag"] & FLAG_UNOBSERVED) > 0)
    np.testing.assert_allclose(a["vx_sigma"][prior], NoiseParams().init_sigma_vel, rtol=1e-12)
    np.testing.assert_allclose(b["vx_sigma"][prior], 2.5, rtol=1e-12)
    assert np.all(b["vx_sigma"][~prior] > a["vx_sigma"][~prior])  # more process noise on v: never less σ
    used = json.loads((wider / "estimator_params.json").read_text())
    assert used["lag_s"] == 1.0 and used["noise"]["q_vel"] == 0.01 and used["noise"]["init_sigma_vel"] == 2.5
    assert json.loads((same / "estimator_params.json").read_text())["noise"]["q_vel"] == NoiseParams().q_vel


@pytest.mark.parametrize("item,says", [("q_vell=0.01", "q_vel"), ("q_vel=fast", "not a number"),
                                       ("q_vel=-1", "q_vel must be a finite number > 0"),
                                       ("sigma_bz=0", "sigma_bz must be a finite number > 0"),
                                       ("pos_scatter_min_points=2.5", "not an integer")])
def test_run_refuses_a_bad_noise_parameter_in_one_line(demo_dir, tmp_path, capsys, item, says):
    log = demo_dir / "logs" / "lateral_sweep"
    code = main(["run", str(log), "--out", str(tmp_path / "o"), "--backend", "kf", "--quiet", "--noise-param", item])
    err = capsys.readouterr().err
    assert code == 2 and says in err and "--noise-param" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o" / "estimates_kf.csv").exists()


@pytest.mark.parametrize("table,damage,says", [
    ("measurements.csv", "swap", "column 't_s' decreases at row 41"),
    ("rpm.csv", "swap", "column 't_s' decreases at row 41"),
    ("measurements.csv", "cut", "the file ends mid-row"),
    ("measurements.csv", "header only", "no rows, so there is no chunk to estimate at"),
])
def test_run_refuses_damaged_frontend_tables_in_one_line(demo_dir, tmp_path, capsys, table, damage, says):
    """Frontend tables out of time order (the look-ups search them by time; the estimators once
    raised a traceback), cut off mid-row or without a single chunk (both once ran silently) are
    refused naming the file."""
    import shutil

    fe = tmp_path / "fe"
    shutil.copytree(demo_dir / "runs" / "lateral_sweep" / "frontend_cc", fe)
    lines = (fe / table).read_text().splitlines()
    if damage == "swap":  # rows 40 and 41 of the file (the header is row 1), chunks apart
        lines[39], lines[40 + 4 * (table == "rpm.csv")] = lines[40 + 4 * (table == "rpm.csv")], lines[39]
        text = "\n".join(lines) + "\n"
    elif damage == "cut":
        text = "\n".join(lines[:-1]) + "\n" + lines[-1][:5]
    else:
        text = lines[0] + "\n"
    (fe / table).write_text(text)
    code = main(["run", str(demo_dir / "logs" / "lateral_sweep"), "--out", str(tmp_path / "o"), "--backend", "kf",
                 "--frontend-dir", str(fe), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert str(fe / table) in err and says in err, err
    assert not (tmp_path / "o" / "estimates_kf.csv").exists()


def test_run_predicts_through_chunks_missing_from_measurements(demo_dir, tmp_path):
    """A measurements.csv that skips 0.8 s of chunks (a table from another frontend) is predicted
    through chunk by chunk: a row per chunk comes out, flagged, and the σ's still cover the error
    at the hole's end. (Taken in one step, a 5 s hole left the KF 12.4 m off in height at a σ of
    0.57 m on a 20 s validation flight, fill_chunk_holes; a 2 s log has no room for that, and on
    this 0.8 s hole the σ's cover the error either way: the row count and the flags are what tell
    the fill.) The bound is the largest |e/σ| over 20 samples × 3 axes, highly correlated: 4 for
    Gaussian errors at about the 0.1 % level, 5 for the heavier tails the record measures (NEES in
    band on 87–90 % of samples, not 95 %)."""
    import shutil

    from eval.truth import GroundTruth
    from factors import FLAG_PREDICTED
    from propsense.flightlog import FlightLog
    from propsense.io.tables import read_table
    from propsense.records import ESTIMATE_DTYPE, ESTIMATE_LATER_COLUMNS

    log = demo_dir / "logs" / "lateral_sweep"
    fe = tmp_path / "fe"
    shutil.copytree(demo_dir / "runs" / "lateral_sweep" / "frontend_cc", fe)
    lines = (fe / "measurements.csv").read_text().splitlines()
    t = np.array([float(ln.split(",", 1)[0]) for ln in lines[1:]])
    hole = (t > 0.6) & (t < 1.4)
    (fe / "measurements.csv").write_text("\n".join([lines[0]] + [ln for ln, h in zip(lines[1:], hole) if not h]) + "\n")
    assert main(["run", str(log), "--out", str(tmp_path / "o"), "--backend", "all", "--frontend-dir", str(fe),
                 "--quiet"]) == 0
    gt = GroundTruth(FlightLog(log))
    for stem in ("kf", "fixed_lag", "batch"):
        est = read_table(tmp_path / "o" / f"estimates_{stem}.csv", ESTIMATE_DTYPE, ESTIMATE_LATER_COLUMNS)
        np.testing.assert_allclose(est["t_s"], t, atol=1e-9)
        inside = (est["t_s"] > 0.65) & (est["t_s"] < 1.35)
        assert np.all(est["flag"][inside] & FLAG_PREDICTED), stem
        end = (est["t_s"] > 1.3) & (est["t_s"] < 1.5)
        e = np.column_stack([est[c][end] for c in ("px", "py", "pz")]) - gt.state_at(est["t_s"][end]).p
        z = e / np.column_stack([est[f"{c}_sigma"][end] for c in ("px", "py", "pz")])
        assert np.abs(z).max() < 5.0, (stem, np.abs(z).max(axis=0))


def test_eval_refuses_a_bad_noise_parameter_before_any_work(tmp_path, capsys):
    """eval checks --noise-param before it reads a log or makes its output directory."""
    code = main(["eval", str(tmp_path / "no_such_log"), "--out", str(tmp_path / "report"), "--quiet",
                 "--noise-param", "q_vel=0"])
    err = capsys.readouterr().err
    assert code == 2 and "NoiseParams.q_vel must be a finite number > 0" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "report").exists()


def test_report_and_summary_say_which_estimator_parameters_ran(demo_dir, tmp_path):
    """summary.json and report.md carry each sequence's lag and the noise parameters set away from
    the defaults: none for the demo, the one given for an eval run with --noise-param."""
    import eval as evaluation

    demo = json.loads((demo_dir / "summary.json").read_text())
    assert demo["sequences"]["lateral_sweep"]["estimator_params"] == {"lag_s": 1.0, "changed_from_defaults": {}}
    assert "default noise parameters" in (demo_dir / "report.md").read_text()
    out = tmp_path / "report"
    code = main(["eval", str(demo_dir / "logs" / "lateral_sweep"), "--out", str(out), "--detectors", "cc",
                 "--backends", "kf", "--no-video", "--quiet", "--lag", "0.5", "--noise-param", "q_vel=0.01"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    evaluation.validate_summary(summary)
    assert summary["sequences"]["lateral_sweep"]["estimator_params"] == {"lag_s": 0.5,
                                                                        "changed_from_defaults": {"q_vel": 0.01}}
    assert "lag 0.5 s; noise: `q_vel` = 0.01" in (out / "report.md").read_text()
