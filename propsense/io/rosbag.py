"""Event messages in ROS 1 bags and ROS 2 bags (sqlite3 or MCAP storage), read without ROS.

Supported message types (the first topic carrying one of them is read, see ``topic``):

- ``event_camera_msgs/EventPacket`` with ``encoding: evt3`` (Prophesee): the payloads of consecutive
  messages are one continuous EVT 3.0 stream (the driver forwards the SDK's raw buffers),
  decoded with the same numba kernel as RAW files, its state carried across messages. Times
  are the sensor's clock in µs, as decoded from the stream; ``time_base`` is left aside
  (event_camera_msgs: "the content of the time_base field is undefined" for evt3).
  External-trigger words become trigger records, never CD events.
- ``event_camera_msgs/EventPacket`` with ``encoding: libcaer_cmp`` (iniVation cameras through
  libcaer_driver): each packet's time restarts at the message's ``time_base`` (ns since the
  epoch), as event_camera_codecs decodes it; times are µs since the epoch.
- ``dvs_msgs/EventArray`` and ``prophesee_event_msgs/EventArray`` (x, y, ts, polarity per
  event): parsed from the serialised bytes with numpy (no per-event Python); times are the
  events' ROS stamps in µs.

rosbags (pure Python) reads the containers; the message types are registered from their
.msg definitions below, so no ROS install and no definitions stored in the bag are needed.
Sensor size: the messages' width and height, else the caller's ``sensor``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import FormatError
from ..events import EVENT_DTYPE, TRIGGER_DTYPE, SensorSize
from . import evt_codec as codec
from .source import BATCH_EVENTS, EventSource, resolve_sensor

# Public message definitions (ros-event-camera/event_camera_msgs, uzh-rpg/rpg_dvs_ros,
# prophesee-ai/prophesee_ros_wrapper). ROS 1 "Header"/"time" and ROS 2 spellings differ.
MSG_EVENT_PACKET = """std_msgs/Header header
uint32 height
uint32 width
uint64 seq
uint64 time_base
string encoding
bool is_bigendian
uint8[] events
"""
MSG_ARRAY = "std_msgs/Header header\nuint32 height\nuint32 width\n{pkg}/Event[] events\n"
MSG_EVENT_ROS1 = "uint16 x\nuint16 y\ntime ts\nbool polarity\n"
MSG_EVENT_ROS2 = "uint16 x\nuint16 y\nbuiltin_interfaces/Time ts\nbool polarity\n"

EVENT_PACKET = "event_camera_msgs/msg/EventPacket"
ARRAY_TYPES = ("dvs_msgs/msg/EventArray", "prophesee_event_msgs/msg/EventArray")
SUPPORTED = (EVENT_PACKET,) + ARRAY_TYPES
PACKET_ENCODINGS = ("evt3", "libcaer_cmp")

_TYPESTORES: dict[bool, object] = {}


def typestore(ros1: bool):
    """A rosbags typestore with the three event message families registered."""
    if ros1 not in _TYPESTORES:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        types = {}
        types.update(get_types_from_msg(MSG_EVENT_PACKET, EVENT_PACKET))
        for pkg in ("dvs_msgs", "prophesee_event_msgs"):
            types.update(get_types_from_msg(MSG_EVENT_ROS1 if ros1 else MSG_EVENT_ROS2, f"{pkg}/msg/Event"))
            types.update(get_types_from_msg(MSG_ARRAY.format(pkg=pkg), f"{pkg}/msg/EventArray"))
        store.register(types)
        _TYPESTORES[ros1] = store
    return _TYPESTORES[ros1]


def _normalise(msgtype: str) -> str:
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[-1]}" if len(parts) == 2 else msgtype


class _Bag:
    """A ROS 1 or ROS 2 bag opened with rosbags' low-level readers."""

    def __init__(self, path: Path):
        self.path = path
        self.ros1 = path.is_file() and path.suffix == ".bag"
        try:
            if self.ros1:
                from rosbags.rosbag1 import Reader

                self.reader = Reader(path)
                self.reader.open()
            else:
                from rosbags.rosbag2 import Reader

                self.reader = self._open_ros2(Reader, path)
        except FormatError:
            raise
        except Exception as exc:
            raise FormatError(f"not a readable ROS bag ({type(exc).__name__}: {str(exc).splitlines()[0]})", path) from None

    @staticmethod
    def _open_ros2(reader_cls, path: Path):
        try:
            reader = reader_cls(path)
            reader.open()
            return reader
        except Exception as exc:
            # metadata.yaml with an empty storage_identifier (seen in real MCAP bags): read the
            # single storage file directly.
            if not path.is_dir():
                raise
            files = sorted(path.glob("*.mcap")) + sorted(path.glob("*.db3"))
            if len(files) != 1:
                raise FormatError(f"ROS 2 bag directory not readable ({str(exc).splitlines()[0]})", path) from None
            reader = reader_cls(files[0])
            reader.open()
            return reader

    def close(self):
        self.reader.close()

    @property
    def connections(self):
        return self.reader.connections

    def messages(self, connections):
        return self.reader.messages(connections=connections)

    def deserialize(self, raw, msgtype):
        store = typestore(self.ros1)
        return store.deserialize_ros1(raw, msgtype) if self.ros1 else store.deserialize_cdr(raw, msgtype)


class RosbagSource(EventSource):
    format = "rosbag"

    def __init__(self, path: str | Path, sensor: SensorSize | None = None, topic: str | None = None):
        path = Path(path)
        bag = _Bag(path)
        try:
            conns = [c for c in bag.connections if _normalise(c.msgtype) in SUPPORTED and (topic is None or c.topic == topic)]
            if not conns:
                found = ", ".join(sorted({f"{c.topic} ({c.msgtype})" for c in bag.connections})) or "no topics"
                raise FormatError(f"no event topic ({', '.join(SUPPORTED)}) in the bag; it holds {found}", path)
            conns.sort(key=lambda c: c.topic)
            self.topic = conns[0].topic
            self._conns = [c for c in conns if c.topic == self.topic]
            self.msgtype = _normalise(self._conns[0].msgtype)
            geometry = None
            for conn, _, raw in bag.messages(self._conns):
                w, h, encoding = self._geometry(bag, raw)
                if self.msgtype == EVENT_PACKET and encoding not in PACKET_ENCODINGS:
                    raise FormatError(f"EventPacket encoding {encoding!r} on {self.topic} is not supported "
                                      f"(only {', '.join(PACKET_ENCODINGS)})", path)
                self.encoding = encoding
                if w > 0 and h > 0:
                    geometry = SensorSize(w, h)
                break
        finally:
            bag.close()
        sensor = resolve_sensor(path, geometry, sensor, f"the messages on {self.topic} (width/height 0)", says="the messages say")
        super().__init__(path, sensor)

    def _geometry(self, bag: _Bag, raw) -> tuple[int, int, str]:
        if self.msgtype == EVENT_PACKET:
            m = bag.deserialize(raw, self.msgtype)
            return int(m.width), int(m.height), str(m.encoding)
        _, h, w, _ = _array_layout(bytes(raw[:4096]), bag.ros1)  # the header and sizes come first
        return w, h, ""

    def _batches(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        bag = _Bag(self.path)
        try:
            if self.msgtype == EVENT_PACKET and self.encoding == "libcaer_cmp":
                yield from self._cmp_batches(bag)
            elif self.msgtype == EVENT_PACKET:
                yield from self._evt3_batches(bag)
            else:
                yield from self._array_batches(bag)
        except FormatError:
            raise
        except Exception as exc:
            raise FormatError(f"corrupt or truncated bag ({type(exc).__name__}: {str(exc).splitlines()[0]})", self.path) from None
        finally:
            bag.close()

    def _evt3_batches(self, bag: _Bag) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        from .raw import StreamDecoder

        stream = StreamDecoder(codec.decode_evt3)
        pending: list[np.ndarray] = []
        n_pending = 0
        carry = b""
        msg_index = 0

        def decode(payloads):
            yield from stream.feed(np.concatenate(payloads).view("<u2"))
            if stream.error is not None:
                raise FormatError(f"corrupt evt3 payload on {self.topic} (before message {msg_index}): "
                                  f"unknown word type 0x{stream.error[1]:X}", self.path)

        for _, _, raw in bag.messages(self._conns):
            m = bag.deserialize(raw, self.msgtype)
            if m.encoding != "evt3":
                raise FormatError(f"message {msg_index} on {self.topic} has encoding {m.encoding!r}, not evt3", self.path)
            if m.is_bigendian:
                raise FormatError(f"message {msg_index} on {self.topic} is big-endian evt3; not supported", self.path)
            payload = np.asarray(m.events, dtype=np.uint8)
            if carry:
                payload = np.concatenate([np.frombuffer(carry, np.uint8), payload])
                carry = b""
            if len(payload) % 2:
                carry = payload[-1:].tobytes()
                payload = payload[:-1]
            pending.append(payload)
            n_pending += len(payload)
            msg_index += 1
            if n_pending >= 1 << 21:
                yield from decode(pending)
                pending, n_pending = [], 0
        if carry:
            raise FormatError("truncated evt3 stream: odd number of payload bytes in total", self.path)
        if pending:
            yield from decode(pending)
        yield from stream.finish()

    def _cmp_batches(self, bag: _Bag) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        state = np.zeros(codec.CMP_STATE_LEN, np.int64)
        no_trig = np.zeros(0, TRIGGER_DTYPE)
        pending: list[np.ndarray] = []
        n_pending = 0
        for msg_index, (_, _, raw) in enumerate(bag.messages(self._conns)):
            m = bag.deserialize(raw, self.msgtype)
            if m.encoding != "libcaer_cmp" or m.is_bigendian:
                raise FormatError(f"message {msg_index} on {self.topic} has encoding {m.encoding!r}"
                                  f"{' (big-endian)' if m.is_bigendian else ''}; expected little-endian libcaer_cmp", self.path)
            payload = np.asarray(m.events, dtype=np.uint8)
            if len(payload) % 2:
                raise FormatError(f"message {msg_index} on {self.topic}: odd libcaer_cmp payload length", self.path)
            words = payload.view("<u2")
            ev = np.empty(8 * len(words), EVENT_DTYPE)
            ne = codec.decode_libcaer_cmp(words, state, np.int64(m.time_base), self.sensor.width, self.sensor.height,
                                          ev["t"], ev["x"], ev["y"], ev["p"])
            if state[codec.C_ERR]:
                raise FormatError(f"message {msg_index} on {self.topic}: unknown libcaer_cmp code "
                                  f"{state[codec.C_ERR] - 1}", self.path)
            pending.append(ev[:ne].copy())
            n_pending += ne
            if n_pending >= BATCH_EVENTS // 2:
                yield np.concatenate(pending), no_trig
                pending, n_pending = [], 0
        if pending:
            yield np.concatenate(pending), no_trig

    def _array_batches(self, bag: _Bag) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        no_trig = np.zeros(0, TRIGGER_DTYPE)
        pending: list[np.ndarray] = []
        n_pending = 0
        for _, _, raw in bag.messages(self._conns):
            ev = parse_event_array(bytes(raw), bag.ros1)
            pending.append(ev)
            n_pending += len(ev)
            if n_pending >= BATCH_EVENTS // 2:
                yield np.concatenate(pending), no_trig
                pending, n_pending = [], 0
        if pending:
            yield np.concatenate(pending), no_trig


def _array_layout(buf: bytes, ros1: bool):
    """``(events_offset, height, width, n_events)`` of a serialised EventArray message."""
    if ros1:
        # Header: uint32 seq, time stamp (2 x uint32), string frame_id (uint32 length + bytes).
        (n_frame,) = np.frombuffer(buf, "<u4", 1, 12)
        off = 16 + int(n_frame)
        h, w, n = np.frombuffer(buf, "<u4", 3, off)
        return off + 12, int(h), int(w), int(n)
    if buf[1] != 0x01:
        raise FormatError("big-endian CDR EventArray messages are not supported")
    base = 4  # CDR encapsulation header; alignment is relative to what follows it
    # Header: Time stamp (int32 sec, uint32 nanosec), string frame_id (uint32 length incl. NUL + bytes).
    (n_frame,) = np.frombuffer(buf, "<u4", 1, base + 8)
    rel = 12 + int(n_frame)
    rel = (rel + 3) & ~3
    h, w, n = np.frombuffer(buf, "<u4", 3, base + rel)
    return base + rel + 12, int(h), int(w), int(n)


def parse_event_array(buf: bytes, ros1: bool) -> np.ndarray:
    """The events of one serialised dvs_msgs / prophesee_event_msgs EventArray, vectorised.

    ROS 1 packs each event in 13 bytes (x, y, sec, nsec, polarity). CDR aligns fields to
    their size relative to the payload start: the first event (4-aligned) is x, y, sec,
    nsec, polarity + 1 pad (14 bytes); every later one starts 2 mod 4 and has 2 pad bytes
    before ``sec`` and 1 after ``polarity`` (16 bytes).
    """
    off, _, _, n = _array_layout(buf, ros1)
    ev = np.empty(n, EVENT_DTYPE)
    if n == 0:
        return ev
    if ros1:
        rec = np.dtype({"names": ["x", "y", "sec", "nsec", "p"], "formats": ["<u2", "<u2", "<u4", "<u4", "u1"],
                        "offsets": [0, 2, 4, 8, 12], "itemsize": 13})
        arr = np.frombuffer(buf, rec, n, off)
    else:
        first = np.dtype({"names": ["x", "y", "sec", "nsec", "p"], "formats": ["<u2", "<u2", "<i4", "<u4", "u1"],
                          "offsets": [0, 2, 4, 8, 12], "itemsize": 14})
        rest = np.dtype({"names": ["x", "y", "sec", "nsec", "p"], "formats": ["<u2", "<u2", "<i4", "<u4", "u1"],
                         "offsets": [0, 2, 6, 10, 14], "itemsize": 16})
        arr = np.empty(n, np.dtype([("x", "<u2"), ("y", "<u2"), ("sec", "<i8"), ("nsec", "<u4"), ("p", "u1")]))
        a0 = np.frombuffer(buf[off: off + 13] + b"\0", first, 1)
        for k in arr.dtype.names:
            arr[k][0] = a0[k][0]
        if n > 1:
            # The last element has no trailing pad byte: read from a copy padded by one.
            tail = buf[off + 14: off + 14 + 16 * (n - 1) - 1] + b"\0"
            ar = np.frombuffer(tail, rest, n - 1)
            for k in arr.dtype.names:
                arr[k][1:] = ar[k]
    ev["t"] = arr["sec"].astype(np.int64) * 1_000_000 + arr["nsec"].astype(np.int64) // 1000
    ev["x"] = arr["x"]
    ev["y"] = arr["y"]
    ev["p"] = arr["p"] != 0
    return ev
