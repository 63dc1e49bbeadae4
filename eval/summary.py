"""``summary.json``: building it from results and checking it against the contract.

Contract (README, "Evaluation")::

    {"sequences": {NAME: {
        "rpm":   {DETECTOR: {"mae_rpm": x, "rmse_rpm": x, "mape_pct": x, "corr": x,
                             "per_prop": {"1": {"mae_rpm": x, "corr": x}, ...}}},
        "state": {BACKEND:  {"pos_rmse_m": [x, y, z], "vel_rmse_mps": [x, y, z],
                             "roll_rmse_deg": x, "pitch_rmse_deg": x, "nees_in_band_pct": x}},
        "measurements": {DETECTOR: {"bz_err_median_deg": x, "bz_err_p95_deg": x,
                             METHOD + "_err_median_m": [x, y, z], METHOD + "_err_p95_m": [x, y, z],
                             "yaw_err_median_deg": x, "yaw_err_p95_deg": x, ...}},
        "timing": {"events": n, "duration_s": x, "frontend_s": x, BACKEND + "_s": x},
        "estimator_params": {"lag_s": x, "changed_from_defaults": {NAME: x}}}},   (when recorded)
     "aggregate": {"rpm": {DETECTOR: {KEY: {"mean": x, "std": x, "sem": x}}},
                   "state": {BACKEND: {KEY: {"mean": ..., "std": ..., "sem": ...}}},
                   "measurements": {DETECTOR: {KEY: {"mean": ..., "std": ..., "sem": ...}}},
                   "state_against_kf": {BACKEND: {"axes": [...], "rmse_ratio_geo_mean": [8 x],
                                        "rmse_ratio_worst": [8 x], "n_below": [8 n], "n_below_30pct": [8 n],
                                        "n": [8 n]}},
                   "sequences": [NAME, ...]}}

DETECTOR is ``cc`` or ``hdbscan``, BACKEND ``kf``, ``fixed_lag`` or ``batch``, METHOD
``selected`` (what ``px, py, pz`` held), ``span`` or ``pnp``; a detector or back-end that was
not run is absent, and so is ``measurements`` for a run without ``measurements.csv``. A number is ``null`` when it is undefined (e.g. a
correlation against a constant truth); JSON never holds NaN. Entries may carry more keys
than the contract lists (``n``, ``rmse_rpm`` per propeller, ``nees_mean``, ...); readers
ignore what they do not know. Of those, a state entry's ``CONSISTENCY_KEYS`` (the NEES's shares
below and above its band, error / σ RMS per axis) are checked when present. ``std`` is the population standard deviation (ddof = 0)
over the sequences that have the entry, as in the paper; ``sem`` the standard error of the
mean (ddof = 1, null with one sequence). ``state_against_kf`` compares each other back-end
with the KF on the same sequences, axis by axis (px py pz vx vy vz roll pitch): the geometric
mean and the worst of its RMSE over the KF's, and on how many sequences it is below the KF
and ≥ 30 % below.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from propsense.errors import PropsenseError

from .metrics import mean_std, rmse_ratios, standard_error

if TYPE_CHECKING:  # pragma: no cover
    from .sequence import SequenceResult

DETECTORS = ("cc", "hdbscan")
BACKENDS = ("kf", "fixed_lag", "batch")
RPM_KEYS = ("mae_rpm", "rmse_rpm", "mape_pct", "corr")
PER_PROP_KEYS = ("mae_rpm", "corr")
STATE_VECTOR_KEYS = ("pos_rmse_m", "vel_rmse_mps")
STATE_SCALAR_KEYS = ("roll_rmse_deg", "pitch_rmse_deg", "nees_in_band_pct")
#: Where the NEES leaves its band and which axis is off (beyond the contract; checked when present):
#: the shares below and above it, and error / σ RMS per axis in ``STATE_AXES`` order.
CONSISTENCY_KEYS = ("nees_below_band_pct", "nees_above_band_pct", "normalised_error_rms")
POSITION_METHODS = ("selected", "span", "pnp")
MEASUREMENT_SCALAR_KEYS = ("bz_valid_pct", "bz_err_median_deg", "bz_err_p95_deg", "yaw_valid_pct",
                           "yaw_err_median_deg", "yaw_err_p95_deg", "yaw_within_10deg_pct") + tuple(
    f"{m}_valid_pct" for m in POSITION_METHODS)
MEASUREMENT_VECTOR_KEYS = tuple(f"{m}_err_{q}_m" for m in POSITION_METHODS for q in ("median", "p95"))


def _num(x) -> float | None:
    """A JSON number: finite float, or None for undefined."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def sequence_entry(res: "SequenceResult") -> dict:
    rpm = {}
    for det, r in res.rpm.items():
        rpm[det] = {
            "mae_rpm": _num(r.mae_rpm), "rmse_rpm": _num(r.rmse_rpm), "mape_pct": _num(r.mape_pct),
            "corr": _num(r.corr), "mae_raw_rpm": _num(r.mae_raw_rpm), "n": r.n, "n_unmatched": r.n_unmatched,
            "per_prop": {
                str(pid): {
                    "mae_rpm": _num(p.mae_rpm), "corr": _num(p.corr), "rmse_rpm": _num(p.rmse_rpm),
                    "mape_pct": _num(p.mape_pct), "n": p.n,
                    "motor_share": {str(k): v for k, v in p.motor_share.items()},
                }
                for pid, p in r.per_prop.items()
            },
        }
        if det in res.recall:
            rpm[det]["recall"] = _num(res.recall[det].recall)
    state = {}
    for b, s in res.state.items():
        state[b] = {
            "pos_rmse_m": [_num(x) for x in s.pos_rmse_m], "vel_rmse_mps": [_num(x) for x in s.vel_rmse_mps],
            "roll_rmse_deg": _num(s.roll_rmse_deg), "pitch_rmse_deg": _num(s.pitch_rmse_deg),
            "nees_in_band_pct": _num(s.nees_in_band_pct), "nees_mean": _num(s.nees_mean),
            "nees_pos_in_band_pct": _num(s.nees_pos_in_band_pct), "nees_vel_in_band_pct": _num(s.nees_vel_in_band_pct),
            "nees_att_in_band_pct": _num(s.nees_att_in_band_pct),
            "nees_below_band_pct": _num(s.nees_below_band_pct), "nees_above_band_pct": _num(s.nees_above_band_pct),
            "normalised_error_rms": [_num(x) for x in s.normalised_error_rms], "n": s.n, "n_flagged": s.n_flagged,
        }
    measurements = {}
    for det, mr in res.measurements.items():
        e = {"n": mr.n, "bz_valid_pct": _num(mr.bz_valid_pct), "bz_err_median_deg": _num(mr.bz_err_deg[0]),
             "bz_err_p95_deg": _num(mr.bz_err_deg[1]), "yaw_valid_pct": _num(mr.yaw_valid_pct),
             "yaw_err_median_deg": _num(mr.yaw_err_deg[0]), "yaw_err_p95_deg": _num(mr.yaw_err_deg[1]),
             "yaw_within_10deg_pct": _num(mr.yaw_within_10deg_pct)}
        for method, pe in mr.position.items():
            e[f"{method}_valid_pct"] = _num(pe.valid_pct)
            e[f"{method}_err_median_m"] = [_num(x) for x in pe.median_m]
            e[f"{method}_err_p95_m"] = [_num(x) for x in pe.p95_m]
        measurements[det] = e
    tm = res.timing
    timing: dict = {}
    if tm.events is not None:
        timing["events"] = int(tm.events)
    if tm.duration_s is not None:
        timing["duration_s"] = _num(tm.duration_s)
    # The paper runs its state estimation on the CC front-end; "frontend_s" is that one.
    main_frontend = next((d for d in DETECTORS if d in tm.frontend_s), None)
    if main_frontend is not None:
        timing["frontend_s"] = _num(tm.frontend_s[main_frontend])
    for det, s in tm.frontend_s.items():
        timing[f"frontend_{det}_s"] = _num(s)
        timing[f"frontend_{det}_rtf"] = _num(tm.real_time_factor(s))
    for b, s in tm.backend_s.items():
        timing[f"{b}_s"] = _num(s)
        timing[f"{b}_rtf"] = _num(tm.real_time_factor(s))
    if tm.stages_s:
        timing["stages_s"] = {det: {k: _num(v) for k, v in st.items()} for det, st in tm.stages_s.items()}
    entry = {"rpm": rpm, "state": state, "measurements": measurements, "timing": timing, "t_start_s": _num(res.t_start_s),
             "t_end_s": _num(res.t_end_s), "notes": list(res.notes)}
    if res.estimator_params is not None:
        entry["estimator_params"] = {
            "lag_s": _num(res.estimator_params["lag_s"]),
            "changed_from_defaults": {k: _num(v) for k, v in res.estimator_params["changed_from_defaults"].items()}}
    return entry


def _agg(values: list) -> dict:
    vals = [np.nan if v is None else v for v in values]
    arr = np.asarray(vals, float)
    if arr.ndim == 2:  # per-axis vectors: mean and std per axis
        ms = [mean_std(arr[:, j]) for j in range(arr.shape[1])]
        return {"mean": [_num(m) for m, _ in ms], "std": [_num(s) for _, s in ms],
                "sem": [_num(standard_error(arr[:, j])) for j in range(arr.shape[1])]}
    m, s = mean_std(arr)
    return {"mean": _num(m), "std": _num(s), "sem": _num(standard_error(arr))}


#: The state axes of :func:`against_kf_entry`, in its vectors' order.
STATE_AXES = ("px", "py", "pz", "vx", "vy", "vz", "roll", "pitch")


def _state_rmse_row(e: dict) -> list:
    vals = list(e.get("pos_rmse_m") or [None] * 3) + list(e.get("vel_rmse_mps") or [None] * 3) + [
        e.get("roll_rmse_deg"), e.get("pitch_rmse_deg")]
    return [np.nan if v is None else float(v) for v in vals]


def against_kf_entry(sequences: dict[str, dict]) -> dict:
    """Each other back-end's RMSE against the KF's on the sequences that have both, per axis
    (``STATE_AXES``; :func:`eval.metrics.rmse_ratios`): ``rmse_ratio_geo_mean``,
    ``rmse_ratio_worst``, ``n_below`` (sequences where it is below the KF), ``n_below_30pct``
    (at most 0.7 of the KF's) and ``n``. Empty without the KF."""
    out = {}
    for b in BACKENDS:
        if b == "kf":
            continue
        pairs = [(s["state"][b], s["state"]["kf"]) for s in sequences.values()
                 if b in s.get("state", {}) and "kf" in s.get("state", {})]
        if not pairs:
            continue
        r = rmse_ratios(np.array([_state_rmse_row(a) for a, _ in pairs]), np.array([_state_rmse_row(k) for _, k in pairs]))
        out[b] = {"axes": list(STATE_AXES), "rmse_ratio_geo_mean": [_num(x) for x in r.geo_mean],
                  "rmse_ratio_worst": [_num(x) for x in r.worst], "n_below": [int(x) for x in r.n_below],
                  "n_below_30pct": [int(x) for x in r.n_below_30pct], "n": [int(x) for x in r.n]}
    return out


def aggregate_entry(sequences: dict[str, dict]) -> dict:
    """Mean and std over sequences of every key of every detector and back-end."""
    out = {"rpm": {}, "state": {}}
    for det in DETECTORS:
        entries = [s["rpm"][det] for s in sequences.values() if det in s.get("rpm", {})]
        if not entries:
            continue
        agg = {k: _agg([e[k] for e in entries]) for k in RPM_KEYS}
        agg["mae_raw_rpm"] = _agg([e.get("mae_raw_rpm") for e in entries])
        if any("recall" in e for e in entries):
            agg["recall"] = _agg([e.get("recall") for e in entries])
        pids = sorted({p for e in entries for p in e["per_prop"]}, key=int)
        for pid in pids:
            for k in PER_PROP_KEYS:
                agg[f"prop_{pid}_{k}"] = _agg([e["per_prop"].get(pid, {}).get(k) for e in entries])
        out["rpm"][det] = agg
    for b in BACKENDS:
        entries = [s["state"][b] for s in sequences.values() if b in s.get("state", {})]
        if not entries:
            continue
        keys = STATE_VECTOR_KEYS + STATE_SCALAR_KEYS + (
            "nees_mean", "nees_pos_in_band_pct", "nees_vel_in_band_pct", "nees_att_in_band_pct") + CONSISTENCY_KEYS
        out["state"][b] = {k: _agg([e.get(k) for e in entries]) for k in keys}
    for det in DETECTORS:
        entries = [s["measurements"][det] for s in sequences.values() if det in s.get("measurements", {})]
        if entries:
            out.setdefault("measurements", {})[det] = {
                k: _agg([e.get(k) for e in entries]) for k in MEASUREMENT_SCALAR_KEYS + MEASUREMENT_VECTOR_KEYS}
    return out


def aggregate_names(names: list[str], validation_name: str | None = "validation") -> list[str]:
    """The sequences the aggregate is over: all but the validation (tuning) sequence,
    unless it is the only one (then the aggregate is that sequence alone)."""
    test = [n for n in names if n != validation_name]
    return test if test else list(names)


def build_summary(results: list["SequenceResult"], validation_name: str | None = "validation") -> dict:
    """``summary.json`` for ``results``; the aggregate leaves out ``validation_name``
    (see :func:`aggregate_names`) and lists the sequences it covers under ``aggregate.sequences``."""
    sequences = {}
    for r in results:
        if r.name in sequences:
            raise PropsenseError(
                f"two sequences are named {r.name!r} ({r.run_dir}); give the flight-log directories distinct names")
        sequences[r.name] = sequence_entry(r)
    names = aggregate_names(list(sequences), validation_name)
    agg = aggregate_entry({n: sequences[n] for n in names})
    agg["state_against_kf"] = against_kf_entry({n: sequences[n] for n in names})
    agg["sequences"] = names
    return {"sequences": sequences, "aggregate": agg}


# --------------------------------------------------------------------------- validation


def _is_num(x) -> bool:
    return x is None or (isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x))


def _check_num(x, where: str) -> None:
    if not _is_num(x):
        raise ValueError(f"{where}: expected a finite number or null, got {x!r}")


def _check_vector(x, where: str, n: int = 3) -> None:
    """A list of ``n`` numbers (or nulls), per axis."""
    if not isinstance(x, list) or len(x) != n:
        raise ValueError(f"{where}: expected a list of {n} numbers, got {x!r}")
    for i, v in enumerate(x):
        _check_num(v, f"{where}[{i}]")


def _check_obj(x, where: str) -> dict:
    if not isinstance(x, dict):
        raise ValueError(f"{where}: expected an object, got {type(x).__name__}")
    return x


def _require(obj: dict, key: str, where: str):
    if key not in obj:
        raise ValueError(f"{where}.{key}: missing")
    return obj[key]


def _check_names(obj: dict, allowed: tuple[str, ...], where: str) -> None:
    for k in obj:
        if k not in allowed:
            raise ValueError(f"{where}.{k}: unknown name (expected one of {', '.join(allowed)})")


def _check_section(section, names: tuple[str, ...], scalar_keys: tuple[str, ...], vector_keys: tuple[str, ...],
                   where: str) -> None:
    """An object of named entries (back-ends or detectors), each with the given number keys."""
    _check_names(_check_obj(section, where), names, where)
    for name, e in section.items():
        wn = f"{where}.{name}"
        _check_obj(e, wn)
        for k in vector_keys:
            _check_vector(_require(e, k, wn), f"{wn}.{k}")
        for k in scalar_keys:
            _check_num(_require(e, k, wn), f"{wn}.{k}")


def _check_consistency(e: dict, where: str) -> None:
    """``CONSISTENCY_KEYS`` where an entry has them: two numbers and one per ``STATE_AXES``."""
    for k in CONSISTENCY_KEYS[:2]:
        if k in e:
            _check_num(e[k], f"{where}.{k}")
    if "normalised_error_rms" in e:
        _check_vector(e["normalised_error_rms"], f"{where}.normalised_error_rms", len(STATE_AXES))


def validate_summary(obj) -> None:
    """Check a parsed ``summary.json`` against the contract; ``ValueError`` names the first bad key.

    Key paths are dotted, e.g. ``sequences.validation.state.kf.pos_rmse_m[2]``.
    """
    root = _check_obj(obj, "summary")
    seqs = _check_obj(_require(root, "sequences", "summary"), "sequences")
    for name, seq in seqs.items():
        w = f"sequences.{name}"
        _check_obj(seq, w)
        rpm = _check_obj(_require(seq, "rpm", w), f"{w}.rpm")
        _check_names(rpm, DETECTORS, f"{w}.rpm")
        for det, e in rpm.items():
            wd = f"{w}.rpm.{det}"
            _check_obj(e, wd)
            for k in RPM_KEYS:
                _check_num(_require(e, k, wd), f"{wd}.{k}")
            pp = _check_obj(_require(e, "per_prop", wd), f"{wd}.per_prop")
            for pid, pe in pp.items():
                wp = f"{wd}.per_prop.{pid}"
                if not (isinstance(pid, str) and pid.isdigit()):
                    raise ValueError(f"{wp}: propeller ids are decimal strings (\"1\" .. \"4\")")
                _check_obj(pe, wp)
                for k in PER_PROP_KEYS:
                    _check_num(_require(pe, k, wp), f"{wp}.{k}")
        _check_section(_require(seq, "state", w), BACKENDS, STATE_SCALAR_KEYS, STATE_VECTOR_KEYS, f"{w}.state")
        for b, e in seq["state"].items():
            _check_consistency(e, f"{w}.state.{b}")
        _check_section(seq.get("measurements", {}), DETECTORS, MEASUREMENT_SCALAR_KEYS, MEASUREMENT_VECTOR_KEYS,
                       f"{w}.measurements")
        timing = _check_obj(_require(seq, "timing", w), f"{w}.timing")
        if "events" in timing and not (isinstance(timing["events"], int) and not isinstance(timing["events"], bool)
                                       and timing["events"] >= 0):
            raise ValueError(f"{w}.timing.events: expected a non-negative integer, got {timing['events']!r}")
        for k in ("duration_s", "frontend_s") + tuple(f"{b}_s" for b in BACKENDS):
            if k in timing:
                _check_num(timing[k], f"{w}.timing.{k}")
        if "estimator_params" in seq:
            ep = _check_obj(seq["estimator_params"], f"{w}.estimator_params")
            _check_num(_require(ep, "lag_s", f"{w}.estimator_params"), f"{w}.estimator_params.lag_s")
            changed = _check_obj(_require(ep, "changed_from_defaults", f"{w}.estimator_params"),
                                 f"{w}.estimator_params.changed_from_defaults")
            for k, v in changed.items():
                _check_num(v, f"{w}.estimator_params.changed_from_defaults.{k}")
    agg = _check_obj(_require(root, "aggregate", "summary"), "aggregate")
    vs = _check_obj(agg.get("state_against_kf", {}), "aggregate.state_against_kf")
    _check_names(vs, tuple(b for b in BACKENDS if b != "kf"), "aggregate.state_against_kf")
    for name, e in vs.items():
        wn = f"aggregate.state_against_kf.{name}"
        _check_obj(e, wn)
        for k in ("rmse_ratio_geo_mean", "rmse_ratio_worst", "n_below", "n_below_30pct", "n"):
            _check_vector(_require(e, k, wn), f"{wn}.{k}", len(STATE_AXES))
    for part, names in (("rpm", DETECTORS), ("state", BACKENDS), ("measurements", DETECTORS)):
        sect = _check_obj(agg.get(part, {}) if part == "measurements" else _require(agg, part, "aggregate"),
                          f"aggregate.{part}")
        _check_names(sect, names, f"aggregate.{part}")
        for name, keys in sect.items():
            wn = f"aggregate.{part}.{name}"
            _check_obj(keys, wn)
            for k, ms in keys.items():
                wk = f"{wn}.{k}"
                _check_obj(ms, wk)
                for stat in ("mean", "std"):
                    v = _require(ms, stat, wk)
                    if isinstance(v, list):
                        for i, x in enumerate(v):
                            _check_num(x, f"{wk}.{stat}[{i}]")
                    else:
                        _check_num(v, f"{wk}.{stat}")


__all__ = ["build_summary", "aggregate_names", "sequence_entry", "aggregate_entry", "validate_summary"]
