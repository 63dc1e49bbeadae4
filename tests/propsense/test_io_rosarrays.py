"""dvs_msgs / prophesee_event_msgs EventArray bags (ROS 1 and ROS 2): our vectorised parser
of the serialised bytes agrees with rosbags' own (per-event) deserialisation, and an
EventPacket evt3 bag written from our EVT3 encoder reads back exactly."""

from __future__ import annotations

import numpy as np
import pytest

from propsense.events import EVENT_DTYPE, TRIGGER_DTYPE, SensorSize
from propsense.io import detect_format, open_events
from propsense.io import evt_codec as codec
from propsense.io.rosbag import EVENT_PACKET, typestore


def _messages(rng, n_msgs=5, per_msg=(0, 40)):
    t = 1_700_000_000_000_000
    out = []
    for k in range(n_msgs):
        n = {1: 0, 2: 1}.get(k, int(rng.integers(*per_msg)))  # an empty and a one-event message
        dt = np.sort(rng.integers(0, 1000, n))
        ev = np.zeros(n, EVENT_DTYPE)
        ev["t"] = t + dt
        ev["x"] = rng.integers(0, 346, n)
        ev["y"] = rng.integers(0, 260, n)
        ev["p"] = rng.integers(0, 2, n)
        out.append(ev)
        t += 1000
    return out


def _write_array_bag(path, pkg, ros1, batches, frame_id):
    store = typestore(ros1)
    msgtype = f"{pkg}/msg/EventArray"
    Array, Event = store.types[msgtype], store.types[f"{pkg}/msg/Event"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    if ros1:
        from rosbags.rosbag1 import Writer
    else:
        from rosbags.rosbag2 import Writer
    kw = {} if ros1 else {"version": 8}
    with Writer(path, **kw) as w:
        conn = w.add_connection("/dvs/events", msgtype, typestore=store)
        for i, ev in enumerate(batches):
            events = [Event(x=int(e["x"]), y=int(e["y"]), ts=Time(sec=int(e["t"]) // 10**6, nanosec=int(e["t"]) % 10**6 * 1000),
                            polarity=bool(e["p"])) for e in ev]
            hdr = Header(seq=i, stamp=Time(sec=1, nanosec=2), frame_id=frame_id) if ros1 else \
                Header(stamp=Time(sec=1, nanosec=2), frame_id=frame_id)
            msg = Array(header=hdr, height=260, width=346, events=events)
            raw = store.serialize_ros1(msg, msgtype) if ros1 else store.serialize_cdr(msg, msgtype)
            w.write(conn, 1000 + i, raw)


@pytest.mark.parametrize("ros1", [True, False])
@pytest.mark.parametrize("pkg", ["dvs_msgs", "prophesee_event_msgs"])
@pytest.mark.parametrize("frame_id", ["cam", "camera_frame"])  # frame_id length moves the CDR alignment
def test_event_array_bags(tmp_path, ros1, pkg, frame_id):
    rng = np.random.default_rng(7)
    batches = _messages(rng)
    path = tmp_path / ("a.bag" if ros1 else "a_bag")
    _write_array_bag(path, pkg, ros1, batches, frame_id)
    assert detect_format(path) == "rosbag"
    src = open_events(path)
    assert src.sensor == SensorSize(346, 260) and src.topic == "/dvs/events"
    got = np.concatenate([b[0] for b in src.batches()])
    np.testing.assert_array_equal(got, np.concatenate(batches))


def test_event_packet_evt3_bag_round_trip_with_triggers(tmp_path):
    from rosbags.rosbag2 import Writer

    rng = np.random.default_rng(2)
    n = 20_000
    ev = np.zeros(n, EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(0, 40_000_000, n))  # two 24-bit timer wraps
    ev["x"] = rng.integers(0, 640, n)
    ev["y"] = rng.integers(0, 480, n)
    ev["p"] = rng.integers(0, 2, n)
    tr = np.zeros(6, TRIGGER_DTYPE)
    tr["t"] = np.sort(rng.integers(0, 40_000_000, 6))
    tr["id"] = 6
    tr["p"] = [1, 0, 1, 0, 1, 0]
    out = np.empty(codec.evt3_words_bound(n, 6, 0, int(ev["t"][-1]), codec.new_encoder_state()), np.uint16)
    k = codec.encode_evt3(ev["t"], ev["x"], ev["y"], ev["p"], tr["t"], tr["id"], tr["p"], 640, 480,
                          codec.new_encoder_state(), out)
    payload = out[:k].view(np.uint8)
    store = typestore(False)
    Packet = store.types[EVENT_PACKET]
    Header, Time = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    path = tmp_path / "p_bag"
    with Writer(path, version=8) as w:
        conn = w.add_connection("/event_camera/events", EVENT_PACKET, typestore=store)
        # Cut the stream at odd byte offsets: a 16-bit word may straddle two messages.
        cuts = [0, 1001, 5003, 20_000, len(payload)]
        for i in range(len(cuts) - 1):
            msg = Packet(header=Header(stamp=Time(sec=0, nanosec=i), frame_id="cam"), height=480, width=640, seq=i,
                         time_base=0, encoding="evt3", is_bigendian=False, events=payload[cuts[i]: cuts[i + 1]].copy())
            w.write(conn, i, store.serialize_cdr(msg, EVENT_PACKET))
    src = open_events(path)
    parts = list(src.batches())
    np.testing.assert_array_equal(np.concatenate([p[0] for p in parts]), ev)
    np.testing.assert_array_equal(np.concatenate([p[1] for p in parts]), tr)
