"""Event-file readers and writers, and THE chunk iterator of the project.

Every format is opened with :func:`open_events` into an :class:`~.source.EventSource`
whose ``batches()`` stream ``(events, triggers)`` (:data:`~propsense.events.EVENT_DTYPE`,
:data:`~propsense.events.TRIGGER_DTYPE`) in time order and bounded memory;
:func:`iter_chunks` turns any source into fixed time windows
(:class:`~propsense.events.EventChunk`). :func:`open_writer` streams events into a file.
:func:`summarize` computes what ``propsense info`` prints. See README, "Formats".
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator
from pathlib import Path

from ..errors import FormatError
from ..events import DEFAULT_CHUNK_US, EventChunk, SensorSize
from .chunking import rechunk
from .source import EventSource, parse_sensor

FORMATS: dict[str, str] = {
    "evt2": "Prophesee RAW, EVT 2.0 (32-bit words), .raw",
    "evt21": "Prophesee RAW, EVT 2.1 (64-bit vectorised words), .raw",
    "evt3": "Prophesee RAW, EVT 3.0 (16-bit vectorised words), .raw",
    "dat": "Prophesee DAT (CD events, 8 bytes each), .dat",
    "aedat4": "iniVation AEDAT 4 (events and trigger tracks), .aedat4",
    "csv": "CSV with a header row t,x,y,p (t in µs; p 1=ON 0=OFF), .csv",
    "npy": "NumPy structured array with fields t,x,y,p, .npy",
    "npz": "NumPy archive: 'events' (t,x,y,p) [+ 'triggers', 'width', 'height'], .npz",
    "hdf5": "HDF5 with datasets events/{x,y,t,p} [+ triggers/{t,id,p}], .h5 .hdf5",
    "rosbag": "ROS 1 .bag or ROS 2 bag (directory, .db3, .mcap) of event_camera_msgs/EventPacket (evt3), "
              "dvs_msgs/EventArray or prophesee_event_msgs/EventArray",
}

# format -> (module, class) of its reader; modules are imported on first use.
_READERS: dict[str, tuple[str, str]] = {
    "evt2": ("raw", "RawSource"),
    "evt21": ("raw", "RawSource"),
    "evt3": ("raw", "RawSource"),
    "dat": ("dat", "DatSource"),
    "aedat4": ("aedat4", "Aedat4Source"),
    "csv": ("text", "CsvSource"),
    "npy": ("numpy_files", "NpySource"),
    "npz": ("numpy_files", "NpzSource"),
    "hdf5": ("hdf5", "Hdf5Source"),
    "rosbag": ("rosbag", "RosbagSource"),
}

_WRITERS: dict[str, tuple[str, str]] = {
    "evt3": ("raw", "Evt3Writer"),
    "hdf5": ("hdf5", "Hdf5Writer"),
    "npz": ("numpy_files", "NpzWriter"),
    "csv": ("text", "CsvWriter"),
}
WRITER_FORMATS = tuple(_WRITERS)

_EXTENSIONS = {
    ".dat": "dat", ".aedat4": "aedat4", ".csv": "csv", ".npy": "npy", ".npz": "npz",
    ".h5": "hdf5", ".hdf5": "hdf5", ".bag": "rosbag", ".db3": "rosbag", ".mcap": "rosbag",
}
_MAGIC = [
    (b"#!AER-DAT4", "aedat4"), (b"\x89HDF\r\n\x1a\n", "hdf5"), (b"\x93NUMPY", "npy"), (b"PK\x03\x04", "npz"),
    (b"#ROSBAG V2.0", "rosbag"), (b"\x89MCAP", "rosbag"), (b"SQLite format 3\x00", "rosbag"),
]


def _check_format_name(fmt: str, path: Path | None = None) -> str:
    if fmt not in FORMATS:
        raise FormatError(f"unknown event format {fmt!r}; known: {', '.join(FORMATS)}", path)
    return fmt


def detect_format(path: str | Path) -> str:
    """The format of ``path`` from its magic bytes, its header, else its extension."""
    path = Path(path)
    if not path.exists():
        raise FormatError("no such file or directory", path)
    if path.is_dir():
        if (path / "metadata.yaml").is_file() or any(path.glob("*.db3")) or any(path.glob("*.mcap")):
            return "rosbag"
        raise FormatError("a directory, and not a ROS 2 bag (no metadata.yaml, .db3 or .mcap inside)", path)
    with open(path, "rb") as f:
        head = f.read(64)
    if not head:
        raise FormatError("empty file", path)
    for magic, fmt in _MAGIC:
        if head.startswith(magic):
            return fmt
    ext = path.suffix.lower()
    if head.startswith(b"%"):
        from .raw import read_raw_header

        header = read_raw_header(path)
        if header.version:
            return header.version
        if ext == ".dat" or "Version" in header.fields or any("data file" in f"{k} {v}".lower() for k, v in header.fields.items()):
            return "dat"
        raise FormatError("'%' header names no EVT version ('% evt 3.0'); pass --format evt2|evt21|evt3", path)
    if ext in _EXTENSIONS:
        return _EXTENSIONS[ext]
    if ext == ".raw":
        raise FormatError("RAW file without a '%' header: pass --format evt2|evt21|evt3", path)
    raise FormatError(f"unknown event format (extension {ext or 'none'!r}); pass --format, one of {', '.join(FORMATS)}", path)


def open_events(path: str | Path, fmt: str | None = None, sensor: SensorSize | None = None) -> EventSource:
    """Open an events file for streaming; ``fmt`` defaults to :func:`detect_format`."""
    path = Path(path)
    if not path.exists():
        raise FormatError("no such file or directory", path)
    if path.is_file() and path.stat().st_size == 0:  # with fmt given, detect_format's own check is skipped
        raise FormatError("empty file", path)
    fmt = _check_format_name(fmt, path) if fmt else detect_format(path)
    module, cls = _READERS[fmt]
    reader = getattr(importlib.import_module(f"{__name__}.{module}"), cls)
    if module == "raw":
        return reader(path, fmt=fmt, sensor=sensor)
    return reader(path, sensor=sensor)


def iter_chunks(path_or_source, fmt: str | None = None, chunk_us: int = DEFAULT_CHUNK_US,
                sensor: SensorSize | None = None, t_offset_us: int = 0, t_start_us: int | None = None,
                t_end_us: int | None = None) -> Iterator[EventChunk]:
    """Fixed, back-to-back time windows of an events file (or an open source).

    Windows are ``[t0 + k*chunk_us, t0 + (k+1)*chunk_us)``, empty ones included, with the
    triggers of each window. ``t_offset_us`` is added to every timestamp; ``t_start_us`` /
    ``t_end_us`` (on the shifted clock) bound the range. ``t0`` is ``t_start_us``, else the
    first timestamp rounded down to a multiple of ``chunk_us``. See :func:`.chunking.rechunk`.
    """
    source = path_or_source if isinstance(path_or_source, EventSource) else open_events(path_or_source, fmt, sensor)
    return rechunk(source.batches(), chunk_us, t_offset_us=t_offset_us, t_start_us=t_start_us, t_end_us=t_end_us)


def open_writer(path: str | Path, fmt: str, sensor: SensorSize):
    """A streaming writer (context manager with ``.write(events, triggers=None)``)."""
    path = Path(path)
    _check_format_name(fmt, path)
    if fmt not in _WRITERS:
        raise FormatError(f"no writer for {fmt!r}; writable formats: {', '.join(_WRITERS)}", path)
    if not path.parent.is_dir():
        raise FormatError("the directory to write into does not exist", path)
    module, cls = _WRITERS[fmt]
    return getattr(importlib.import_module(f"{__name__}.{module}"), cls)(path, sensor)


def summarize(path: str | Path, fmt: str | None = None, sensor: SensorSize | None = None):
    """Counts, polarity split, triggers and time span of a file, in one streaming pass."""
    from .summary import summarize_source

    source = path if isinstance(path, EventSource) else open_events(path, fmt, sensor)
    return summarize_source(source)


def __getattr__(name: str):
    if name == "EventSummary":
        from .summary import EventSummary

        return EventSummary
    raise AttributeError(name)


__all__ = [
    "FORMATS", "WRITER_FORMATS", "EventSource", "detect_format", "open_events", "iter_chunks", "open_writer",
    "summarize", "EventSummary", "parse_sensor", "DEFAULT_CHUNK_US",
]
