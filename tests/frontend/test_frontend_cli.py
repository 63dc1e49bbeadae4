"""`propsense frontend` on a small EVT3 flight log: tables written, refusal without --force."""

import numpy as np
import pytest
import tomli_w

from propsense.cli import main
from propsense.events import SensorSize
from propsense.io import open_writer
from propsense.io.tables import read_table
from propsense.records import DETECTION_DTYPE, RPM_DTYPE

CENTRES = [(800, 200), (480, 200), (480, 520), (800, 520)]
RPMS = [5200.0, 5500.0, 5800.0, 6100.0]


@pytest.fixture
def log_dir(tmp_path, minimal_meta, synth):
    d = tmp_path / "log"
    d.mkdir()
    (d / "meta.toml").write_text(tomli_w.dumps(minimal_meta))
    rng = np.random.default_rng(0)
    ev = synth.quad_stream(rng, CENTRES, RPMS, radius_px=25.0, duration_s=0.25, width=1280, height=720,
                           t0_us=1_000_000)
    with open_writer(d / "events.raw", "evt3", SensorSize(1280, 720)) as w:
        w.write(ev)
    t = np.arange(0.9, 1.4, 0.01)
    obs = np.column_stack([t, np.zeros_like(t), np.zeros_like(t), np.full_like(t, 8.0),
                           np.zeros_like(t), np.zeros_like(t), np.zeros_like(t), np.ones_like(t)])
    np.savetxt(d / "observer.csv", obs, delimiter=",", header="t_s,px,py,pz,qx,qy,qz,qw", comments="")
    return d


def test_cli_writes_rpm_and_detections(log_dir, tmp_path, capsys):
    out = tmp_path / "fe"
    assert main(["frontend", str(log_dir), "--out", str(out), "--quiet", "--no-measurements"]) == 0
    rpm = read_table(out / "rpm.csv", RPM_DTYPE)
    det = read_table(out / "detections.csv", DETECTION_DTYPE)
    header = (out / "rpm.csv").read_text().splitlines()[0].split(",")
    assert header == list(RPM_DTYPE.names)
    assert {"t_s", "prop_id", "u_px", "v_px", "rpm_raw", "rpm"} <= set(header)
    assert set(det["prop_id"]) == {1, 2, 3, 4} and det["valid"].mean() > 0.9
    good = rpm[rpm["valid"]]
    for pid, truth in zip((1, 2, 3, 4), RPMS):
        r = good[good["prop_id"] == pid]
        assert len(r) >= 10 and np.all(np.abs(r["rpm"] / truth - 1) < 5e-3)
    assert (out / "timing.json").is_file()
    assert "latency 50 ms" in capsys.readouterr().out
    # A second run into the same directory is refused without --force.
    assert main(["frontend", str(log_dir), "--out", str(out), "--quiet", "--no-measurements"]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["frontend", str(log_dir), "--out", str(out), "--quiet", "--no-measurements", "--force",
                 "--detector", "hdbscan", "--rpm-method", "paper", "--param", "rpm_window_ms=80"]) == 0


def test_cli_rejects_bad_parameters(log_dir, tmp_path, capsys):
    out = tmp_path / "fe2"
    assert main(["frontend", str(log_dir), "--out", str(out), "--param", "nonsense=1"]) == 2
    assert "nonsense" in capsys.readouterr().err
    assert main(["frontend", str(log_dir), "--out", str(out), "--param", "rpm_window_ms=abc"]) == 2
    assert main(["frontend", str(log_dir), "--out", str(out), "--chunk-ms", "0.1"]) == 2
    assert main(["frontend", str(tmp_path / "missing"), "--out", str(out)]) == 2


def test_an_unreadable_observer_log_is_named_and_every_measurement_says_why(log_dir, tmp_path, caplog):
    """The frontend still writes RPM without the observer's pose, but the warning carries the
    reader's own reason (it once said only "no readable observer.csv"), and no row has a position:
    reason 6 where a propeller was seen (1 where none was)."""
    from propsense.records import MEASUREMENT_DTYPE

    text = (log_dir / "observer.csv").read_text()
    (log_dir / "observer.csv").write_text(text[: text.rindex("\n", 0, len(text) - 1) + 4])  # cut mid-row
    out = tmp_path / "fe3"
    assert main(["frontend", str(log_dir), "--out", str(out), "--quiet"]) == 0
    err = caplog.text  # the CLI's warnings go through logging
    assert "observer.csv" in err and "the file ends mid-row" in err and "reason 6" in err, err
    meas = read_table(out / "measurements.csv", MEASUREMENT_DTYPE)
    assert len(meas) and not meas["pos_valid"].any() and 6 in set(meas["reason"]) <= {1, 6}


def test_run_frontend_appends_tables_in_batches(log_dir, tmp_path):
    # Tiny batches: the CSV written in pieces equals the one written at once.
    from propsense.flightlog import FlightLog
    from propsense.pipeline import run_frontend

    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    ra = run_frontend(FlightLog(log_dir), a, progress=False, measure=False, flush_rows=7)
    rb = run_frontend(FlightLog(log_dir), b, progress=False, measure=False)
    assert (a / "rpm.csv").read_text() == (b / "rpm.csv").read_text()
    assert (a / "detections.csv").read_text() == (b / "detections.csv").read_text()
    assert ra.n_rpm_rows == rb.n_rpm_rows > 0
    t = ra.timing_dict()
    assert t["events"] > 0 and set(t["stages_s"]) == {"filter", "frames", "detect", "track", "rpm"}


def test_measure_params_reach_the_geometry_stage_and_bad_ones_are_one_line(log_dir, tmp_path, capsys):
    from propsense.cli.frontend import _measurer_options_from_args

    opts = _measurer_options_from_args(["span_blend_weight=0", "span_blend_depths_m=6, 7", "cut_outlines=false",
                                        "pnp_bias_window_s=0.3"])
    assert opts == {"span_blend_weight": 0.0, "span_blend_depths_m": (6.0, 7.0), "cut_outlines": False,
                    "pnp_bias_window_s": 0.3}
    out = tmp_path / "fe3"
    for bad, says in (("nonsense=1", "nonsense"), ("span_blend_weight=abc", "span_blend_weight"),
                      ("span_blend_depths_m=6", "2 comma-separated numbers"), ("cut_outlines=maybe", "true or false"),
                      ("span_blend_weight=2", "span_blend_weight must lie in [0, 1]")):
        assert main(["frontend", str(log_dir), "--out", str(out), "--quiet", "--measure-param", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], (bad, err)
        assert not out.exists()  # refused before anything was written
    assert main(["frontend", str(log_dir), "--out", str(out), "--quiet", "--measure-param", "span_blend_weight=0"]) == 0
