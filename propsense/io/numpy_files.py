"""NumPy files: ``.npy`` (one structured array t,x,y,p) and ``.npz`` archives.

A ``.npy`` holds a structured array with fields ``t`` (µs), ``x``, ``y``, ``p`` (any integer
types), or an ``(N, 4)`` integer array with those columns in that order. It carries no
sensor size: ``--sensor`` is required. It is memory-mapped and read in slices.

A ``.npz`` holds ``events`` (as a .npy) and optionally ``triggers`` (fields t, id, p) and
scalar ``width`` and ``height`` (the writer stores them). Members are streamed out of the
zip (stored or deflated) in slices, never loaded whole.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import FormatError
from ..events import EVENT_DTYPE, TRIGGER_DTYPE, SensorSize
from .source import BATCH_EVENTS, EventSource, no_geometry_error, resolve_sensor, polarity_from


def _as_events(path: Path, block: np.ndarray, first_index: int) -> np.ndarray:
    ev = np.empty(len(block), EVENT_DTYPE)
    columns = {k: (block[k] if block.dtype.names else block[:, j]) for j, k in enumerate(EVENT_DTYPE.names)}
    for k in ("x", "y"):
        if len(ev) and columns[k].min() < 0:
            raise FormatError(f"negative pixel coordinate {k} near event {first_index}", path)
    for k in ("t", "x", "y"):
        ev[k] = columns[k]
    ev["p"] = polarity_from(columns["p"], path, first_index)
    return ev


def _check_array_layout(path: Path, dtype: np.dtype, shape: tuple, what: str) -> None:
    if dtype.names:
        missing = [k for k in EVENT_DTYPE.names if k not in dtype.names]
        if missing:
            raise FormatError(f"{what} lacks field(s) {', '.join(missing)}; expected t, x, y, p", path)
        bad = [k for k in EVENT_DTYPE.names if dtype[k].kind not in "iub"]
        if bad:
            raise FormatError(f"{what} field(s) {', '.join(bad)} are not integers (t must be integer microseconds)", path)
    elif not (len(shape) == 2 and shape[1] == 4 and dtype.kind in "iu"):
        raise FormatError(f"{what} is {dtype} of shape {shape}; expected a structured array t,x,y,p "
                          "or an (N, 4) integer array of columns t,x,y,p", path)


class NpySource(EventSource):
    format = "npy"

    def __init__(self, path: str | Path, sensor: SensorSize | None = None):
        path = Path(path)
        try:
            self._arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise FormatError(f"not a readable .npy file ({str(exc).splitlines()[0]})", path) from None
        _check_array_layout(path, self._arr.dtype, self._arr.shape, "the array")
        if sensor is None:
            raise no_geometry_error(path, "a .npy file")
        super().__init__(path, sensor)

    def _batches(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        no_trig = np.zeros(0, TRIGGER_DTYPE)
        for a in range(0, len(self._arr), BATCH_EVENTS):
            yield _as_events(self.path, np.asarray(self._arr[a: a + BATCH_EVENTS]), a), no_trig


def _member_header(zf: zipfile.ZipFile, name: str, path: Path):
    with zf.open(name) as fh:
        version = np.lib.format.read_magic(fh)
        shape, fortran, dtype = np.lib.format._read_array_header(fh, version)  # noqa: SLF001 - public in numpy 2
        if fortran and len(shape) > 1:
            raise FormatError(f"member {name} is Fortran-ordered; expected C order", path)
    return shape, dtype


def _stream_member(zf: zipfile.ZipFile, name: str, rows: int) -> Iterator[np.ndarray]:
    with zf.open(name) as fh:
        version = np.lib.format.read_magic(fh)
        shape, _, dtype = np.lib.format._read_array_header(fh, version)  # noqa: SLF001
        row_dtype = np.dtype((dtype, shape[1:])) if len(shape) > 1 else dtype
        left = shape[0] if shape else 0
        while left > 0:
            k = min(rows, left)
            buf = fh.read(k * row_dtype.itemsize)
            if len(buf) < k * row_dtype.itemsize:
                raise EOFError(name)
            block = np.frombuffer(buf, dtype=dtype).reshape((k,) + tuple(shape[1:]))
            left -= k
            yield block


class NpzSource(EventSource):
    format = "npz"

    def __init__(self, path: str | Path, sensor: SensorSize | None = None):
        path = Path(path)
        try:
            with zipfile.ZipFile(path) as zf:
                names = set(zf.namelist())
                if "events.npy" not in names:
                    raise FormatError(f"no 'events' array in the archive (it holds {sorted(n[:-4] for n in names)})", path)
                shape, dtype = _member_header(zf, "events.npy", path)
                _check_array_layout(path, dtype, shape, "'events'")
                self.n_events = shape[0]
                geometry = None
                if "width.npy" in names and "height.npy" in names:
                    with zf.open("width.npy") as fw, zf.open("height.npy") as fh:
                        geometry = SensorSize(int(np.load(fw)), int(np.load(fh)))
                self.has_triggers = "triggers.npy" in names
        except zipfile.BadZipFile as exc:
            raise FormatError(f"not a readable .npz archive ({exc})", path) from None
        sensor = resolve_sensor(path, geometry, sensor, "the archive (no width/height arrays)")
        super().__init__(path, sensor)

    def _batches(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        try:
            with zipfile.ZipFile(self.path) as zf:
                trig = np.zeros(0, TRIGGER_DTYPE)
                if self.has_triggers:
                    with zf.open("triggers.npy") as ft:
                        raw = np.load(ft, allow_pickle=False)
                    trig = np.empty(len(raw), TRIGGER_DTYPE)
                    for k in TRIGGER_DTYPE.names:
                        trig[k] = raw[k]
                ti = 0
                done = 0
                for block in _stream_member(zf, "events.npy", BATCH_EVENTS):
                    ev = _as_events(self.path, block, done)
                    done += len(ev)
                    tj = len(trig) if done == self.n_events else int(np.searchsorted(trig["t"], ev["t"][-1], side="right"))
                    yield ev, trig[ti:tj]
                    ti = tj
                if ti < len(trig):
                    yield np.zeros(0, EVENT_DTYPE), trig[ti:]
        except (EOFError, zipfile.BadZipFile, ValueError) as exc:
            raise FormatError(f"truncated or corrupt archive ({exc})", self.path) from None


class NpzWriter:
    """Streams events into a ``.npz`` (``events``, ``triggers``, ``width``, ``height``).

    Rows go to temporary files beside the output while writing; :meth:`close` copies them
    into the (uncompressed) archive block by block, so memory stays bounded.
    """

    format = "npz"

    def __init__(self, path: str | Path, sensor: SensorSize):
        from .raw import check_writable

        self._check = check_writable
        self.path = Path(path)
        self.sensor = sensor
        self._tmp = {k: tempfile.NamedTemporaryFile(dir=self.path.parent, prefix=f".{self.path.name}.{k}.", delete=False)
                     for k in ("events", "triggers")}
        self._n = {"events": 0, "triggers": 0}
        self._last_t = -1
        self._last_trig_t = -1
        self._closed = False

    @property
    def events_written(self) -> int:
        return self._n["events"]

    def write(self, events: np.ndarray, triggers: np.ndarray | None = None) -> None:
        if triggers is None:
            triggers = np.zeros(0, TRIGGER_DTYPE)
        self._check(self.path, events, triggers, self.sensor, self._last_t, self._last_trig_t)
        for key, arr, dtype in (("events", events, EVENT_DTYPE), ("triggers", triggers, TRIGGER_DTYPE)):
            if len(arr):
                out = np.empty(len(arr), dtype)
                for k in dtype.names:
                    out[k] = arr[k]
                self._tmp[key].write(out.tobytes())
                self._n[key] += len(arr)
        if len(events):
            self._last_t = int(events["t"][-1])
        if len(triggers):
            self._last_trig_t = int(triggers["t"][-1])

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            with zipfile.ZipFile(self.path, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
                for key, dtype in (("events", EVENT_DTYPE), ("triggers", TRIGGER_DTYPE)):
                    tmp = self._tmp[key]
                    tmp.flush()
                    with zf.open(f"{key}.npy", "w", force_zip64=True) as out:
                        header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                                  "shape": (self._n[key],)}
                        np.lib.format.write_array_header_2_0(out, header)
                        with open(tmp.name, "rb") as src:
                            while block := src.read(1 << 24):
                                out.write(block)
                for key, value in (("width", self.sensor.width), ("height", self.sensor.height)):
                    with zf.open(f"{key}.npy", "w") as out:
                        np.lib.format.write_array(out, np.asarray(value, dtype=np.int64))
        finally:
            for tmp in self._tmp.values():
                tmp.close()
                os.unlink(tmp.name)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
