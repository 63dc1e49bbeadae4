"""Stream a flight log through the frontend and write its tables.

:func:`run_frontend` reads the log's events chunk by chunk (:meth:`FlightLog.iter_chunks`),
feeds :class:`frontend.Frontend`, and writes into ``out_dir``:

``rpm.csv``           ``RPM_DTYPE`` rows (t_s = FFT window centre, t_avail_s = window end)
``detections.csv``    ``DETECTION_DTYPE`` rows, one per tracked propeller per chunk
``measurements.csv``  ``MEASUREMENT_DTYPE`` rows, one per chunk (when :mod:`frontend.measure`
                      is installed), using the observer pose at the chunk's centre

Tables are appended every ``flush_rows`` rows, so memory stays bounded whatever the log's
length. The frontend never sees ground truth.
"""

from __future__ import annotations

import io
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ConfigError, PropsenseError
from .flightlog import FlightLog
from .io.tables import write_table


class _TableAppender:
    """Appends record batches to one CSV, formatted by :func:`write_table` (header once)."""

    def __init__(self, path: Path, dtype: np.dtype, flush_rows: int = 20000):
        self.path, self.dtype, self.flush_rows = Path(path), dtype, flush_rows
        self._parts: list[np.ndarray] = []
        self._n_pending = 0
        self._started = False
        self.n_rows = 0

    def add(self, rows: np.ndarray) -> None:
        if len(rows):
            self._parts.append(rows)
            self._n_pending += len(rows)
            if self._n_pending >= self.flush_rows:
                self.flush()

    def flush(self) -> None:
        rows = np.concatenate(self._parts) if self._parts else np.zeros(0, dtype=self.dtype)
        self._parts, self._n_pending = [], 0
        if self._started and not len(rows):
            return
        buf = io.StringIO()
        write_table(buf, rows)
        text = buf.getvalue()
        if self._started:
            text = text.split("\n", 1)[1] if "\n" in text else ""
        with open(self.path, "a" if self._started else "w", encoding="utf-8", newline="") as f:
            f.write(text)
        self._started = True
        self.n_rows += len(rows)


@dataclass
class FrontendRun:
    """What :func:`run_frontend` wrote and how long each stage took."""

    out_dir: Path
    rpm_path: Path
    detections_path: Path
    measurements_path: Path | None
    detector: str
    n_chunks: int = 0
    n_events: int = 0
    n_events_kept: int = 0
    n_rpm_rows: int = 0
    n_rpm_valid: int = 0
    n_detection_rows: int = 0
    n_measurements: int = 0
    t_start_s: float = float("nan")
    duration_s: float = 0.0
    wall_s: float = 0.0
    read_s: float = 0.0
    stages_s: dict = field(default_factory=dict)
    latency_s: float = float("nan")
    warnings: list = field(default_factory=list)

    @property
    def frontend_s(self) -> float:
        """Processing time of the frontend proper (all stages, excluding reading the file)."""
        return float(sum(self.stages_s.values()))

    @property
    def rpm_frontend_s(self) -> float:
        """Time of the events -> RPM stages alone (filter, frames, detect, track, rpm)."""
        return float(sum(v for k, v in self.stages_s.items() if k != "measure"))

    @property
    def mev_per_s(self) -> float:
        """Throughput of the events -> RPM stages [million events / s]."""
        return self.n_events / self.rpm_frontend_s / 1e6 if self.rpm_frontend_s > 0 else float("nan")

    def timing_dict(self) -> dict:
        return {
            "detector": self.detector, "events": self.n_events, "events_kept": self.n_events_kept,
            "chunks": self.n_chunks, "t_start_s": self.t_start_s, "duration_s": self.duration_s,
            "frontend_s": self.frontend_s, "read_s": self.read_s, "wall_s": self.wall_s,
            "stages_s": dict(self.stages_s), "rpm_frontend_s": self.rpm_frontend_s,
            "rpm_frontend_mev_per_s": self.mev_per_s, "rpm_latency_s": self.latency_s,
            "rpm_rows": self.n_rpm_rows, "rpm_valid_rows": self.n_rpm_valid,
        }


def _expected_span(log: FlightLog) -> tuple[float, float] | None:
    """(start, end) [s] of the log from its observer trajectory, for the progress bar only."""
    try:
        obs = log.observer()
    except PropsenseError:
        return None
    return (float(obs.t_s[0]), float(obs.t_s[-1])) if len(obs.t_s) else None


POSITION_METHODS = ("span", "pnp")
BZ_METHODS = ("main", "fused")
DEFAULT_POSITION_METHOD = "pnp"  # validation scenario: position error p95 z 0.28 m vs 0.55 m (span)
DEFAULT_BZ_METHOD = "main"


def make_measurer(log: FlightLog, position_method: str = DEFAULT_POSITION_METHOD,
                   bz_method: str = DEFAULT_BZ_METHOD, options: dict | None = None):
    """The geometry stage for ``log`` (None without the frontend package): the one place a
    :class:`frontend.measure.Measurer` is built from a flight log; ``options`` its other keyword
    arguments, an out-of-range one a :class:`ConfigError`."""
    try:
        from frontend.measure import Measurer
    except ImportError:
        return None
    m = log.meta
    try:
        return Measurer(m.camera, m.vehicle, m.T_fcu_camera, position_method=position_method, bz_method=bz_method,
                        **(options or {}))
    except ValueError as exc:  # an option out of its range
        raise ConfigError(f"geometry stage: {exc}") from None


def run_frontend(log: FlightLog, out_dir: str | Path, config=None, progress: bool = True,
                 chunk_us: int | None = None, flush_rows: int = 20000, measure: bool = True,
                 position_method: str = DEFAULT_POSITION_METHOD, bz_method: str = DEFAULT_BZ_METHOD,
                 measurer_options: dict | None = None) -> FrontendRun:
    """Run the frontend over ``log`` and write rpm.csv, detections.csv (and measurements.csv).

    ``out_dir`` must exist (the CLI prepares it, refusing to overwrite without --force).
    ``position_method`` ("span": the paper's hub span; "pnp": planar PnP on the hubs) and
    ``bz_method`` ("main" or "fused") configure :class:`frontend.measure.Measurer`, and
    ``measurer_options`` its other keyword arguments.
    """
    from frontend import Frontend, FrontendConfig

    from .records import DETECTION_DTYPE, MEASUREMENT_DTYPE, RPM_DTYPE

    config = config or FrontendConfig()
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise PropsenseError("output directory does not exist", out_dir)
    fe = Frontend(log.meta.camera, log.meta.vehicle, config)
    if position_method not in POSITION_METHODS:
        raise PropsenseError(f"position method must be one of {', '.join(POSITION_METHODS)}, got {position_method!r}")
    if bz_method not in BZ_METHODS:
        raise PropsenseError(f"b_z method must be one of {', '.join(BZ_METHODS)}, got {bz_method!r}")
    measurer = make_measurer(log, position_method, bz_method, measurer_options) if measure else None
    observer = None
    if measurer is not None:
        try:
            observer = log.observer()
        except PropsenseError as exc:
            observer = None
            fe.warn_once("observer", f"{exc} (without the observer pose there is no measurement: reason 6)")

    run = FrontendRun(out_dir, out_dir / "rpm.csv", out_dir / "detections.csv",
                      out_dir / "measurements.csv" if measurer is not None else None, config.detector)
    rpm_out = _TableAppender(run.rpm_path, RPM_DTYPE, flush_rows)
    det_out = _TableAppender(run.detections_path, DETECTION_DTYPE, flush_rows)
    meas_out = _TableAppender(run.measurements_path, MEASUREMENT_DTYPE, flush_rows) if measurer is not None else None

    span = _expected_span(log) if progress else None
    bar = task = None
    if progress:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        bar = Progress(TextColumn(f"frontend ({config.detector}) {log.name}"), BarColumn(),
                       TextColumn("{task.fields[t]:.1f} s of log"), TimeElapsedColumn(), TimeRemainingColumn(),
                       transient=True)
        bar.start()
        task = bar.add_task("frontend", total=(span[1] - span[0]) if span else None, t=0.0)

    wall0 = time.perf_counter()
    read_s = meas_s = 0.0
    t_first = t_last = None
    try:
        it = iter(log.iter_chunks(chunk_us))
        while True:
            r0 = time.perf_counter()
            chunk = next(it, None)
            read_s += time.perf_counter() - r0
            if chunk is None:
                break
            res = fe.process(chunk)
            if t_first is None:
                t_first = chunk.t_start_us * 1e-6
            t_last = chunk.t_end_us * 1e-6
            rpm_out.add(res.rpm)
            det_out.add(res.detections)
            if measurer is not None:
                m0 = time.perf_counter()
                pose = observer.transform_at(res.t_s) if observer is not None and observer.covers(res.t_s) else None
                meas_out.add(measurer.measure(res.t_s, res.events, res.detections, pose, res.rpm))
                meas_s += time.perf_counter() - m0
            if bar is not None and fe.n_chunks % 20 == 0:
                done = t_last - (span[0] if span else t_first)
                bar.update(task, completed=max(done, 0.0), t=t_last - t_first)
        fe.finish()
    finally:
        if bar is not None:
            bar.stop()
    for w in (rpm_out, det_out) + ((meas_out,) if meas_out is not None else ()):
        w.flush()

    run.wall_s = time.perf_counter() - wall0
    run.read_s = read_s
    run.n_chunks, run.n_events, run.n_events_kept = fe.n_chunks, fe.n_events_in, fe.n_events_kept
    run.n_rpm_rows, run.n_rpm_valid = rpm_out.n_rows, fe.n_rpm_valid
    run.n_detection_rows = det_out.n_rows
    run.n_measurements = meas_out.n_rows if meas_out is not None else 0
    run.t_start_s = t_first if t_first is not None else float("nan")
    run.duration_s = (t_last - t_first) if t_first is not None else 0.0
    run.stages_s = dict(fe.timings_s)
    if measurer is not None:
        run.stages_s["measure"] = meas_s
    run.latency_s = fe.latency_s
    run.warnings = sorted(fe.warnings)
    return run
