"""Per-chunk measurements for the estimators: world position of the target and its body z-axis.

:class:`Measurer` turns one chunk's events and tracked propeller detections into one
``MEASUREMENT_DTYPE`` row (paper Sec. III-E; the math is in :mod:`frontend.geometry`):

1. **Propeller outlines.** Every event of the chunk goes to the nearest detection centre
   (within 1.6 expected radii, the expected radius being ``r/D`` times the hubs' image span);
   isolated pixels are dropped as sensor noise. A propeller's blades make events only where
   the background behind them has contrast, so its disk is seen in patches: the outline is
   the *envelope* of its pixels — the farthest pixel of each of 36 angular sectors, trimmed
   to those on the rim and fitted by Fitzgibbon's direct least squares
   (:func:`~frontend.geometry.fit_ellipse_envelope`, after undistortion). A direct fit on
   *all* events of a filled disk is badly biased, the second moments of the mask are exact
   only for a fully filled disk (both measured in ``bench/bench_geometry.py`` and the tests).
   Fit quality: the RMS Sampson distance of the rim points; an outline too flat, of the
   wrong size for the span, or with its rim seen over less than 250° is "degenerate"; one
   crossing the image edge is "at the border". The fitted circles also give the hub pixels
   (the projection of the chosen circle's 3-D centre), far better than the detector's blob
   centroids (``hub_source="detection"`` keeps those).
2. **Body z-axis.** The ellipse of the propeller with the most events is back-projected
   through the intrinsics to the two circles of the known propeller radius (G1–G3). The two
   are scored by their agreement with the other propellers' solutions, with the hubs' planar
   PnP and with a level-flight prior, and the scores are carried from chunk to chunk by a
   two-hypothesis tracker (how the previous measurement enters); the better one is kept.
   ``bz_method="fused"`` additionally averages, weighted by information, the disambiguated
   normals of every fully visible propeller (and the PnP z-axis when ``position_method="pnp"``),
   its covariance widened by sqrt(n) for the correlated errors. The covariance is the
   unscented spread of the ellipse-parameter covariance through the back-projection, plus a
   floor, plus half the distance to the rejected circle solution as 1σ along it when that
   solution is not ruled out (probability > 10⁻³) or lies within 20°.
3. **Position.** ``"span"`` is the paper's: ``Z = f D / d`` from the mean image diagonal of
   the hubs, the centre at the diagonals' intersection, pinhole back-projection. ``"pnp"``
   solves the planar PnP of the four hub centres on the known motor layout (IPPE), which
   corrects the span's foreshortening under tilt. With fewer than four hubs ``"pnp"`` falls
   back to the span. Both are computed whenever possible and written side by side
   (``px_span ..``, ``px_pnp ..``) so evaluation compares them on the same chunks.
4. **Yaw.** The PnP pose gives the heading up to the layout's symmetries: the planar
   reversal is resolved by the camera-facing constraint and the ellipse normal; the four
   relabellings of a square layout (yaw + k·90°) by the rotors' spin directions, seen in the
   order of each disk's events (:mod:`frontend.spin`; needs each propeller's RPM, passed as
   ``rpm`` rows), which tells the diagonal pairs apart, and by tracking: the candidate yaws
   are carried from chunk to chunk as hypotheses (evidence forgotten by ``yaw_memory`` per
   chunk, a small bonus for the one chosen before). What no view from above can tell —
   the layout turned by 180°, same spins — is settled when the track starts by a prior
   towards the observer's heading (σ ``yaw_prior_deg``, the leader–follower formation) and
   then kept by tracking.
5. **Frames.** camera → observer FCU (``T_fcu_camera``) → world (the observer pose at the
   chunk's time, supplied by the caller); covariances rotated with them.

``measure`` never raises: bad input yields a row with ``pos_valid``/``bz_valid`` False and
a ``reason`` code from ``MEASUREMENT_REASONS``. The last chunk's intermediate results are
kept in :attr:`Measurer.last` for diagnostics and benchmarks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from propsense.config import CameraConfig, VehicleConfig
from propsense.frames import RigidTransform, roll_pitch_from_bz
from propsense.records import MEASUREMENT_DTYPE, set_cov_upper

from . import geometry as geo
from . import spin as spin_sense

POSITION_METHODS = ("span", "pnp")
BZ_METHODS = ("main", "fused")

REASON_OK = 0
REASON_NO_DETECTION = 1
REASON_TOO_FEW = 2
REASON_DEGENERATE = 3
REASON_BORDER = 4
REASON_BEHIND = 5
REASON_NO_POSE = 6
REASON_NONFINITE = 7
REASON_INCONSISTENT_LAYOUT = 8


@dataclass
class PropellerFit:
    """One propeller's ellipse (ideal pixels) with its quality and parameter covariance."""

    prop_id: int
    n_events: int
    ellipse: geo.Ellipse | None = None
    boundary: np.ndarray | None = None  # ideal-pixel boundary points of the mask
    rms_px: float = math.nan  # fit quality: RMS Sampson distance of the boundary
    cov5: np.ndarray | None = None
    circles: list[geo.CircleSolution] | None = None
    reason: int = REASON_OK
    # A disk cut by the image edge (its own fit failed): the outline of the nearest fitted
    # propeller's shape that its visible rim places (geo.fit_ellipse_centre), for its hub
    # only (a borrowed shape says nothing of this disk's own tilt), and that centre's variance.
    cut_outline: geo.Ellipse | None = None
    cut_centre_var_px2: float = math.nan
    # 1σ [px] of its blob centroid as the hub when the edge cuts the disk and no outline
    # placed it: a visible sliver's centroid lies anywhere within the disk's radius of the hub.
    centroid_sigma_px: float = math.nan
    _normal_covs: dict = field(default_factory=dict)  # per circle solution, cached
    _sigma_normals: tuple | None = None  # circle normals (11, 2, 3) of the sigma points, their mask
    _sigma_centres: np.ndarray | None = None  # circle centres (11, 2, 3) of the same sigma points


@dataclass
class MeasurementDetail:
    """Intermediate results of the last :meth:`Measurer.measure` call (camera frame)."""

    fits: list[PropellerFit] = field(default_factory=list)
    main_prop_id: int = 0
    bz_camera: np.ndarray | None = None
    cov_bz_camera: np.ndarray | None = None
    position_camera: np.ndarray | None = None
    cov_position_camera: np.ndarray | None = None
    position_method_used: str = ""
    pnp: geo.PnPSolution | None = None
    bz_p_ambiguous: float = math.nan  # probability left on the rejected circle solution
    bz_alternative: np.ndarray | None = None  # the rejected circle solution
    position_span_camera: np.ndarray | None = None  # both methods, whichever was selected
    position_pnp_camera: np.ndarray | None = None
    yaw_world_rad: float = math.nan  # (camera frame without an observer pose: not written)
    yaw_sigma_rad: float = math.nan
    spin_evidence: np.ndarray | None = None  # per detection [nats] for image sense +1 (frontend.spin)
    motor_of_hub: dict | None = None  # detection index -> motor id under the chosen PnP labelling
    error: str = ""


def span_blended_position(P_pnp: np.ndarray, P_span: np.ndarray, w: float) -> np.ndarray:
    """The PnP position moved along its own ray by ``w`` of the way to the span's range:
    P + w ((P_span · û) − |P|) û, û = P / |P| (camera frame; the direction stays the PnP's)."""
    r = float(np.linalg.norm(P_pnp))
    u = P_pnp / r
    return P_pnp + w * (float(P_span @ u) - r) * u


def hub_image_radius_px(hubs_px: np.ndarray) -> float:
    """r: the hubs' mean image distance from their centre [px] (the scale of ρ = σ / r)."""
    hubs = np.asarray(hubs_px, float)
    return float(np.mean(np.linalg.norm(hubs - hubs.mean(axis=0), axis=1)))


def pnp_hub_sigma_px(rms2_px2: float) -> float:
    """The hubs' pixel noise σ̂ whose median per-hub reprojection RMS² is ``rms2_px2``: four hubs,
    six pose parameters, so rms² = σ² χ²(2) / 4, whose median is σ² ln 2 / 2 (a median: the
    residuals are heavy-tailed)."""
    return math.sqrt(2.0 * float(rms2_px2) / math.log(2.0))


def pnp_tilt_sin2_denoised(sin2: float, rms_px: float, r_px: float, excess_per_rho: float) -> float:
    """sin²θ of a PnP pose's tilt to the line of sight less the part the hubs' noise adds:

        max(0, sin²θ̂ − α ρ̂),   ρ̂ = σ̂ / r,   α = ``excess_per_rho``,

    r the hubs' mean image distance from their centre (:func:`hub_image_radius_px`), σ̂ =
    :func:`pnp_hub_sigma_px` of the chosen solution's per-hub reprojection RMS², as in the PnP
    range correction. Near face-on the layout's tilt
    is poorly observed and noise makes a spurious one of order √ρ rad
    (:func:`frontend.geometry.pnp_range_bias`), so sin²θ̂ exceeds the truth's by about α ρ; on
    the eleven tuning flights (640x360) the mean excess over the true tilt's sin² is 1.1–1.3 ρ̂ in
    every ρ̂ bin below 0.08 (0.5–0.7 ρ̂ beyond, where the excess saturates); a Monte Carlo of
    IPPE solves (Gaussian hub noise, the solution nearer the true tilt) gives 2.1–2.3 ρ face-on,
    1.1 ρ at θ = √ρ, under 0.1 ρ beyond 3 √ρ."""
    rho = pnp_hub_sigma_px(float(rms_px) ** 2) / max(float(r_px), 1e-9)
    return max(0.0, float(sin2) - float(excess_per_rho) * rho)


def range_disagreement_covariance(P_c: np.ndarray, P_pnp_c: np.ndarray, P_span_c: np.ndarray,
                                  var_scale: float) -> np.ndarray:
    """The variance that the disagreement of two ranges from the same hubs adds along the line
    of sight of the written position ``P_c`` (camera frame, 3 x 3):

        κ d² û ûᵀ,   d = (P_pnp − P_span) · û,   û = P / |P|,   κ = ``var_scale``.

    The PnP range (G4 with the layout's tilt) and the paper's span range (G5, ``Z = f D / d``)
    come from the same four hub pixels, so they differ by much more than the hubs' independent
    noise only when some hub is off (an outline pulled by an arm, a blob centre, a cut disk):
    the error the hub-noise covariance cannot see. d is a witness of that error, row by row,
    and its square is added along the ray, where a hub error moves the range. The span's own
    foreshortening under tilt (long by about (1 − cos θ) / 2) is left in d: corrected with the
    measured tilt, the witness predicted the error less well (the measured b_z's noise adds a
    spurious tilt; see the Measurer's ``range_disagreement_var_scale``)."""
    P = np.asarray(P_c, float)
    u = P / np.linalg.norm(P)
    d = float((np.asarray(P_pnp_c, float) - np.asarray(P_span_c, float)) @ u)
    return float(var_scale) * d * d * np.outer(u, u)


def image_velocity_px_s(tracks: dict, t_s: float, window_s: float, min_fill: float = 0.6,
                        chunk_s: float = 0.01) -> np.ndarray:
    """The target's image motion [px/s] (2,): the median over propellers of the least-squares
    slope of each tracked centre over ``(t_s − window_s, t_s]``; a track needs ``min_fill`` of
    the window's chunks (``chunk_s`` apart). Zero when no track qualifies (no motion known)."""
    slopes = []
    need = max(3, int(math.ceil(min_fill * window_s / chunk_s)))
    for hist in tracks.values():
        h = np.array([r for r in hist if t_s - window_s - 1e-9 < r[0] <= t_s + 1e-9])
        if len(h) < need:
            continue
        dt = h[:, 0] - h[:, 0].mean()
        den = float(dt @ dt)
        if den > 0:
            slopes.append(dt @ (h[:, 1:] - h[:, 1:].mean(axis=0)) / den)
    return np.median(np.array(slopes), axis=0) if slopes else np.zeros(2)


def tilt_sin2(bz, ray, cov_bz=None) -> np.ndarray:
    """sin²θ, θ the angle between the body z-axis ``bz`` and the line of sight ``ray`` (any
    frame, the same for all three; vectorised over leading axes; 0 where ``bz`` is not finite).

    With the covariance ``cov_bz`` of the measured axis (tangent-plane, as written with the
    measurement), the estimate is corrected for that measurement's own noise: for
    b = b_true + δ, δ ⊥ b_true, E[δδᵀ] = C, to second order in δ

        E[(b·r)²] = cos²θ_true (1 − tr C) + rᵀ C r
        E[sin²θ_meas] = sin²θ_true + cos²θ_true tr C − rᵀ C r

    (for a level target on the optical axis: sin²θ_true + tr C, the noise across the ray), so

        sin²θ = max(0, sin²θ_meas − (cos²θ_meas tr C − rᵀ C r))

    is unbiased wherever the floor does not bite. Why it matters: the ellipse b_z error
    (validation: 13° median, frontend σ ≈ 0.25 rad per tangent axis, normalised RMS 1.05)
    exceeds the true tilt of a level flight (median ~12°), so the raw sin²θ is mostly noise
    (E ≈ 0.12 against a true ~0.04) and the tilt term it drives over-stated the error of calm
    flights 1.5–3×."""
    b = np.asarray(bz, float)
    r = np.asarray(ray, float)
    bb = np.einsum("...i,...i->...", b, b)
    rr = np.einsum("...i,...i->...", r, r)
    br = np.einsum("...i,...i->...", b, r)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos2 = br**2 / np.maximum(bb * rr, 1e-300)
        sin2 = np.maximum(0.0, 1.0 - cos2)
        if cov_bz is not None:
            C = np.asarray(cov_bz, float)
            bias = cos2 * np.trace(C, axis1=-2, axis2=-1) - np.einsum("...i,...ij,...j->...", r, C, r) / np.maximum(rr, 1e-300)
            sin2 = np.where(np.isfinite(bias), np.maximum(0.0, sin2 - bias), sin2)
    return np.where(np.isfinite(sin2), sin2, 0.0)


def position_error_added_variance(Z, v_m_s, sin2, c_geom_diag, motion_sigma_s: float, motion_depth_sigma_s: float,
                                  tilt_sigma_lat: float, tilt_sigma_depth: float, motion_geom_lat_s2: float = 0.0,
                                  motion_geom_depth_s2: float = 0.0) -> np.ndarray:
    """The variance [m²] (..., 3) that :func:`position_error_covariance` adds to the scaled
    geometric covariance's diagonal, per camera axis (x, y lateral, z depth)::

        σ_x² += (motion_sigma_s v_x)² + (tilt_sigma_lat Z sin θ)² + motion_geom_lat_s2 |v|² C_geom,xx   (likewise y)
        σ_z² += (motion_depth_sigma_s |v|)² + (tilt_sigma_depth Z sin θ)² + motion_geom_depth_s2 |v|² C_geom,zz

    ``Z`` the depth [m], ``v_m_s`` (..., 2) the image motion at that depth [m/s], ``sin2`` from
    :func:`tilt_sin2`, ``c_geom_diag`` (..., 3) the geometric covariance's diagonal (only its
    diagonal enters here; :func:`position_error_covariance` scales the whole matrix). The one
    function both the Measurer and ``bench/tune_estimators.py fit`` use."""
    Z = np.asarray(Z, float)
    v = np.asarray(v_m_s, float)
    tilt2 = np.asarray(sin2, float) * Z * Z
    v2 = np.einsum("...i,...i->...", v, v)
    cg = np.asarray(c_geom_diag, float)
    return np.stack([
        (motion_sigma_s * v[..., 0]) ** 2 + tilt_sigma_lat**2 * tilt2 + motion_geom_lat_s2 * v2 * cg[..., 0],
        (motion_sigma_s * v[..., 1]) ** 2 + tilt_sigma_lat**2 * tilt2 + motion_geom_lat_s2 * v2 * cg[..., 1],
        motion_depth_sigma_s**2 * v2 + tilt_sigma_depth**2 * tilt2 + motion_geom_depth_s2 * v2 * cg[..., 2],
    ], axis=-1)


def line_of_sight_axes(P_c: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose rows are the line-of-sight frame's axes in camera axes: two across
    the line of sight to ``P_c`` (the first the camera's x axis made perpendicular to it, the second
    completing a right-handed frame) and the line of sight itself, û = P_c / |P_c|. On the optical
    axis it is the identity."""
    u = np.asarray(P_c, float) / np.linalg.norm(P_c)
    l1 = np.array([1.0, 0.0, 0.0]) - u[0] * u
    n1 = np.linalg.norm(l1)
    if n1 < 1e-9:  # looking along the camera's x axis: no target the camera can see
        l1 = np.array([0.0, 1.0, 0.0]) - u[1] * u
        n1 = np.linalg.norm(l1)
    l1 = l1 / n1
    return np.vstack([l1, np.cross(u, l1), u])


def position_error_covariance(C_geom: np.ndarray, P_c: np.ndarray, bz_c: np.ndarray | None, v_img_px_s: np.ndarray,
                              fx: float, fy: float, var_scale: np.ndarray, motion_sigma_s: float,
                              motion_depth_sigma_s: float, tilt_sigma_lat: float, tilt_sigma_depth: float,
                              cov_bz_c: np.ndarray | None = None, motion_geom_lat_s2: float = 0.0,
                              motion_geom_depth_s2: float = 0.0, line_of_sight: bool = False) -> np.ndarray:
    """The position covariance (camera frame) written with a measurement: the geometric one
    ``C_geom`` (independent hub-pixel noise through PnP/span), each camera axis scaled by
    ``sqrt(var_scale)``, plus the errors it does not model, diagonal in camera axes
    (:func:`position_error_added_variance`):

        σ_x² += (motion_sigma_s v_x)² + (tilt_sigma_lat Z sin θ)² + motion_geom_lat_s2 |v|² C_geom,xx   (likewise y)
        σ_z² += (motion_depth_sigma_s |v|)² + (tilt_sigma_depth Z sin θ)² + motion_geom_depth_s2 |v|² C_geom,zz

    with v = (v_u Z / f_x, v_v Z / f_y) the image motion at the target's depth Z [m/s], θ the
    angle between b_z and the line of sight, sin²θ by :func:`tilt_sin2`: corrected for the
    noise of the measured b_z when its covariance ``cov_bz_c`` is given (the Measurer always
    gives it; without it, the raw sin²θ of the measured axis).

    Why (simulator validation flight, per-chunk error against the truth, PnP rows): the
    hub-noise covariance over-states the error of a slow, level target, while the error grows
    with the image motion (lateral 1.3 cm RMS in the slowest quarter, 3.8 cm in the fastest;
    the 10 ms chunk's events smear the outlines) and with the tilt (the fitted outlines of a
    tilted disk). The ``|v|² C_geom`` term is the smear acting on the hub-pixel noise itself
    (the outlines' rims are blurred in proportion to the image motion): a variance that grows
    with speed where C_geom is large (far, small targets), which the absolute v² terms cannot
    express. The coefficients (defaults of :class:`Measurer`) are the trimmed least-squares fit
    of the squared errors on [C_geom, v², Z² sin²θ] (``bench/tune_estimators.py
    fit``, its ``fit_position_error_model``; validation only, 20 s, 640x360, seed 0, logs
    simulated at bb948c7); see the Measurer's docstring for their values and history (the
    ``|v|² C_geom`` term is there, 0 by default: rejected on validation). No constant term: a
    fixed lateral floor over-stated slow, level flights.

    ``line_of_sight``: the same model on the axes of the line-of-sight frame
    (:func:`line_of_sight_axes` R: x, y across the line of sight, z along it) instead of the camera's:
    Rᵀ (R C_geom Rᵀ ∘ s sᵀ + diag(added)) R, s = √var_scale, the image motion taken across the
    line of sight and C_geom's diagonal in that frame. A range error lies along the line of
    sight, which off the image centre the camera's z axis is not: on the camera axes the added
    range variance turns the covariance's long axis several degrees off it (tuning log, "The
    covariance's orientation"), and the precise lateral errors then leak into the range.
    Identical on the optical axis."""
    C = np.asarray(C_geom, float)
    s = np.sqrt(np.asarray(var_scale, float))
    Z = float(P_c[2])
    v = np.asarray(v_img_px_s, float) * np.array([Z / fx, Z / fy])
    if not np.all(np.isfinite(v)):
        v = np.zeros(2)
    sin2 = 0.0
    if bz_c is not None and np.all(np.isfinite(bz_c)):
        sin2 = float(tilt_sin2(bz_c, P_c, cov_bz_c))
    # the model's axes: the camera's (R = I, exact) or the line of sight's
    R = line_of_sight_axes(P_c) if line_of_sight else np.eye(3)
    C_axes = R @ C @ R.T
    add = position_error_added_variance(Z, R[:2, :2] @ v, sin2, np.diag(C_axes), motion_sigma_s, motion_depth_sigma_s,
                                        tilt_sigma_lat, tilt_sigma_depth, motion_geom_lat_s2, motion_geom_depth_s2)
    return R.T @ (C_axes * np.outer(s, s) + np.diag(add)) @ R


def _make_nan_row() -> np.ndarray:
    rec = np.zeros(1, dtype=MEASUREMENT_DTYPE)
    for name in MEASUREMENT_DTYPE.names:
        if MEASUREMENT_DTYPE[name].kind == "f":
            rec[name] = np.nan
    return rec


_NAN_ROW = _make_nan_row()


def _nan_row(t_s: float) -> np.ndarray:
    rec = _NAN_ROW.copy()
    rec["t_s"] = t_s
    return rec


#: [px] a body-sector pixel within this of the outline fitted without the sector is taken as rim
RIM_MARGIN_PX = 0.5
#: [px], [pixels] the sector holds arm or body edges when this many of its pixels lie farther
#: than ARM_MARGIN_PX beyond that outline (else it is fitted with the rest, as without a sector).
#: On validation a still target (< 0.3 m/s) has 0 such pixels at the median and 3 at p95 (the
#: rim's own scatter), a moving one 10 (0.3–1 m/s) and 25 (1–5 m/s) at the median: 5 leaves 3 %
#: of the still target's fits on the two-stage path, against 8 % at 3 (whose outline alone
#: comes out 0.2 % large at rest there when every fit takes it).
ARM_MARGIN_PX = 1.0
ARM_MIN_PIXELS = 5


def vehicle_centre_directions(centres: np.ndarray) -> np.ndarray:
    """Unit image direction from each propeller centre towards the vehicle's centre (N, 2).

    With four propellers the centre is their mean; with three, the midpoint of the farthest
    pair (the diagonal of the hub rectangle); with fewer, unknown (NaN)."""
    c = np.asarray(centres, float).reshape(-1, 2)
    out = np.full_like(c, np.nan)
    if len(c) >= 4:
        centre = c.mean(axis=0)
    elif len(c) == 3:
        d = np.linalg.norm(c[:, None, :] - c[None, :, :], axis=2)
        i, j = np.unravel_index(int(np.argmax(d)), d.shape)
        centre = 0.5 * (c[i] + c[j])
    else:
        return out
    v = centre - c
    n = np.linalg.norm(v, axis=1)
    ok = n > 1e-9
    out[ok] = v[ok] / n[ok, None]
    return out


def in_body_sector(pix: np.ndarray, centre: np.ndarray, towards: np.ndarray, min_dist: float,
                   half_width_rad: float) -> np.ndarray:
    """Mask of the pixels farther than ``min_dist`` from ``centre`` whose bearing is within
    ``half_width_rad`` of the unit direction ``towards`` (where the vehicle's arm and body are)."""
    d = np.asarray(pix, float).reshape(-1, 2) - np.asarray(centre, float)
    r = np.hypot(d[:, 0], d[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_angle = (d @ np.asarray(towards, float)) / r
    return (r > min_dist) & (cos_angle > math.cos(half_width_rad))


@numba.njit(cache=True)
def _propeller_pixels(x, y, centres, gates, label):
    """Each event to the nearest centre (the first of equals) when closer than that centre's
    gate; returns the distinct pixels (x, y, owner index) having an 8-neighbour pixel with
    the same owner (an isolated pixel is sensor noise), grouped by owner in raster order, and
    the event count per owner.
    ``label`` (height, width) is zero scratch space, left zero."""
    n_c = centres.shape[0]
    height, width = label.shape
    n_events = np.zeros(n_c, np.int64)
    px = np.empty(len(x), np.int64)
    py = np.empty(len(x), np.int64)
    own = np.empty(len(x), np.int64)
    n = 0
    for i in range(len(x)):
        k, best = geo.nearest_centre(np.float64(x[i]), np.float64(y[i]), centres)
        if k < 0 or not (math.sqrt(best) < gates[k]):
            continue
        n_events[k] += 1
        ix, iy = np.int64(x[i]), np.int64(y[i])
        if ix >= width or iy >= height:
            continue
        if label[iy, ix] == 0:
            label[iy, ix] = k + 1
            px[n], py[n], own[n] = ix, iy, k
            n += 1
    # per owner, its pixels in raster order (a scan of its gate's box), kept when supported
    ox = np.empty(n, np.int64)
    oy = np.empty(n, np.int64)
    oo = np.empty(n, np.int64)
    m = 0
    for k in range(n_c):
        g = gates[k]
        if not (g > 0):
            continue
        x0 = max(int(math.floor(centres[k, 0] - g)), 0)
        x1 = min(int(math.ceil(centres[k, 0] + g)), width - 1)
        y0 = max(int(math.floor(centres[k, 1] - g)), 0)
        y1 = min(int(math.ceil(centres[k, 1] + g)), height - 1)
        lab = k + 1
        for yy in range(y0, y1 + 1):
            for xx in range(x0, x1 + 1):
                if label[yy, xx] != lab:
                    continue
                ok = False
                for dy in range(-1, 2):
                    y2 = yy + dy
                    if y2 < 0 or y2 >= height:
                        continue
                    for dx in range(-1, 2):
                        x2 = xx + dx
                        if (dx != 0 or dy != 0) and 0 <= x2 < width and label[y2, x2] == lab:
                            ok = True
                if ok:
                    ox[m], oy[m], oo[m] = xx, yy, k
                    m += 1
    for i in range(n):
        label[py[i], px[i]] = 0
    return ox[:m], oy[:m], oo[:m], n_events


@numba.njit(cache=True)
def _lut_lookup(lut, px, py):
    """``lut[py, px]`` (N, 2) and how many of its rows are still NaN (not yet undistorted)."""
    out = np.empty((len(px), 2))
    n_nan = 0
    for i in range(len(px)):
        out[i, 0] = lut[py[i], px[i], 0]
        out[i, 1] = lut[py[i], px[i], 1]
        if np.isnan(out[i, 0]):
            n_nan += 1
    return out, n_nan


_UNDISTORT_LUTS: dict = {}


def _undistort_lut(camera: CameraConfig) -> np.ndarray:
    """Ideal pixel of every integer pixel (height, width, 2), filled on demand (NaN = not yet),
    shared by the Measurers of one camera: events sit on integer pixels, so each is undistorted
    once per process instead of once per chunk."""
    key = (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy, tuple(np.ravel(camera.dist_coeffs)))
    lut = _UNDISTORT_LUTS.get(key)
    if lut is None:
        if len(_UNDISTORT_LUTS) >= 4:
            _UNDISTORT_LUTS.pop(next(iter(_UNDISTORT_LUTS)))
        lut = _UNDISTORT_LUTS[key] = np.full((camera.height, camera.width, 2), np.nan)
    return lut


class Measurer:
    """Position and body z-axis measurement per chunk (see the module docstring).

    Parameters
    ----------
    camera, vehicle, T_fcu_camera
        From the flight log's ``meta.toml``.
    position_method
        ``"span"`` (paper) or ``"pnp"``.
    bz_method
        ``"main"`` (paper: the propeller with the most events) or ``"fused"``.
    sigma_px
        1σ of a hub centre's pixel noise [px], for the position covariance.
    bz_floor_deg
        1σ [deg] added isotropically to the body z-axis covariance (model error: a disk's
        events are not an exact filled ellipse).
    ellipse_sigma_scale
        Multiplies the boundary-residual noise when computing the ellipse parameter
        covariance: boundary quantisation errors are correlated along the contour, so the
        independent-noise covariance is optimistic (3: tuned on the simulator's validation
        scenario, for 3σ coverage of the b_z error; the test scenarios were not used).
    tilt_prior_deg
        1σ of the level-flight prior on the tilt, used only to choose between the two circle
        solutions.
    hypothesis_memory
        Per-chunk forgetting factor of the accumulated evidence for each circle solution.
    hub_source
        ``"ellipse"`` (centre of each propeller's fitted outline, falling back to the detection
        centre) or ``"detection"`` (the detector's centres, as the paper).
    detection_sigma_px
        1σ [px] of a detection centre used in place of a failed fit.
    min_axis_ratio, max_rim_gap_deg
        A propeller outline is rejected as degenerate when flatter than this (cos 65°) or
        when its rim points leave an angular gap wider than this.
    body_sector_deg
        Half-width of the sector, seen from each propeller's centre towards the vehicle's
        centre, where the arm, the centre plate and the top box lie just beyond the rim (hub
        0.25 m from the centre, rim 0.127 m, plate corner 0.144 m, within ±15° of the arm).
        When the target moves their edges make events, and the envelope's farthest points there
        pulled each fitted centre towards the vehicle's centre: the hub layout came out 2.1 /
        4.1 % small at 0.3–1 / 1–5 m/s on validation (640x360), PnP depths long by 6–18 cm.
        The outline is therefore fitted without the sector's pixels beyond 0.75 expected radii
        first; if at least ``ARM_MIN_PIXELS`` of them lie more than ``ARM_MARGIN_PX`` beyond
        it, only those inside it (plus ``RIM_MARGIN_PX``) join the final fit, else all of them
        do (:meth:`_fit_one`). Validation, layout scale error per speed band (0–0.3 / 0.3–1 /
        1–5 m/s): −0.01 / −2.13 / −4.11 % (std 0.31 / 2.58 / 3.13) without, +0.04 / +0.03 /
        −0.16 % (0.28 / 1.23 / 1.39) with 30° (3 pixels, before the speed gate below); failed
        outline fits per chunk 0.17 → 0.11. 0 turns it off.
    body_sector_min_speed_px_s
        The body sector is used only while the target's image motion (from its tracks over
        ``motion_window_s``) is at least this: edges that move less than a quarter pixel per
        10 ms chunk make next to no events. On validation without the sector the layout error
        is −0.01 / +0.01 / −0.48 / −2.34 / −3.79 / −5.97 % at 0–10 / 10–25 / 25–50 / 50–100 /
        100–200 / > 200 px/s, and with it +0.02 / +0.06 / +0.15 / +0.07 / −0.12 / −0.52 %. Forcing
        the two-stage fit on every outline there made a still target's layout 0.2 % large.
    border_margin_px
        A propeller whose mask comes this close to the image edge is "at the border".
    cut_outlines
        A propeller at the border gets its hub from its visible rim, with the shape of the
        nearest fitted propeller (:meth:`_fit_cut_outline`), not from its blob's centroid.
    circle_depth_floor
        With only one or two propellers the position comes from their outlines' circles; their
        depth gets this relative 1σ as model error (the envelope outline's size error).
    yaw_prior_deg
        1σ of the prior towards the observer's heading when a yaw track starts.
    yaw_memory, yaw_hysteresis_nats, yaw_gate_deg, yaw_rate_max_deg_s, yaw_reset_s
        Per-chunk forgetting factor of the yaw hypotheses' evidence; the bonus of the one chosen
        in the previous chunk (what keeps the 180° choice once made); the largest yaw change
        accepted from one measured yaw to the next (``yaw_gate_deg + yaw_rate_max_deg_s · Δt``; a
        bigger jump is a bad hub configuration, not a turn); after how long without a yaw the
        track restarts.
    yaw_max_rms_sigma
        A PnP pose gives a yaw only when its reprojection RMS is within this many hub σ and at
        least three hubs come from fitted outlines (not from detection blobs).
    spin_cap_nats, rpm_max_age_s
        Cap of one disk's spin-sense evidence per chunk (:func:`frontend.spin.sense_evidence`);
        the oldest RPM estimate used for it.
    pnp_lateral_var_scale, pnp_depth_var_scale, motion_sigma_s, motion_depth_sigma_s,
    tilt_sigma_lat, tilt_sigma_depth, motion_window_s
        The position covariance written (:func:`position_error_covariance`): the PnP pose
        covariance of independent hub noise, scaled per camera axis (lateral, depth), plus the
        error of a moving, tilted target: σ = ``motion_sigma_s`` · v per lateral camera axis
        (v the target's image motion over the last ``motion_window_s`` of its tracks, in m/s at
        its depth), ``motion_depth_sigma_s`` · |v| in depth, and ``tilt_sigma_lat`` ·
        Z sin θ, ``tilt_sigma_depth`` · Z sin θ (θ between the measured b_z and the ray, sin²θ
        corrected for that b_z's own noise by :func:`tilt_sin2`). Fitted to the per-chunk errors
        of the simulator's validation scenario only (``bench/tune_estimators.py fit``; 20 s,
        640x360, seed 0, logs simulated at bb948c7), refitted after the outline fits left out
        the body sector (``body_sector_deg``, session 5): lateral scale 0.607, 0 ms, 18.9 mm/m;
        depth 0.286, 0 ms, 41.3 mm/m. The 75 ms depth motion term of the fit before was the
        inward pull of the outlines by the moving arms (depth too long by 6–18 cm at 0.3–5 m/s),
        which the outlines no longer have. Before that, after the CC detector's pixel scale (1 px
        frame cells at 640x360, commit e668bfc): lateral scale 0.467, 0 ms (the
        motion term is not needed once the tilt term is 21.1 mm/m), 21.1 mm/m; depth 0.293,
        75 ms, 118 mm/m. The likelihood-weighted fit (``fit --weighted 4``: each chunk's squared
        error divided by its fitted variance) gave 0.363, 8.6 ms, 12.8 mm/m; 0.058, 52 ms,
        115 mm/m: better RMSE through the estimators on validation (fixed-lag / batch pz 6.80 /
        5.86 → 5.58 / 5.09 cm) but a lower NEES in band (86 / 84 → 83 / 84 %), the issue's unmet
        target; not used. With 2 px cells: 0.26, 15.2 ms, 14.0 mm/m; 0.133, 93 ms, 94 mm/m (not
        refitted at 1280x720, where the cells are still 2 px). Before the b_z-noise correction (raw sin²θ of the measured
        axis, whose noise E ≈ tr C_bz ≈ 0.18 exceeded validation's true mean sin²θ of 0.05) the
        same fit gave 0.24, 9.6 ms, 11.3 mm/m; 0.10, 67 ms, 76 mm/m, and its noise-driven tilt
        term made σ 1.5–3× the calm test flights' error (PnP e/σ 0.33–0.70); corrected, e/σ
        is 1.1–1.4 lateral, 0.6–1.1 in depth on every flight (``calibrate``).
    pnp_span_depth_ratio
        (lo, hi): a PnP position is used only when its depth is lo to hi times the span depth of
        the same hubs (else the row's position is invalid). The span of a layout
        tilted by θ to the line of sight shrinks by about cos θ, so the ratio is cos θ to 1
        (0.7: up to 45°) plus the hubs' noise (1.4); a wrong hub (an arm a re-detection window
        slid onto, a degenerate quadrilateral) puts it far outside. Validation (20 s, 640x360):
        1 of 1922 rows outside (PnP error 0.44 m, the rest's median 5 cm). Reason 8.
    pnp_bias_window_s, pnp_bias_noise_window_s, pnp_bias_max_sigma_rel
        The PnP range is divided by 1 + :func:`frontend.geometry.pnp_range_bias`: IPPE's
        range is short near face-on, by 0.6 ρ (ρ = σ/r, the hubs' independent pixel noise over
        their image radius), fading with the tilt θ to the line of sight (Monte Carlo in
        ``bench/pnp_depth_bias.py``). σ is estimated from the data: over the last
        ``pnp_bias_noise_window_s`` the median squared reprojection error of the chosen PnP
        solution is σ² ln 2 / 2 (four hubs, six pose parameters: σ² χ²(2) / 4). θ is from the
        mean over the last ``pnp_bias_window_s`` of sin²θ of the written b_z, corrected for its
        own noise (:func:`tilt_sin2`; median error 2–4° against the truth on the simulator's
        flights, where one chunk's b_z is ~8° off). Only when every hub is a small-noise one
        (σ_hub/r < ``pnp_bias_max_sigma_rel``: a blob-centre hub, σ ~ the disk radius, is
        not). 0 turns it off. Not tuned: on the simulator's flights (640x360) σ comes out
        0.13–0.3 px, half the Measurer's hub σ, which also covers correlated errors that the
        PnP absorbs into the pose; the median relative depth error goes from −0.22 / −0.36 %
        (validation seeds 0 / 100) to +0.02 / −0.05 %, with the true tilt −0.05 / −0.08 %.
    span_blend_depths_m, span_blend_weight, span_blend_max_tilt_deg, span_blend_tilt_noise
        Far away the PnP range is worse than the paper's span range from the same hubs: on the
        eleven tuning flights (640x360) the relative range error, median / RMS, is −0.91 / 2.71 %
        (PnP) against −0.50 / 2.05 % (span) at 6–7 m and −1.37 / 3.34 % against −0.40 / 2.55 % at
        7–8 m, while at 3–6 m the PnP is the better (−0.03 / 1.06 % against −0.13 / 1.54 % at
        3–5 m). So the written PnP position is moved along its ray towards the span's range by
        w = ``span_blend_weight`` · the PnP depth's place between the two ``span_blend_depths_m``
        (0 below the first, the full weight beyond the second; :func:`span_blended_position`),
        times 1 − sin²θ / sin²(``span_blend_max_tilt_deg``): a layout tilted by θ to the line
        of sight images its diagonals about (1 + cos θ) / 2 as long, so the span range is long
        by about (1 − cos θ) / 2 (0.8 % at 10°, 7 % at 30°), and correcting it needs a tilt that far
        away is not known well enough (the mean noise-corrected sin²θ of the written b_z is
        0.009–0.038 at 7–9.5 m where the truth's is 0.002–0.008; with that correction the blend
        lost its gain on the tuning flights); θ is the PnP pose's own tilt;
        0.8 being about the best linear blend of the two errors at 6–8 m (0.76–0.86 for their
        RMS and correlation 0.5–0.65). The written covariance stays the PnP's (at those depths
        larger than the blend's error). ``px_pnp`` .. keep the PnP's own. 0 turns it off.
        Since session 16 sin²θ is that tilt's less the hubs' noise share,
        ``span_blend_tilt_noise`` α times ρ̂ (:func:`pnp_tilt_sin2_denoised`; α 1.2, the mean
        excess measured on the tuning flights; 0 = session 13's rule): far away a chunk whose
        hubs are noisy gets a spurious PnP tilt of ~20° (ρ̂ ≥ 0.08 on a third of validation_far
        seed 0's rows), so the old rule blended it half as much as a level target while its PnP
        range was 3.5–4.6 % short against the span's −0.7 %. Pooled over the tuning flights the
        written range error at 6.5–7.5 m goes from median / RMS −1.33 / 5.30 % to −1.05 / 4.33 %
        (7.5 m and beyond −0.32 / 4.14 → −0.19 / 3.98 %), nothing moves below 5.5 m, and through
        the estimators (docs/estimators-tuning-log.md, session 16) the NEES in band rises.
    range_disagreement_var_scale
        κ of :func:`range_disagreement_covariance`: on a PnP row with a span range from the same
        hubs, κ d² along the ray is added to the written covariance, d = the PnP range less the
        span's (after the range correction, before the blend). The error the hub-noise
        covariance misses grows with d: on the eleven tuning flights (640x360, PnP rows,
        written covariance without the term) the RMS range error over its σ is 0.83 where |d|/σ
        is in its lowest fifth and 1.75 in its highest, with 0.8 against 9.7 % of the rows
        beyond 3σ. Pooled Gaussian log-likelihood per row of the position errors (``bench/
        tune_estimators.py disagreement``): 9.47 at κ = 0, 9.84 at 0.25, 9.87 at 0.5 and at
        1; rows beyond the χ²(3) 99 % point 17.3 → 13.7 % (0.25), 12.0 % (1). Through the
        estimators on the same flights (mean NEES in band kf / fixed-lag / batch,
        docs/estimators-tuning-log.md): 82.5 / 84.9 / 82.9 % at 0, 82.1 / 86.0 / 85.4 at 0.1, 82.1 / 86.4 / 86.1
        at 0.25, 82.1 / 86.1 at 0.5, 82.3 / 86.1 at 1. **Off (0) by default**: at 0.25, the five
        test flights' NEES stays where it is (86.9 / 87.1 / 88.4 → 87.5 / 87.0 / 88.2 %) and
        aggressive_lateral's fixed-lag pz goes from 0.99 to 1.09 of the KF's, which the issue
        wants below it (batch pz −6 %, lateral_sweep's batch py −8 %; docs/estimators-tuning-log.md,
        "The range disagreement"). The tilt-corrected witness (the span
        range times (1 + cos θ) / 2, θ from the measured b_z) and the selected position's
        disagreement with the span (which far away is mostly the blend's) predicted the error
        less well (log-likelihood at its best 0.05 and 0.02 below this witness's). 0 turns it off.
    motion_geom_lat_s2, motion_geom_depth_s2
        [s²/m²] the geometric variance's growth with the image speed, |v|² C_geom,ii
        (:func:`position_error_added_variance`). 0: fitted on validation together with the
        rest, it is nearly collinear with the ``pnp_*_var_scale`` term and took the lateral
        scale to 0 (0.43 s²/m²), leaving a still, level target with σ ≈ 0 (e/σ ≈ 70 in the
        slowest quarter of validation's chunks).
    covariance_line_of_sight
        the position covariance's scales and added variances on the axes of the line-of-sight
        frame instead of the camera's (:func:`position_error_covariance`). **Off by default**
        (docs/estimators-tuning-log.md, session 28): on seventeen tuning flights, with the
        coefficients above (fitted on the camera axes), the smoothers' px RMSE falls 8 %, py
        13–15 %, vx and vy 5–8 %, pz rises 2–3 %, and the NEES in band goes 83.1 / 88.0 / 88.2 →
        82.6 / 87.7 / 88.4 % (kf / fixed-lag / batch).
    """

    def __init__(
        self,
        camera: CameraConfig,
        vehicle: VehicleConfig,
        T_fcu_camera: RigidTransform,
        position_method: str = "span",
        sigma_px: float = 0.5,
        bz_method: str = "main",
        bz_floor_deg: float = 1.0,
        ellipse_sigma_scale: float = 3.0,
        tilt_prior_deg: float = 30.0,
        hypothesis_memory: float = 0.5,
        border_margin_px: int = 1,
        cut_outlines: bool = True,
        min_events: int = 20,
        hub_source: str = "ellipse",
        min_axis_ratio: float = 0.42,
        max_rim_gap_deg: float = 110.0,
        body_sector_deg: float = 30.0,
        body_sector_min_speed_px_s: float = 25.0,
        detection_sigma_px: float = 8.0,
        circle_depth_floor: float = 0.03,
        yaw_prior_deg: float = 45.0,
        yaw_memory: float = 0.8,
        yaw_hysteresis_nats: float = 0.5,
        yaw_gate_deg: float = 30.0,
        yaw_rate_max_deg_s: float = 180.0,
        yaw_reset_s: float = 1.0,
        yaw_max_rms_sigma: float = 3.0,
        spin_cap_nats: float = 4.0,
        rpm_max_age_s: float = 0.25,
        pnp_lateral_var_scale: float = 0.607,
        pnp_depth_var_scale: float = 0.286,
        motion_sigma_s: float = 0.0,
        motion_depth_sigma_s: float = 0.0,
        tilt_sigma_lat: float = 0.0189,
        tilt_sigma_depth: float = 0.0413,
        motion_geom_lat_s2: float = 0.0,
        motion_geom_depth_s2: float = 0.0,
        motion_window_s: float = 0.1,
        pnp_span_depth_ratio: tuple[float, float] = (0.7, 1.4),
        pnp_bias_window_s: float = 0.2,
        pnp_bias_noise_window_s: float = 0.5,
        pnp_bias_max_sigma_rel: float = 0.04,
        span_blend_depths_m: tuple[float, float] = (5.5, 6.5),
        span_blend_weight: float = 0.8,
        span_blend_max_tilt_deg: float = 30.0,
        span_blend_tilt_noise: float = 1.2,
        range_disagreement_var_scale: float = 0.0,
        covariance_line_of_sight: bool = False,
    ):
        if position_method not in POSITION_METHODS:
            raise ValueError(f"position_method must be one of {POSITION_METHODS}, got {position_method!r}")
        if bz_method not in BZ_METHODS:
            raise ValueError(f"bz_method must be one of {BZ_METHODS}, got {bz_method!r}")
        self.camera = camera
        self.vehicle = vehicle
        self.T_fcu_camera = T_fcu_camera
        self.position_method = position_method
        self.bz_method = bz_method
        self.sigma_px = float(sigma_px)
        self.bz_floor_rad = math.radians(bz_floor_deg)
        self.ellipse_sigma_scale = float(ellipse_sigma_scale)
        self.tilt_prior_rad = math.radians(tilt_prior_deg)
        self.hypothesis_memory = float(hypothesis_memory)
        self.hypothesis_gate_rad = math.radians(20.0)
        self._hyp: list[tuple[np.ndarray, float]] = []
        self.border_margin_px = int(border_margin_px)
        self.cut_outlines = bool(cut_outlines)
        self.min_events = int(min_events)
        if hub_source not in ("ellipse", "detection"):
            raise ValueError(f"hub_source must be 'ellipse' or 'detection', got {hub_source!r}")
        self.hub_source = hub_source
        self.min_axis_ratio = float(min_axis_ratio)
        self.max_rim_gap_deg = float(max_rim_gap_deg)
        self.body_sector_deg = float(body_sector_deg)
        self.body_sector_min_speed_px_s = float(body_sector_min_speed_px_s)
        self.detection_sigma_px = float(detection_sigma_px)
        self.circle_depth_floor = float(circle_depth_floor)
        self.yaw_prior_rad = math.radians(yaw_prior_deg)
        self.yaw_memory = float(yaw_memory)
        self.yaw_hysteresis_nats = float(yaw_hysteresis_nats)
        self.yaw_gate_rad = math.radians(yaw_gate_deg)
        self.yaw_reset_s = float(yaw_reset_s)
        self.yaw_rate_max_rad_s = math.radians(yaw_rate_max_deg_s)
        self.yaw_max_rms_sigma = float(yaw_max_rms_sigma)
        self.pnp_span_depth_ratio = (float(pnp_span_depth_ratio[0]), float(pnp_span_depth_ratio[1]))
        if not (0.0 <= span_blend_weight <= 1.0 and span_blend_depths_m[0] < span_blend_depths_m[1]):
            raise ValueError("span_blend_weight must lie in [0, 1] and span_blend_depths_m increase")
        self.span_blend_depths_m = (float(span_blend_depths_m[0]), float(span_blend_depths_m[1]))
        self.span_blend_weight = float(span_blend_weight)
        self.span_blend_max_tilt_deg = float(span_blend_max_tilt_deg)
        if not (span_blend_tilt_noise >= 0):
            raise ValueError(f"span_blend_tilt_noise must be >= 0, got {span_blend_tilt_noise!r}")
        self.span_blend_tilt_noise = float(span_blend_tilt_noise)
        if not (range_disagreement_var_scale >= 0):
            raise ValueError(f"range_disagreement_var_scale must be >= 0, got {range_disagreement_var_scale!r}")
        self.range_disagreement_var_scale = float(range_disagreement_var_scale)
        self.pnp_bias_window_s = float(pnp_bias_window_s)
        self.pnp_bias_max_sigma_rel = float(pnp_bias_max_sigma_rel)
        self.pnp_bias_noise_window_s = float(pnp_bias_noise_window_s)
        self._pnp_rms2: list[tuple[float, float]] = []  # (t_s, PnP RMS reprojection error² [px²])
        self._tilt_sin2: list[tuple[float, float]] = []  # (t_s, noise-corrected sin² of b_z to the ray)
        self.spin_cap_nats = float(spin_cap_nats)
        self.rpm_max_age_s = float(rpm_max_age_s)
        self.pnp_var_scale = np.array([pnp_lateral_var_scale, pnp_lateral_var_scale, pnp_depth_var_scale], float)
        self.motion_sigma_s = float(motion_sigma_s)
        self.motion_depth_sigma_s = float(motion_depth_sigma_s)
        self.tilt_sigma_lat = float(tilt_sigma_lat)
        self.tilt_sigma_depth = float(tilt_sigma_depth)
        self.motion_geom_s2 = (float(motion_geom_lat_s2), float(motion_geom_depth_s2))
        self.covariance_line_of_sight = bool(covariance_line_of_sight)
        self.motion_window_s = float(motion_window_s)
        self._tracks: dict[int, list[tuple[float, float, float]]] = {}  # prop_id -> [(t_s, u, v)] in the window
        self._yaw_hyps: list[tuple[float, float]] = []  # (yaw [rad] in world or camera, log-weight)
        self._yaw_chosen: float | None = None
        self._yaw_t = -math.inf
        self._rpm_latest: dict[int, tuple[float, float]] = {}  # prop_id -> (t_s, rpm)
        self._motor_spin = np.array([m.spin_sign for m in vehicle.motors], float)
        self._sigma_hub = np.full(4, self.sigma_px)  # per hub [px], set per chunk
        self._label: np.ndarray | None = None  # scratch image of the pixel-to-propeller assignment
        self._lut = _undistort_lut(camera)
        motors = vehicle.motors
        self._motor_body = np.array([m.position_m for m in motors], float)
        self._motor_angle_order = np.argsort(np.arctan2(self._motor_body[:, 1] - self._motor_body[:, 1].mean(),
                                                        self._motor_body[:, 0] - self._motor_body[:, 0].mean()))
        self._layout_centre, self._layout_rot90 = self._square_layout()
        self._pnp_facing_direction = 1  # the correspondence direction whose PnP faced the camera last
        # per (direction, shift): motor indices of the hubs ordered by image angle, their positions
        self._correspondences = {}
        if len(self._motor_angle_order) == 4:
            for direction in (1, -1):
                for shift in range(4):
                    idx = self._motor_angle_order[(direction * np.arange(4) + shift) % 4]
                    body = self._motor_body[idx]
                    idx.flags.writeable = body.flags.writeable = False  # shared by every chunk's candidates
                    self._correspondences[(direction, shift)] = (idx, body)
        self._layout_shift = ([(Rz.T, self._layout_centre - Rz.T @ self._layout_centre) for Rz in self._layout_rot90]
                              if self._layout_rot90 is not None else None)
        self.prev_bz_world: np.ndarray | None = None
        self.prev_bz_camera: np.ndarray | None = None
        self.prev_cov_bz_camera: np.ndarray | None = None  # with the floor and ambiguity terms, as written
        self._depth_ref: tuple[float, float] | None = None  # (camera depth [m], t_s) last measured
        self._t_s = math.nan
        self.last = MeasurementDetail()

    # ------------------------------------------------------------------ public

    def reset(self) -> None:
        """Forget the carried state (previous b_z, hypotheses, yaw): a new, unrelated sequence."""
        self.prev_bz_world = None
        self.prev_bz_camera = None
        self.prev_cov_bz_camera = None
        self._hyp = []
        self._depth_ref = None
        self._yaw_hyps, self._yaw_chosen, self._yaw_t = [], None, -math.inf
        self._rpm_latest = {}
        self._tracks = {}
        self._pnp_rms2, self._tilt_sin2 = [], []
        self._image_velocity_px_s = np.zeros(2)

    def measure(
        self, t_s: float, events: np.ndarray, detections: np.ndarray, T_world_fcu: RigidTransform | None,
        rpm: np.ndarray | None = None,
    ) -> np.ndarray:
        """One ``MEASUREMENT_DTYPE`` row (shape (1,)) for the chunk centred at ``t_s``.

        ``rpm``: the frontend's RPM_DTYPE rows emitted so far at this chunk (only their newest
        valid value per propeller is kept); used for the spin senses that resolve the yaw."""
        rec = _nan_row(t_s)
        self.last = MeasurementDetail()
        self._t_s = float(t_s)
        if rpm is not None and len(rpm):
            for r in np.atleast_1d(rpm):
                if r["valid"] and np.isfinite(r["rpm"]):
                    self._rpm_latest[int(r["prop_id"])] = (float(r["t_s"]), float(r["rpm"]))
        try:
            self._remember_tracks(detections)
            # the image motion of this chunk: the outline fits' body sector and the covariance
            self._image_velocity_px_s = image_velocity_px_s(self._tracks, self._t_s, self.motion_window_s)
            self._measure(rec, events, detections, T_world_fcu)
        except Exception as exc:  # the pipeline must go on; the row says why it is invalid
            rec = _nan_row(t_s)
            rec["reason"] = REASON_NONFINITE
            self.last.error = f"{type(exc).__name__}: {exc}"
        return rec

    # ------------------------------------------------------------------ steps

    def _measure(self, rec, events, detections, T_world_fcu) -> None:
        dets = np.atleast_1d(detections)
        if dets.dtype.names is None or len(dets) == 0:
            rec["reason"] = REASON_NO_DETECTION
            return
        dets = dets[dets["valid"].astype(bool)]
        finite = np.isfinite(dets["u_px"]) & np.isfinite(dets["v_px"])
        dets = dets[finite]
        if len(dets) == 0:
            rec["reason"] = REASON_NO_DETECTION
            return
        T_world_camera = None if T_world_fcu is None else geo.world_from_camera(T_world_fcu, self.T_fcu_camera)

        fits = self._fit_propellers(events, dets)
        self.last.fits = fits
        hubs_px, self._sigma_hub = self._hub_centres(dets, fits)
        pnp_cands = self._pnp_candidates(hubs_px) if len(hubs_px) == 4 else []
        bz_reason = self._body_z(fits, T_world_camera, [c[0] for c in pnp_cands])
        if self.hub_source == "ellipse" and self.last.bz_camera is not None:
            # Second pass: an ellipse's centre is not the image of the circle's centre under
            # perspective; with the branch chosen, use the projected 3-D centre instead.
            hubs_px, self._sigma_hub = self._hub_centres(dets, fits, self.last.bz_camera)
            pnp_cands = self._pnp_candidates(hubs_px) if len(hubs_px) == 4 else []
        chosen_pnp = None
        if pnp_cands:
            evidence = self._spin_evidence(events, dets, fits, hubs_px)
            chosen_pnp = self._select_pnp(pnp_cands, evidence, T_world_camera, T_world_fcu, fits)
        pos_reason = self._position(hubs_px, chosen_pnp)
        if pos_reason == REASON_OK and self.last.position_camera is not None:
            self._depth_ref = (float(self.last.position_camera[2]), self._t_s)

        if self.last.bz_camera is not None:
            # Added after any fusion: the model error (a disk's events are not an exact filled
            # ellipse) is common to all propellers, and the other cues share the chosen branch
            # of the reversal ambiguity.
            bz = self.last.bz_camera
            P = np.eye(3) - np.outer(bz, bz)
            self.last.cov_bz_camera = self.last.cov_bz_camera + self.bz_floor_rad**2 * P
            d_alt = geo.angle_between(self.last.bz_alternative, bz)
            if self.last.bz_p_ambiguous > 1e-3 or d_alt < self.hypothesis_gate_rad:
                # near-coincident solutions swap easily between chunks: keep the other in reach
                d = self.last.bz_alternative - bz
                self.last.cov_bz_camera = self.last.cov_bz_camera + 0.25 * np.outer(d, d)
            self.prev_cov_bz_camera = self.last.cov_bz_camera
        r_hubs_px = hub_image_radius_px(hubs_px) if len(hubs_px) == 4 else math.nan
        if len(hubs_px) == 4:
            self._correct_pnp_range(r_hubs_px)
        if self.last.position_method_used == "pnp" and self.last.position_span_camera is not None:
            self._blend_span_range(r_hubs_px)
        if T_world_camera is None:
            rec["reason"] = REASON_NO_POSE
            return
        R_wc = T_world_camera.R
        if self.last.bz_camera is not None:
            bz_w = R_wc @ self.last.bz_camera
            cov_w = geo.rotate_covariance(R_wc, self.last.cov_bz_camera)
            if np.all(np.isfinite(bz_w)) and np.all(np.isfinite(cov_w)):
                rec["bz_x"], rec["bz_y"], rec["bz_z"] = bz_w
                set_cov_upper(rec, "cov_bz_", cov_w)
                roll, pitch = roll_pitch_from_bz(bz_w)
                rec["roll_deg"], rec["pitch_deg"] = math.degrees(roll), math.degrees(pitch)
                rec["bz_valid"] = True
                self.prev_bz_world = bz_w
            else:
                bz_reason = bz_reason or REASON_NONFINITE
        if np.isfinite(self.last.yaw_world_rad):
            rec["yaw_deg"] = math.degrees(self.last.yaw_world_rad)
            rec["yaw_sigma_deg"] = math.degrees(self.last.yaw_sigma_rad)
            rec["yaw_valid"] = bool(np.isfinite(self.last.yaw_sigma_rad))
        for name, P_c in (("span", self.last.position_span_camera), ("pnp", self.last.position_pnp_camera)):
            if P_c is not None and np.all(np.isfinite(P_c)):
                rec[f"px_{name}"], rec[f"py_{name}"], rec[f"pz_{name}"] = T_world_camera.apply(P_c)
        if self.last.position_camera is not None:
            P_c = self.last.position_camera
            p_w = T_world_camera.apply(P_c)
            if self.last.bz_camera is not None:
                bz_c, cov_bz_c = self.last.bz_camera, self.last.cov_bz_camera
            else:
                bz_c, cov_bz_c = self.prev_bz_camera, self.prev_cov_bz_camera
            self.last.cov_position_camera = position_error_covariance(
                self.last.cov_position_camera, P_c, bz_c, self._image_velocity_px_s,
                self.camera.fx, self.camera.fy,
                self.pnp_var_scale if self.last.position_method_used == "pnp" else np.ones(3),
                self.motion_sigma_s, self.motion_depth_sigma_s, self.tilt_sigma_lat, self.tilt_sigma_depth,
                cov_bz_c=cov_bz_c, motion_geom_lat_s2=self.motion_geom_s2[0], motion_geom_depth_s2=self.motion_geom_s2[1],
                line_of_sight=self.covariance_line_of_sight)
            if (self.range_disagreement_var_scale > 0 and self.last.position_method_used == "pnp"
                    and self.last.position_span_camera is not None and self.last.position_pnp_camera is not None):
                self.last.cov_position_camera = self.last.cov_position_camera + range_disagreement_covariance(
                    P_c, self.last.position_pnp_camera, self.last.position_span_camera,
                    self.range_disagreement_var_scale)
            cov_w = geo.rotate_covariance(R_wc, self.last.cov_position_camera)
            ray_w = R_wc @ (P_c / np.linalg.norm(P_c))
            if np.all(np.isfinite(p_w)) and np.all(np.isfinite(cov_w)):
                rec["px"], rec["py"], rec["pz"] = p_w
                set_cov_upper(rec, "cov_p_", cov_w)
                rec["depth_m"] = P_c[2]
                rec["ray_x"], rec["ray_y"], rec["ray_z"] = ray_w
                rec["pos_valid"] = True
            else:
                pos_reason = pos_reason or REASON_NONFINITE
        rec["reason"] = pos_reason or bz_reason

    def _remember_tracks(self, detections) -> None:
        """Keep each propeller's tracked centre over the last ``motion_window_s`` (image motion)."""
        dets = np.atleast_1d(detections)
        if dets.dtype.names is None:
            return
        for r in dets:
            if r["valid"] and np.isfinite(r["u_px"]) and np.isfinite(r["v_px"]):
                self._tracks.setdefault(int(r["prop_id"]), []).append((self._t_s, float(r["u_px"]), float(r["v_px"])))
        oldest = self._t_s - self.motion_window_s - 1e-9
        for pid in list(self._tracks):
            kept = [h for h in self._tracks[pid] if h[0] > oldest]
            if kept:
                self._tracks[pid] = kept
            else:
                del self._tracks[pid]

    @property
    def _sigma_hub(self) -> np.ndarray:
        return self._sigma_hub_px

    @_sigma_hub.setter
    def _sigma_hub(self, sigma: np.ndarray) -> None:
        # the RMS is read many times per chunk: computed once per assignment
        self._sigma_hub_px = sigma
        self._sigma_rms = float(np.sqrt(np.mean(np.asarray(sigma) ** 2)))

    def _hub_centres(self, dets: np.ndarray, fits: list[PropellerFit], bz_camera: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Hub pixels for span and PnP, and their 1σ [px].

        ``hub_source="ellipse"``: the centre of the propeller's fitted outline where the fit
        succeeded (with ``bz_camera``: the projection of the 3-D centre of its circle solution
        nearest that axis) (the detector's blob centroid is pulled towards wherever the blades happen
        to make events), the detection centre elsewhere; σ combines ``sigma_px`` with the fitted
        centres' own uncertainty. ``"detection"``: the detection centres, σ = ``sigma_px``."""
        hubs = np.column_stack([dets["u_px"], dets["v_px"]]).astype(float)
        if self.hub_source != "ellipse":
            return hubs, np.full(len(hubs), self.sigma_px)
        var = []
        for k, f in enumerate(fits):
            if f.reason == REASON_OK and f.ellipse is not None:
                e, circles, v = f.ellipse, f.circles, 0.5 * (f.cov5[0, 0] + f.cov5[1, 1])
            elif f.cut_outline is not None:
                e, v = f.cut_outline, f.cut_centre_var_px2
                circles = geo.circles_from_ellipse(self.camera, e, self.vehicle.propeller_radius_m) if bz_camera is not None else None
            else:
                var.append(np.nanmax([self.detection_sigma_px, f.centroid_sigma_px]) ** 2)
                continue
            if bz_camera is not None and circles:
                k_sol = int(np.argmax([abs(float(c.normal @ bz_camera)) for c in circles]))
                proj = geo.project_points(self.camera, np.array([c.centre for c in circles]))
                hubs[k] = proj[k_sol]
                v += 0.25 * float(np.sum((proj[0] - proj[1]) ** 2))  # the branch could be the other
            else:
                hubs[k] = geo.distort_ideal(self.camera, np.array([[e.u, e.v]]))[0]
            var.append(v)
        return hubs, np.sqrt(self.sigma_px**2 + np.asarray(var))

    def _fit_propellers(self, events: np.ndarray, dets: np.ndarray) -> list[PropellerFit]:
        """Ellipse of every detected propeller from the chunk's events.

        Each event goes to the nearest detection centre (so a neighbour's blades never enter
        a fit) when within 1.6 expected radii of it; the expected radius is ``r/D`` times the
        hubs' image span (or half the bounding box with fewer than three hubs)."""
        cam = self.camera
        centres = np.column_stack([dets["u_px"], dets["v_px"]]).astype(float)
        centres_ideal = geo.undistort_pixels(cam, centres)
        if len(dets) >= 3:
            sr = geo.hub_span(centres_ideal)
            r0 = np.full(len(dets), self.vehicle.propeller_radius_m / self.vehicle.hub_diagonal_m * sr.span_px)
        else:
            r0 = 0.5 * np.maximum(dets["bbox_x1"].astype(float) - dets["bbox_x0"], dets["bbox_y1"].astype(float) - dets["bbox_y0"])
        fits = [PropellerFit(prop_id=int(d["prop_id"]), n_events=0) for d in dets]
        if events is None or len(events) == 0:
            for f in fits:
                f.reason = REASON_DEGENERATE
            return fits
        if self._label is None:
            self._label = np.zeros((cam.height, cam.width), np.int16)
        # From a bounding box the radius is that of the blob itself, not of a span's guess: a
        # tighter gate, as an undetected neighbour's rim lies only ~1.5 r away at 25° tilt.
        gate = (1.6 if len(dets) >= 3 else 1.3) * r0 + 2
        px, py, own, n_events = _propeller_pixels(events["x"], events["y"], centres, gate, self._label)
        ideal, n_todo = _lut_lookup(self._lut, px, py)
        if n_todo:
            todo = np.isnan(ideal[:, 0])
            ideal[todo] = geo.undistort_pixels(cam, np.column_stack([px[todo], py[todo]]).astype(float))
            self._lut[py[todo], px[todo]] = ideal[todo]
        bounds = np.searchsorted(own, np.arange(len(fits) + 1))
        moving = float(np.linalg.norm(self._image_velocity_px_s)) >= self.body_sector_min_speed_px_s
        towards = vehicle_centre_directions(centres_ideal) if self.body_sector_deg > 0 and moving else None
        for k, fit in enumerate(fits):
            sl = slice(bounds[k], bounds[k + 1])
            fit.n_events = int(n_events[k])
            pix, sector_pix = ideal[sl], None
            if towards is not None and np.isfinite(towards[k]).all():
                in_sector = in_body_sector(pix, centres_ideal[k], towards[k], 0.75 * float(r0[k]),
                                           math.radians(self.body_sector_deg))
                pix, sector_pix = pix[~in_sector], pix[in_sector]
            self._fit_one(fit, pix, centres_ideal[k], float(r0[k]), sector_pix)
        if self.cut_outlines:
            m = self.border_margin_px
            on_edge = (px <= m) | (py <= m) | (px >= cam.width - 1 - m) | (py >= cam.height - 1 - m)
            for k, fit in enumerate(fits):
                sl = slice(bounds[k], bounds[k + 1])
                if fit.reason != REASON_OK and np.any(on_edge[sl]):
                    self._fit_cut_outline(fit, fits, ideal[sl], on_edge[sl], centres_ideal[k])
                    if fit.cut_outline is None:
                        fit.centroid_sigma_px = float(r0[k])
        return fits

    def _fit_cut_outline(self, fit: PropellerFit, fits: list[PropellerFit], pix_ideal: np.ndarray,
                         on_edge: np.ndarray, centre0_ideal: np.ndarray) -> None:
        """The hub of a disk the image edge cuts (``fit.cut_outline``): the shape of the nearest
        propeller fitted in this chunk, placed by this disk's visible rim
        (:func:`~frontend.geometry.fit_ellipse_centre`), with the pixels on the edge left out.

        Why: the blob centroid that stood in for it is pulled away from the edge by the missing
        part of the disk, by up to half a radius, and not at random. On validation (640x360)
        the two seconds with a propeller at the edge had PnP depths 15–20 cm long against a
        1σ of 4–6 cm, the whole flight's largest estimator errors.

        Its variance: the centre's from the rim's residuals (as for a full fit, σ =
        ``ellipse_sigma_scale`` · max(rms, 0.3 px)) plus the borrowed shape's error, taken as
        its own semi-axes' variance plus the spread of the semi-major axes of the chunk's fits
        (disks at different depths image at different sizes)."""
        done = [f for f in fits if f.reason == REASON_OK and f.ellipse is not None]
        if not done or len(pix_ideal) < 5:
            return
        ref = min(done, key=lambda f: math.hypot(f.ellipse.u - centre0_ideal[0], f.ellipse.v - centre0_ideal[1]))
        res = geo.fit_ellipse_centre(pix_ideal, ref.ellipse, centre0_ideal, on_edge)
        if res is None:
            return
        e, rim, JtJ = res
        if not geo.point_in_image(self.camera, geo.distort_ideal(self.camera, np.array([[e.u, e.v]])))[0]:
            return  # a hub beyond the edge: too little of its disk is seen (validation: median 12 px off)
        rms = float(np.sqrt(np.mean(geo.sampson_distances(e, rim) ** 2)))
        sigma = self.ellipse_sigma_scale * max(rms, 0.3)
        cov_c = sigma**2 * np.linalg.inv(JtJ)
        spread = float(np.var([f.ellipse.a for f in done])) if len(done) > 1 else 0.0
        fit.cut_outline = e
        fit.cut_centre_var_px2 = 0.5 * float(np.trace(cov_c)) + 0.5 * float(ref.cov5[2, 2] + ref.cov5[3, 3]) + spread

    def _fit_one(self, fit: PropellerFit, pix_ideal: np.ndarray, centre0_ideal: np.ndarray, r0: float,
                 sector_pix: np.ndarray | None = None) -> None:
        """The envelope ellipse of one propeller's (supported, distinct) pixels, undistorted.

        With ``sector_pix`` (its pixels in the body sector, left out of ``pix_ideal``), the
        envelope is fitted without them first; then the ones inside that ellipse grown by
        ``RIM_MARGIN_PX`` (the rim where the sector sees it) join the rest for the final fit,
        while those beyond it (the arm and body edges) stay out; when fewer than
        ``ARM_MIN_PIXELS`` of them lie beyond it (a still target's arms make no events) all of
        its pixels are fitted together: the fit without the sector comes out slightly large
        (validation's first 3 s with every outline on this path: the hub layout 0.2 % large at
        rest, against 0.0 % with every pixel)."""
        cam = self.camera
        if fit.n_events < max(self.min_events, 5) or not np.isfinite(r0) or r0 < 2:
            fit.reason = REASON_DEGENERATE
            return
        if len(pix_ideal) < 5:
            fit.reason = REASON_DEGENERATE
            return
        m = self.border_margin_px
        env = geo.fit_ellipse_envelope(pix_ideal, centre0_ideal, r0)
        if sector_pix is not None and len(sector_pix):
            ratio = geo.ellipse_radius_ratio(env[0], sector_pix) if env is not None else None
            if ratio is not None and np.count_nonzero(ratio > 1.0 + ARM_MARGIN_PX / env[0].a) >= ARM_MIN_PIXELS:
                # arm or body edges beyond the rim: only the sector's rim side joins the fit
                rim_side = sector_pix[ratio <= 1.0 + RIM_MARGIN_PX / env[0].a]
                e0 = env[0]
                env = geo.fit_ellipse_envelope(np.concatenate([pix_ideal, rim_side]), np.array([e0.u, e0.v]), e0.a) or env
            else:  # nothing beyond the rim there (a still target): every pixel, as without the sector
                env = geo.fit_ellipse_envelope(np.concatenate([pix_ideal, sector_pix]), centre0_ideal, r0)
        if env is None:
            fit.reason = REASON_DEGENERATE
            return
        e, rim = env
        # The disk reaches the image edge: its outline there is the border, not the rim.
        if not geo.outline_in_image(cam, e, margin_px=m + 0.5, n=72):
            fit.reason = REASON_BORDER
            return
        # A disk of the known radius: its major axis is r0 (up to the span's own error), its
        # minor axis no shorter than a 65° tilt makes it, and its rim seen all round.
        ang = np.sort(np.arctan2(rim[:, 1] - e.v, rim[:, 0] - e.u))
        max_gap = float(np.max(np.diff(np.append(ang, ang[0] + 2 * np.pi))))
        if (not (e.b >= 1.0 and e.b / e.a >= self.min_axis_ratio) or not (0.7 * r0 < e.a < 1.4 * r0)
                or max_gap > math.radians(self.max_rim_gap_deg)):
            fit.reason = REASON_DEGENERATE
            return
        fit.ellipse, fit.boundary = e, rim
        # RMS Sampson distance, parameter covariance (σ = scale · max(rms, 0.3 px)), and the
        # nominal ellipse with its unscented sigma points back-projected in one batch: row 0
        # gives the two circle solutions, the rest their covariances (_normal_covariance).
        rms, fit.cov5, normals, centres, ok = geo.ellipse_fit_statistics(
            cam, e, rim, self.ellipse_sigma_scale, 0.3, self.vehicle.propeller_radius_m)
        fit.rms_px = float(rms)
        if not ok[0]:
            fit.reason = REASON_DEGENERATE
            return
        fit.circles = [geo.CircleSolution(normal=normals[0, j], centre=centres[0, j]) for j in range(2)]
        fit._sigma_normals = (normals, ok)
        fit._sigma_centres = centres

    def _body_z(self, fits: list[PropellerFit], T_world_camera: RigidTransform | None,
                pnp_cands: list[geo.PnPSolution]) -> int:
        """Disambiguated body z-axis of the main propeller (camera frame) into ``self.last``.

        The two circle solutions are scored per chunk by (log-likelihoods, Gaussian in angle):
        agreement with the other propellers' nearest solutions, with the nearest planar-PnP
        solution's reprojection error, and a level-flight prior on the tilt from the world
        vertical (σ ``tilt_prior_deg``). Scores accumulate over chunks in a two-hypothesis
        tracker (each candidate inherits the weight of the previous hypothesis it is nearest
        to, forgotten by ``hypothesis_memory`` per chunk), which is how the previous estimate
        enters. When the runner-up keeps a probability above 10⁻³, half the distance between
        the two is added as 1σ along it to the covariance: the measurement stays honest when
        the reversal ambiguity (weak perspective) cannot be resolved.
        """
        usable = [f for f in fits if f.reason == REASON_OK]
        if not usable:
            main = max(fits, key=lambda f: f.n_events) if fits else None
            self._hyp = []
            return main.reason if main is not None else REASON_NO_DETECTION
        main = max(usable, key=lambda f: f.n_events)
        self.last.main_prop_id = main.prop_id
        others = [f for f in usable if f is not main]
        cands = [self._oriented_up(s.normal, T_world_camera) for s in main.circles]
        covs = [self._normal_covariance(main, n) for n in cands]
        logL = np.zeros(2)
        for j, n in enumerate(cands):
            var_main = 0.5 * np.trace(covs[j])
            for o in others:
                best = -np.inf
                for sol in o.circles:
                    m = self._oriented_up(sol.normal, None, like=n)
                    var = var_main + 0.5 * np.trace(self._normal_covariance(o, m))
                    best = max(best, -0.5 * geo.angle_between(n, m) ** 2 / var)
                logL[j] += best
            if pnp_cands:
                near = min(pnp_cands, key=lambda s: geo.angle_between(s.bz_camera, n))
                if geo.angle_between(near.bz_camera, n) < 3.0 * math.sqrt(var_main) + math.radians(5.0):
                    logL[j] += -0.5 * 4 * near.rms_px**2 / self._sigma_rms**2
                else:
                    logL[j] += -0.5 * 4 * (max(s.rms_px for s in pnp_cands) + 2 * self._sigma_rms) ** 2 / self._sigma_rms**2
            if T_world_camera is not None:
                tilt = geo.angle_between(T_world_camera.R @ n, np.array([0.0, 0.0, 1.0]))
                logL[j] += -0.5 * (tilt / self.tilt_prior_rad) ** 2
        # Two-hypothesis tracking in the world frame (camera frame without a pose).
        R = T_world_camera.R if T_world_camera is not None else np.eye(3)
        cands_ref = [R @ n for n in cands]
        logw = logL.copy()
        for j, c in enumerate(cands_ref):
            if self._hyp:
                prev_c, prev_w = min(self._hyp, key=lambda h: geo.angle_between(h[0], c))
                if geo.angle_between(prev_c, c) < self.hypothesis_gate_rad:
                    logw[j] += self.hypothesis_memory * prev_w
                else:
                    logw[j] += self.hypothesis_memory * min(h[1] for h in self._hyp)
        logw -= logw.max()
        logw = np.maximum(logw, -50.0)
        self._hyp = [(cands_ref[j], float(logw[j])) for j in range(2)]
        j = int(np.argmax(logw))
        bz, cov = cands[j], covs[j]
        p_other = 1.0 / (1.0 + math.exp(-float(logw[1 - j])))  # logw[j] == 0
        self.last.bz_p_ambiguous = p_other
        self.last.bz_alternative = cands[1 - j]
        if self.bz_method == "fused" and others:
            for o in others:
                n = max((s.normal for s in o.circles), key=lambda m: abs(float(m @ bz)))
                n = self._oriented_up(n, None, like=bz)
                bz, cov = geo.fuse_unit_vectors(bz, cov, n, self._normal_covariance(o, n))
            # The propellers' outline errors are not independent (the same background texture,
            # the same viewing geometry): the fused covariance is widened by sqrt(n).
            cov = cov * math.sqrt(1 + len(others))
        self.last.bz_camera, self.last.cov_bz_camera = bz, cov
        self.prev_bz_camera = bz
        return REASON_OK

    @staticmethod
    def _oriented_up(n: np.ndarray, T_world_camera, like: np.ndarray | None = None) -> np.ndarray:
        """The thrust axis points up in the world (a quadrotor is never upside down); without a
        world pose, towards the camera (the observer looks down on the target)."""
        if like is not None:
            return n if float(n @ like) >= 0 else -n
        if T_world_camera is not None:
            return n if float((T_world_camera.R @ n)[2]) >= 0 else -n
        return n

    def _normal_covariance(self, fit: PropellerFit, n: np.ndarray) -> np.ndarray:
        """Unscented covariance of the fit's circle solution nearest ``n`` (cached per solution)."""
        k = int(np.argmax([abs(float(s.normal @ n)) for s in fit.circles]))
        if k not in fit._normal_covs:
            m = fit.circles[k].normal
            fit._normal_covs[k] = (m, self._normal_covariance_uncached(fit, m))
        m, C = fit._normal_covs[k]
        return C  # tangent-plane covariance: the same for ±m

    def _normal_covariance_uncached(self, fit: PropellerFit, n: np.ndarray) -> np.ndarray:
        # geo.circle_normal_samples, from the sigma points back-projected once in _fit_one
        return geo.normal_covariance_from_batch(*fit._sigma_normals, n, 0.05 * self.bz_floor_rad)

    def _position(self, hubs_px: np.ndarray, chosen_pnp) -> int:
        """Position of the selected method into ``self.last`` (both methods' when available)."""
        if len(hubs_px) < 3:
            return self._position_from_circles()
        pnp_selected = self.position_method == "pnp" and chosen_pnp is not None
        span = self._span_position(hubs_px, with_covariance=not pnp_selected)
        if not isinstance(span, int):
            self.last.position_span_camera = span[0]
        if chosen_pnp is not None and chosen_pnp[0].t[2] > 0:
            self.last.position_pnp_camera = chosen_pnp[0].t
        if self.position_method == "pnp" and chosen_pnp is not None:
            sol, cov_pose = chosen_pnp
            if sol.t[2] <= 0:
                return REASON_BEHIND
            if not isinstance(span, int) and not (
                    self.pnp_span_depth_ratio[0] * span[0][2] <= sol.t[2] <= self.pnp_span_depth_ratio[1] * span[0][2]):
                # A rigid layout tilted by θ to the line of sight images its span shrunk by about
                # cos θ, so the PnP depth is cos θ to 1 times the span's: outside, a "hub" is no
                # hub (an arm, two blobs of one disk) and the pose is wrong by metres.
                return REASON_INCONSISTENT_LAYOUT
            cov_t, cov_bz, _ = geo.pnp_covariance_parts(sol, cov_pose)
            self.last.position_camera, self.last.cov_position_camera = sol.t, cov_t
            self.last.position_method_used = "pnp"
            if self.bz_method == "fused" and self.last.bz_camera is not None:
                bz_p = sol.bz_camera if float(sol.bz_camera @ self.last.bz_camera) >= 0 else -sol.bz_camera
                self.last.bz_camera, self.last.cov_bz_camera = geo.fuse_unit_vectors(
                    self.last.bz_camera, self.last.cov_bz_camera, bz_p, cov_bz + np.eye(3) * (0.05 * self.bz_floor_rad) ** 2)
            return REASON_OK
        if isinstance(span, int):
            return span
        self.last.position_camera, self.last.cov_position_camera = span
        self.last.position_method_used = "span"
        return REASON_OK

    def _blend_span_range(self, r_px: float) -> None:
        """Move the PnP position towards the span's range beyond ``span_blend_depths_m`` (class
        docstring), less the more the target is tilted to the line of sight: the weight falls
        as 1 − s² / sin²(``span_blend_max_tilt_deg``), s² = :func:`pnp_tilt_sin2_denoised` of the
        PnP pose's own tilt. A large tilt is well observed; near face-on the hubs' noise adds a
        spurious tilt of order √(σ/r), which far away would lower the weight where it need not.
        ``r_px``: :func:`hub_image_radius_px` of the four hubs."""
        P = self.last.position_camera
        a, b = self.span_blend_depths_m
        w = self.span_blend_weight * min(1.0, max(0.0, (float(P[2]) - a) / (b - a)))
        if w <= 0 or self.last.pnp is None:
            return
        cos_t = float(self.last.pnp.R[:, 2] @ P) / float(np.linalg.norm(P))
        sin2 = pnp_tilt_sin2_denoised(1.0 - cos_t * cos_t, self.last.pnp.rms_px, r_px, self.span_blend_tilt_noise)
        w *= max(0.0, 1.0 - sin2 / math.sin(math.radians(self.span_blend_max_tilt_deg)) ** 2)
        if w > 0:
            self.last.position_camera = span_blended_position(P, self.last.position_span_camera, w)

    def _correct_pnp_range(self, r_px: float) -> None:
        """Divide this chunk's PnP range by 1 + :func:`geo.pnp_range_bias` (class docstring,
        ``pnp_bias_window_s``): ρ from the hubs' noise σ̂ (a running median of the PnP
        reprojection error) over their image radius, θ from the mean noise-corrected sin²θ of
        the written b_z over the window. Not when off, without a PnP solution, or when some hub
        is not a small-noise one (σ_hub / r ≥ ``pnp_bias_max_sigma_rel``). ``r_px``:
        :func:`hub_image_radius_px` of the four hubs."""
        P = self.last.position_pnp_camera
        if self.pnp_bias_window_s <= 0 or self.last.pnp is None or P is None:
            return
        t = self._t_s
        ray = P / np.linalg.norm(P)
        small = float(np.sqrt(np.mean(np.asarray(self._sigma_hub, float) ** 2))) < self.pnp_bias_max_sigma_rel * r_px
        if small:
            self._pnp_rms2.append((t, self.last.pnp.rms_px**2))
        if self.last.bz_camera is not None:
            sin2 = float(tilt_sin2(self.last.bz_camera, ray, self.last.cov_bz_camera))
            if math.isfinite(sin2):
                self._tilt_sin2.append((t, sin2))
        self._pnp_rms2 = [(ti, v) for ti, v in self._pnp_rms2 if t - ti < self.pnp_bias_noise_window_s - 1e-9]
        self._tilt_sin2 = [(ti, v) for ti, v in self._tilt_sin2 if t - ti < self.pnp_bias_window_s - 1e-9]
        if not (small and self._pnp_rms2 and self._tilt_sin2):
            return
        sigma_px = pnp_hub_sigma_px(float(np.median([v for _, v in self._pnp_rms2])))
        theta = math.asin(math.sqrt(min(1.0, max(0.0, float(np.mean([v for _, v in self._tilt_sin2]))))))
        k = 1.0 / (1.0 + float(geo.pnp_range_bias(theta, sigma_px / max(r_px, 1e-9))))
        self.last.position_pnp_camera = k * P
        if self.last.position_method_used == "pnp":
            self.last.position_camera = k * self.last.position_camera
            self.last.cov_position_camera = k * k * self.last.cov_position_camera

    def _span_position(self, hubs_px: np.ndarray, with_covariance: bool = True
                       ) -> tuple[np.ndarray, np.ndarray | None] | int:
        """The paper's position (G4, G5) from three or four hubs: (P, covariance) in the camera
        frame (covariance None unless ``with_covariance``: the side-by-side value needs none),
        or a reason code."""
        hubs_ideal = geo.undistort_pixels(self.camera, hubs_px)
        D = self.vehicle.hub_diagonal_m
        sig = np.asarray(self._sigma_hub, float)
        good = sig <= 3.0 * max(float(np.min(sig)), self.sigma_px)
        if 3 <= good.sum() < len(sig):  # a hub known only from its detection blob: leave it out
            hubs_ideal, sig = hubs_ideal[good], sig[good]
        sr = geo.hub_span(hubs_ideal)
        if sr is None or sr.span_px < 2.0:
            return REASON_TOO_FEW
        P = geo.span_position_camera(self.camera, hubs_ideal, D)
        if P is None or not np.all(np.isfinite(P)):
            return REASON_NONFINITE
        if P[2] <= 0:
            return REASON_BEHIND
        bz = self.last.bz_camera if self.last.bz_camera is not None else self.prev_bz_camera
        if bz is not None:
            # The hubs' plane lies mean(z_motor) above the body origin along b_z.
            P = P - self._motor_body[:, 2].mean() * bz
        if not with_covariance:
            return P, None
        cov = geo.span_position_covariance(self.camera, hubs_ideal, D, sig)
        # The span shrinks by the foreshortening of the tilted hub plane: Z is overestimated by
        # about Z (1 − cos θ)/2 (θ between the disk normal and the line of sight); counted as 1σ.
        ray = P / np.linalg.norm(P)
        cos_t = abs(float(bz @ ray)) if bz is not None else math.cos(math.radians(20.0))
        sigma_fs = P[2] * (1.0 - cos_t) / 2.0
        return P, cov + sigma_fs**2 * np.outer(ray, ray) / ray[2] ** 2

    def _circle_centre(self, fit: PropellerFit, bz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The 3-D hub (camera frame) of one propeller: the centre of its outline's circle
        solution of the known radius nearest ``bz`` (G1–G3), and its covariance: the unscented
        spread of the sigma-point centres (same branch), the other branch's centre at half
        their distance as 1σ when the choice is not certain, and a depth floor of
        ``circle_depth_floor`` · Z along the ray (the envelope outline's size error)."""
        k = int(np.argmax([abs(float(c.normal @ bz)) for c in fit.circles]))
        c0 = fit.circles[k].centre
        normals, ok = fit._sigma_normals
        dots = np.abs(normals[ok] @ bz)
        pick = np.where(dots[:, 0] >= dots[:, 1], 0, 1)
        samples = fit._sigma_centres[ok][np.arange(int(ok.sum())), pick][1:]
        d = samples - c0
        cov = d.T @ d / max(len(d), 1)
        ray = c0 / np.linalg.norm(c0)
        cov = cov + (self.circle_depth_floor * c0[2]) ** 2 * np.outer(ray, ray) / ray[2] ** 2
        alt = fit.circles[1 - k].centre
        if self.last.bz_p_ambiguous > 1e-3 or geo.angle_between(self.last.bz_alternative, bz) < self.hypothesis_gate_rad:
            cov = cov + 0.25 * np.outer(alt - c0, alt - c0)
        return c0, cov

    def _position_from_circles(self) -> int:
        """Position from one or two propellers, whose outlines each give the hub in 3-D.

        The target centre is ``hub − z̄ b_z − R(b_z, ψ) x_i`` (``x_i`` the motor's in-plane
        offset from the layout centre, ``z̄`` the hubs' mean height): the yaw ψ and which motor
        it is are unknown, so the centre lies on a ring of radius ``|x_i|`` about the hub in the
        plane normal to ``b_z``. The estimate is the ring's centre and the ring's exact second
        moment (``|x_i|²/2`` on each in-plane axis) is added to the hub's covariance. Two hubs
        whose 3-D distance matches a diagonal of the layout (the layout's midpoint offset
        ``m = (x_i + x_j)/2`` ≈ 0) give the centre at their midpoint; matching only adjacent
        motors, the centre is ``|m|`` off the midpoint on one side or the other, counted as
        ``|m|²`` of in-plane variance; unmatched, the better-fitted hub alone is used."""
        bz = self.last.bz_camera
        fits = [f for f in self.last.fits if f.reason == REASON_OK and f.circles]
        if bz is None or not fits or len(self._motor_body) < 2:
            return REASON_TOO_FEW
        centres = [self._circle_centre(f, bz) for f in fits]
        X = self._motor_body
        layout_c = X.mean(axis=0)
        offsets = X[:, :2] - layout_c[:2]
        z_off = float(layout_c[2])
        P_plane = np.eye(3) - np.outer(bz, bz)
        chosen = None
        if len(centres) == 2:
            (c1, C1), (c2, C2) = centres
            dist = float(np.linalg.norm(c2 - c1))
            u = (c2 - c1) / max(dist, 1e-9)
            sigma_d = math.sqrt(max(float(u @ (C1 + C2) @ u), 0.0))
            pair_m = []
            for i in range(len(X)):
                for j in range(i + 1, len(X)):
                    dij = float(np.linalg.norm(offsets[i] - offsets[j]))
                    if abs(dist - dij) <= 3.0 * sigma_d + 0.1 * dij:
                        pair_m.append(float(np.linalg.norm(0.5 * (offsets[i] + offsets[j]))))
            if pair_m:
                # The errors of the two hubs share the outline model's bias: averaged as if
                # fully correlated (the larger of the two, not their mean halved).
                centre = 0.5 * (c1 + c2)
                cov = 0.5 * (C1 + C2)
                spread2 = max(pair_m) ** 2
                chosen = (centre, cov + spread2 * P_plane)
            else:
                # Two outlines no motor pair of the layout can be: a blob of merged propellers.
                return REASON_TOO_FEW
        if chosen is None:
            k = int(np.argmin([np.trace(C) for _, C in centres]))
            hub, cov = centres[k]
            ring2 = float(np.max(np.sum(offsets**2, axis=1)))
            chosen = (hub, cov + 0.5 * ring2 * P_plane)
        P, cov = chosen
        # The hubs' plane lies z̄ above the body origin along b_z; b_z's own error moves it.
        P = P - z_off * bz
        cov = cov + z_off**2 * self.last.cov_bz_camera
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(cov))):
            return REASON_NONFINITE
        if P[2] <= 0:
            return REASON_BEHIND
        if self._depth_ref is not None:
            # A detection covering several merged propellers fits an outline two or three
            # times too large: the depth must stay near the last one measured, the allowance
            # growing with the time since (ln 1.3, plus 0.2 per second).
            z_ref, t_ref = self._depth_ref
            allowed = math.log(1.3) + 0.2 * max(self._t_s - t_ref, 0.0)
            if abs(math.log(P[2] / z_ref)) > allowed:
                return REASON_TOO_FEW
        self.last.position_camera, self.last.cov_position_camera = P, cov
        self.last.position_method_used = "circles"
        return REASON_OK

    # ------------------------------------------------------------------ PnP on the hubs

    def _square_layout(self):
        """(centre, [Rz(k·90°) for k = 0..3]) when turning the motor layout by 90° about its centre
        maps each motor onto the next by body angle (a square, coplanar layout), else (None, None)."""
        X, mo = self._motor_body, self._motor_angle_order
        if len(X) != 4:
            return None, None
        c = X.mean(axis=0)
        rots = [np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
                for a in (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi)]
        for k in range(4):
            for j in range(4):
                if np.linalg.norm(rots[k] @ (X[mo[j]] - c) + c - X[mo[(j + k) % 4]]) > 1e-9 * max(1.0, np.abs(X).max()):
                    return None, None
        return c, rots

    def _pnp_candidates(self, hubs_px: np.ndarray) -> list[tuple]:
        """Planar PnP over the layout's cyclic correspondences (hubs ordered by image angle,
        motors by body angle, both directions, every rotation), each with both IPPE solutions;
        kept: the camera-facing ones (``b_z · t < 0``) within 2σ of the best reprojection RMS.
        The layout's symmetries leave several with equal error (differing in yaw only).
        Each is ``(solution, motor positions, hub pixels, hub order, motor indices)``: the i-th
        of the ordered hubs (detection ``order[i]``) is motor ``motor_indices[i]``."""
        mo = self._motor_angle_order
        if len(mo) != 4 or len(hubs_px) != 4:
            return []
        c = hubs_px.mean(axis=0)
        order = np.argsort(np.arctan2(hubs_px[:, 1] - c[1], hubs_px[:, 0] - c[0]))
        uv = hubs_px[order]
        square = self._layout_rot90 is not None
        sols0 = {}
        if square:
            # The reversed correspondence of a square is its mirror image, the pose turned by π about
            # an in-plane axis: the same reprojection with b_z·t negated. When the solutions of one
            # direction all face the camera clearly (b_z·t < −10⁻³ |t|, far beyond IPPE's rounding),
            # the other's all face away and would be rejected below: it is not solved. The direction
            # that faced the camera last time is tried first.
            first = self._pnp_facing_direction
            for direction in (first, -first):
                body0 = self._motor_body[self._motor_angle_order[(direction * np.arange(4)) % 4]]
                sols0[direction] = geo.solve_planar_pnp(self.camera, uv, body0)
                if sols0[direction] and all(float(s.bz_camera @ s.t) < -1e-3 * float(np.linalg.norm(s.t))
                                            for s in sols0[direction]):
                    self._pnp_facing_direction = direction
                    sols0[-direction] = []
                    break
        cands = []
        for direction in (1, -1):
            if square and not sols0[direction]:
                continue
            for shift in range(4):
                motor_idx, body = self._correspondences[(direction, shift)]
                if not square:
                    sols = geo.solve_planar_pnp(self.camera, uv, body)
                else:
                    # A square layout: relabelling by `shift` is the layout turned by shift·90° about
                    # its centre c, so the pose is the unshifted one turned back (the same reprojection).
                    RzT, offset = self._layout_shift[shift]  # Rz(shift·90°)ᵀ, c − Rzᵀ c
                    sols = [geo.PnPSolution(R=s0.R @ RzT, t=s0.t + s0.R @ offset, rms_px=s0.rms_px)
                            for s0 in sols0[direction]]
                for sol in sols:
                    if sol.t[2] <= 0 or float(sol.bz_camera @ sol.t) >= 0:
                        continue
                    cands.append((sol, body, uv, order, motor_idx))
        if not cands:
            return []
        tol = min(c[0].rms_px for c in cands) + 2.0 * self._sigma_rms
        return [c for c in cands if c[0].rms_px <= tol]

    def _spin_evidence(self, events: np.ndarray, dets: np.ndarray, fits: list[PropellerFit],
                       hubs_px: np.ndarray) -> np.ndarray | None:
        """Per detection, the evidence [nats] that its blades turn towards increasing image angle
        (:mod:`frontend.spin`, S1–S3), or None when no propeller has a recent RPM estimate."""
        omega = np.full(len(dets), np.nan)
        for k, d in enumerate(dets):
            known = self._rpm_latest.get(int(d["prop_id"]))
            if known is not None and self._t_s - known[0] <= self.rpm_max_age_s:
                omega[k] = known[1] * 2.0 * math.pi / 60.0
        if events is None or len(events) == 0 or not np.isfinite(omega).any():
            return None
        a = dets["semi_major_px"].astype(float)
        b = dets["semi_minor_px"].astype(float)
        ang = np.radians(dets["angle_deg"].astype(float))
        centres = np.asarray(hubs_px, float).copy()
        for k, f in enumerate(fits):
            if f.ellipse is not None:  # the outline's shape, about its centre (not the hub's image)
                a[k], b[k], ang[k] = f.ellipse.a, f.ellipse.b, math.radians(f.ellipse.angle_deg)
                centres[k] = geo.distort_ideal(self.camera, np.array([[f.ellipse.u, f.ellipse.v]]))[0]
        ok = (a > 1.0) & (b > 1.0)
        a, b = np.where(ok, a, 1.0), np.where(ok, b, 1.0)
        omega = np.where(ok, omega, np.nan)
        powers, counts = spin_sense.rotation_sense_powers(events, centres, spin_sense.ellipse_whitening(a, b, ang),
                                                          omega, self.vehicle.blades, 1.2 * a + 2.0)
        evidence = spin_sense.sense_evidence(powers, self.spin_cap_nats)
        evidence[counts < self.min_events] = 0.0
        self.last.spin_evidence = evidence
        return evidence

    def _select_pnp(self, cands, spin_evidence: np.ndarray | None, T_world_camera: RigidTransform | None,
                    T_world_fcu: RigidTransform | None, fits_of_dets: list[PropellerFit]):
        """The PnP pose, refined by weighted Gauss–Newton, and its 6×6 covariance.

        The planar reversal: the solution whose z-axis is nearest the disambiguated ellipse
        normal, with the least reprojection error. The layout's relabellings (same error,
        yaws k·90° apart) are scored by the spin senses (each hub's evidence for the sense its
        motor would show, S4) and tracked as hypotheses in the world frame (see the module
        docstring); a new track gets the prior towards the observer's heading. A pose that fits
        badly, rests on blob centres, or jumps in yaw gives no yaw and leaves the track as it was."""
        bz_ref = self.last.bz_camera if self.last.bz_camera is not None else self.prev_bz_camera
        two_pi = 2.0 * math.pi

        def geometric_score(item):
            sol = item[0]
            s = 4 * (sol.rms_px / max(self._sigma_rms, 1e-3)) ** 2
            if bz_ref is not None:
                s += (geo.angle_between(sol.bz_camera, bz_ref) / math.radians(5.0)) ** 2
            return s

        scores = np.array([geometric_score(c) for c in cands])
        s0 = float(scores.min())
        R_ref = T_world_camera.R if T_world_camera is not None else np.eye(3)
        items = []  # (yaw, candidate, log-likelihood), one per distinct yaw
        for i in np.argsort(scores, kind="stable"):
            if scores[i] > s0 + 4.0:
                break
            c = cands[i]
            yaw = geo.yaw_in_plane(R_ref @ c[0].R)
            if any(abs(math.remainder(yaw - y, two_pi)) < math.radians(5.0) for y, _, _ in items):
                continue
            ll = -0.5 * (float(scores[i]) - s0)
            if spin_evidence is not None:
                sense = spin_sense.image_rotation_sense(self._motor_spin[c[4]], c[0].bz_camera)
                ll += 0.5 * float(np.sum(sense * spin_evidence[c[3]]))
            items.append((yaw, c, ll))
        tracking = bool(self._yaw_hyps) and (self._t_s - self._yaw_t) <= self.yaw_reset_s
        logw = np.empty(len(items))
        for j, (yaw, _, ll) in enumerate(items):
            w = ll
            if tracking:
                # the hypotheses lie 90° apart: the nearest is the same relabelling, turned a little
                prev_y, prev_w = min(self._yaw_hyps, key=lambda h: abs(math.remainder(h[0] - yaw, two_pi)))
                w += self.yaw_memory * prev_w
                if abs(math.remainder(self._yaw_chosen - yaw, two_pi)) < math.pi / 4:
                    w += self.yaw_hysteresis_nats
            elif T_world_fcu is not None and T_world_camera is not None:
                heading = geo.yaw_in_plane(T_world_fcu.R)
                w += -0.5 * (math.remainder(yaw - heading, two_pi) / self.yaw_prior_rad) ** 2
            logw[j] = w
        best = int(np.argmax(logw))
        n_fitted = sum(1 for f in fits_of_dets if f.reason == REASON_OK and f.ellipse is not None)
        usable = n_fitted >= 3 and items[best][1][0].rms_px <= self.yaw_max_rms_sigma * self._sigma_rms
        if usable and tracking:
            gate = self.yaw_gate_rad + self.yaw_rate_max_rad_s * (self._t_s - self._yaw_t)
            usable = abs(math.remainder(items[best][0] - self._yaw_chosen, two_pi)) <= gate
        if usable:
            logw = np.maximum(logw - logw.max(), -50.0)
            self._yaw_hyps = [(items[j][0], float(logw[j])) for j in range(len(items))]
        _, (sol, body, uv, order, motor_idx), _ = items[best]
        sigma = np.asarray(self._sigma_hub)[order]
        sol = geo.refine_pnp_weighted(self.camera, sol, uv, body, sigma)
        cov_pose = geo.pnp_pose_covariance(self.camera, sol, body, sigma)
        self.last.pnp = sol
        if usable:
            self._yaw_chosen = geo.yaw_in_plane(R_ref @ sol.R)
            self._yaw_t = self._t_s
            self.last.motor_of_hub = {int(order[i]): self.vehicle.motors[int(motor_idx[i])].id for i in range(len(order))}
            if T_world_camera is not None:
                self.last.yaw_world_rad = self._yaw_chosen
                self.last.yaw_sigma_rad = geo.pnp_covariance_parts(sol, cov_pose)[2]
        return sol, cov_pose
