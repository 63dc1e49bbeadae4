"""Bad input gives one clear line naming the file and the problem, and exit code 2."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from propsense.cli import main
from propsense.errors import FormatError
from propsense.events import EVENT_DTYPE, TRIGGER_DTYPE, SensorSize
from propsense.io import iter_chunks, open_events, open_writer

SENSOR = SensorSize(64, 48)


def events(n=100, t0=0):
    ev = np.zeros(n, EVENT_DTYPE)
    ev["t"] = t0 + np.arange(n) * 10
    ev["x"] = np.arange(n) % SENSOR.width
    ev["y"] = np.arange(n) % SENSOR.height
    ev["p"] = np.arange(n) % 2
    return ev


def run_info(capsys, *args):
    code = main(["info", *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(capsys, path, *args, expect):
    code, out, err = run_info(capsys, path, *args)
    assert code == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and str(path) in lines[0], lines[0]
    assert expect in lines[0], lines[0]
    assert out == ""


def test_missing_file(tmp_path, capsys):
    assert_one_line_error(capsys, tmp_path / "nope.raw", expect="no such file")


def test_unknown_format(tmp_path, capsys):
    p = tmp_path / "notes.txt"
    p.write_text("hello\n")
    assert_one_line_error(capsys, p, expect="unknown event format")


def test_empty_file(tmp_path, capsys):
    p = tmp_path / "empty.raw"
    p.write_bytes(b"")
    assert_one_line_error(capsys, p, expect="empty file")
    # also with the format given (as a flight log's meta.toml gives it): once read as no events
    assert_one_line_error(capsys, p, "--format", "evt3", expect="empty file")
    with pytest.raises(FormatError, match="empty file"):
        open_events(p, "evt3")


def test_raw_without_version(tmp_path, capsys):
    p = tmp_path / "x.raw"
    p.write_bytes(b"% Date 2020\n% end\n" + b"\x00" * 8)
    assert_one_line_error(capsys, p, expect="names no EVT version")


def test_truncated_evt3(tmp_path, capsys):
    p = tmp_path / "t.raw"
    with open_writer(p, "evt3", SENSOR) as w:
        w.write(events())
    p.write_bytes(p.read_bytes()[:-1])
    assert_one_line_error(capsys, p, expect="truncated")


def test_corrupt_evt3_word(tmp_path, capsys):
    p = tmp_path / "c.raw"
    with open_writer(p, "evt3", SENSOR) as w:
        w.write(events())
    data = bytearray(p.read_bytes())
    data[-4:-2] = (0xC123).to_bytes(2, "little")  # word type 0xC is reserved in EVT 3.0
    p.write_bytes(bytes(data))
    assert_one_line_error(capsys, p, expect="unknown word type 0xC")


def test_corrupt_evt3_pixel_outside_sensor(tmp_path, capsys):
    p = tmp_path / "o.raw"
    with open_writer(p, "evt3", SENSOR) as w:
        w.write(events())
    data = bytearray(p.read_bytes())
    data[-2:] = (0x2000 | 0x7FF).to_bytes(2, "little")  # an EVT_ADDR_X at x=2047
    p.write_bytes(bytes(data))
    assert_one_line_error(capsys, p, expect="outside the sensor 64x48")


def test_header_without_geometry_needs_sensor(tmp_path, capsys):
    p = tmp_path / "g.raw"
    with open_writer(p, "evt3", SENSOR) as w:
        w.write(events())
    body = p.read_bytes().split(b"% end\n", 1)[1]
    p.write_bytes(b"% evt 3.0\n% plugin_name hal_plugin_unknown\n% end\n" + body)
    assert_one_line_error(capsys, p, expect="--sensor")
    code, out, _ = run_info(capsys, p, "--sensor", "64x48", "--json")
    assert code == 0 and json.loads(out)["width"] == 64


def test_bad_sensor_flag(tmp_path, capsys):
    p = tmp_path / "s.npy"
    np.save(p, events())
    code, out, err = run_info(capsys, p, "--sensor", "64by48")
    assert code == 2 and "WIDTHxHEIGHT" in err and len(err.strip().splitlines()) == 1


def test_sensor_contradicting_header(tmp_path, capsys):
    p = tmp_path / "h.raw"
    with open_writer(p, "evt3", SENSOR) as w:
        w.write(events())
    assert_one_line_error(capsys, p, "--sensor", "640x480", expect="the header says the sensor is 64x48")


def test_npy_without_sensor(tmp_path, capsys):
    p = tmp_path / "e.npy"
    np.save(p, events())
    assert_one_line_error(capsys, p, expect="--sensor")


def test_csv_missing_column(tmp_path, capsys):
    p = tmp_path / "m.csv"
    p.write_text("# sensor 64x48\nt,x,p\n1,2,1\n")
    assert_one_line_error(capsys, p, expect="missing column(s) y")


@pytest.mark.parametrize("row,what", [("20,abc,3,1", "column 'x' is 'abc'"), ("20,2,3,7", "column 'p' is '7'"),
                                      ("20.5,2,3,1", "column 't' is '20.5'"), ("20,-1,3,0", "column 'x' is '-1'")])
def test_csv_bad_values(tmp_path, capsys, row, what):
    p = tmp_path / "v.csv"
    p.write_text("# sensor 64x48\nt,x,y,p\n10,1,1,1\n" + row + "\n")
    assert_one_line_error(capsys, p, expect=f"line 4: {what}")


def test_csv_non_monotonic(tmp_path, capsys):
    p = tmp_path / "n.csv"
    p.write_text("# sensor 64x48\nt,x,y,p\n10,1,1,1\n30,1,1,1\n20,1,1,0\n")
    assert_one_line_error(capsys, p, expect="timestamps decrease at event 2 (30 us then 20 us)")


def test_non_monotonic_across_batches(tmp_path):
    """The order check spans batch boundaries (HDF5 read in 2^21-event slices)."""
    from propsense.io import source

    p = tmp_path / "b.h5"
    ev = events(50)
    ev["t"][30] = 5  # goes back
    with h5py.File(p, "w") as f:
        f.attrs["width"], f.attrs["height"] = SENSOR.width, SENSOR.height
        for k in ("t", "x", "y", "p"):
            f[f"events/{k}"] = ev[k]
    old = source.BATCH_EVENTS
    try:
        import propsense.io.hdf5 as h5mod

        h5mod.BATCH_EVENTS = 30  # the decrease falls exactly on a batch boundary
        with pytest.raises(FormatError, match="decrease at event 30"):
            list(open_events(p).batches())
    finally:
        h5mod.BATCH_EVENTS = old


def test_hdf5_missing_dataset_and_float_time(tmp_path, capsys):
    p = tmp_path / "d.h5"
    with h5py.File(p, "w") as f:
        f["events/x"] = np.zeros(3, np.uint16)
        f["events/t"] = np.zeros(3)
    assert_one_line_error(capsys, p, expect="missing dataset(s) events/y, events/p")
    with h5py.File(p, "w") as f:
        for k in ("x", "y", "p"):
            f[f"events/{k}"] = np.zeros(3, np.uint16)
        f["events/t"] = np.zeros(3)
        f.attrs["width"], f.attrs["height"] = 4, 4
    assert_one_line_error(capsys, p, expect="events/t has dtype float64")


def test_not_really_hdf5(tmp_path, capsys):
    p = tmp_path / "fake.h5"
    p.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 20)
    assert_one_line_error(capsys, p, expect="not a readable HDF5 file")


def test_truncated_npz(tmp_path, capsys):
    p = tmp_path / "z.npz"
    with open_writer(p, "npz", SENSOR) as w:
        w.write(events(1000))
    p.write_bytes(p.read_bytes()[:600])
    code, _, err = run_info(capsys, p)
    assert code == 2 and len(err.strip().splitlines()) == 1 and str(p) in err


def test_truncated_dat(tmp_path, capsys):
    p = tmp_path / "t.dat"
    p.write_bytes(b"% Version 2\n% Width 64\n% Height 48\n" + bytes([0x0C, 8]) + b"\x00" * 13)
    assert_one_line_error(capsys, p, expect="truncated")


def test_ros_bag_without_event_topic(tmp_path, capsys):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    p = tmp_path / "other.bag"
    with Writer(p) as w:
        conn = w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        w.write(conn, 1, store.serialize_ros1(store.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    assert_one_line_error(capsys, p, expect="no event topic")


def test_garbage_bag(tmp_path, capsys):
    p = tmp_path / "g.bag"
    p.write_bytes(b"#ROSBAG V2.0\n" + b"\xff" * 64)
    assert_one_line_error(capsys, p, expect="not a readable ROS bag")


def test_writer_refuses_bad_events(tmp_path):
    ev = events()
    with open_writer(tmp_path / "w.raw", "evt3", SENSOR) as w:
        w.write(ev[:50])
        with pytest.raises(FormatError, match="before the previous one"):
            w.write(ev[:10])  # goes back in time
        bad = ev[50:].copy()
        bad["x"][3] = SENSOR.width
        with pytest.raises(FormatError, match="outside the sensor"):
            w.write(bad)
        tr = np.zeros(1, TRIGGER_DTYPE)
        tr["t"] = bad["t"][0]
        with pytest.raises(FormatError, match="event 3 of this batch: a pixel outside the sensor"):
            w.write(bad, tr)  # the encoder path that merges triggers checks too
        w.write(ev[50:], tr)  # a refused write leaves the stream intact
    back = np.concatenate([b[0] for b in open_events(tmp_path / "w.raw").batches()])
    np.testing.assert_array_equal(back, ev)
    with pytest.raises(FormatError, match="no writer for 'aedat4'"):
        open_writer(tmp_path / "w.aedat4", "aedat4", SENSOR)
    with pytest.raises(FormatError, match="unknown event format 'evt4'"):
        open_writer(tmp_path / "w.raw", "evt4", SENSOR)


def test_iter_chunks_rejects_bad_chunk_length(tmp_path):
    p = tmp_path / "c.raw"
    with open_writer(p, "evt3", SENSOR) as w:
        w.write(events())
    with pytest.raises(Exception, match="positive number of microseconds"):
        next(iter_chunks(p, chunk_us=0))


def test_csv_tolerated_layouts(tmp_path):
    """CRLF line ends, spaces, blank lines, a missing final newline, faery's column names,
    other column orders and -1 for OFF all read the same events."""
    p = tmp_path / "ok.csv"
    p.write_bytes(b"# a comment\r\n# sensor 64x48\r\nx, y, t, p\r\n1, 2, 10, 1\r\n\r\n3,4,20,-1\r\n 5 ,6, 30 ,0")
    ev = np.concatenate([b[0] for b in open_events(p).batches()])
    assert ev.tolist() == [(10, 1, 2, 1), (20, 3, 4, 0), (30, 5, 6, 0)]
    p2 = tmp_path / "faery.csv"
    p2.write_text("t,x@64,y@48,on\n10,1,2,1\n")
    src = open_events(p2)
    assert src.sensor == SENSOR and np.concatenate([b[0] for b in src.batches()]).tolist() == [(10, 1, 2, 1)]


def test_csv_errors_name_the_right_line(tmp_path, capsys):
    p = tmp_path / "l.csv"
    p.write_text("# sensor 64x48\nt,x,y,p\n10,1,1,1\n\n20,1,1,1,9\n")
    assert_one_line_error(capsys, p, expect="line 5: 5 fields, expected 4")
    p.write_text("# sensor 64x48\nt,x,y,p\n10,1,1,1\n\n20,1,1,5\n")
    assert_one_line_error(capsys, p, expect="line 5: column 'p' is '5'")


def _evt3_words(*words):
    return np.array(words, "<u2").tobytes()


def test_evt3_time_going_back_is_reported_with_its_position(tmp_path, capsys):
    # TIME_HIGH 1, TIME_LOW 800, y=3, x=5; TIME_LOW 790 (back 10 µs), x=6.
    body = _evt3_words(0x8001, 0x6000 | 800, 0x0003, 0x2005, 0x6000 | 790, 0x2006)
    p = tmp_path / "back.raw"
    p.write_bytes(b"% evt 3.0\n% geometry 64x48\n% end\n" + body)
    assert_one_line_error(capsys, p, expect="timestamps decrease at event 1 (4896 us then 4886 us)")


def test_headerless_raw_needs_format_and_sensor(tmp_path, capsys):
    p = tmp_path / "bare.raw"
    p.write_bytes(_evt3_words(0x8001, 0x6000 | 800, 0x0003, 0x2005))
    assert_one_line_error(capsys, p, expect="pass --format")
    assert_one_line_error(capsys, p, "--format", "evt3", expect="--sensor")
    code, out, _ = run_info(capsys, p, "--format", "evt3", "--sensor", "64x48", "--json")
    assert code == 0
    assert json.loads(out) == {"format": "evt3", "width": 64, "height": 48, "events": 1, "on": 0, "off": 1,
                               "triggers": 0, "t_first_us": 4896, "t_last_us": 4896}


def test_signed_polarity_is_mapped_and_bad_polarity_refused(tmp_path, capsys):
    arr = np.zeros(4, [("t", "<i8"), ("x", "<i4"), ("y", "<i4"), ("p", "i1")])
    arr["t"] = [1, 2, 3, 4]
    arr["p"] = [-1, 1, -1, 1]
    np.save(tmp_path / "s.npy", arr)
    ev = np.concatenate([b[0] for b in open_events(tmp_path / "s.npy", sensor=SENSOR).batches()])
    assert ev["p"].tolist() == [0, 1, 0, 1]
    arr["p"][2] = 2
    np.save(tmp_path / "s.npy", arr)
    assert_one_line_error(capsys, tmp_path / "s.npy", "--sensor", "64x48", expect="event 2 has polarity 2")
    arr["p"][2] = 0
    arr["x"][1] = -3
    np.save(tmp_path / "s.npy", arr)
    assert_one_line_error(capsys, tmp_path / "s.npy", "--sensor", "64x48", expect="negative pixel coordinate x")
