"""Fabricated flight logs and run directories with errors known by construction.

The target flies a smooth 2 s path under a hovering observer whose camera looks down; the
run directory's files are the ground truth plus chosen errors, so every metric has a value
computable by hand:

* ``rpm.csv``: motor m's estimate is truth + ``RPM_OFFSET[m]``; rows before the warm-up, rows
  flagged invalid and one false track far from every hub carry huge errors that must not count.
* ``estimates_kf.csv``: truth + ``STATE_OFFSET`` with σ = |offset| (NEES = 6 exactly, inside
  the 95 % band); ``estimates_fixed_lag.csv``: same offsets, σ = |offset| / 3 (NEES = 54,
  outside); no ``estimates_batch.csv`` (a back-end not run).
* ``detections.csv``: every visible hub detected, except motor 2 from t = 1 s on.
* ``measurements.csv`` (CC only): the span position truth + ``SPAN_OFFSET`` (also in px, py, pz),
  PnP truth + ``PNP_OFFSET`` except every fifth chunk (NaN), b_z tilted ``BZ_ERROR_DEG`` off
  the truth, yaw truth + ``YAW_ERROR_DEG``; warm-up rows wildly wrong.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from propsense.config import CameraConfig, EventsFileConfig, FlightLogMeta, Motor, VehicleConfig, write_meta
from propsense.flightlog import GT_TARGET_COLUMNS, OBSERVER_COLUMNS, gt_hubs_columns, gt_rpm_columns
from propsense.frames import R_FCU_CAMERA_DOWNWARD, RigidTransform, rotmat_from_rpy, rotmat_to_quat, roll_pitch_from_bz
from propsense.io.tables import write_table
from propsense.records import DETECTION_DTYPE, ESTIMATE_DTYPE, MEASUREMENT_DTYPE, RPM_DTYPE

DURATION_S = 2.0
GT_DT = 0.005
CHUNK_S = 0.01
MOTOR_IDS = (1, 2, 3, 4)
RPM_OFFSET = {1: 50.0, 2: -100.0, 3: 30.0, 4: 0.0}
STATE_OFFSET = np.array([0.1, -0.2, 0.3, 0.05, -0.1, 0.2, 2.0, -3.0])
CAMERA = CameraConfig(width=320, height=180, fx=200.0, fy=200.0, cx=160.0, cy=90.0)
OBSERVER_P = np.array([0.0, 0.0, 6.0])
T_FCU_CAMERA = RigidTransform(R_FCU_CAMERA_DOWNWARD, np.array([0.0, 0.0, -0.08]))
LOST_MOTOR, LOST_FROM_S = 2, 1.0
SPAN_OFFSET = np.array([0.01, -0.02, 0.10])
PNP_OFFSET = np.array([0.005, 0.004, -0.03])
BZ_ERROR_DEG = 2.0
YAW_ERROR_DEG = -3.0


def _columns_table(path: Path, columns: list[str], data: np.ndarray) -> None:
    rec = np.zeros(len(data), dtype=[(c, "f8") for c in columns])
    for j, c in enumerate(columns):
        rec[c] = data[:, j]
    write_table(path, rec)


def make_meta() -> FlightLogMeta:
    a = 0.177
    motors = (
        Motor(1, (a, -a, 0.0), "ccw"), Motor(2, (a, a, 0.0), "cw"),
        Motor(3, (-a, a, 0.0), "ccw"), Motor(4, (-a, -a, 0.0), "cw"),
    )
    vehicle = VehicleConfig(
        mass_kg=2.0, thrust_coefficient=1.1e-5, torque_coefficient=1.6e-7, k_roll=-0.0012, k_pitch=0.0012,
        hub_diagonal_m=0.5, propeller_radius_m=0.127, blades=2, motors=motors,
    )
    return FlightLogMeta(CAMERA, T_FCU_CAMERA, vehicle, EventsFileConfig("events.raw", "evt3", 0))


def truth_trajectory(t: np.ndarray):
    p = np.column_stack([0.5 * t - 0.5, 0.2 * t**2 - 0.3, 2.0 - 0.25 * t])
    v = np.column_stack([np.full_like(t, 0.5), 0.4 * t, np.full_like(t, -0.25)])
    roll, pitch, yaw = 0.1 * np.sin(3 * t), 0.05 + 0.02 * t, 0.15 * t
    R = np.stack([rotmat_from_rpy(r, pi, y) for r, pi, y in zip(roll, pitch, yaw)])
    return p, v, R


def truth_rpm(t: np.ndarray) -> np.ndarray:
    return np.column_stack([5000 + 100 * m + 300 * np.sin(2 * np.pi * 0.7 * t + m) for m in MOTOR_IDS])


def hub_pixels(p: np.ndarray, R: np.ndarray, meta: FlightLogMeta) -> np.ndarray:
    """(N, 4, 2) pinhole projection of the hubs (observer level, FCU = world axes)."""
    hub_b = np.array([m.position_m for m in meta.vehicle.motors])
    hub_w = p[:, None, :] + np.einsum("nij,mj->nmi", R, hub_b)
    R_wc = T_FCU_CAMERA.R
    t_wc = OBSERVER_P + T_FCU_CAMERA.t
    pc = (hub_w - t_wc) @ R_wc  # R_cw @ x  ==  x @ R_wc
    return np.stack([CAMERA.fx * pc[..., 0] / pc[..., 2] + CAMERA.cx,
                     CAMERA.fy * pc[..., 1] / pc[..., 2] + CAMERA.cy], axis=-1)


def quadrant_id(u: np.ndarray, v: np.ndarray, cu, cv) -> np.ndarray:
    """Paper's numbering about the target's centre (cu, cv): 1 top-right, anticlockwise."""
    right, top = u >= cu, v < cv
    return np.where(top, np.where(right, 1, 2), np.where(right, 4, 3))


def write_log(root: Path, with_truth: bool = True, with_hubs: bool = True) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    meta = make_meta()
    write_meta(meta, root / "meta.toml")
    (root / "events.raw").write_bytes(b"")
    t = np.arange(0.0, DURATION_S + 1e-9, GT_DT)
    q_obs = np.tile([0.0, 0.0, 0.0, 1.0], (len(t), 1))
    _columns_table(root / "observer.csv", OBSERVER_COLUMNS, np.column_stack([t, np.tile(OBSERVER_P, (len(t), 1)), q_obs]))
    if with_truth:
        p, v, R = truth_trajectory(t)
        q = rotmat_to_quat(R)
        w = np.zeros((len(t), 3))
        _columns_table(root / "gt_target.csv", GT_TARGET_COLUMNS, np.column_stack([t, p, v, q, w]))
        _columns_table(root / "gt_rpm.csv", gt_rpm_columns(MOTOR_IDS), np.column_stack([t, truth_rpm(t)]))
        if with_hubs:
            uv = hub_pixels(p, R, meta)
            _columns_table(root / "gt_hubs_px.csv", gt_hubs_columns(MOTOR_IDS), np.column_stack([t, uv.reshape(len(t), -1)]))
    return root


def _measurements(tc: np.ndarray, p: np.ndarray, R: np.ndarray) -> np.ndarray:
    m = np.zeros(len(tc), MEASUREMENT_DTYPE)
    bad = np.where(tc >= 0.3, 0.0, 7.0)[:, None]  # warm-up rows must not count
    m["t_s"] = tc
    span = p + SPAN_OFFSET + bad
    pnp = p + PNP_OFFSET + bad
    pnp[np.arange(len(tc)) % 5 == 0] = np.nan
    for j, a in enumerate("xyz"):
        m[f"p{a}"] = m[f"p{a}_span"] = span[:, j]
        m[f"p{a}_pnp"] = pnp[:, j]
    # b_z turned by BZ_ERROR_DEG about the body x axis (perpendicular to it)
    tilt = np.radians(BZ_ERROR_DEG)
    bz = np.cos(tilt) * R[:, :, 2] + np.sin(tilt) * R[:, :, 1]
    m["bz_x"], m["bz_y"], m["bz_z"] = bz.T
    yaw = np.degrees(np.arctan2(R[:, 1, 0], R[:, 0, 0])) + YAW_ERROR_DEG + 90.0 * (tc < 0.3)
    m["yaw_deg"] = yaw
    m["pos_valid"] = m["bz_valid"] = m["yaw_valid"] = True
    return m


@dataclass
class Fabricated:
    log_dir: Path
    run_dir: Path
    rows_t: np.ndarray  # evaluated rpm rows: time, motor index, truth
    rows_motor: np.ndarray
    rows_truth: np.ndarray
    rows_prop: np.ndarray
    state_t: np.ndarray
    state_truth: np.ndarray  # (N, 8)


def write_run(run_dir: Path, log_dir: Path, detectors=("cc", "hdbscan"), backends=("kf", "fixed_lag")) -> Fabricated:
    meta = make_meta()
    tc = np.arange(CHUNK_S / 2, DURATION_S, CHUNK_S)  # chunk centres
    p, v, R = truth_trajectory(tc)
    uv = hub_pixels(p, R, meta)
    rpm_gt = truth_rpm(tc)
    rng = np.random.default_rng(7)
    for det in detectors:
        fdir = run_dir / f"frontend_{det}"
        fdir.mkdir(parents=True, exist_ok=True)
        rows = []
        for k, t in enumerate(tc):
            for j, m in enumerate(MOTOR_IDS):
                u, vv = uv[k, j] + rng.normal(0, 0.5, 2)
                pid = int(quadrant_id(u, vv, *uv[k].mean(axis=0)))
                err = RPM_OFFSET[m] if t >= 0.3 else 5000.0  # warm-up rows are wildly wrong
                rows.append((t, t + 0.01, pid, u, vv, rpm_gt[k, j] + err + 7.0, rpm_gt[k, j] + err, 20.0, True, 20.0))
            if k % 10 == 5:  # an invalid row and a false track far from every hub
                rows.append((t, t + 0.01, 1, uv[k, 0, 0], uv[k, 0, 1], np.nan, 99999.0, 1.0, False, np.nan))
                rows.append((t, t + 0.01, 3, 2.0, 2.0, 0.0, 20000.0, 1.0, True, 1.0))
        rec = np.array(rows, dtype=RPM_DTYPE)
        write_table(fdir / "rpm.csv", rec)
        drows = []
        for k, t in enumerate(tc):
            for j, m in enumerate(MOTOR_IDS):
                if m == LOST_MOTOR and t >= LOST_FROM_S:
                    continue
                u, vv = uv[k, j]
                pid = int(quadrant_id(u, vv, *uv[k].mean(axis=0)))
                drows.append((t, pid, u + 1.0, vv, 8, 6, 0, 150, 300, 0, 0, 0, 0, True))
        write_table(fdir / "detections.csv", np.array(drows, dtype=DETECTION_DTYPE))
        if det == "cc":
            write_table(fdir / "measurements.csv", _measurements(tc, p, R))
        (fdir / "timing.json").write_text(json.dumps(
            {"events": 123456, "duration_s": DURATION_S, "frontend_s": 1.0 if det == "cc" else 3.0,
             "stages_s": {"filter": 0.2, "detect": 0.5, "fft": 0.3}}))
    # estimates at every other truth sample so the interpolated truth is the sample itself
    te = np.arange(0.0, DURATION_S + 1e-9, 2 * GT_DT)
    p, v, R = truth_trajectory(te)
    roll, pitch = roll_pitch_from_bz(R[:, :, 2])
    truth = np.column_stack([p, v, np.degrees(roll), np.degrees(pitch)])
    for b, scale in (("kf", 1.0), ("fixed_lag", 1.0 / 3.0)):
        if b not in backends:
            continue
        rec = np.zeros(len(te), dtype=ESTIMATE_DTYPE)
        rec["t_s"] = te
        names = ["px", "py", "pz", "vx", "vy", "vz", "roll_deg", "pitch_deg"]
        for j, c in enumerate(names):
            rec[c] = truth[:, j] + np.where(te >= 0.3, STATE_OFFSET[j], 50.0)
            rec[f"{c}_sigma"] = abs(STATE_OFFSET[j]) * scale
        run_dir.mkdir(parents=True, exist_ok=True)
        write_table(run_dir / f"estimates_{b}.csv", rec)
    (run_dir / "timing.json").write_text(json.dumps({"kf_s": 0.5, "fixed_lag_s": 2.0}))
    keep = tc >= 0.3
    n = int(keep.sum())
    return Fabricated(
        log_dir, run_dir,
        rows_t=np.repeat(tc[keep], 4), rows_motor=np.tile(np.arange(4), n), rows_truth=rpm_gt[keep].ravel(),
        rows_prop=quadrant_id(uv[keep, :, 0], uv[keep, :, 1], uv[keep, None, :, 0].mean(axis=2),
                              uv[keep, None, :, 1].mean(axis=2)).ravel(),
        state_t=te[te >= 0.3], state_truth=truth[te >= 0.3],
    )


@pytest.fixture(scope="session")
def _fabricated_template(tmp_path_factory) -> Fabricated:
    root = tmp_path_factory.mktemp("fabricated")
    log = write_log(root / "logs" / "validation")
    return write_run(root / "run" / "validation", log)


@pytest.fixture
def fabricated(tmp_path, _fabricated_template) -> Fabricated:
    """A private copy of the fabricated log and run (tests may edit its files)."""
    import dataclasses
    import shutil

    src = _fabricated_template.log_dir.parents[1]
    shutil.copytree(src / "logs", tmp_path / "logs")
    shutil.copytree(src / "run", tmp_path / "run")
    return dataclasses.replace(_fabricated_template, log_dir=tmp_path / "logs" / "validation",
                               run_dir=tmp_path / "run" / "validation")


@pytest.fixture(scope="session")
def fabric():
    """This module (its builders and the constants the expected values derive from)."""
    import sys

    return sys.modules[__name__]
