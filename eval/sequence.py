"""Evaluate one sequence: a run directory's outputs against its flight log's ground truth.

:func:`evaluate_sequence` reads only files (the run directory the pipeline wrote and the
flight log) and returns a :class:`SequenceResult` holding every number of ``summary.json``
and the aligned series the figures draw. Run-directory layout (``RUN/<sequence>/``)::

    frontend_cc/       rpm.csv  detections.csv  [measurements.csv]  timing.json
    frontend_hdbscan/  (same)
    estimates_kf.csv  estimates_fixed_lag.csv  estimates_batch.csv  timing.json

Any of these may be missing (a detector or back-end not run): its entry is then omitted
from the result, and a note says so.

Conventions (paper, Section IV): samples before ``t_start + 0.3 s`` are not evaluated;
ground truth is interpolated to each estimate's time stamp; each tracked propeller row
(``prop_id, u_px, v_px`` at ``t_s``) is matched to the motor whose true hub is nearest in
the image at that time, so RPM errors stay honest when the target yaws, while per-propeller
figures are reported by ``prop_id`` (image quadrant), as the paper does.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from propsense.errors import FormatError, PropsenseError
from propsense.events import DEFAULT_CHUNK_US
from propsense.flightlog import FlightLog
from propsense.io.tables import read_table
from propsense.records import (DETECTION_DTYPE, ESTIMATE_DTYPE, ESTIMATE_LATER_COLUMNS, MEASUREMENT_DTYPE,
                               MEASUREMENT_LATER_COLUMNS, RPM_DTYPE, RPM_LATER_COLUMNS, pv_covariance)

from . import metrics as M
from .truth import GroundTruth, match_to_motors

DETECTORS = ("cc", "hdbscan")
BACKENDS = ("kf", "fixed_lag", "batch")
STATE_COMPONENTS = ("px", "py", "pz", "vx", "vy", "vz", "roll_deg", "pitch_deg")
#: A tracked propeller farther than this many apparent propeller radii from every hub is
#: unmatched (a false track); it is counted, not scored against an arbitrary motor.
MATCH_GATE_RADII = 2.0
#: A visible hub counts as detected in a chunk when a valid detection's centre lies within
#: this many apparent propeller radii of it.
RECALL_GATE_RADII = 1.0
NEES_DOF = 6


@dataclass
class PropMetrics:
    mae_rpm: float
    rmse_rpm: float
    mape_pct: float
    corr: float
    n: int
    motor_share: dict[int, float]  # fraction of this prop_id's rows matched to each motor


@dataclass
class RpmResult:
    """One detector's RPM accuracy on one sequence, from its ``rpm.csv``."""

    detector: str
    mae_rpm: float
    rmse_rpm: float
    mape_pct: float
    corr: float
    mae_raw_rpm: float  # the FFT peak before the RPM Kalman filter
    n: int  # rows evaluated
    n_unmatched: int  # valid rows after warm-up with no hub within the gate
    per_prop: dict[int, PropMetrics]
    # evaluated rows, aligned
    t_s: np.ndarray
    prop_id: np.ndarray
    motor_id: np.ndarray
    rpm: np.ndarray
    rpm_raw: np.ndarray
    truth_rpm: np.ndarray
    windowed: dict[int, M.WindowedError]  # per prop_id, bins relative to t_start

    @property
    def error(self) -> np.ndarray:
        return self.rpm - self.truth_rpm


@dataclass
class StateResult:
    """One back-end's state accuracy on one sequence, from ``estimates_<backend>.csv``."""

    backend: str
    pos_rmse_m: list[float]
    vel_rmse_mps: list[float]
    roll_rmse_deg: float
    pitch_rmse_deg: float
    nees_in_band_pct: float
    nees_mean: float
    # the same test on sub-blocks (3, 3 and 2 dof): which part is inconsistent
    nees_pos_in_band_pct: float
    nees_vel_in_band_pct: float
    nees_att_in_band_pct: float  # roll and pitch
    # which side of the 6-D band the rest falls on: below = σ too wide, above = too narrow
    nees_below_band_pct: float
    nees_above_band_pct: float
    #: RMS of error / σ per component (STATE_COMPONENTS order): 1 when the σ column is right
    normalised_error_rms: list[float]
    n: int
    n_flagged: int  # rows whose flag is not 0 (predicted, RPM incomplete, position never observed, ...)
    t_s: np.ndarray
    estimate: np.ndarray  # (N, 8) in STATE_COMPONENTS order
    sigma: np.ndarray  # (N, 8)
    error: np.ndarray  # (N, 8) estimate − truth (angles wrapped)
    nees: np.ndarray  # (N,) 6-D position–velocity NEES
    #: (N, 6) the position–velocity error whitened by its full covariance (``metrics.whitened_error``):
    #: independent N(0, 1) components when consistent; NEES is the row's squared norm
    whitened: np.ndarray | None = None


@dataclass
class PositionErrors:
    """One position method's measurement errors: share of chunks with a value, and the median
    and 95th percentile of the absolute error per world axis [m]."""

    valid_pct: float
    median_m: list[float]
    p95_m: list[float]


@dataclass
class MeasurementResult:
    """One detector's per-chunk geometry measurements (``measurements.csv``) against truth,
    after the warm-up: the b_z angle error, the position error of the method the run selected
    (``selected``) and of both methods side by side (``span``: the paper's, ``pnp``), and the
    yaw error (wrapped to ±180°). Percentages are of the chunks evaluated."""

    detector: str
    n: int
    bz_valid_pct: float
    bz_err_deg: tuple[float, float]  # median, p95
    position: dict[str, PositionErrors]
    yaw_valid_pct: float
    yaw_err_deg: tuple[float, float]
    yaw_within_10deg_pct: float


@dataclass
class RecallSamples:
    """Per motor and chunk after warm-up: was its hub visible, was it detected, how far."""

    detector: str
    distance_m: np.ndarray  # (K,) one per visible motor-chunk
    detected: np.ndarray  # (K,) bool

    @property
    def recall(self) -> float:
        return float(np.mean(self.detected)) if self.detected.size else float("nan")


@dataclass
class TimingResult:
    events: int | None = None
    duration_s: float | None = None
    frontend_s: dict[str, float] = field(default_factory=dict)  # per detector
    stages_s: dict[str, dict[str, float]] = field(default_factory=dict)  # per detector
    backend_s: dict[str, float] = field(default_factory=dict)  # per back-end

    def real_time_factor(self, seconds: float | None) -> float | None:
        """Processing time / sequence duration (< 1 is faster than real time)."""
        if seconds is None or not self.duration_s:
            return None
        return float(seconds) / float(self.duration_s)


@dataclass
class SequenceResult:
    name: str
    log_dir: Path
    run_dir: Path
    t_start_s: float
    t_end_s: float
    rpm: dict[str, RpmResult]
    state: dict[str, StateResult]
    recall: dict[str, RecallSamples]
    timing: TimingResult
    measurements: dict[str, MeasurementResult]
    # truth for the figures
    truth_t_s: np.ndarray
    truth_target_p: np.ndarray
    truth_observer_p: np.ndarray
    truth_rpm_t_s: np.ndarray
    truth_rpm: np.ndarray  # (N, n_motors)
    motor_ids: list[int]
    notes: list[str] = field(default_factory=list)
    #: the estimators' fixed-lag window and the noise parameters set away from the defaults
    #: (``estimator_params.json``; None for a run directory without it)
    estimator_params: dict | None = None

    def to_summary(self) -> dict:
        """This sequence's entry of ``summary.json`` (see :mod:`eval.summary`)."""
        from .summary import sequence_entry

        return sequence_entry(self)


# --------------------------------------------------------------------------- reading


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FormatError(f"not valid JSON ({exc})", path) from None
    if not isinstance(data, dict):
        raise FormatError("expected a JSON object", path)
    return data


def _number(data: dict, key: str, path: Path) -> float | None:
    if key not in data or data[key] is None:
        return None
    v = data[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise FormatError(f"field '{key}' must be a number, got {v!r}", path)
    return float(v)


def _read_timing(run_dir: Path, detectors: list[str]) -> tuple[TimingResult, float | None]:
    timing = TimingResult()
    t_start = None
    seq_path = run_dir / "timing.json"
    if seq_path.is_file():
        data = _read_json(seq_path)
        for b in BACKENDS:
            s = _number(data, f"{b}_s", seq_path)
            if s is not None:
                timing.backend_s[b] = s
        t_start = _number(data, "t_start_s", seq_path)
        timing.duration_s = _number(data, "duration_s", seq_path)
        ev = _number(data, "events", seq_path)
        timing.events = None if ev is None else int(ev)
    for det in detectors:
        path = run_dir / f"frontend_{det}" / "timing.json"
        if not path.is_file():
            continue
        data = _read_json(path)
        s = _number(data, "frontend_s", path)
        if s is not None:
            timing.frontend_s[det] = s
        stages = data.get("stages_s", {})
        if not isinstance(stages, dict):
            raise FormatError("field 'stages_s' must be an object of stage: seconds", path)
        timing.stages_s[det] = {str(k): float(_number(stages, k, path)) for k in stages if stages[k] is not None}
        if timing.events is None and _number(data, "events", path) is not None:
            timing.events = int(data["events"])
        if timing.duration_s is None:
            timing.duration_s = _number(data, "duration_s", path)
        if t_start is None:
            t_start = _number(data, "t_start_s", path)
    return timing, t_start


# --------------------------------------------------------------------------- RPM


def truth_rpm_of_rows(rows: np.ndarray, gt: GroundTruth) -> tuple[np.ndarray, np.ndarray]:
    """For ``rpm.csv`` rows: the motor column each row's propeller is (the nearest true hub within
    ``MATCH_GATE_RADII`` of its propeller radius at the row's ``t_s``; −1 when none is) and that
    motor's true RPM at ``t_s`` (NaN where there is none)."""
    t = rows["t_s"].astype(float)
    gate = MATCH_GATE_RADII * gt.propeller_radius_px_at(t)
    idx = match_to_motors(np.column_stack([rows["u_px"], rows["v_px"]]).astype(float), gt.hubs_px_at(t), gate)
    return idx, gt.rpm_at(t, idx)


def evaluate_rpm(detector: str, rpm: np.ndarray, gt: GroundTruth, t_start_s: float, t_end_s: float) -> RpmResult:
    """RPM accuracy of one detector's ``rpm.csv`` rows (see the module docstring)."""
    rows = rpm[rpm["valid"] & np.isfinite(rpm["rpm"]) & (rpm["t_s"] >= t_start_s + M.WARMUP_S)]
    t = rows["t_s"].astype(float)
    idx, truth = truth_rpm_of_rows(rows, gt)
    keep = (idx >= 0) & np.isfinite(truth)
    n_unmatched = int(np.sum(idx < 0))
    rows, t, idx, truth = rows[keep], t[keep], idx[keep], truth[keep]
    motor_id = np.asarray(gt.motor_ids)[idx] if len(idx) else np.zeros(0, int)
    est = rows["rpm"].astype(float)

    per_prop: dict[int, PropMetrics] = {}
    windowed: dict[int, M.WindowedError] = {}
    for pid in sorted(set(int(p) for p in rows["prop_id"])):
        sel = rows["prop_id"] == pid
        ids, counts = np.unique(motor_id[sel], return_counts=True)
        per_prop[pid] = PropMetrics(
            mae_rpm=M.mae(est[sel], truth[sel]), rmse_rpm=M.rmse(est[sel], truth[sel]),
            mape_pct=M.mape(est[sel], truth[sel]), corr=M.pearson(est[sel], truth[sel]), n=int(sel.sum()),
            motor_share={int(i): float(c / sel.sum()) for i, c in zip(ids, counts)},
        )
        windowed[pid] = M.windowed_error(t[sel], est[sel] - truth[sel], t_start_s=t_start_s, t_end_s=t_end_s)
    return RpmResult(
        detector=detector, mae_rpm=M.mae(est, truth), rmse_rpm=M.rmse(est, truth), mape_pct=M.mape(est, truth),
        corr=M.pearson(est, truth), mae_raw_rpm=M.mae(rows["rpm_raw"], truth), n=int(len(rows)),
        n_unmatched=n_unmatched, per_prop=per_prop, t_s=t, prop_id=rows["prop_id"].astype(int),
        motor_id=motor_id, rpm=est, rpm_raw=rows["rpm_raw"].astype(float), truth_rpm=truth, windowed=windowed,
    )


# --------------------------------------------------------------------------- state


def evaluate_state(backend: str, est: np.ndarray, gt: GroundTruth, t_start_s: float) -> StateResult:
    """RMSE per component and NEES of one back-end's estimates against interpolated truth."""
    est = est[est["t_s"] >= t_start_s + M.WARMUP_S]
    t = est["t_s"].astype(float)
    X = np.column_stack([est[c] for c in STATE_COMPONENTS]).astype(float)
    S = np.column_stack([est[f"{c}_sigma"] for c in STATE_COMPONENTS]).astype(float)
    C = pv_covariance(est)
    truth = gt.state_at(t).as_matrix()
    inside = np.isfinite(truth).all(axis=1)
    t, X, S, C, truth = t[inside], X[inside], S[inside], C[inside], truth[inside]
    n_flagged = int(np.count_nonzero(est["flag"][inside]))
    E = X - truth
    E[:, 6:] = M.angle_error_deg(X[:, 6:], truth[:, 6:])
    zeros = np.zeros(len(t))

    def comp_rmse(j: int) -> float:
        return M.rmse(E[:, j], zeros)

    whitened = M.whitened_error(E[:, :6], C) if len(t) else np.zeros((0, 6))
    nees = M.nees_of_whitened(whitened)

    def block(a: int, b: int) -> float:
        if not len(t):
            return float("nan")
        if b <= 6:  # position or velocity: their block of the full covariance
            return M.nees_in_band(M.nees_full(E[:, a:b], C[:, a:b, a:b]), b - a)
        return M.nees_in_band(M.nees(E[:, a:b], S[:, a:b]), b - a)  # roll–pitch: diagonal
    finite_nees = nees[np.isfinite(nees)]
    below, above = M.nees_band_sides(nees, NEES_DOF)
    return StateResult(
        backend=backend,
        pos_rmse_m=[comp_rmse(j) for j in range(3)],
        vel_rmse_mps=[comp_rmse(j) for j in range(3, 6)],
        roll_rmse_deg=comp_rmse(6), pitch_rmse_deg=comp_rmse(7),
        nees_in_band_pct=M.nees_in_band(nees, NEES_DOF),
        nees_mean=float(finite_nees.mean()) if finite_nees.size else float("nan"),
        nees_pos_in_band_pct=block(0, 3), nees_vel_in_band_pct=block(3, 6), nees_att_in_band_pct=block(6, 8),
        nees_below_band_pct=below, nees_above_band_pct=above,
        normalised_error_rms=[float(x) for x in M.normalised_error_rms(E, S)] if len(t) else [float("nan")] * 8,
        n=int(len(t)), n_flagged=n_flagged, t_s=t, estimate=X, sigma=S, error=E, nees=nees, whitened=whitened,
    )


# --------------------------------------------------------------------------- recall


def evaluate_measurements(detector: str, meas: np.ndarray, gt: GroundTruth, t_start_s: float) -> MeasurementResult:
    m = meas[meas["t_s"] >= t_start_s + M.WARMUP_S]
    truth = gt.state_at(m["t_s"])
    inside = np.isfinite(truth.p[:, 0])
    m = m[inside]
    p_true, bz_true, yaw_true = truth.p[inside], truth.bz[inside], truth.yaw_deg[inside]
    n = len(m)

    def pct(mask) -> float:
        return float(100.0 * np.mean(mask)) if n else float("nan")

    bz = np.column_stack([m["bz_x"], m["bz_y"], m["bz_z"]])
    ok_bz = m["bz_valid"].astype(bool) & np.all(np.isfinite(bz), axis=1)
    cos = np.sum(bz[ok_bz] * bz_true[ok_bz], axis=1) / np.linalg.norm(bz[ok_bz], axis=1)
    bz_err = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    position = {}
    for method, cols, valid in (("selected", ("px", "py", "pz"), m["pos_valid"].astype(bool)),
                                ("span", ("px_span", "py_span", "pz_span"), None),
                                ("pnp", ("px_pnp", "py_pnp", "pz_pnp"), None)):
        p = np.column_stack([m[c] for c in cols])
        ok = np.all(np.isfinite(p), axis=1) & (valid if valid is not None else True)
        err = np.abs(p[ok] - p_true[ok])
        stats = [M.median_p95(err[:, j]) for j in range(3)]
        position[method] = PositionErrors(pct(ok), [a for a, _ in stats], [b for _, b in stats])
    ok_yaw = m["yaw_valid"].astype(bool) & np.isfinite(m["yaw_deg"])
    yaw_err = np.abs(M.angle_error_deg(m["yaw_deg"][ok_yaw], yaw_true[ok_yaw]))
    return MeasurementResult(
        detector=detector, n=n, bz_valid_pct=pct(ok_bz), bz_err_deg=M.median_p95(bz_err), position=position,
        yaw_valid_pct=pct(ok_yaw), yaw_err_deg=M.median_p95(yaw_err),
        yaw_within_10deg_pct=float(100.0 * np.mean(yaw_err <= 10.0)) if yaw_err.size else float("nan"),
    )


def _chunk_grid(det_t: np.ndarray, t_start_s: float, t_end_s: float) -> tuple[np.ndarray, float]:
    """Chunk centres covering [t_start, t_end], aligned to the detections' own stamps."""
    u = np.unique(det_t)
    chunk_s = float(np.median(np.diff(u))) if len(u) > 1 else DEFAULT_CHUNK_US * 1e-6
    if not chunk_s > 0:
        chunk_s = DEFAULT_CHUNK_US * 1e-6
    phase = float(u[0]) if len(u) else t_start_s + 0.5 * chunk_s
    k0 = np.ceil((t_start_s - phase) / chunk_s - 1e-6)
    k1 = np.floor((t_end_s - phase) / chunk_s + 1e-6)
    centres = phase + chunk_s * np.arange(k0, k1 + 1)
    return centres, chunk_s


def evaluate_recall(detector: str, det: np.ndarray, gt: GroundTruth, t_start_s: float, t_end_s: float) -> RecallSamples:
    """Recall per visible motor and chunk (see RECALL_GATE_RADII), with its true distance."""
    valid = det[det["valid"]]
    centres, chunk_s = _chunk_grid(det["t_s"].astype(float), t_start_s, t_end_s)
    centres = centres[centres >= t_start_s + M.WARMUP_S]
    if len(centres) == 0:
        return RecallSamples(detector, np.zeros(0), np.zeros(0, bool))
    hubs = gt.hubs_px_at(centres)  # (K, M, 2)
    radius = gt.propeller_radius_px_at(centres)  # (K, M)
    visible = np.isfinite(hubs).all(axis=2) & np.isfinite(radius)
    detected = np.zeros(visible.shape, bool)
    k = np.round((valid["t_s"].astype(float) - centres[0]) / chunk_s).astype(int)
    inside = (k >= 0) & (k < len(centres))
    k = k[inside]
    uv = np.column_stack([valid["u_px"], valid["v_px"]]).astype(float)[inside]
    for j in range(hubs.shape[1]):
        d = np.linalg.norm(uv - hubs[k, j, :], axis=1)
        hit = d <= RECALL_GATE_RADII * radius[k, j]
        detected[k[hit], j] = True
    distance = gt.distance_at(centres)
    dist_mk = np.broadcast_to(distance[:, None], visible.shape)
    return RecallSamples(detector, dist_mk[visible].copy(), detected[visible])


# --------------------------------------------------------------------------- sequence


def _read_estimator_params(run_dir: Path) -> dict | None:
    """``estimator_params.json`` of a run directory as {"lag_s": x, "changed_from_defaults":
    {name: value}} (None when absent: a run before the file was written)."""
    path = run_dir / "estimator_params.json"
    if not path.is_file():
        return None
    data = _read_json(path)
    changed = data.get("changed_from_defaults", {})
    if not isinstance(changed, dict):
        raise FormatError("field 'changed_from_defaults' must be an object of name: value", path)
    return {"lag_s": _number(data, "lag_s", path),
            "changed_from_defaults": {str(k): _number(changed, k, path) for k in changed}}


def evaluate_sequence(log_dir: str | Path, run_dir: str | Path) -> SequenceResult:
    """Everything ``summary.json`` and the figures need for one sequence, from files only.

    Raises :class:`~propsense.errors.PropsenseError` (one line, naming the path) when the
    log is missing or carries no ground truth, or the run directory does not exist.
    """
    log_dir, run_dir = Path(log_dir), Path(run_dir)
    log = FlightLog(log_dir)
    log.require_ground_truth()
    if not run_dir.is_dir():
        raise PropsenseError("no such run directory (the output of `propsense run`)", run_dir)
    gt = GroundTruth(log)
    notes: list[str] = []

    timing, t_start = _read_timing(run_dir, list(DETECTORS))
    t_start_s = float(t_start) if t_start is not None else gt.t_start_s
    t_end_s = min(t_start_s + timing.duration_s, gt.t_end_s) if timing.duration_s else gt.t_end_s

    rpm_results: dict[str, RpmResult] = {}
    recall: dict[str, RecallSamples] = {}
    measurements: dict[str, MeasurementResult] = {}
    for det in DETECTORS:
        fdir = run_dir / f"frontend_{det}"
        if (fdir / "rpm.csv").is_file():
            rpm_results[det] = evaluate_rpm(det, read_table(fdir / "rpm.csv", RPM_DTYPE, RPM_LATER_COLUMNS), gt, t_start_s, t_end_s)
            if rpm_results[det].n == 0:
                notes.append(f"{det}: rpm.csv has no valid row matched to a motor after the warm-up")
        else:
            notes.append(f"{det}: no {fdir.name}/rpm.csv, RPM not evaluated")
        if (fdir / "detections.csv").is_file():
            recall[det] = evaluate_recall(det, read_table(fdir / "detections.csv", DETECTION_DTYPE), gt, t_start_s, t_end_s)
        if (fdir / "measurements.csv").is_file():
            meas = read_table(fdir / "measurements.csv", MEASUREMENT_DTYPE, MEASUREMENT_LATER_COLUMNS)
            measurements[det] = evaluate_measurements(det, meas, gt, t_start_s)

    state: dict[str, StateResult] = {}
    for b in BACKENDS:
        path = run_dir / f"estimates_{b}.csv"
        if path.is_file():
            state[b] = evaluate_state(b, read_table(path, ESTIMATE_DTYPE, ESTIMATE_LATER_COLUMNS), gt, t_start_s)
            if state[b].n == 0:
                notes.append(f"{b}: {path.name} has no row inside the ground truth after the warm-up")
            elif state[b].n_flagged:
                notes.append(f"{b}: {state[b].n_flagged} of {state[b].n} evaluated rows carry a non-zero flag "
                             "(predicted without measurements or never observed); they are scored as they are")
        else:
            notes.append(f"{b}: no {path.name}, back-end not evaluated")

    tt = gt.target
    return SequenceResult(
        name=run_dir.name, log_dir=log_dir, run_dir=run_dir, t_start_s=t_start_s, t_end_s=t_end_s,
        rpm=rpm_results, state=state, recall=recall, timing=timing, measurements=measurements,
        truth_t_s=tt.t_s, truth_target_p=tt.p, truth_observer_p=gt.observer.position_at(tt.t_s),
        truth_rpm_t_s=gt.rpm.t_s, truth_rpm=gt.rpm.rpm, motor_ids=list(gt.motor_ids), notes=notes,
        estimator_params=_read_estimator_params(run_dir),
    )


__all__ = [
    "DETECTORS", "BACKENDS", "STATE_COMPONENTS", "PropMetrics", "RpmResult", "StateResult", "RecallSamples",
    "PositionErrors", "MeasurementResult", "TimingResult", "SequenceResult", "evaluate_sequence", "evaluate_rpm",
    "evaluate_state", "evaluate_recall", "evaluate_measurements", "truth_rpm_of_rows",
]
