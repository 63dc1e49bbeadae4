"""Frontend outputs -> estimator inputs -> estimates: the glue behind ``propsense run``.

The frontend stamps each RPM at the centre of its FFT window (``t_s``) and says when it was
available online (``t_avail_s``, the window's end). Online back-ends (``kf``, ``fixed-lag``)
consume RPM *causally*: at a chunk, the newest estimate already available. The offline
``batch`` smoother consumes the *centre-stamped* RPM interpolated to each chunk's time, which
removes the half-window lag.

The target's heading (which propeller is which motor, and which way the RPM differential
turns the body) is the frontend's yaw measurement (``yaw_deg``: planar PnP with the spin
senses, :mod:`frontend.measure`), the newest one at or before each time and at most
``YAW_HOLD_S`` old (causal, the same for every back-end); where there is none, the observer's
own heading (the leader–follower assumption of :mod:`propsense.motors`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import FlightLogMeta
from .flightlog import PoseTrajectory
from .frames import quat_to_rotmat
from .motors import assign_motors, heading_of, image_offsets_to_world_azimuths
from .records import DETECTION_DTYPE, MEASUREMENT_DTYPE, REASON_NO_ROW, RPM_DTYPE

BACKENDS = ("kf", "fixed-lag", "batch")
YAW_HOLD_S = 1.0
CAUSAL_BACKENDS = {"kf": True, "fixed-lag": True, "batch": False}


def backend_file_stem(backend: str) -> str:
    """``fixed-lag`` -> ``fixed_lag`` (file names and summary keys use underscores)."""
    return backend.replace("-", "_")


def motor_of_detections(
    detections: np.ndarray, meta: FlightLogMeta, observer: PoseTrajectory,
    measurements: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """For every detection row, the motor id it is assigned to (0 when unassigned).

    Per chunk, the valid detections' offsets from their mean centre are turned into world
    azimuths and matched jointly to the motor layout turned by the target's heading
    (:func:`target_heading`: the measured yaw from ``measurements``, else the observer's
    heading; see :mod:`propsense.motors`).
    Returns ``(chunk_times, motor_ids)`` with motor_ids aligned to ``detections``.
    """
    if np.any(np.diff(detections["t_s"]) < 0):
        raise ValueError("detections must be sorted by t_s")
    motor_ids = np.zeros(len(detections), dtype=np.int16)
    times = np.unique(detections["t_s"])
    starts = np.searchsorted(detections["t_s"], times, side="left")
    ends = np.searchsorted(detections["t_s"], times, side="right")
    R_fcu_camera = meta.T_fcu_camera.R
    headings = target_heading(times, measurements, observer) if measurements is not None else None
    for k, (t, a, b) in enumerate(zip(times, starts, ends)):
        rows = detections[a:b]
        good = rows["valid"] & np.isfinite(rows["u_px"]) & np.isfinite(rows["v_px"])
        if good.sum() < 2 or not observer.covers(t):
            continue
        R_world_fcu = observer.transform_at(t).R
        uv = np.column_stack([rows["u_px"][good], rows["v_px"][good]])
        az = image_offsets_to_world_azimuths(uv, uv.mean(axis=0), meta.camera, R_world_fcu @ R_fcu_camera)
        heading = headings[k] if headings is not None else heading_of(R_world_fcu)
        mapping = assign_motors(rows["prop_id"][good], az, meta.vehicle, heading)
        idx = np.flatnonzero(good) + a
        motor_ids[idx] = [mapping[int(p)] for p in rows["prop_id"][good]]
    return times, motor_ids


def omega_per_motor(
    t_query: np.ndarray,
    rpm: np.ndarray,
    detections: np.ndarray,
    detection_motor: np.ndarray,
    motor_ids: list[int],
    causal: bool,
    max_age_s: float = 0.1,
    gate_ratio: float = 0.0,
) -> np.ndarray:
    """Motor speeds Ω [rad/s] at ``t_query`` (K, n_motors), NaN where no RPM is known.

    Each RPM row is attributed to the motor its propeller was assigned to in the nearest
    earlier chunk. ``causal``: the newest row with ``t_avail_s <= t`` (and not older than
    ``max_age_s``); otherwise linear interpolation of the centre-stamped rows on either side,
    each at most ``max_age_s`` away (a short hole is bridged; inside a longer one the speed is
    unknown, as online: the line between the ends of a propeller's 0.5 s out of view is no
    measurement, and differenced against the other motors it reads as a torque).
    ``gate_ratio`` > 1 first drops the rows that
    :func:`consistent_rpm_rows` finds implausible (the estimators' ``rpm_gate_ratio``), so that
    neither look-up carries a wrong peak into the neighbouring chunks; ``causal``, against the
    rows known when each becomes known.
    """
    K = len(t_query)
    out = np.full((K, len(motor_ids)), np.nan)
    ok = rpm["valid"] & np.isfinite(rpm["rpm"])
    rpm = rpm[ok]
    if gate_ratio > 1.0 and len(rpm):
        rpm = rpm[consistent_rpm_rows(rpm["t_avail_s"] if causal else rpm["t_s"], rpm["rpm"], gate_ratio,
                                      causal=causal)]
    if len(rpm) == 0:
        return out
    # attribute each rpm row to a motor through the detection of the same prop at the same or earlier chunk
    motor_of_row = np.zeros(len(rpm), dtype=np.int16)
    for pid in np.unique(rpm["prop_id"]):
        det = detections["prop_id"] == pid
        dt_s, dm = detections["t_s"][det], detection_motor[det]
        assigned = dm != 0
        dt_s, dm = dt_s[assigned], dm[assigned]
        rows = np.flatnonzero(rpm["prop_id"] == pid)
        if len(dt_s) == 0:
            continue
        j = np.clip(np.searchsorted(dt_s, rpm["t_s"][rows], side="right") - 1, 0, len(dt_s) - 1)
        motor_of_row[rows] = dm[j]
    rad_per_rpm = 2 * np.pi / 60.0
    for k, mid in enumerate(motor_ids):
        rows = rpm[motor_of_row == mid]
        if len(rows) == 0:
            continue
        if causal:
            fresh, val = newest_known(t_query, rows["t_avail_s"], rows["rpm"], max_age_s)
            out[fresh, k] = val[fresh] * rad_per_rpm
        else:
            order = np.argsort(rows["t_s"], kind="stable")
            ts, val = rows["t_s"][order], rows["rpm"][order]
            # between two rows each at most max_age_s away; beyond an end both indices clip to the
            # end row, so there the one condition is that row's distance
            nxt = np.clip(np.searchsorted(ts, t_query, side="left"), 0, len(ts) - 1)
            prv = np.clip(np.searchsorted(ts, t_query, side="right") - 1, 0, len(ts) - 1)
            inside = (np.abs(ts[nxt] - t_query) <= max_age_s) & (np.abs(t_query - ts[prv]) <= max_age_s)
            out[inside, k] = np.interp(t_query[inside], ts, val) * rad_per_rpm
    return out


def consistent_rpm_rows(t_s: np.ndarray, rpm: np.ndarray, ratio: float, window_s: float = 0.05,
                        causal: bool = False) -> np.ndarray:
    """Mask of the RPM rows whose RPM² lies within a factor ``ratio`` of the median RPM² of
    all propellers' rows within ±``window_s`` (itself included). An attitude-controlled
    quadrotor's motors stay within ~10 % of each other in Ω² (validation truth), so a row far
    outside is a wrong spectral peak (in the simulator: the band floor, ~1500 RPM against
    ~5000), not a speed; with four propellers the median ignores one such row.

    ``causal``: ``t_s`` are the times the rows become known (``t_avail_s``), and each row is
    judged against the rows known by then, over the window's full width before it
    ([t − 2 ``window_s``, t]), so that the online back-ends' look-up uses nothing from after the
    instant it answers for. Rows whose time is not finite are never known: dropped."""
    t = np.asarray(t_s, float)
    sq = np.asarray(rpm, float) ** 2
    finite = np.isfinite(t)
    order = np.flatnonzero(finite)[np.argsort(t[finite], kind="stable")]
    ts, vs = t[order], sq[order]
    if causal:
        lo = np.searchsorted(ts, ts - 2.0 * window_s - 1e-9, side="left")
        hi = np.searchsorted(ts, ts + 1e-9, side="right")
    else:
        lo = np.searchsorted(ts, ts - window_s - 1e-9, side="left")
        hi = np.searchsorted(ts, ts + window_s + 1e-9, side="right")
    med = np.array([np.median(vs[a:b]) for a, b in zip(lo, hi)])
    keep_sorted = (vs <= ratio * med) & (vs * ratio >= med)
    keep = np.zeros(len(t), bool)
    keep[order] = keep_sorted
    return keep


def newest_known(t_query: np.ndarray, t_known: np.ndarray, values: np.ndarray, max_age_s: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """For each query time, the newest value known at or before it and at most ``max_age_s``
    old (causal): ``(have, value)``, value undefined where ``have`` is False."""
    order = np.argsort(t_known, kind="stable")
    tk, vk = np.asarray(t_known)[order], np.asarray(values)[order]
    if len(tk) == 0:
        return np.zeros(len(t_query), bool), np.full(len(t_query), np.nan)
    j = np.searchsorted(tk, t_query + 1e-9, side="right") - 1
    jj = np.clip(j, 0, len(tk) - 1)
    return (j >= 0) & (t_query - tk[jj] <= max_age_s), vk[jj]


def assumed_target_heading(t_s: np.ndarray, observer: PoseTrajectory) -> np.ndarray:
    """The target heading the estimators assume [rad]: the observer's own (leader-follower).

    Clamped to the observer series' ends; yaw is unobservable from the propeller ellipses.
    """
    if len(observer.t_s) == 0 or len(t_s) == 0:
        return np.zeros(len(t_s))
    R = quat_to_rotmat(observer.quat_at(t_s))
    return np.arctan2(R[:, 1, 0], R[:, 0, 0])


def target_heading(t_s: np.ndarray, measurements: np.ndarray, observer: PoseTrajectory,
                   hold_s: float = YAW_HOLD_S) -> np.ndarray:
    """The target heading [rad] at ``t_s``: the newest valid ``yaw_deg`` measurement at or
    before each time, at most ``hold_s`` old; elsewhere :func:`assumed_target_heading`."""
    t_s = np.asarray(t_s, float)
    out = assumed_target_heading(t_s, observer)
    ok = measurements["yaw_valid"].astype(bool) & np.isfinite(measurements["yaw_deg"])
    have, yaw = newest_known(t_s, measurements["t_s"][ok], np.radians(measurements["yaw_deg"][ok]), hold_s)
    out[have] = yaw[have]
    return out


@dataclass
class EstimationRun:
    backend: str
    estimates: np.ndarray
    wall_s: float
    per_step_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    csv_path: Path | None = None
    tum_path: Path | None = None


def rpm_delay_s(rpm: np.ndarray) -> float:
    """How long after the instant it describes an RPM row becomes known: the median of
    ``t_avail_s − t_s`` over the valid rows (half the frontend's FFT window), 0 without any."""
    ok = rpm["valid"] & np.isfinite(rpm["t_avail_s"]) & np.isfinite(rpm["t_s"])
    if not ok.any():
        return 0.0
    return max(float(np.median(rpm["t_avail_s"][ok] - rpm["t_s"][ok])), 0.0)


def fill_chunk_holes(measurements: np.ndarray, path: str | Path = "measurements.csv") -> np.ndarray:
    """``measurements`` with an invalid row (``REASON_NO_ROW``, every value NaN) at each chunk a
    hole in the table leaves out, on the table's own chunk grid (the median time step).

    The frontend writes one row per 10 ms chunk, valid or not; a table from elsewhere may skip
    chunks. The estimators predict through a hole in sub-steps of a chunk whatever they are
    given (``factors.backends._Estimator.LONG_STEP_S``), but return a row only per push: filled,
    the hole has a row per chunk in ``estimates_*.csv``, flagged. A hole longer than
    ``factors.MAX_STEP_S`` (which the estimators refuse) raises :class:`PropsenseError` naming
    ``path``. A table with fewer than three time steps (no grid to
    read) or with times not finite and sorted is returned as it is (``read_table`` refuses the
    latter, and the estimators refuse time going back)."""
    from factors import MAX_STEP_S

    from .errors import PropsenseError

    t = measurements["t_s"].astype(float)
    dt = np.diff(t)
    if len(t) < 2 or not np.all(np.isfinite(t)) or np.any(dt < 0):
        return measurements
    longest = int(np.argmax(dt))
    if dt[longest] > MAX_STEP_S:
        raise PropsenseError(
            f"column 't_s' jumps {dt[longest]:.1f} s, from {t[longest]:g} to {t[longest + 1]:g} s; a hole over "
            f"{MAX_STEP_S:g} s is taken for a timestamp error: check the times", path)
    if np.count_nonzero(dt > 0) < 3:
        return measurements
    step = float(np.median(dt[dt > 0]))
    missing = np.maximum(np.rint(dt / step).astype(np.int64) - 1, 0)
    missing[dt <= 1.5 * step] = 0
    if not missing.any():
        return measurements
    before = np.repeat(np.arange(len(dt)), missing)  # the row each filled chunk follows
    k = np.arange(missing.sum()) - np.repeat(np.cumsum(missing) - missing, missing) + 1
    filled = np.zeros(len(before), MEASUREMENT_DTYPE)
    for name in MEASUREMENT_DTYPE.names:
        if MEASUREMENT_DTYPE[name].kind == "f":
            filled[name] = np.nan
    filled["t_s"] = t[before] + k * step
    filled["reason"] = REASON_NO_ROW
    out = np.concatenate([measurements, filled])
    return out[np.argsort(out["t_s"], kind="stable")]


def run_backend(
    backend: str,
    meta: FlightLogMeta,
    observer: PoseTrajectory,
    rpm: np.ndarray,
    detections: np.ndarray,
    measurements: np.ndarray,
    lag_s: float = 1.0,
    noise=None,
    progress=None,
) -> EstimationRun:
    """Run one back-end over a log's frontend outputs (records in memory, one measurement row
    per chunk: :func:`fill_chunk_holes` mends a table that skips chunks)."""
    import factors

    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose from {', '.join(BACKENDS)}")
    assert rpm.dtype == RPM_DTYPE and detections.dtype == DETECTION_DTYPE and measurements.dtype == MEASUREMENT_DTYPE
    _, det_motor = motor_of_detections(detections, meta, observer, measurements)
    t = measurements["t_s"]
    noise = noise if noise is not None else factors.NoiseParams()
    omega = omega_per_motor(t, rpm, detections, det_motor, meta.vehicle.motor_ids(), causal=CAUSAL_BACKENDS[backend],
                            gate_ratio=noise.rpm_gate_ratio)
    est = factors.make_estimator(backend, meta.vehicle, noise, lag_s=lag_s)
    yaw = target_heading(t, measurements, observer)
    delay = rpm_delay_s(rpm) if CAUSAL_BACKENDS[backend] else 0.0
    steps = np.zeros(len(t))
    start = time.perf_counter()
    for k in range(len(t)):
        s = time.perf_counter()
        est.push(factors.EstimatorInput(t_s=float(t[k]), omega_rad_s=omega[k], measurement=measurements[k], yaw_rad=yaw[k],
                                        rpm_delay_s=delay))
        steps[k] = time.perf_counter() - s
        if progress is not None:
            progress()
    estimates = est.finish()
    return EstimationRun(backend, estimates, time.perf_counter() - start, steps)


def noise_params_from_items(items, base=None, option: str = "--noise-param") -> "factors.NoiseParams":  # noqa: F821
    """The estimators' noise parameters from ``NAME=VALUE`` items (``--noise-param``): ``base``
    (default: the defaults, ``factors.NoiseParams``, README "Estimators") with each named field
    set, converted to its type. Raises :class:`ConfigError` naming ``option``, the item and the
    fix for an unknown name, a value that is not a number, or one the parameters refuse
    (negative, zero for a divisor)."""
    from dataclasses import fields, replace

    import factors

    from .config import split_assignment
    from .errors import ConfigError

    defaults = base if base is not None else factors.NoiseParams()
    # the field's declared type, a string under postponed annotations
    kinds = {f.name: "int" if f.type in ("int", int) else "float" for f in fields(defaults)}
    values = {}
    for item in items:
        name, text = split_assignment(item, kinds, option)
        try:
            values[name] = int(text) if kinds[name] == "int" else float(text)
        except ValueError:
            kind = "an integer" if kinds[name] == "int" else "a number"
            raise ConfigError(f"{option} {name}: {text!r} is not {kind}") from None
    try:
        return replace(defaults, **values)
    except ValueError as e:
        raise ConfigError(f"{option}: {e}") from None


def noise_params_record(noise, vehicle, lag_s: float) -> dict:
    """The parameters a run used, for ``estimator_params.json``: the fixed-lag window, every noise
    parameter (the drag resolved from the vehicle when left to it) and, under
    ``changed_from_defaults``, those set away from ``factors.NoiseParams()`` (the drag only when
    it was set rather than taken from the vehicle)."""
    from dataclasses import asdict, fields

    import factors

    defaults = factors.NoiseParams()
    changed = {f.name: getattr(noise, f.name) for f in fields(noise) if getattr(noise, f.name) != getattr(defaults, f.name)}
    return {"lag_s": float(lag_s), "noise": asdict(noise.for_vehicle(vehicle)), "changed_from_defaults": changed}
