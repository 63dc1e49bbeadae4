"""Every real recording in ../shared/data/real decodes, confirmed by an independent decoder.

Second decodings: faery (EVT 2.0), the ``evt3`` package (EVT 3.0; faery clamps EVT3 time
words that step back, see test_faery_clamps_evt3_time), dv-processing and the ``aedat``
package (AEDAT 4), and for
the ROS bags the counts published by event_camera_py's own test suite for these very files
(ros-event-camera/event_camera_py tests/test_1.py and test_2.py, decoded there by the C++
event_camera_codecs).
"""

from __future__ import annotations

import numpy as np
import pytest

from propsense.events import SensorSize
from propsense.io import detect_format, iter_chunks, open_events, summarize


def _read_all(path, **kw):
    src = open_events(path, **kw)
    evs, trs = zip(*src.batches())
    return src, np.concatenate(evs), np.concatenate(trs)


def _assert_sorted(t):
    assert (np.diff(t) >= 0).all()


def test_evt2_matches_faery_and_takes_sensor_from_plugin(real_data):
    from faery.extension import evt

    path = real_data / "evt2_spinner_640x480.raw"
    src, ev, tr = _read_all(path)
    assert src.format == "evt2"
    # The header has no geometry; hal_plugin_gen3_fx3 is a 640x480 Gen3 sensor.
    assert src.sensor == SensorSize(640, 480)
    assert ev["x"].max() < 640 and ev["y"].max() < 480
    with evt.Decoder(path, (640, 480), "evt2") as d:
        ref = np.concatenate([p["events"] for p in d if "events" in p])
    assert len(ev) == len(ref) == 539_481
    for ours, theirs in (("t", "t"), ("x", "x"), ("y", "y"), ("p", "on")):
        np.testing.assert_array_equal(ev[ours], ref[theirs].astype(ev[ours].dtype))
    _assert_sorted(ev["t"])
    assert len(tr) == 0


def test_evt3_matches_evt3_package_exactly(real_data):
    evt3 = pytest.importorskip("evt3", reason="the evt3 package (test extra) is not installed")
    path = real_data / "evt3_driving_1280x720.raw"
    src, ev, tr = _read_all(path)
    assert src.format == "evt3" and src.sensor == SensorSize(1280, 720)  # hal_plugin_gen41_evk3
    ref, ref_trig = evt3.decode_file_with_triggers(str(path))
    assert len(ev) == len(ref.timestamp) == 219_596
    np.testing.assert_array_equal(ev["t"], ref.timestamp.astype(np.int64))
    np.testing.assert_array_equal(ev["x"], ref.x)
    np.testing.assert_array_equal(ev["y"], ref.y)
    np.testing.assert_array_equal(ev["p"], ref.polarity)
    assert len(tr) == len(ref_trig) == 0
    _assert_sorted(ev["t"])


def test_faery_clamps_evt3_time(real_data):
    """faery agrees on counts and pixels but never lets time step back at a TIME_LOW word;
    the stream has TIME_LOW 811 then 800 with no event between, so faery stamps events up
    to 11 µs late. Our times are the sensor's (and the evt3 package's)."""
    from faery.extension import evt

    path = real_data / "evt3_driving_1280x720.raw"
    _, ev, _ = _read_all(path)
    with evt.Decoder(path, (1280, 720), "evt3") as d:
        ref = np.concatenate([p["events"] for p in d if "events" in p])
    assert len(ref) == len(ev)
    np.testing.assert_array_equal(ev["x"], ref["x"])
    np.testing.assert_array_equal(ev["p"], ref["on"].astype(np.uint8))
    lag = ref["t"].astype(np.int64) - ev["t"]
    assert lag.min() == 0 and 0 < lag.max() < 4096


def _aedat4_reference(module, path):
    if module == "dv_processing":
        dv = pytest.importorskip("dv_processing", reason="dv-processing (bench extra) is not installed")
        rec = dv.io.MonoCameraRecording(str(path))
        assert tuple(rec.getEventResolution()) == (320, 240)
        parts = []
        while rec.isRunning():
            batch = rec.getNextEventBatch()
            if batch is None:
                break
            parts.append(batch.numpy())
        ref = np.concatenate(parts)
        return ref["timestamp"], ref["x"], ref["y"], ref["polarity"]
    aedat = pytest.importorskip("aedat", reason="the aedat package (test extra) is not installed")
    decoder = aedat.Decoder(str(path))
    assert decoder.id_to_stream()[0] == {"type": "events", "width": 320, "height": 240}
    ref = np.concatenate([p["events"] for p in decoder if "events" in p])
    return ref["t"], ref["x"], ref["y"], ref["on"]


@pytest.mark.parametrize("module", ["dv_processing", "aedat"])
def test_aedat4_matches_an_independent_decoder(real_data, module):
    """dv-processing is iniVation's own C++ library; the aedat package shares its authors
    with faery (our AEDAT4 reader) but not its code path, and is the test extra CI has."""
    path = real_data / "aedat4_dvxplorer_320x240.aedat4"
    src, ev, tr = _read_all(path)
    assert src.format == "aedat4" and src.sensor == SensorSize(320, 240)
    t, x, y, p = _aedat4_reference(module, path)
    assert len(ev) == len(t) == 111_954
    np.testing.assert_array_equal(ev["t"], t.astype(np.int64))
    np.testing.assert_array_equal(ev["x"], x)
    np.testing.assert_array_equal(ev["y"], y)
    np.testing.assert_array_equal(ev["p"], p.astype(np.uint8))
    assert len(tr) == 0
    _assert_sorted(ev["t"])


@pytest.mark.parametrize("name", ["ros1_event_packet_evt3.bag", "ros2_events_sqlite3"])
def test_evt3_bags_match_event_camera_py_counts(real_data, name):
    src, ev, tr = _read_all(real_data / name)
    assert src.format == "rosbag" and src.sensor == SensorSize(640, 480)
    # event_camera_py tests/test_1.py on this recording: 218291 OFF, 125183 ON, 2078
    # triggers with edge 0, first sensor time 7139845 µs, and the sum of all CD and trigger
    # times 2885601049874 µs.
    assert np.count_nonzero(ev["p"] == 0) == 218_291
    assert np.count_nonzero(ev["p"] == 1) == 125_183
    assert np.count_nonzero(tr["p"] == 0) == 2078
    assert int(ev["t"][0]) == 7_139_845
    assert int(ev["t"].sum()) + int(tr["t"].sum()) == 2_885_601_049_874
    # The external triggers stay out of the CD stream: one channel, alternating edges.
    assert len(tr) == 4157 and set(np.unique(tr["id"])) == {6}
    assert (np.diff(tr["p"].astype(int)) != 0).all()
    _assert_sorted(ev["t"])
    _assert_sorted(tr["t"])


def test_mcap_bag_libcaer_cmp_matches_event_camera_py_counts(real_data):
    path = real_data / "ros2_events_mcap"
    src, ev, tr = _read_all(path)
    assert src.format == "rosbag" and src.sensor == SensorSize(346, 260)
    # event_camera_py tests/test_2.py: 360223 OFF, 211043 ON, no triggers, first sensor
    # time 1744227144732712 µs.
    assert np.count_nonzero(ev["p"] == 0) == 360_223
    assert np.count_nonzero(ev["p"] == 1) == 211_043
    assert len(tr) == 0
    assert int(ev["t"][0]) == 1_744_227_144_732_712
    _assert_sorted(ev["t"])
    # The recording lasts about one second (metadata.yaml: 0.99 s of messages).
    assert 0.95e6 < ev["t"][-1] - ev["t"][0] < 1.05e6


@pytest.mark.parametrize("name,fmt", [
    ("evt2_spinner_640x480.raw", "evt2"), ("evt3_driving_1280x720.raw", "evt3"),
    ("aedat4_dvxplorer_320x240.aedat4", "aedat4"), ("ros1_event_packet_evt3.bag", "rosbag"),
    ("ros2_events_sqlite3", "rosbag"), ("ros2_events_mcap", "rosbag"),
    ("ros2_events_sqlite3/test_events_1.db3", "rosbag"), ("ros2_events_mcap/test_events_2_0.mcap", "rosbag"),
])
def test_detect_summarize_and_chunk_every_real_file(real_data, name, fmt):
    path = real_data / name
    assert detect_format(path) == fmt
    s = summarize(path)
    _, ev, tr = _read_all(path)
    assert (s.events, s.on, s.triggers) == (len(ev), int(ev["p"].sum()), len(tr))
    assert (s.t_first_us, s.t_last_us) == (int(ev["t"][0]), int(ev["t"][-1]))
    chunks = list(iter_chunks(path, chunk_us=10_000))
    assert sum(len(c) for c in chunks) == len(ev)
    assert sum(len(c.triggers) for c in chunks) == len(tr)
    assert all(b.t_start_us == a.t_end_us for a, b in zip(chunks, chunks[1:]))
    for c in chunks:
        assert c.t_end_us - c.t_start_us == 10_000
        if len(c):
            assert c.t_start_us <= c.events["t"][0] and c.events["t"][-1] < c.t_end_us
