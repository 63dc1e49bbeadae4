"""Typed records that pass between stages, as numpy structured dtypes.

Each dtype is one row of a CSV file of the same name the CLI writes (column names are the
field names, in this order). Times ``t_s`` are seconds on the event clock; each record says
at what instant it is stamped.

``RPM_DTYPE`` (``rpm.csv``) — one row per tracked propeller per RPM update.
    ``t_s`` the instant the estimate represents: the centre of its FFT window;
    ``t_avail_s`` when it became available online (the window's end, plus nothing else:
    the latency is ``t_avail_s - t_s``); ``prop_id`` 1..4 numbered from the image's top-right
    quadrant anticlockwise as in the paper; ``u_px, v_px`` the propeller's centre in the
    image; ``rpm_raw`` the FFT peak converted to RPM (NaN when no valid peak);
    ``rpm`` the RPM Kalman filter's estimate; ``rpm_sigma`` its 1σ; ``valid``;
    ``rpm_raw_sigma`` the 1σ of ``rpm_raw`` from its spectral peak's height over the noise
    floor (added later: a file without it reads with NaN there, ``RPM_LATER_COLUMNS``).

``DETECTION_DTYPE`` (``detections.csv``) — one row per tracked propeller per chunk, stamped
    at the chunk's centre: centre, ellipse (semi-axes in px, angle in degrees as OpenCV),
    area, event count, bounding box, ``valid`` (False when the track is predicted only).

``MEASUREMENT_DTYPE`` (``measurements.csv``) — one row per chunk, stamped at its centre:
    world position of the target centre ``px, py, pz`` [m] and its covariance (upper
    triangle ``cov_p_xx .. cov_p_zz`` [m²]); the body z-axis in world ``bz_x, bz_y, bz_z``
    and its covariance; ``roll_deg, pitch_deg`` implied by it (yaw-free decomposition);
    ``depth_m`` the camera-frame depth; the camera-frame ray ``ray_x, ray_y, ray_z`` (world
    frame) along which depth noise lies; validity flags and a reason code
    (``MEASUREMENT_REASONS``). ``yaw_deg`` the target's heading in world (the body x axis
    about world z, from the hubs' planar PnP with the layout's symmetry resolved by the
    rotors' spin directions and tracking), its 1σ ``yaw_sigma_deg`` and ``yaw_valid``. Both
    position methods side by side, whichever ``px, py, pz`` holds: ``px_span .. pz_span``
    (the paper's span depth) and ``px_pnp .. pz_pnp`` (planar PnP), NaN where a method had
    no answer. The columns after ``reason`` were added later: a file without them reads with
    NaN / False there (``MEASUREMENT_LATER_COLUMNS``).

``ESTIMATE_DTYPE`` (``estimates_<backend>.csv``) — one row per state: position, velocity,
    roll, pitch and their 1σ, ``flag``: a bit mask, 0 = ok; 1 = predicted through (no usable
    measurement at this step); 2 = some motor speed unknown (substituted); 4 = no position
    measurement seen yet (σ is the prior's); 8 = the fixed-lag solver restarted here.
    ``cov_px_py .. cov_vy_vz``: the 15 off-diagonal entries of the position–velocity
    covariance (upper triangle, row-major; its diagonal is the σ columns squared), so that the
    NEES can use the full 6×6 block. Added later: a file without them reads as NaN there,
    and :func:`pv_covariance` then falls back to the diagonal (``ESTIMATE_LATER_COLUMNS``).
"""

from __future__ import annotations

import numpy as np

RPM_DTYPE = np.dtype(
    [
        ("t_s", "f8"), ("t_avail_s", "f8"), ("prop_id", "i1"), ("u_px", "f4"), ("v_px", "f4"),
        ("rpm_raw", "f8"), ("rpm", "f8"), ("rpm_sigma", "f8"), ("valid", "?"), ("rpm_raw_sigma", "f8"),
    ]
)
RPM_LATER_COLUMNS = ("rpm_raw_sigma",)

DETECTION_DTYPE = np.dtype(
    [
        ("t_s", "f8"), ("prop_id", "i1"), ("u_px", "f4"), ("v_px", "f4"),
        ("semi_major_px", "f4"), ("semi_minor_px", "f4"), ("angle_deg", "f4"), ("area_px", "f4"),
        ("n_events", "i4"), ("bbox_x0", "i2"), ("bbox_y0", "i2"), ("bbox_x1", "i2"), ("bbox_y1", "i2"),
        ("valid", "?"),
    ]
)

_COV = ["xx", "xy", "xz", "yy", "yz", "zz"]

MEASUREMENT_DTYPE = np.dtype(
    [("t_s", "f8"), ("px", "f8"), ("py", "f8"), ("pz", "f8")]
    + [(f"cov_p_{c}", "f8") for c in _COV]
    + [("bz_x", "f8"), ("bz_y", "f8"), ("bz_z", "f8")]
    + [(f"cov_bz_{c}", "f8") for c in _COV]
    + [
        ("roll_deg", "f8"), ("pitch_deg", "f8"), ("depth_m", "f8"),
        ("ray_x", "f8"), ("ray_y", "f8"), ("ray_z", "f8"),
        ("pos_valid", "?"), ("bz_valid", "?"), ("reason", "i1"),
        ("yaw_deg", "f8"), ("yaw_sigma_deg", "f8"), ("yaw_valid", "?"),
        ("px_span", "f8"), ("py_span", "f8"), ("pz_span", "f8"),
        ("px_pnp", "f8"), ("py_pnp", "f8"), ("pz_pnp", "f8"),
    ]
)
MEASUREMENT_LATER_COLUMNS = ("yaw_deg", "yaw_sigma_deg", "yaw_valid", "px_span", "py_span", "pz_span",
                             "px_pnp", "py_pnp", "pz_pnp")

MEASUREMENT_REASONS = {
    0: "ok",
    1: "no detection",
    2: "too few propellers for the span",
    3: "degenerate ellipse",
    4: "propeller at the image border",
    5: "target behind the camera",
    6: "no observer pose at this time",
    7: "non-finite value",
    8: "hub layout inconsistent (PnP and span depths disagree)",
    9: "no row for this chunk (a hole in the table, filled for the estimators)",
}
#: The reason of the rows ``propsense.estimation.fill_chunk_holes`` adds (the frontend never writes it).
REASON_NO_ROW = 9

_STATE = ["px", "py", "pz", "vx", "vy", "vz", "roll_deg", "pitch_deg"]
_PV = _STATE[:6]
#: (i, j, column) of the upper off-diagonal position–velocity covariance entries
ESTIMATE_PV_PAIRS = [(i, j, f"cov_{_PV[i]}_{_PV[j]}") for i in range(6) for j in range(i + 1, 6)]
ESTIMATE_LATER_COLUMNS = tuple(c for _, _, c in ESTIMATE_PV_PAIRS)
ESTIMATE_COLUMNS = ["t_s"] + _STATE + [f"{s}_sigma" for s in _STATE] + ["flag"] + list(ESTIMATE_LATER_COLUMNS)
ESTIMATE_DTYPE = np.dtype([(c, "i1" if c == "flag" else "f8") for c in ESTIMATE_COLUMNS])


def pv_covariance(rec: np.ndarray) -> np.ndarray:
    """(N, 6, 6) position–velocity covariances of ESTIMATE_DTYPE rows: the σ columns squared on
    the diagonal, the ``cov_*`` columns off it (NaN there, from an older file: 0)."""
    rec = np.atleast_1d(rec)
    C = np.zeros((len(rec), 6, 6))
    for k, c in enumerate(_PV):
        C[:, k, k] = np.asarray(rec[f"{c}_sigma"], float) ** 2
    for i, j, c in ESTIMATE_PV_PAIRS:
        v = np.nan_to_num(np.asarray(rec[c], float), nan=0.0)
        C[:, i, j] = C[:, j, i] = v
    return C


def set_pv_covariance(rec: np.ndarray, C: np.ndarray) -> None:
    """Write the off-diagonal entries of (N, ≥6, ≥6) or (≥6, ≥6) covariances (states p, v
    first) into the ``cov_*`` columns of ESTIMATE_DTYPE rows."""
    C = np.asarray(C, float)
    for i, j, c in ESTIMATE_PV_PAIRS:
        rec[c] = C[..., i, j]


def cov_from_upper(rec: np.ndarray, prefix: str) -> np.ndarray:
    """(N, 3, 3) symmetric covariances from the six upper-triangle fields ``{prefix}xx`` ..."""
    rec = np.atleast_1d(rec)
    C = np.empty((len(rec), 3, 3))
    idx = {"x": 0, "y": 1, "z": 2}
    for c in _COV:
        i, j = idx[c[0]], idx[c[1]]
        C[:, i, j] = C[:, j, i] = rec[f"{prefix}{c}"]
    return C


def set_cov_upper(rec: np.ndarray, prefix: str, C: np.ndarray) -> None:
    """Write (N, 3, 3) or (3, 3) covariances into the six upper-triangle fields."""
    C = np.asarray(C, float)
    idx = {"x": 0, "y": 1, "z": 2}
    for c in _COV:
        rec[f"{prefix}{c}"] = C[..., idx[c[0]], idx[c[1]]]
