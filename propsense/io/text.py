"""CSV events: a header row naming the columns ``t,x,y,p``, one event per row.

``t`` is integer microseconds; ``p`` is 1/0 (also accepted: -1 for OFF, and the column
name ``on``, as faery writes). Leading ``#`` lines are comments; one of the form
``# sensor 1280x720`` (as the writer puts first) gives the sensor size, as do faery's
column names ``x@1280,y@720``; else ``--sensor`` is required. The file is parsed by pandas' C parser in blocks; a missing column, a
non-numeric or non-integer value names the file, the column and the line.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import FormatError
from ..events import EVENT_DTYPE, TRIGGER_DTYPE, SensorSize
from .source import BATCH_EVENTS, EventSource, no_geometry_error, parse_sensor

COLUMN_ALIASES = {"t": ("t", "t_us", "timestamp"), "x": ("x",), "y": ("y",), "p": ("p", "on", "polarity")}
_SENSOR_COMMENT = re.compile(r"^#\s*sensor[\s=:]+(\S+)", re.IGNORECASE)
_CSV_BLOCK = min(BATCH_EVENTS, 1 << 20)


def _read_preamble(path: Path) -> tuple[int, SensorSize | None, list[str]]:
    """Comment lines count, the sensor named in them, and the header row's column names."""
    comments = 0
    sensor = None
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.startswith("#"):
                comments += 1
                m = _SENSOR_COMMENT.match(line.strip())
                if m:
                    sensor = parse_sensor(m.group(1))
                continue
            header = [c.strip().lower() for c in line.strip().split(",")]
            return comments, sensor, header
    raise FormatError("empty CSV (no header row t,x,y,p)", path)


class CsvSource(EventSource):
    format = "csv"

    def __init__(self, path: str | Path, sensor: SensorSize | None = None):
        path = Path(path)
        self._comments, geometry, raw_header = _read_preamble(path)
        # faery writes the sensor size into the column names: t,x@1280,y@720,on
        header = [c.split("@", 1)[0] for c in raw_header]
        sizes = {c.split("@", 1)[0]: c.split("@", 1)[1] for c in raw_header if "@" in c}
        if geometry is None and sizes.get("x", "").isdigit() and sizes.get("y", "").isdigit():
            geometry = SensorSize(int(sizes["x"]), int(sizes["y"]))
        self._columns = {}
        for field, aliases in COLUMN_ALIASES.items():
            found = [c for c in header if c in aliases]
            if found:
                self._columns[field] = found[0]
        missing = [f for f in COLUMN_ALIASES if f not in self._columns]
        if missing:
            raise FormatError(f"missing column(s) {', '.join(missing)} in the header row {','.join(header)!r}; "
                              "expected a header t,x,y,p", path)
        if geometry is not None and sensor is not None and sensor != geometry:
            raise FormatError(f"the file says the sensor is {geometry} but {sensor} was given; drop --sensor or fix it", path)
        sensor = geometry or sensor
        if sensor is None:
            raise no_geometry_error(path, "the CSV (no '# sensor WIDTHxHEIGHT' line)")
        super().__init__(path, sensor)

    def _batches(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        names = {v: k for k, v in self._columns.items()}
        base = lambda c: c.strip().lower().split("@", 1)[0]  # noqa: E731
        no_trig = np.zeros(0, TRIGGER_DTYPE)
        first_line = self._comments + 2  # 1-based line number of the first data row
        row = 0
        try:
            reader = pd.read_csv(self.path, skiprows=self._comments, chunksize=_CSV_BLOCK,
                                 skipinitialspace=True, usecols=lambda c: base(c) in names,
                                 na_filter=False, engine="c", low_memory=False)
            for df in reader:
                df.columns = [names[base(c)] for c in df.columns]
                ev = np.empty(len(df), EVENT_DTYPE)
                for field in ("t", "x", "y", "p"):
                    ev[field] = self._integers(df[field], field, first_line + row)
                row += len(df)
                yield ev, no_trig
        except pd.errors.ParserError as exc:
            raise FormatError(f"malformed CSV ({str(exc).splitlines()[0]})", self.path) from None

    def _integers(self, col: pd.Series, field: str, line0: int) -> np.ndarray:
        """The column as int64 (pandas' C parser already made integers of clean columns);
        anything else is located and named."""
        if col.dtype.kind in "iu":
            values = col.to_numpy(dtype=np.int64)
            bad = np.zeros(len(values), bool)
        else:
            as_float = pd.to_numeric(col, errors="coerce").to_numpy(dtype=np.float64)
            bad = ~np.isfinite(as_float) | (as_float != np.round(as_float))
            values = np.where(bad, 0, as_float).astype(np.int64)
        if field == "p":
            bad |= (values != 0) & (values != 1) & (values != -1)
        elif field in ("x", "y"):
            bad |= values < 0
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            what = {"p": "0/1 (or -1 for OFF)", "x": "a non-negative integer", "y": "a non-negative integer",
                    "t": "an integer number of microseconds"}[field]
            raise FormatError(f"line {line0 + i}: column '{self._columns[field]}' is {str(col.iloc[i])!r}, "
                              f"expected {what}", self.path)
        if field == "p":
            return (values > 0).astype(np.uint8)
        return values


class CsvWriter:
    """Writes ``# sensor WxH`` then a ``t,x,y,p`` header and one row per event (triggers are not stored)."""

    format = "csv"

    def __init__(self, path: str | Path, sensor: SensorSize):
        from .raw import check_writable

        self._check = check_writable
        self.path = Path(path)
        self.sensor = sensor
        self._f = open(self.path, "w", encoding="ascii", newline="\n")
        self._f.write(f"# sensor {sensor}\nt,x,y,p\n")
        self._last_t = -1
        self.events_written = 0

    def write(self, events: np.ndarray, triggers: np.ndarray | None = None) -> None:
        if triggers is not None and len(triggers):
            raise FormatError("CSV event files hold no triggers; write them to evt3 or hdf5", self.path)
        self._check(self.path, events, np.zeros(0, TRIGGER_DTYPE), self.sensor, self._last_t, -1)
        if len(events):
            table = np.stack([events[k].astype(np.int64) for k in ("t", "x", "y", "p")], axis=1)
            np.savetxt(self._f, table, fmt="%d", delimiter=",")
            self._last_t = int(events["t"][-1])
            self.events_written += len(events)

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
