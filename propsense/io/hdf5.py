"""HDF5 events in the plain layout ``events/{t,x,y,p}`` (+ optional ``triggers/{t,id,p}``).

``t`` is integer microseconds, ``x``/``y`` pixel indices, ``p`` 1=ON 0=OFF. The sensor size
is the ``width`` and ``height`` attributes of the file root or the ``events`` group (as the
writer stores them), else the caller's ``sensor``, else a FormatError. Prophesee Metavision
HDF5 files (``CD/events`` compressed with their ECF filter, on no public registry) are
recognised and refused with that reason.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from ..errors import FormatError
from ..events import EVENT_DTYPE, TRIGGER_DTYPE, SensorSize
from .source import BATCH_EVENTS, EventSource, resolve_sensor, polarity_from

EVENT_FIELDS = ("t", "x", "y", "p")
TRIGGER_FIELDS = ("t", "id", "p")
_H5_CHUNK = 1 << 18


def _open(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise FormatError(f"not a readable HDF5 file ({str(exc).splitlines()[0]})", path) from None


class Hdf5Source(EventSource):
    format = "hdf5"

    def __init__(self, path: str | Path, sensor: SensorSize | None = None):
        path = Path(path)
        with _open(path) as f:
            if "events" not in f:
                if "CD" in f and "events" in f["CD"]:
                    raise FormatError("a Metavision HDF5 file (CD/events, ECF-compressed): not supported; "
                                      "convert it to RAW or DAT with the Metavision SDK", path)
                raise FormatError("no 'events' group; expected datasets events/t, events/x, events/y, events/p", path)
            g = f["events"]
            missing = [k for k in EVENT_FIELDS if k not in g]
            if missing:
                raise FormatError(f"missing dataset(s) {', '.join('events/' + m for m in missing)}", path)
            lengths = {k: g[k].shape[0] if g[k].ndim == 1 else -1 for k in EVENT_FIELDS}
            if len(set(lengths.values())) != 1 or -1 in lengths.values():
                raise FormatError(f"events datasets must be 1-D of equal length, got {lengths}", path)
            for k in EVENT_FIELDS:
                if g[k].dtype.kind not in "iub":
                    raise FormatError(f"events/{k} has dtype {g[k].dtype}; expected integers (t in microseconds)", path)
            self.n_events = lengths["t"]
            geometry = None
            for obj in (f, g):
                if "width" in obj.attrs and "height" in obj.attrs:
                    geometry = SensorSize(int(obj.attrs["width"]), int(obj.attrs["height"]))
                    break
            self.has_triggers = "triggers" in f and all(k in f["triggers"] for k in TRIGGER_FIELDS)
        sensor = resolve_sensor(path, geometry, sensor, "the file (no width/height attributes)")
        super().__init__(path, sensor)

    def _batches(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        with _open(self.path) as f:
            g = f["events"]
            if self.has_triggers:
                tg = f["triggers"]
                trig = np.empty(tg["t"].shape[0], TRIGGER_DTYPE)
                for k in TRIGGER_FIELDS:
                    trig[k] = tg[k][:]
            else:
                trig = np.zeros(0, TRIGGER_DTYPE)
            ti = 0
            for a in range(0, self.n_events, BATCH_EVENTS):
                b = min(a + BATCH_EVENTS, self.n_events)
                ev = np.empty(b - a, EVENT_DTYPE)
                for k in ("t", "x", "y"):
                    ev[k] = g[k][a:b]
                ev["p"] = polarity_from(g["p"][a:b], self.path, a)
                # Triggers up to this batch's last event go with it, so both streams stay in step.
                tj = len(trig) if b == self.n_events else int(np.searchsorted(trig["t"], ev["t"][-1], side="right"))
                yield ev, trig[ti:tj]
                ti = tj
            if ti < len(trig):
                yield np.zeros(0, EVENT_DTYPE), trig[ti:]


class Hdf5Writer:
    """Streams events into ``events/{t,x,y,p}`` (chunked, resizable datasets)."""

    format = "hdf5"

    def __init__(self, path: str | Path, sensor: SensorSize):
        from .raw import check_writable

        self._check = check_writable
        self.path = Path(path)
        self.sensor = sensor
        self._f = h5py.File(self.path, "w")
        self._f.attrs["width"] = sensor.width
        self._f.attrs["height"] = sensor.height
        self._f.attrs["generator"] = "propsense"
        self._ev = {k: self._f.create_dataset(f"events/{k}", shape=(0,), maxshape=(None,), dtype=EVENT_DTYPE[k],
                                              chunks=(_H5_CHUNK,)) for k in EVENT_FIELDS}
        self._tr = {k: self._f.create_dataset(f"triggers/{k}", shape=(0,), maxshape=(None,), dtype=TRIGGER_DTYPE[k],
                                              chunks=(4096,)) for k in TRIGGER_FIELDS}
        self._last_t = -1
        self._last_trig_t = -1
        self.events_written = 0
        self.triggers_written = 0

    def write(self, events: np.ndarray, triggers: np.ndarray | None = None) -> None:
        if triggers is None:
            triggers = np.zeros(0, TRIGGER_DTYPE)
        self._check(self.path, events, triggers, self.sensor, self._last_t, self._last_trig_t)
        for arr, dsets, fields in ((events, self._ev, EVENT_FIELDS), (triggers, self._tr, TRIGGER_FIELDS)):
            if len(arr) == 0:
                continue
            n0 = dsets["t"].shape[0]
            for k in fields:
                dsets[k].resize((n0 + len(arr),))
                dsets[k][n0:] = arr[k]
        if len(events):
            self._last_t = int(events["t"][-1])
            self.events_written += len(events)
        if len(triggers):
            self._last_trig_t = int(triggers["t"][-1])
            self.triggers_written += len(triggers)

    def close(self) -> None:
        if self._f.id.valid:
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
