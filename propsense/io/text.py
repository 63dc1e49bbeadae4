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

import numba
import numpy as np
import pandas as pd

from ..errors import FormatError
from ..events import EVENT_DTYPE, TRIGGER_DTYPE, SensorSize
from .source import BATCH_EVENTS, EventSource, resolve_sensor, parse_sensor

COLUMN_ALIASES = {"t": ("t", "t_us", "timestamp"), "x": ("x",), "y": ("y",), "p": ("p", "on", "polarity")}
_SENSOR_COMMENT = re.compile(r"^#\s*sensor[\s=:]+(\S+)", re.IGNORECASE)
_CSV_BLOCK = min(BATCH_EVENTS, 1 << 20)
_CSV_BYTES = 1 << 24


@numba.njit(cache=True, nogil=True)
def _parse_int_rows(buf, out):
    """Rows of four comma-separated integers from ``buf`` (which ends with a newline).

    Spaces and tabs around fields, ``\\r\\n`` line ends and blank lines are accepted.
    Returns ``(rows, err_col, end)``: rows parsed into ``out`` (stopping when it is full),
    the column of the first malformed field (-1 when none), and the byte offset where parsing
    stopped (the start of the malformed line, or of the first unparsed one).
    """
    n = buf.shape[0]
    cap = out.shape[0]
    i = 0
    r = 0
    while i < n and r < cap:
        c = buf[i]
        if c == 10 or c == 13:
            i += 1
            continue
        line_start = i
        for col in range(4):
            while i < n and (buf[i] == 32 or buf[i] == 9):
                i += 1
            neg = False
            if i < n and (buf[i] == 45 or buf[i] == 43):
                neg = buf[i] == 45
                i += 1
            v = np.int64(0)
            nd = 0
            while i < n and 48 <= buf[i] <= 57:
                v = v * 10 + (buf[i] - 48)
                i += 1
                nd += 1
            while i < n and (buf[i] == 32 or buf[i] == 9):
                i += 1
            ok = nd > 0 and nd <= 18 and i < n
            if ok:
                if col < 3:
                    ok = buf[i] == 44
                else:
                    if buf[i] == 13:
                        i += 1
                    ok = i < n and buf[i] == 10
            if not ok:
                return r, col, line_start
            out[r, col] = -v if neg else v
            i += 1
        r += 1
    return r, -1, i


def _read_preamble(path: Path) -> tuple[int, SensorSize | None, list[str], int]:
    """Comment lines count, the sensor named in them, the header row's column names and the
    byte offset of the first data row."""
    comments = 0
    sensor = None
    offset = 0
    with open(path, "rb") as f:
        for raw in f:
            offset += len(raw)
            line = raw.decode("utf-8", errors="replace")
            if line.startswith("#"):
                comments += 1
                m = _SENSOR_COMMENT.match(line.strip())
                if m:
                    sensor = parse_sensor(m.group(1))
                continue
            header = [c.strip().lower() for c in line.strip().split(",")]
            return comments, sensor, header, offset
    raise FormatError("empty CSV (no header row t,x,y,p)", path)


class CsvSource(EventSource):
    format = "csv"

    def __init__(self, path: str | Path, sensor: SensorSize | None = None):
        path = Path(path)
        self._comments, geometry, raw_header, self._data_offset = _read_preamble(path)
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
        sensor = resolve_sensor(path, geometry, sensor, "the CSV (no '# sensor WIDTHxHEIGHT' line)")
        super().__init__(path, sensor)
        # The numba parser handles the usual file: exactly the four columns, integers only.
        self._order = [next(f for f, a in COLUMN_ALIASES.items() if c in a) for c in header] \
            if len(header) == 4 and set(self._columns.values()) == set(header) else None

    def _batches(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        if self._order is not None:
            yield from self._fast_batches()
        else:
            yield from self._pandas_batches()

    def _fast_batches(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        no_trig = np.zeros(0, TRIGGER_DTYPE)
        line = self._comments + 2  # 1-based line number of the first data row
        cols = [self._order.index(f) for f in ("t", "x", "y", "p")]
        carry = b""
        with open(self.path, "rb") as f:
            f.seek(self._data_offset)
            while True:
                block = f.read(_CSV_BYTES)
                eof = len(block) < _CSV_BYTES
                data = carry + block
                if eof:
                    if data and not data.endswith(b"\n"):
                        data += b"\n"
                    carry = b""
                else:
                    cut = data.rfind(b"\n") + 1
                    if cut == 0:
                        carry = data
                        continue
                    data, carry = data[:cut], data[cut:]
                buf = np.frombuffer(data, np.uint8)
                pos = 0
                while pos < len(buf):
                    out = np.empty((_CSV_BLOCK, 4), np.int64)
                    rows, err_col, end = _parse_int_rows(buf[pos:], out)
                    if err_col >= 0:
                        self._raise_parse_error(buf, pos, end, err_col, line)
                    table = out[:rows]
                    ev = np.empty(rows, EVENT_DTYPE)
                    for field, c in zip(("t", "x", "y", "p"), cols):
                        ev[field] = self._checked(table[:, c], field, buf, pos, line)
                    line += int(np.count_nonzero(buf[pos: pos + end] == 10))
                    pos += end
                    if rows:
                        yield ev, no_trig
                if eof:
                    return

    def _raise_parse_error(self, buf, pos, end, err_col, line0):
        start = pos + end
        line = line0 + int(np.count_nonzero(buf[pos:start] == 10))
        eol = buf[start:].tobytes().find(b"\n")
        text = buf[start: start + (eol if eol >= 0 else len(buf))].tobytes().decode("utf-8", "replace").rstrip("\r")
        fields = text.split(",")
        field = self._order[err_col] if err_col < 4 else None
        if len(fields) != 4:
            raise FormatError(f"line {line}: {len(fields)} fields, expected 4 ({','.join(self._order)})", self.path)
        what = {"p": "0/1 (or -1 for OFF)", "x": "a non-negative integer", "y": "a non-negative integer",
                "t": "an integer number of microseconds"}[field]
        raise FormatError(f"line {line}: column '{self._columns[field]}' is {fields[err_col].strip()!r}, "
                          f"expected {what}", self.path)

    def _checked(self, values, field, buf, pos, line0):
        if field == "p":
            bad = (values != 0) & (values != 1) & (values != -1)
        elif field in ("x", "y"):
            bad = values < 0
        else:
            return values
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            line_starts = np.concatenate([[0], np.flatnonzero(buf[pos:] == 10) + 1])
            # Row i is the i-th non-blank line; blank lines are rare, so locate it by scanning.
            row = -1
            for a in line_starts[:-1]:
                if buf[pos + a] not in (10, 13):
                    row += 1
                    if row == i:
                        self._raise_parse_error(buf, pos, int(a), self._order.index(field), line0)
        return (values > 0).astype(np.uint8) if field == "p" else values

    def _pandas_batches(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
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
