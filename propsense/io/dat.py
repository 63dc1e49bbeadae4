"""Prophesee DAT files (CD events): ``%`` header lines, two bytes (event type, event size),
then 8-byte records ``uint32 t`` (µs) and ``uint32`` with x in bits 0-13, y in bits 14-27
and polarity in bits 28-31.

The sensor size is the header's ``% Width`` / ``% Height`` (or ``% geometry``), else the
caller's, else a FormatError. The 32-bit timestamp wraps every 71.6 minutes: a decrease of
more than 2^31 µs between consecutive records is taken as a wrap (faery instead clamps it,
which freezes time); smaller decreases are reported as out-of-order timestamps.
Decoding is vectorised numpy over memory-mapped blocks.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import FormatError
from ..events import TRIGGER_DTYPE, SensorSize
from .raw import read_raw_header
from .source import BATCH_EVENTS, EventSource, resolve_sensor

CD_TYPES = (0x00, 0x0C)  # Event2D and EventCD


class DatSource(EventSource):
    format = "dat"

    def __init__(self, path: str | Path, sensor: SensorSize | None = None):
        path = Path(path)
        header = read_raw_header(path)
        f = header.fields
        version = f.get("Version", "2").strip()
        if version != "2":
            raise FormatError(f"DAT version {version} is not supported (only version 2)", path)
        geometry = None
        try:
            if "Width" in f and "Height" in f:
                geometry = SensorSize(int(f["Width"]), int(f["Height"]))
            elif header.geometry is not None:
                geometry = header.geometry
        except ValueError:
            raise FormatError(f"DAT header Width/Height are not integers: {f.get('Width')!r}, {f.get('Height')!r}", path) from None
        sensor = resolve_sensor(path, geometry, sensor, "the DAT header (no Width/Height)", says="the header says")
        super().__init__(path, sensor)
        size = path.stat().st_size
        if size < header.data_offset + 2:
            raise FormatError("truncated: no event type/size bytes after the header", path)
        with open(path, "rb") as fh:
            fh.seek(header.data_offset)
            ev_type, ev_size = fh.read(2)
        if ev_type not in CD_TYPES:
            raise FormatError(f"DAT event type 0x{ev_type:02X} is not CD events (0x00 or 0x0C)", path)
        if ev_size != 8:
            raise FormatError(f"DAT event size {ev_size} bytes; expected 8", path)
        self._offset = header.data_offset + 2
        data = size - self._offset
        if data % 8:
            raise FormatError(f"truncated: {data} data bytes is not a whole number of 8-byte events", path)
        self.n_events = data // 8

    def _batches(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        from . import evt_codec as codec
        from ..events import EVENT_DTYPE

        if self.n_events == 0:
            return
        words = np.memmap(self.path, dtype="<u4", mode="r", offset=self._offset, shape=(self.n_events, 2))
        no_trig = np.zeros(0, TRIGGER_DTYPE)
        state = np.array([-1, 0], np.int64)
        for a in range(0, self.n_events, BATCH_EVENTS):
            block = np.asarray(words[a: a + BATCH_EVENTS])
            ev = np.empty(len(block), EVENT_DTYPE)
            codec.decode_dat(block, state, ev["t"], ev["x"], ev["y"], ev["p"])
            yield ev, no_trig
