"""Flight-log directories: CSV tables are checked column by column, outputs are never clobbered."""

import numpy as np
import pytest

from propsense.config import parse_meta, write_meta
from propsense.errors import FormatError, OutputExistsError, PropsenseError
from propsense.flightlog import FlightLog, prepare_output_dir
from propsense.io.tables import read_table, write_table
from propsense.records import RPM_DTYPE


@pytest.fixture
def log_dir(tmp_path, minimal_meta):
    meta = parse_meta(minimal_meta, tmp_path / "meta.toml")
    write_meta(meta, tmp_path / "meta.toml")
    (tmp_path / "events.raw").write_bytes(b"")
    t = np.linspace(0, 1, 11)
    rows = ["t_s,px,py,pz,qx,qy,qz,qw"] + [f"{x},0,0,10,0,0,0,1" for x in t]
    (tmp_path / "observer.csv").write_text("\n".join(rows) + "\n")
    return tmp_path


def test_observer_pose_interpolates(log_dir):
    obs = FlightLog(log_dir).observer()
    T = obs.transform_at(0.55)
    np.testing.assert_allclose(T.t, [0, 0, 10])
    assert obs.covers(0.55) and not obs.covers(1.5)


def test_observer_rows_without_a_pose_are_gaps_and_non_unit_quaternions_are_refused(log_dir):
    """An empty or NaN row is a missing sample (a zero one crashed the motor assignment); a
    quaternion off unit length by rounding is normalised, a zero or scaled one refused."""
    t = np.linspace(0, 1, 11)
    rows = ["t_s,px,py,pz,qx,qy,qz,qw"] + [f"{x},0,0,10,0,0,0,1.02" for x in t]
    rows[4] = f"{t[3]},,,,,,,"
    rows[5] = f"{t[4]},0,0,10,nan,nan,nan,nan"
    (log_dir / "observer.csv").write_text("\n".join(rows) + "\n")
    obs = FlightLog(log_dir).observer()
    np.testing.assert_allclose(obs.t_s, np.delete(t, [3, 4]))
    np.testing.assert_allclose(np.linalg.norm(obs.q_xyzw, axis=1), 1.0, rtol=1e-12)
    assert not obs.covers(0.35)  # 0.3 s between the rows either side: a pose gap at covers()' 0.25 s
    assert obs.covers(0.35, max_gap_s=0.3) and obs.covers(0.15)
    rows[6] = f"{t[5]},nan,nan,nan,0,0,0,0"  # a logger's "no pose": still a missing sample
    (log_dir / "observer.csv").write_text("\n".join(rows) + "\n")
    assert len(FlightLog(log_dir).observer().t_s) == 8
    rows[6] = f"{t[5]},0,0,10,0,0,0,0"
    (log_dir / "observer.csv").write_text("\n".join(rows[:2] + ["# a comment line"] + rows[2:]) + "\n")
    with pytest.raises(FormatError, match=r"row 8: the quaternion \(qx, qy, qz, qw\) has norm 0, not 1"):
        FlightLog(log_dir).observer()  # row 8: the file's line, the comment counted
    (log_dir / "observer.csv").write_text("\n".join(rows[:1] + [f"{x},,,,,,," for x in t]) + "\n")
    with pytest.raises(FormatError, match="no row has a finite pose"):
        FlightLog(log_dir).observer()


def test_missing_column_is_named(log_dir):
    (log_dir / "observer.csv").write_text("t_s,px,py,qx,qy,qz,qw\n0,0,0,0,0,0,1\n")
    with pytest.raises(FormatError, match="missing column.*pz"):
        FlightLog(log_dir).observer()


def test_non_numeric_value_names_row_and_column(log_dir):
    (log_dir / "observer.csv").write_text("t_s,px,py,pz,qx,qy,qz,qw\n0,0,0,10,0,0,0,1\n0.1,abc,0,10,0,0,0,1\n")
    with pytest.raises(FormatError, match="column 'px' row 3"):
        FlightLog(log_dir).observer()


def test_decreasing_time_is_refused(log_dir):
    (log_dir / "observer.csv").write_text("t_s,px,py,pz,qx,qy,qz,qw\n0.2,0,0,10,0,0,0,1\n0.1,0,0,10,0,0,0,1\n")
    with pytest.raises(FormatError, match="decreases"):
        FlightLog(log_dir).observer()


def test_missing_log_and_missing_events_file(tmp_path, log_dir):
    with pytest.raises(PropsenseError, match="no such flight-log directory"):
        FlightLog(tmp_path / "nope")
    (log_dir / "events.raw").unlink()
    with pytest.raises(PropsenseError, match="events file 'events.raw'"):
        FlightLog(log_dir)


def test_no_ground_truth_is_reported(log_dir):
    with pytest.raises(PropsenseError, match="no ground truth"):
        FlightLog(log_dir).require_ground_truth()


def test_output_dir_refused_unless_forced(log_dir):
    with pytest.raises(OutputExistsError, match="--force"):
        prepare_output_dir(log_dir, force=False)
    assert prepare_output_dir(log_dir, force=True) == log_dir


def test_record_table_round_trip(tmp_path):
    rec = np.zeros(3, RPM_DTYPE)
    rec["t_s"] = [0.1, 0.2, 0.3]
    rec["prop_id"] = [1, 2, 3]
    rec["rpm"] = [5000.5, np.nan, 5100.25]
    rec["valid"] = [True, False, True]
    write_table(tmp_path / "rpm.csv", rec)
    back = read_table(tmp_path / "rpm.csv", RPM_DTYPE)
    np.testing.assert_array_equal(back["prop_id"], rec["prop_id"])
    np.testing.assert_array_equal(back["valid"], rec["valid"])
    np.testing.assert_allclose(back["rpm"], rec["rpm"], equal_nan=True)


def test_rpm_table_written_before_rpm_raw_sigma_reads_with_nan_there(tmp_path):
    from propsense.records import RPM_LATER_COLUMNS
    rec = np.zeros(2, RPM_DTYPE)
    rec["t_s"], rec["rpm"], rec["valid"], rec["rpm_raw_sigma"] = [0.1, 0.2], [5000.0, 5010.0], True, 12.5
    old = np.zeros(2, np.dtype([(n, RPM_DTYPE[n]) for n in RPM_DTYPE.names if n not in RPM_LATER_COLUMNS]))
    for n in old.dtype.names:
        old[n] = rec[n]
    write_table(tmp_path / "old.csv", old)
    back = read_table(tmp_path / "old.csv", RPM_DTYPE, RPM_LATER_COLUMNS)
    np.testing.assert_allclose(back["rpm"], rec["rpm"])
    assert np.isnan(back["rpm_raw_sigma"]).all()
    write_table(tmp_path / "new.csv", rec)
    np.testing.assert_allclose(read_table(tmp_path / "new.csv", RPM_DTYPE, RPM_LATER_COLUMNS)["rpm_raw_sigma"], 12.5)
    with pytest.raises(FormatError, match="rpm_raw_sigma"):
        read_table(tmp_path / "old.csv", RPM_DTYPE)  # required unless the reader says it may be absent


def _rpm_table(tmp_path, n=3):
    rec = np.zeros(n, RPM_DTYPE)
    rec["t_s"], rec["prop_id"], rec["rpm"], rec["valid"] = np.arange(1, n + 1) * 0.1, 1, 5000.0, True
    write_table(tmp_path / "rpm.csv", rec)
    return tmp_path / "rpm.csv"


def test_table_cut_off_mid_row_is_refused_naming_the_row(tmp_path):
    path = _rpm_table(tmp_path)
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:3])  # the last row's first field only
    with pytest.raises(FormatError, match=r"row 4 has 1 of the header's \d+ fields: the file ends mid-row"):
        read_table(path, RPM_DTYPE)


def test_table_without_final_newline_or_with_a_trailing_comment_reads(tmp_path):
    path = _rpm_table(tmp_path)
    path.write_text(path.read_text().rstrip("\n"))
    assert len(read_table(path, RPM_DTYPE)) == 3
    path.write_text(path.read_text() + "\n# written by hand\n")
    assert len(read_table(path, RPM_DTYPE)) == 3


def test_empty_flag_or_integer_field_is_refused_not_read_as_set(tmp_path):
    path = _rpm_table(tmp_path)
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    for column in ("valid", "prop_id"):
        row = lines[2].split(",")
        row[header.index(column)] = ""
        path.write_text("\n".join(lines[:2] + [",".join(row)] + lines[3:]) + "\n")
        with pytest.raises(FormatError, match=f"column '{column}' row 3 is empty"):
            read_table(path, RPM_DTYPE)


def test_errors_name_the_files_line_past_comments_and_blank_lines(tmp_path):
    path = _rpm_table(tmp_path)
    lines = path.read_text().splitlines()
    row = lines[3].split(",")
    row[lines[0].split(",").index("valid")] = ""
    path.write_text("\n".join(["# written by hand", lines[0], lines[1], "", "# a note", lines[2], ",".join(row)])
                    + "\n")
    with pytest.raises(FormatError, match="column 'valid' row 7 is empty"):
        read_table(path, RPM_DTYPE)


def test_table_rows_out_of_time_order_or_without_a_time_are_refused(tmp_path):
    path = _rpm_table(tmp_path)
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], lines[2], lines[1], lines[3]]) + "\n")
    with pytest.raises(FormatError, match="column 't_s' decreases at row 3"):
        read_table(path, RPM_DTYPE)
    path.write_text("\n".join([lines[0], lines[1], "," + lines[2].split(",", 1)[1], lines[3]]) + "\n")
    with pytest.raises(FormatError, match="column 't_s' row 3 is empty"):
        read_table(path, RPM_DTYPE)


def test_ground_truth_quaternions_are_normalised_or_refused(log_dir):
    header = "t_s,px,py,pz,vx,vy,vz,qx,qy,qz,qw,wx,wy,wz"
    rows = [header] + [f"{t},0,0,5,0,0,0,0,0,0.0102,1.02,0,0,0" for t in (0.0, 0.1, 0.2)]
    (log_dir / "gt_target.csv").write_text("\n".join(rows) + "\n")
    q = FlightLog(log_dir).target_truth().q_xyzw
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=1e-12)
    rows[2] = "0.1,0,0,5,0,0,0,0,0,0,0,0,0,0"
    (log_dir / "gt_target.csv").write_text("\n".join(rows) + "\n")
    with pytest.raises(FormatError, match="gt_target.csv: row 3: the quaternion"):
        FlightLog(log_dir).target_truth()
