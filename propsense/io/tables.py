"""CSV tables of typed records (the one CSV reader and writer of the project).

A table's columns are a dtype's field names; reading checks every column is present and
numeric and names the file, the column and the row when one is not. A last row with fewer fields
than the header (a file cut off mid-write) and an empty integer or flag field are refused too:
pandas would read both as NaN, and a NaN flag as set.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import FormatError


def write_table(path: str | Path, records: np.ndarray, float_format: str = "%.9g") -> None:
    """Write a structured array as CSV with a header row of its field names."""
    df = pd.DataFrame({name: records[name] for name in records.dtype.names})
    for name in records.dtype.names:
        if records.dtype[name] == np.bool_:
            df[name] = df[name].astype(np.int8)
    df.to_csv(path, index=False, float_format=float_format)


def read_columns(path: str | Path, columns: list[str], optional: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Read the named float columns of a CSV, checking presence and numeric values."""
    path = Path(path)
    if not path.is_file():
        raise FormatError("file not found", path)
    try:
        df = pd.read_csv(path, skipinitialspace=True, comment="#")
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise FormatError(f"not a readable CSV table ({str(exc).splitlines()[0]})", path) from None
    df.columns = [str(c).strip() for c in df.columns]
    if len(df):
        _check_last_row_complete(path, len(df.columns), len(df) - 1)
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise FormatError(
            f"missing column(s) {', '.join(missing)}; expected header: {', '.join(columns)}", path
        )
    out = {}
    for c in list(columns) + [c for c in optional if c in df.columns]:
        col = pd.to_numeric(df[c], errors="coerce")
        bad = col.isna() & df[c].notna()
        if bad.any():
            row = int(np.flatnonzero(bad.to_numpy())[0])
            raise FormatError(f"column '{c}' row {file_line(path, row)} is not a number: {df[c].iloc[row]!r}", path)
        out[c] = col.to_numpy(dtype=float)
    return out


def file_line(path: str | Path, data_row: int) -> int:
    """The file's line number (from 1, the header's line included) of data row ``data_row`` (from
    0, as pandas numbers the rows: blank lines and ``#`` comment lines are no rows). Read only
    when an error is reported."""
    counted = 0  # the header is the first line counted
    with open(path, "rb") as f:
        for number, line in enumerate(f, start=1):
            if line.split(b"#", 1)[0].strip():
                if counted == data_row + 1:
                    return number
                counted += 1
    return data_row + 2


def _check_last_row_complete(path: Path, n_fields: int, last_row: int, tail_bytes: int = 1 << 16) -> None:
    """Refuse a file whose last data row (``last_row``, from 0) has fewer fields than its header:
    where a write was cut off, pandas would fill the missing fields with NaN. Only the end is read
    (truncation happens there); a trailing ``#`` comment is not a field, and a file with quotes is
    not checked (a quoted comma is no separator)."""
    with open(path, "rb") as f:
        f.seek(0, 2)
        size = f.tell()
        f.seek(max(size - tail_bytes, 0))
        tail = f.read()
    if b'"' in tail:
        return
    lines = [ln.split(b"#", 1)[0].strip() for ln in tail.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines:
        return
    found = lines[-1].count(b",") + 1
    if found < n_fields:
        raise FormatError(
            f"row {file_line(path, last_row)} has {found} of the header's {n_fields} fields: the file ends mid-row "
            "(cut off while it was written?); write it again, or delete that row", path)


def read_table(path: str | Path, dtype: np.dtype, optional: tuple[str, ...] = ()) -> np.ndarray:
    """Read a CSV written by :func:`write_table` back into a structured array of ``dtype``.

    Columns named in ``optional`` may be absent (a file written before they existed): they
    read as NaN (floats) or False (flags). A table with a ``t_s`` column must be sorted by it
    (:func:`check_monotonic`): every reader searches these tables by time."""
    cols = read_columns(path, [n for n in dtype.names if n not in optional], optional)
    n = len(next(iter(cols.values()))) if cols else 0
    rec = np.zeros(n, dtype=dtype)
    for name in dtype.names:
        if name not in cols:
            if dtype[name].kind == "f":
                rec[name] = np.nan
            continue
        if dtype[name].kind != "f" and np.isnan(cols[name]).any():
            row = int(np.flatnonzero(np.isnan(cols[name]))[0])
            kind = "a flag (0 or 1)" if dtype[name] == np.bool_ else "an integer"
            raise FormatError(f"column '{name}' row {file_line(path, row)} is empty; it must hold {kind}", path)
        rec[name] = cols[name].astype(dtype[name]) if dtype[name] != np.bool_ else cols[name] != 0
    if "t_s" in cols:
        check_monotonic(path, cols["t_s"])
    return rec


def check_monotonic(path: str | Path, t: np.ndarray, column: str = "t_s") -> None:
    """Refuse a time column with an empty value or one that decreases (equal times are allowed)."""
    if np.isnan(t).any():
        row = int(np.flatnonzero(np.isnan(t))[0])
        raise FormatError(f"column '{column}' row {file_line(path, row)} is empty; every row needs its time", path)
    if len(t) > 1 and np.any(np.diff(t) < 0):
        row = int(np.flatnonzero(np.diff(t) < 0)[0]) + 1
        raise FormatError(f"column '{column}' decreases at row {file_line(path, row)}; rows must be sorted by time",
                          path)
