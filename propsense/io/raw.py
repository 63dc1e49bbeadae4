"""Prophesee RAW files (EVT 2.0, EVT 2.1, EVT 3.0): header, streaming reader, EVT 3.0 writer.

A RAW file is an ASCII header of lines starting with ``%`` (``% evt 3.0``, ``% format
EVT3;height=720;width=1280``, ``% geometry 1280x720``, ``% plugin_name ...``, optionally
``% end``) followed by little-endian words: 16-bit (EVT 3.0), 32-bit (EVT 2.0) or 64-bit
(EVT 2.1). Decoding is done here with numba kernels (:mod:`.evt_codec`), block by block.

Sensor size: the header's ``geometry`` / ``format`` fields; else the sensor of a known HAL
plugin (:data:`~.source.PLUGIN_SENSORS`, e.g. ``hal_plugin_gen3_fx3`` is a 640x480 Gen3);
else the caller's ``sensor``; else a FormatError. A ``sensor`` that contradicts the header's
geometry is an error; one that differs from the plugin's is taken (the user knows better
than a lookup table).

EVT 2.1 words are little-endian 64-bit (validity mask in the low half), or, when the
header's format says ``endianness=legacy`` (IMX636), two 32-bit halves with the high one first.

Events before the stream's first TIME_HIGH word have no time base and are dropped, as
Prophesee's own decoder does.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import FormatError
from ..events import EVENT_DTYPE, TRIGGER_DTYPE, SensorSize
from . import evt_codec as codec
from .source import BATCH_EVENTS, PLUGIN_SENSORS, EventSource, resolve_sensor, trimmed

MAX_HEADER_BYTES = 1 << 20

WORD_DTYPES = {"evt2": np.dtype("<u4"), "evt21": np.dtype("<u8"), "evt3": np.dtype("<u2")}
_KERNELS = {"evt2": codec.decode_evt2, "evt21": codec.decode_evt21, "evt3": codec.decode_evt3}
_VERSION_NAMES = {"2.0": "evt2", "2.1": "evt21", "3.0": "evt3", "EVT2": "evt2", "EVT21": "evt21", "EVT3": "evt3"}


@dataclass
class RawHeader:
    fields: dict[str, str] = field(default_factory=dict)
    data_offset: int = 0
    version: str | None = None  # "evt2" / "evt21" / "evt3"
    geometry: SensorSize | None = None

    @property
    def plugin(self) -> str | None:
        return self.fields.get("plugin_name")


def read_raw_header(path: Path) -> RawHeader:
    """Parse the ``%`` header lines of a RAW file (no data is read)."""
    header = RawHeader()
    with open(path, "rb") as f:
        offset = 0
        while True:
            first = f.read(1)
            if first != b"%":
                break
            line = f.readline()
            offset += 1 + len(line)
            if offset > MAX_HEADER_BYTES or not line.endswith(b"\n"):
                raise FormatError("RAW header is unterminated or longer than 1 MiB (truncated or not a RAW file)", path)
            text = line.decode("latin-1").strip()
            if text == "end":
                break
            key, _, value = text.partition(" ")
            header.fields[key] = value.strip()
        header.data_offset = offset
    f_evt = header.fields.get("evt")
    fmt = header.fields.get("format", "")
    kv = dict(part.split("=", 1) for part in fmt.split(";")[1:] if "=" in part)
    if f_evt in _VERSION_NAMES:
        header.version = _VERSION_NAMES[f_evt]
    elif fmt.split(";")[0].strip().upper() in _VERSION_NAMES:
        header.version = _VERSION_NAMES[fmt.split(";")[0].strip().upper()]
    try:
        if "width" in kv and "height" in kv:
            header.geometry = SensorSize(int(kv["width"]), int(kv["height"]))
        elif "geometry" in header.fields:
            w, _, h = header.fields["geometry"].lower().partition("x")
            header.geometry = SensorSize(int(w), int(h))
    except ValueError:
        raise FormatError(f"RAW header geometry is not WIDTHxHEIGHT: {header.fields.get('geometry', fmt)!r}", path) from None
    return header


def resolve_raw_sensor(path: Path, header: RawHeader, sensor: SensorSize | None) -> SensorSize:
    """Header geometry, else ``--sensor``, else the size known for the header's plugin name."""
    geometry = header.geometry
    if geometry is None and sensor is None:
        geometry = PLUGIN_SENSORS.get(header.plugin)
    where = "the RAW header (no geometry" + (f", unknown plugin {header.plugin!r})" if header.plugin else ", no plugin name)")
    return resolve_sensor(path, geometry, sensor, where, says="the header says")


class RawSource(EventSource):
    """Streaming reader of a Prophesee RAW file in EVT 2.0, 2.1 or 3.0."""

    def __init__(self, path: str | Path, fmt: str | None = None, sensor: SensorSize | None = None,
                 block_words: int | None = None):
        path = Path(path)
        header = read_raw_header(path)
        version = header.version
        if fmt is not None and version is not None and fmt != version:
            raise FormatError(f"the header says {version} but the format {fmt} was requested", path)
        version = version or fmt
        if version is None:
            raise FormatError("RAW header names no EVT version ('% evt 3.0' or '% format EVT3'); pass --format", path)
        super().__init__(path, resolve_raw_sensor(path, header, sensor))
        self.format = version
        self.header = header
        self.word_dtype = WORD_DTYPES[version]
        size = path.stat().st_size
        data_bytes = size - header.data_offset
        if data_bytes % self.word_dtype.itemsize:
            raise FormatError(
                f"truncated: {data_bytes} data bytes is not a whole number of {self.word_dtype.itemsize}-byte "
                f"{version} words", path,
            )
        self.n_words = data_bytes // self.word_dtype.itemsize
        # Words per read: an EVT3 word yields at most 12 events, EVT2.1 32, so this keeps
        # one block's events within a few batches.
        self.block_words = block_words or (1 << 21)
        self.dropped_before_time_base = 0
        # EVT 2.1 from an IMX636 sends each 64-bit word as two little-endian 32-bit halves,
        # the half with type/time/x/y first; Metavision marks such files "endianness=legacy".
        self.evt21_legacy = version == "evt21" and "endianness=legacy" in header.fields.get("format", "").replace(" ", "")

    def _batches(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        stream = StreamDecoder(_KERNELS[self.format])
        itemsize = self.word_dtype.itemsize
        with open(self.path, "rb") as f:
            f.seek(self.header.data_offset)
            words_done = 0
            while words_done < self.n_words:
                words = np.fromfile(f, dtype=self.word_dtype, count=min(self.block_words, self.n_words - words_done))
                if len(words) == 0:
                    raise FormatError(f"truncated: file ended at word {words_done} of {self.n_words}", self.path)
                if self.evt21_legacy:
                    words = np.ascontiguousarray(words.view("<u4").reshape(-1, 2)[:, ::-1]).view("<u8").ravel()
                for batch in stream.feed(words):
                    yield batch
                if stream.error is not None:
                    index, kind = stream.error
                    raise FormatError(f"corrupt {self.format} data: unknown word type 0x{kind:X} "
                                      f"at byte {self.header.data_offset + (words_done + index) * itemsize}", self.path)
                words_done += len(words)
        yield from stream.finish()
        self.dropped_before_time_base = int(stream.state[codec.S_DROPPED])


class StreamDecoder:
    """Feeds blocks of words to a resumable EVT kernel and yields full batches.

    The output buffer persists across blocks, so batches come out full (BATCH_EVENTS) and
    none needs copying out of a mostly empty buffer; only the last one is trimmed. After
    :meth:`feed`, ``error`` is ``(word index in that block, word type)`` when an unknown
    word stopped decoding.
    """

    TRIGGER_CAPACITY = 1 << 16

    def __init__(self, kernel):
        self.kernel = kernel
        self.state = codec.new_state()
        self.error: tuple[int, int] | None = None
        self._new_buffers()

    def _new_buffers(self) -> None:
        self.ev = np.empty(BATCH_EVENTS, EVENT_DTYPE)
        self.tr = np.empty(self.TRIGGER_CAPACITY, TRIGGER_DTYPE)
        self.ne = 0
        self.nt = 0

    def _take(self) -> tuple[np.ndarray, np.ndarray]:
        out = trimmed(self.ev, self.ne), self.tr[: self.nt].copy()
        self._new_buffers()
        return out

    def feed(self, words: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        pos = 0
        while pos < len(words):
            ev, tr, ne, nt = self.ev, self.tr, self.ne, self.nt
            used, dn, dt = self.kernel(words[pos:], self.state, ev["t"][ne:], ev["x"][ne:], ev["y"][ne:],
                                       ev["p"][ne:], tr["t"][nt:], tr["id"][nt:], tr["p"][nt:])
            self.ne += dn
            self.nt += dt
            pos += used
            if self.state[codec.S_ERR_CODE]:
                self.error = (pos, int(self.state[codec.S_ERR_CODE]) - 1)
                return
            if pos < len(words):  # an output buffer is full
                yield self._take()

    def finish(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        if self.ne or self.nt:
            yield self._take()


def raw_header_bytes(version: str, sensor: SensorSize, extra: dict[str, str] | None = None) -> bytes:
    name = {"evt3": ("3.0", "EVT3"), "evt2": ("2.0", "EVT2"), "evt21": ("2.1", "EVT21")}[version]
    lines = [
        f"% evt {name[0]}",
        f"% format {name[1]};height={sensor.height};width={sensor.width}",
        f"% geometry {sensor.width}x{sensor.height}",
        "% integrator_name propsense",
    ]
    lines += [f"% {k} {v}" for k, v in (extra or {}).items()]
    lines.append("% end")
    return ("\n".join(lines) + "\n").encode("ascii")


class Evt3Writer:
    """Streams time-sorted events (and triggers) into an EVT 3.0 RAW file.

    Call :meth:`write` any number of times with consecutive chunks; each is encoded by a
    numba kernel straight to the file, so memory stays bounded by the chunk size.
    Timestamps must be >= 0 and non-decreasing across calls; x and y inside the sensor.
    """

    format = "evt3"

    def __init__(self, path: str | Path, sensor: SensorSize):
        self.path = Path(path)
        self.sensor = sensor
        if sensor.width > 2048 or sensor.height > 2048:
            raise FormatError(f"EVT 3.0 addresses at most 2048x2048 pixels, not {sensor}", self.path)
        self._state = codec.new_encoder_state()
        self._last_trig_t = -1
        self._file = open(self.path, "wb")
        self._file.write(raw_header_bytes("evt3", sensor))
        self.events_written = 0
        self.triggers_written = 0

    def write(self, events: np.ndarray, triggers: np.ndarray | None = None) -> None:
        if triggers is None:
            triggers = np.zeros(0, TRIGGER_DTYPE)
        # Events are validated inside the encoding loop; triggers (few) here.
        check_writable(self.path, events[:0], triggers, self.sensor, -1, self._last_trig_t)
        n, m = len(events), len(triggers)
        if n == 0 and m == 0:
            return
        ts = [a["t"] for a in (events, triggers) if len(a)]
        t_first = min(int(a[0]) for a in ts)
        t_last = max(int(a[-1]) for a in ts)
        out = np.empty(codec.evt3_words_bound(n, m, max(t_first, 0), t_last, self._state), np.uint16)
        saved = self._state.copy()
        k = codec.encode_evt3(events["t"], events["x"], events["y"], events["p"],
                              triggers["t"], triggers["id"], triggers["p"],
                              self.sensor.width, self.sensor.height, self._state, out)
        if k < 0:
            i, why = int(self._state[codec.E_ERR_INDEX]), int(self._state[codec.E_ERR_REASON])
            self._state[:] = saved
            raise_invalid(self.path, events, i, why, self.sensor)
        out[:k].tofile(self._file)
        if m:
            self._last_trig_t = int(triggers["t"][-1])
        self.events_written += n
        self.triggers_written += m

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_INVALID_REASONS = {1: "a negative timestamp", 2: "a timestamp before the previous one (each write must continue "
                    "the last, in time order)", 3: "a pixel outside the sensor", 4: "a polarity other than 0/1"}


def raise_invalid(path: Path, events: np.ndarray, i: int, why: int, sensor: SensorSize):
    raise FormatError(f"cannot write event {i} of this batch: {_INVALID_REASONS[why]} "
                      f"(t={int(events['t'][i])}, x={int(events['x'][i])}, y={int(events['y'][i])}, "
                      f"p={int(events['p'][i])}; sensor {sensor})", path)


def check_writable(path: Path, events: np.ndarray, triggers: np.ndarray, sensor: SensorSize,
                   last_t: int, last_trig_t: int) -> None:
    """Refuse what a writer would store wrongly: bad dtype, unsorted, negative time, off-sensor."""
    for name, arr, dtype in (("events", events, EVENT_DTYPE), ("triggers", triggers, TRIGGER_DTYPE)):
        if arr.dtype.names is None or not set(dtype.names) <= set(arr.dtype.names):
            raise FormatError(f"cannot write {name} of dtype {arr.dtype}; expected fields {dtype.names}", path)
    if len(events):
        i, why = codec.first_invalid_event(events["t"], events["x"], events["y"], events["p"],
                                           last_t, sensor.width, sensor.height)
        if i >= 0:
            raise_invalid(path, events, i, why, sensor)
    if len(triggers):
        i, why = codec.first_invalid_event(triggers["t"], np.zeros(len(triggers), np.uint16),
                                           np.zeros(len(triggers), np.uint16), triggers["p"], last_trig_t, 1, 1)
        if i >= 0:
            raise FormatError(f"cannot write trigger {i} of this batch: {_INVALID_REASONS[why]}", path)
