"""Whole-log jobs shared by ``propsense run``, ``propsense eval`` and ``propsense demo``.

One sequence's run directory (the layout ``eval`` reads):

    SEQ_DIR/
      frontend_cc/         rpm.csv, detections.csv, measurements.csv, timing.json
      frontend_hdbscan/    (same, when that detector is run)
      estimates_kf.csv, estimates_fixed_lag.csv, estimates_batch.csv   (+ .tum trajectories)
      timing.json          {"events", "duration_s", "frontend_s", "kf_s", "fixed_lag_s", "batch_s"}
      estimator_params.json  {"lag_s", "noise": every factors.NoiseParams field, as used}

The estimators run on the outputs of the first detector listed (CC by default, as the paper).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from .errors import PropsenseError
from .estimation import BACKENDS, backend_file_stem, fill_chunk_holes, noise_params_record, run_backend
from .flightlog import FlightLog
from .io.tables import read_table, write_table
from .io.trajectory import write_tum
from .records import DETECTION_DTYPE, MEASUREMENT_DTYPE, MEASUREMENT_LATER_COLUMNS, RPM_DTYPE, RPM_LATER_COLUMNS

DETECTORS = ("cc", "hdbscan")
FRONTEND_FILES = ("rpm.csv", "detections.csv", "measurements.csv")
ESTIMATOR_PARAMS_FILE = "estimator_params.json"


@dataclass
class SequenceRun:
    name: str
    log_dir: Path
    seq_dir: Path
    timing: dict


def frontend_dir(seq_dir: Path, detector: str) -> Path:
    return Path(seq_dir) / f"frontend_{detector}"


def has_frontend_outputs(path: Path) -> bool:
    return all((Path(path) / f).is_file() for f in FRONTEND_FILES)


def ensure_frontend(log: FlightLog, out: Path, detector: str, reuse: bool, progress: bool = True) -> dict:
    """Run the frontend into ``out`` unless ``reuse`` and its outputs are already there."""
    from frontend import FrontendConfig

    from .pipeline import run_frontend

    timing_path = out / "timing.json"
    if reuse and has_frontend_outputs(out) and timing_path.is_file():
        return json.loads(timing_path.read_text())
    out.mkdir(parents=True, exist_ok=True)
    result = run_frontend(log, out, FrontendConfig(detector=detector), progress=progress)
    timing = result.timing_dict()
    timing_path.write_text(json.dumps(timing, indent=2))
    return timing


def load_frontend_outputs(path: Path):
    """(rpm, detections, measurements) of the frontend outputs in ``path``, the measurements with
    a row for every chunk (:func:`propsense.estimation.fill_chunk_holes`: the estimators step
    one chunk at a time)."""
    path = Path(path)
    missing = [f for f in FRONTEND_FILES if not (path / f).is_file()]
    if missing:
        raise PropsenseError(f"frontend output {missing[0]} not found; run `propsense frontend` first", path)
    tables = (
        read_table(path / "rpm.csv", RPM_DTYPE, RPM_LATER_COLUMNS),
        read_table(path / "detections.csv", DETECTION_DTYPE),
        read_table(path / "measurements.csv", MEASUREMENT_DTYPE, MEASUREMENT_LATER_COLUMNS),
    )
    if len(tables[2]) == 0:  # one row per 10 ms chunk, valid or not: none means no chunk at all
        raise PropsenseError("no rows, so there is no chunk to estimate at; run `propsense frontend` on a log "
                             "with events", path / "measurements.csv")
    return tables[0], tables[1], fill_chunk_holes(tables[2], path / "measurements.csv")


def run_estimators(
    log: FlightLog, fe_dir: Path, seq_dir: Path, backends: tuple[str, ...], lag_s: float, progress: bool = True,
    noise=None,
) -> dict:
    """Run each back-end on the frontend outputs in ``fe_dir`` with the noise parameters ``noise``
    (``factors.NoiseParams``; None: the defaults); write estimates into ``seq_dir``, and the
    parameters used into ``seq_dir/estimator_params.json``."""
    import factors

    noise = noise if noise is not None else factors.NoiseParams()
    for backend in backends:
        if backend not in BACKENDS:
            raise PropsenseError(f"unknown backend '{backend}'; choose from {', '.join(BACKENDS)} or all")
    rpm, det, meas = load_frontend_outputs(fe_dir)
    observer = log.observer()
    timing = {}
    (Path(seq_dir) / ESTIMATOR_PARAMS_FILE).write_text(
        json.dumps(noise_params_record(noise, log.meta.vehicle, lag_s), indent=2) + "\n")
    for backend in backends:
        bar = _Progress(f"{log.name}: {backend}", len(meas), enabled=progress)
        with bar:
            run = run_backend(backend, log.meta, observer, rpm, det, meas, lag_s=lag_s, noise=noise,
                              progress=bar.advance)
        stem = backend_file_stem(backend)
        write_table(seq_dir / f"estimates_{stem}.csv", run.estimates)
        write_tum(seq_dir / f"estimates_{stem}.tum", run.estimates)
        timing[f"{stem}_s"] = run.wall_s
    return timing


def process_log(
    log_dir: Path,
    seq_dir: Path,
    detectors: tuple[str, ...] = DETECTORS,
    backends: tuple[str, ...] = BACKENDS,
    lag_s: float = 1.0,
    reuse: bool = False,
    progress: bool = True,
    noise=None,
) -> SequenceRun:
    """Frontend with each detector, then every back-end on the first detector's outputs (with the
    noise parameters ``noise``; None: the defaults)."""
    log = FlightLog(log_dir)
    seq_dir = Path(seq_dir)
    seq_dir.mkdir(parents=True, exist_ok=True)
    timing: dict = {}
    for i, det in enumerate(detectors):
        fe = ensure_frontend(log, frontend_dir(seq_dir, det), det, reuse=reuse, progress=progress)
        if i == 0:
            timing.update({k: fe[k] for k in ("events", "duration_s", "frontend_s") if k in fe})
        timing[f"frontend_{det}_s"] = fe.get("frontend_s")
    if backends:
        timing.update(run_estimators(log, frontend_dir(seq_dir, detectors[0]), seq_dir, backends, lag_s, progress,
                                     noise))
    (seq_dir / "timing.json").write_text(json.dumps(timing, indent=2))
    return SequenceRun(log.name, Path(log_dir), seq_dir, timing)


class _Progress:
    """A rich progress bar that is a no-op when disabled (tests, --quiet, parallel workers)."""

    def __init__(self, description: str, total: int, enabled: bool = True):
        self.enabled, self.description, self.total = enabled, description, total
        self._progress = None

    def __enter__(self):
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self._progress = Progress(
                TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), transient=True
            )
            self._progress.__enter__()
            self._task = self._progress.add_task(self.description, total=self.total)
        return self

    def advance(self, n: int = 1) -> None:
        if self._progress is not None:
            self._progress.advance(self._task, n)

    def __exit__(self, *exc):
        if self._progress is not None:
            self._progress.__exit__(*exc)
        return False


def _process_log_quiet(args) -> SequenceRun:
    log_dir, seq_dir, detectors, backends, lag_s, reuse, noise = args
    return process_log(log_dir, seq_dir, detectors, backends, lag_s, reuse=reuse, progress=False, noise=noise)


def process_logs(
    log_dirs: list[Path],
    runs_dir: Path,
    detectors: tuple[str, ...] = DETECTORS,
    backends: tuple[str, ...] = BACKENDS,
    lag_s: float = 1.0,
    jobs: int = 1,
    reuse: bool = False,
    progress: bool = True,
    noise=None,
) -> list[SequenceRun]:
    """``process_log`` over many logs, ``jobs`` in parallel processes (one bar over the logs)."""
    names = [Path(d).resolve().name for d in log_dirs]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise PropsenseError(f"two logs share the directory name '{sorted(dup)[0]}'; results would collide")
    tasks = [(Path(d), Path(runs_dir) / n, detectors, backends, lag_s, reuse, noise) for d, n in zip(log_dirs, names)]
    if jobs <= 1:
        return [process_log(*t[:5], reuse=reuse, progress=progress, noise=noise) for t in tasks]
    from concurrent.futures import ProcessPoolExecutor

    results: dict[str, SequenceRun] = {}
    bar = _Progress(f"processing {len(tasks)} logs in {jobs} processes", len(tasks), enabled=progress)
    with bar, ProcessPoolExecutor(max_workers=jobs) as pool:
        for run in pool.map(_process_log_quiet, tasks):
            results[run.name] = run
            bar.advance()
    return [results[n] for n in names]
