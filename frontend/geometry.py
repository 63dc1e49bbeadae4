"""Projective geometry that turns propeller detections into position and body z-axis measurements.

Pure functions; the camera model lives here and only here (every function that touches
pixels takes a :class:`propsense.config.CameraConfig`). Frames as in :mod:`propsense.frames`:
camera = OpenCV optical frame (x right, y down, z forward), body = FLU, world = ENU.

Pixel convention: an event at integer ``(x, y)`` is the pixel whose *centre* is at ``(x, y)``
(OpenCV's convention), so event coordinates are pixel coordinates without any half-pixel shift.
"Ideal" pixels are undistorted pixel coordinates with the same intrinsics ``K``; normalised
coordinates are ``K⁻¹ [u, v, 1]``.

Contents and references
-----------------------
* Camera model: undistortion (OpenCV's iterative inverse of the Brown–Conrady model),
  pinhole back-projection ``P = Z · K⁻¹ ũ`` (paper Sec. III-E-1, "the depth obtained is used
  to convert the coordinate of the quadrotor centre").
* Ellipses: conic matrix of an ellipse, the inverse, Fitzgibbon's direct least-squares fit
  (paper ref. [fitzgibbon1996direct], ``cv2.fitEllipseDirect``), the ellipse of a filled
  region from its second moments (paper Eq. for Σ_j, the HDBSCAN cluster ellipse), and the
  Sampson distance of points to a conic as the fit-quality residual.
* Circle from its image (paper Sec. III-E-2, "reverse projection of the best-fit ellipse",
  P1E, Gaudillière et al. 2023; Safaee-Rad et al. 1992; Kanatani's eigen-decomposition of the
  cone): the image conic ``C`` back-projects to the cone ``Q = Kᵀ C K`` through the camera
  centre. With its eigenvalues ordered ``λ1 ≥ λ2 > 0 > λ3`` (eigenvectors ``e1, e2, e3``),
  the planes cutting the cone in a circle have the two unit normals

      n± = ± sqrt((λ1 − λ2)/(λ1 − λ3)) e1 + sqrt((λ2 − λ3)/(λ1 − λ3)) e3          (G1)

  and a circle of radius ``r`` lies on the plane ``n·X = d`` with

      d = r · λ2 / sqrt(−λ1 λ3)                                                  (G2)

  Its centre projects to the pole of the plane's vanishing line ``n`` w.r.t. the conic,
  ``m ∝ Q⁻¹ n``, so the 3-D centre is ``c = d · m / (n·m)``                       (G3).
  Both (n+, c+) and (n−, c−) reproject to the same ellipse: the two-fold ambiguity.
* Depth from span (paper Sec. III-E-1): ``Z = f · D / d`` with ``D`` the known hub-to-hub
  diagonal and ``d`` its image length (G4); ``σ_Z = Z² σ_d / (f D)`` (G5).
* Planar PnP on the four hubs (``cv2.solvePnPGeneric`` with ``SOLVEPNP_IPPE``, Collins &
  Bartoli 2014): both solutions of the planar ambiguity, and the pose covariance
  ``Σ = σ_px² (JᵀJ)⁻¹`` from the reprojection Jacobian (G6).
* Chain camera → observer FCU → world: ``T_world_camera = T_world_fcu ∘ T_fcu_camera`` and
  covariances rotate as ``R Σ Rᵀ`` (G7).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from propsense.config import CameraConfig
from propsense.frames import RigidTransform

# --------------------------------------------------------------------------- points


@numba.njit(cache=True)
def nearest_centre(x: float, y: float, centres: np.ndarray) -> tuple[int, float]:
    """Index of the centre (rows of ``centres``, (K, 2)) nearest the point, the first of equals,
    and its squared distance; (−1, inf) without centres."""
    best = np.inf
    k = -1
    for j in range(centres.shape[0]):
        dx = x - centres[j, 0]
        dy = y - centres[j, 1]
        d2 = dx * dx + dy * dy
        if d2 < best:
            best = d2
            k = j
    return k, best


# --------------------------------------------------------------------------- camera model


@dataclass(frozen=True)
class _CameraConstants:
    """Per-camera arrays, built once: ``K``, the distortion coefficients, whether any is non-zero,
    and the five Brown–Conrady coefficients ``(k1, k2, p1, p2, k3)`` when the model has no other
    terms (then :func:`_project_kernel` replaces ``cv2.projectPoints``), else None."""

    K: np.ndarray
    dist: np.ndarray
    has_distortion: bool
    brown5: np.ndarray | None


_CAMERA_CONSTANTS: dict = {}


def _camera_constants(camera: CameraConfig) -> _CameraConstants:
    c = _CAMERA_CONSTANTS.get(camera)
    if c is None:
        dist = np.ascontiguousarray(camera.dist_coeffs, float).ravel()
        K = np.ascontiguousarray(camera.K, float)
        brown5 = None
        if len(dist) <= 5 or not np.any(dist[5:]):
            brown5 = np.zeros(5)
            brown5[:min(len(dist), 5)] = dist[:5]
        for a in (K, dist):
            a.flags.writeable = False
        if len(_CAMERA_CONSTANTS) >= 16:
            _CAMERA_CONSTANTS.pop(next(iter(_CAMERA_CONSTANTS)))
        c = _CAMERA_CONSTANTS[camera] = _CameraConstants(K, dist, bool(np.any(dist != 0.0)), brown5)
    return c


@numba.njit(cache=True, inline="always")
def _brown_conrady(x, y, k1, k2, p1, p2, k3):
    """The lens polynomial of :func:`_project_kernel` at normalised ``(x, y)``: the distorted
    ``(x_d, y_d)`` and the terms the Jacobian reuses, ``(r², r⁴, 1 + k1 r² + k2 r⁴ + k3 r⁶)``."""
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    a1 = 2 * x * y
    a2 = r2 + 2 * x * x
    a3 = r2 + 2 * y * y
    cdist = 1 + k1 * r2 + k2 * r4 + k3 * r6
    return x * cdist + p1 * a1 + p2 * a2, y * cdist + p1 * a3 + p2 * a1, r2, r4, cdist


@numba.njit(cache=True)
def _project_kernel(P, fx, fy, cx, cy, k, from_ideal):
    """Distorted pixels (N, 2) of camera-frame points ``P`` (N, 3) through the Brown–Conrady model
    ``k = (k1, k2, p1, p2, k3)``; with ``from_ideal``, ``P`` holds ideal pixels ``(u, v)`` (N, 2)
    taken to normalised coordinates ``((u − cx)/fx, (v − cy)/fy)`` at ``z = 1`` first. With
    ``x = X/Z, y = Y/Z, r² = x² + y²``:

        x_d = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2 x²)
        y_d = y (1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2 y²) + 2 p2 x y,   u = fx x_d + cx

    in ``cv2.projectPoints``' order of operations (``x = X · (1/Z)``, the same rounding), so the
    results are OpenCV's to the bit for these five coefficients."""
    n = P.shape[0]
    out = np.empty((n, 2))
    k1, k2, p1, p2, k3 = k[0], k[1], k[2], k[3], k[4]
    for i in range(n):
        if from_ideal:
            x = (P[i, 0] - cx) / fx
            y = (P[i, 1] - cy) / fy
        else:
            z = P[i, 2]
            z = 1.0 / z if z != 0.0 else 1.0
            x = P[i, 0] * z
            y = P[i, 1] * z
        xd, yd, _, _, _ = _brown_conrady(x, y, k1, k2, p1, p2, k3)
        out[i, 0] = xd * fx + cx
        out[i, 1] = yd * fy + cy
    return out


@numba.njit(cache=True)
def _project_translation_jacobian_kernel(P, fx, fy, cx, cy, k):
    """:func:`_project_kernel` of camera-frame points (N, 3) and the derivative (N, 2, 3) of each
    pixel w.r.t. its point ``∂uv/∂P`` (the chain rule through ``x = X/Z``, ``y = Y/Z`` and the
    Brown–Conrady polynomial), in ``cv2.projectPoints``' order of operations for its Jacobian
    w.r.t. the translation at the identity pose (the same values to the bit)."""
    n = P.shape[0]
    uv = np.empty((n, 2))
    jac = np.empty((n, 2, 3))
    k1, k2, p1, p2, k3 = k[0], k[1], k[2], k[3], k[4]
    for i in range(n):
        z = P[i, 2]
        z = 1.0 / z if z != 0.0 else 1.0
        x = P[i, 0] * z
        y = P[i, 1] * z
        xd, yd, r2, r4, cdist = _brown_conrady(x, y, k1, k2, p1, p2, k3)
        uv[i, 0] = xd * fx + cx
        uv[i, 1] = yd * fy + cy
        for j in range(3):
            dxdt = z if j == 0 else (0.0 if j == 1 else -x * z)
            dydt = 0.0 if j == 0 else (z if j == 1 else -y * z)
            dr2dt = 2 * x * dxdt + 2 * y * dydt
            dcdist_dt = k1 * dr2dt + 2 * k2 * r2 * dr2dt + 3 * k3 * r4 * dr2dt
            da1dt = 2 * (x * dydt + y * dxdt)
            dmxdt = dxdt * cdist + x * dcdist_dt + p1 * da1dt + p2 * (dr2dt + 4 * x * dxdt)
            dmydt = dydt * cdist + y * dcdist_dt + p1 * (dr2dt + 4 * y * dydt) + p2 * da1dt
            jac[i, 0, j] = fx * dmxdt
            jac[i, 1, j] = fy * dmydt
    return uv, jac


def undistort_pixels(camera: CameraConfig, uv: np.ndarray) -> np.ndarray:
    """Ideal (undistorted) pixel coordinates (N, 2) of distorted pixels ``uv`` (N, 2)."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    cc = _camera_constants(camera)
    if len(uv) == 0 or not cc.has_distortion:
        return uv.copy()
    K = cc.K
    out = cv2.undistortPointsIter(
        uv.reshape(-1, 1, 2), K, cc.dist, None, K,
        (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10),
    )
    return out.reshape(-1, 2)


def normalized_from_ideal(camera: CameraConfig, uv_ideal: np.ndarray) -> np.ndarray:
    """Normalised image coordinates ``(x/z, y/z)`` of ideal pixels: ``K⁻¹ [u, v, 1]``."""
    uv = np.asarray(uv_ideal, float).reshape(-1, 2)
    return np.column_stack([(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy])


def ideal_from_normalized(camera: CameraConfig, xy: np.ndarray) -> np.ndarray:
    xy = np.asarray(xy, float).reshape(-1, 2)
    return np.column_stack([xy[:, 0] * camera.fx + camera.cx, xy[:, 1] * camera.fy + camera.cy])


def project_points(camera: CameraConfig, P_cam: np.ndarray) -> np.ndarray:
    """Distorted pixel coordinates (N, 2) of camera-frame points (N, 3) (``cv2.projectPoints``,
    or its five-coefficient model compiled, :func:`_project_kernel`)."""
    P = np.ascontiguousarray(P_cam, float).reshape(-1, 3)
    cc = _camera_constants(camera)
    if cc.brown5 is not None:
        return _project_kernel(P, camera.fx, camera.fy, camera.cx, camera.cy, cc.brown5, False)
    uv, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cc.K, cc.dist)
    return uv.reshape(-1, 2)


def project_ideal(camera: CameraConfig, P_cam: np.ndarray) -> np.ndarray:
    """Ideal (undistorted) pixel coordinates of camera-frame points: ``K P / P_z``."""
    P = np.asarray(P_cam, float).reshape(-1, 3)
    return ideal_from_normalized(camera, P[:, :2] / P[:, 2:3])


def distort_ideal(camera: CameraConfig, uv_ideal: np.ndarray) -> np.ndarray:
    """Distorted pixel coordinates of ideal (undistorted) pixels: the lens model applied."""
    cc = _camera_constants(camera)
    if cc.has_distortion and cc.brown5 is not None:
        uv = np.ascontiguousarray(uv_ideal, float).reshape(-1, 2)
        return _project_kernel(uv, camera.fx, camera.fy, camera.cx, camera.cy, cc.brown5, True)
    xy = normalized_from_ideal(camera, uv_ideal)
    if not cc.has_distortion:
        return ideal_from_normalized(camera, xy)
    return project_points(camera, np.column_stack([xy, np.ones(len(xy))]))


@numba.njit(cache=True)
def _outline_in_image_kernel(u, v, a, b, th, n, fx, fy, cx, cy, k, lo_x, hi_x, lo_y, hi_y, guard):
    """1 when all ``n`` points of :meth:`Ellipse.boundary` (ideal pixels), distorted, lie within
    ``[lo, hi]`` on both axes, 0 when one lies clearly outside, −1 when one lies within ``guard``
    px of a limit (the caller then decides with numpy's own trigonometry)."""
    c, si = math.cos(th), math.sin(th)
    pts = np.empty((n, 2))
    step = 2.0 * math.pi / n
    for i in range(n):
        t = i * step
        x, y = a * math.cos(t), b * math.sin(t)
        pts[i, 0] = u + c * x - si * y
        pts[i, 1] = v + si * x + c * y
    uv = _project_kernel(pts, fx, fy, cx, cy, k, True)
    undecided = False
    for i in range(n):
        for val, lo, hi in ((uv[i, 0], lo_x, hi_x), (uv[i, 1], lo_y, hi_y)):
            if not (val >= lo - guard and val <= hi + guard):
                return 0
            if not (val >= lo + guard and val <= hi - guard):
                undecided = True
    return -1 if undecided else 1


def outline_in_image(camera: CameraConfig, e_ideal: Ellipse, margin_px: float = 0.0, n: int = 72) -> bool:
    """Whether the distorted image of an ideal-pixel ellipse (``n`` points of its boundary) lies
    inside the image, ``margin_px`` from its edges: ``all(point_in_image(distort_ideal(...)))``,
    compiled for the five-coefficient lens model."""
    cc = _camera_constants(camera)
    if cc.brown5 is not None:
        lo_x, lo_y = -0.5 + margin_px, -0.5 + margin_px
        hi_x, hi_y = camera.width - 0.5 - margin_px, camera.height - 0.5 - margin_px
        r = _outline_in_image_kernel(e_ideal.u, e_ideal.v, e_ideal.a, e_ideal.b, math.radians(e_ideal.angle_deg), n,
                                     camera.fx, camera.fy, camera.cx, camera.cy, cc.brown5,
                                     lo_x, hi_x, lo_y, hi_y, 1e-6)
        if r >= 0:
            return bool(r)
    return bool(np.all(point_in_image(camera, distort_ideal(camera, e_ideal.boundary(n)), margin_px=margin_px)))


def backproject(camera: CameraConfig, uv: np.ndarray, depth: np.ndarray | float) -> np.ndarray:
    """Pinhole back-projection of distorted pixels at camera-frame depth Z: ``P = Z · K⁻¹ ũ``."""
    xy = normalized_from_ideal(camera, undistort_pixels(camera, uv))
    Z = np.broadcast_to(np.asarray(depth, float), (len(xy),))
    return np.column_stack([xy * Z[:, None], Z])


def pixel_rays(camera: CameraConfig, uv: np.ndarray) -> np.ndarray:
    """Unit camera-frame rays (N, 3) through distorted pixels ``uv``."""
    xy = normalized_from_ideal(camera, undistort_pixels(camera, uv))
    r = np.column_stack([xy, np.ones(len(xy))])
    return r / np.linalg.norm(r, axis=1, keepdims=True)


def point_in_image(camera: CameraConfig, uv: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
    uv = np.asarray(uv, float).reshape(-1, 2)
    return (
        (uv[:, 0] >= -0.5 + margin_px) & (uv[:, 0] <= camera.width - 0.5 - margin_px)
        & (uv[:, 1] >= -0.5 + margin_px) & (uv[:, 1] <= camera.height - 0.5 - margin_px)
    )


# --------------------------------------------------------------------------- frames (G7)


def world_from_camera(T_world_fcu: RigidTransform, T_fcu_camera: RigidTransform) -> RigidTransform:
    """``T_world_camera = T_world_fcu ∘ T_fcu_camera`` (G7)."""
    return T_world_fcu.compose(T_fcu_camera)


def rotate_covariance(R: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``R C Rᵀ`` (G7): a covariance written in frame b, expressed in frame a (R = R_a_b)."""
    return R @ C @ R.T


# --------------------------------------------------------------------------- ellipses


@dataclass(frozen=True)
class Ellipse:
    """An image ellipse: centre ``(u, v)`` [px], semi-axes ``a ≥ b`` [px], ``angle_deg`` of the
    major axis from the image x axis towards +y (OpenCV's rotation sense)."""

    u: float
    v: float
    a: float
    b: float
    angle_deg: float

    @staticmethod
    def from_rotated_rect(rect) -> "Ellipse":
        """From OpenCV's ``((cx, cy), (width, height), angle)`` (full axis lengths)."""
        (cx, cy), (w, h), ang = rect
        if w >= h:
            return Ellipse(float(cx), float(cy), 0.5 * w, 0.5 * h, float(ang) % 180.0)
        return Ellipse(float(cx), float(cy), 0.5 * h, 0.5 * w, (float(ang) + 90.0) % 180.0)

    def params(self) -> np.ndarray:
        return np.array([self.u, self.v, self.a, self.b, math.radians(self.angle_deg)])

    @staticmethod
    def from_params(p: np.ndarray) -> "Ellipse":
        u, v, a, b, th = (float(x) for x in p)
        if b > a:
            a, b, th = b, a, th + 0.5 * math.pi
        return Ellipse(u, v, a, b, math.degrees(th) % 180.0)

    def boundary(self, n: int = 64) -> np.ndarray:
        s = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
        th = math.radians(self.angle_deg)
        c, si = math.cos(th), math.sin(th)
        x, y = self.a * np.cos(s), self.b * np.sin(s)
        return np.column_stack([self.u + c * x - si * y, self.v + si * x + c * y])


def ellipse_to_conic(e: Ellipse) -> np.ndarray:
    """Symmetric 3×3 conic ``C`` with ``[u v 1] C [u v 1]ᵀ = 0`` on the ellipse, < 0 inside.

    ``C = Tᵀ diag(1/a², 1/b², −1) T`` with ``T`` the rigid map from the image to the ellipse's
    axes frame.
    """
    th = math.radians(e.angle_deg)
    c, s = math.cos(th), math.sin(th)
    R = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    T = R @ np.array([[1.0, 0.0, -e.u], [0.0, 1.0, -e.v], [0.0, 0.0, 1.0]])
    return T.T @ np.diag([1.0 / e.a**2, 1.0 / e.b**2, -1.0]) @ T


def conic_to_ellipse(C: np.ndarray) -> Ellipse | None:
    """The ellipse of a real, non-degenerate conic matrix, or None (hyperbola, parabola, empty)."""
    C = 0.5 * (np.asarray(C, float) + np.asarray(C, float).T)
    if np.trace(C[:2, :2]) < 0:  # the conic's overall sign is free: make its quadratic part positive
        C = -C
    A = C[:2, :2]
    if np.linalg.det(A) <= 0:
        return None
    det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    centre = -np.array([A[1, 1] * C[0, 2] - A[0, 1] * C[1, 2], A[0, 0] * C[1, 2] - A[1, 0] * C[0, 2]]) / det
    k = C[2, 2] + C[:2, 2] @ centre  # value at the centre: x̃ᵀ A x̃ = −k on the curve
    w, V = np.linalg.eigh(A)
    if k * w[0] >= 0:
        return None
    axes = np.sqrt(-k / w)  # w ascending -> axes descending
    major = V[:, 0]
    return Ellipse(float(centre[0]), float(centre[1]), float(axes[0]), float(axes[1]),
                   math.degrees(math.atan2(major[1], major[0])) % 180.0)


def conics_from_params(params: np.ndarray) -> np.ndarray:
    """Conic matrices (M, 3, 3) of ellipses given as rows ``(u, v, a, b, θ [rad])`` (M, 5):
    :func:`ellipse_to_conic` for a batch (no per-ellipse Python work)."""
    p = np.asarray(params, float).reshape(-1, 5)
    u, v, a, b, th = p.T
    c, s = np.cos(th), np.sin(th)
    ia, ib = 1.0 / a**2, 1.0 / b**2
    # C = Tᵀ diag(1/a², 1/b², −1) T, T = R·translate(−u, −v): expanded
    A = c * c * ia + s * s * ib
    B = c * s * (ia - ib)
    Cc = s * s * ia + c * c * ib
    D = -(A * u + B * v)
    E = -(B * u + Cc * v)
    F = A * u * u + 2.0 * B * u * v + Cc * v * v - 1.0
    out = np.empty((len(p), 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = A, B, D
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = B, Cc, E
    out[:, 2, 0], out[:, 2, 1], out[:, 2, 2] = D, E, F
    return out


def sampson_distances_batch(conics: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """:func:`sampson_distances` (M, N) of N points to each of M conics (M, 3, 3)."""
    P = np.asarray(pts, float).reshape(-1, 2)
    x, y = P[:, 0], P[:, 1]
    C = conics
    gx = C[:, 0, 0, None] * x + C[:, 0, 1, None] * y + C[:, 0, 2, None]
    gy = C[:, 1, 0, None] * x + C[:, 1, 1, None] * y + C[:, 1, 2, None]
    gw = C[:, 2, 0, None] * x + C[:, 2, 1, None] * y + C[:, 2, 2, None]
    f = gx * x + gy * y + gw
    g = 2.0 * np.sqrt(gx * gx + gy * gy)
    return f / np.maximum(g, 1e-12)


def ellipse_radius_ratio(e: Ellipse, pts: np.ndarray) -> np.ndarray:
    """For each point, its distance from the centre of ``e`` over the ellipse's radius in that
    direction (< 1 inside, 1 on the ellipse, > 1 outside): √(x²/a² + y²/b²) in the ellipse's axes,
    i.e. √(1 + [p 1] C [p 1]ᵀ) with C its conic (:func:`ellipse_to_conic`)."""
    xy = np.asarray(pts, float).reshape(-1, 2)
    P = np.column_stack([xy, np.ones(len(xy))])
    q = np.einsum("ni,ij,nj->n", P, ellipse_to_conic(e), P)
    return np.sqrt(np.maximum(q + 1.0, 0.0))


def sampson_distances(e: Ellipse, pts: np.ndarray) -> np.ndarray:
    """First-order geometric distance of points (N, 2) to the ellipse: ``f / |∇f|`` of the
    conic form ``f(x) = x̃ᵀ C x̃`` (Sampson), in pixels; signed, negative inside."""
    C = ellipse_to_conic(e)
    P = np.column_stack([np.asarray(pts, float).reshape(-1, 2), np.ones(len(pts))])
    CP = P @ C
    f = np.sum(CP * P, axis=1)
    g = 2.0 * np.linalg.norm(CP[:, :2], axis=1)
    return f / np.maximum(g, 1e-12)


@numba.njit(cache=True)
def _direct_fit_kernel(pts: np.ndarray) -> np.ndarray:
    """:func:`fit_ellipse_direct`'s algebra, compiled: ``(ok, u, v, a, b, angle_deg)``, with
    ``ok`` 0 (degenerate), 1 (an ellipse) or −1 (complex eigenvalues: use the numpy path)."""
    out = np.zeros(6)
    n = pts.shape[0]
    mx = 0.0
    my = 0.0
    for i in range(n):
        mx += pts[i, 0]
        my += pts[i, 1]
    mx /= n
    my /= n
    ss = 0.0
    for i in range(n):
        ss += (pts[i, 0] - mx) ** 2 + (pts[i, 1] - my) ** 2
    scale = math.sqrt(ss / n)
    if not scale > 0:
        return out
    D1 = np.empty((n, 3))
    D2 = np.empty((n, 3))
    for i in range(n):
        x = (pts[i, 0] - mx) / scale
        y = (pts[i, 1] - my) / scale
        D1[i, 0], D1[i, 1], D1[i, 2] = x * x, x * y, y * y
        D2[i, 0], D2[i, 1], D2[i, 2] = x, y, 1.0
    S1 = D1.T @ D1
    S2 = D1.T @ D2
    S3 = D2.T @ D2
    w, V = np.linalg.eigh(S3)
    wmax = max(w[2], 1e-300)
    for k in range(3):
        w[k] = max(w[k], 1e-12 * wmax)
    S3inv = (V / w) @ V.T
    T = -S3inv @ S2.T
    M = S1 + S2 @ T
    M2 = np.empty((3, 3))
    for j in range(3):
        M2[0, j] = M[2, j] / 2.0
        M2[1, j] = -M[1, j]
        M2[2, j] = M[0, j] / 2.0
    if not np.all(np.isfinite(M2)):
        return out
    # the characteristic cubic has real roots in exact arithmetic; numba's eig refuses complex ones
    ev, EV = np.linalg.eig(M2)
    k_ok = -1
    for k in range(3):
        if 4.0 * EV[0, k] * EV[2, k] - EV[1, k] ** 2 > 0:
            k_ok = k
            break
    if k_ok < 0:
        return out
    a, b, c = EV[0, k_ok], EV[1, k_ok], EV[2, k_ok]
    d = T[0, 0] * a + T[0, 1] * b + T[0, 2] * c
    e = T[1, 0] * a + T[1, 1] * b + T[1, 2] * c
    f = T[2, 0] * a + T[2, 1] * b + T[2, 2] * c
    # back to pixels: q = (p − m)/scale
    A = a / scale**2
    B = b / scale**2  # coefficient of x y
    Cq = c / scale**2
    Dl = d / scale - 2 * A * mx - B * my
    El = e / scale - 2 * Cq * my - B * mx
    F = f + A * mx * mx + B * mx * my + Cq * my * my - d * mx / scale - e * my / scale
    # conic [[A, B/2, Dl/2], [B/2, Cq, El/2], [Dl/2, El/2, F]] to an ellipse (conic_to_ellipse)
    p00, p01, p11 = A, B / 2, Cq
    if p00 + p11 < 0:
        p00, p01, p11, Dl, El, F = -p00, -p01, -p11, -Dl, -El, -F
    det = p00 * p11 - p01 * p01
    if not det > 0:
        return out
    u = -(p11 * Dl / 2 - p01 * El / 2) / det
    v = -(p00 * El / 2 - p01 * Dl / 2) / det
    kk = F + Dl / 2 * u + El / 2 * v
    half = 0.5 * (p00 + p11)
    rad = math.sqrt(0.25 * (p00 - p11) ** 2 + p01 * p01)
    w0, w1 = half - rad, half + rad  # ascending
    if not (kk * w0 < 0 and kk * w1 < 0):
        return out
    # the major axis is the eigenvector of the smaller eigenvalue
    phi = 0.5 * math.atan2(2 * p01, p00 - p11)  # direction of the larger eigenvalue's eigenvector
    out[0] = 1.0
    out[1], out[2] = u, v
    out[3], out[4] = math.sqrt(-kk / w0), math.sqrt(-kk / w1)
    out[5] = (math.degrees(phi) + 90.0) % 180.0
    return out


def fit_ellipse_direct(pts: np.ndarray) -> Ellipse | None:
    """Fitzgibbon's direct least-squares ellipse of points (N, 2), in float64.

    Minimises the algebraic distance ``Σ (aᵀ d_i)²`` of ``d = [x², xy, y², x, y, 1]`` under the
    ellipse constraint ``4 a c − b² = 1`` (Fitzgibbon, Pilu & Fisher 1999), in the numerically
    stable block form of Halíř & Flusser 1998, on points centred and scaled to unit RMS radius.
    (``cv2.fitEllipseDirect`` is the same estimator, but computes in float32.)
    None for fewer than 5 points or a degenerate (collinear, non-finite, non-elliptic) set.
    """
    pts = np.ascontiguousarray(pts, float).reshape(-1, 2)
    if len(pts) < 5 or not np.all(np.isfinite(pts)):
        return None
    try:
        ok, u, v, a, b, ang = _direct_fit_kernel(pts)
    except (ValueError, np.linalg.LinAlgError):
        ok = -1.0
    if ok == 0:
        return None
    if ok > 0:
        if not all(np.isfinite([u, v, a, b])) or b <= 1e-9 * math.sqrt(float(np.mean(np.sum((pts - pts.mean(0)) ** 2, 1)))):
            return None
        return Ellipse(float(u), float(v), float(a), float(b), float(ang))
    return _fit_ellipse_direct_numpy(pts)


def _fit_ellipse_direct_numpy(pts: np.ndarray) -> Ellipse | None:
    mu = pts.mean(axis=0)
    q = pts - mu
    scale = math.sqrt(float(np.mean(np.sum(q * q, axis=1))))
    if scale <= 0:
        return None
    q = q / scale
    x, y = q[:, 0], q[:, 1]
    D1 = np.column_stack([x * x, x * y, y * y])
    D2 = np.column_stack([x, y, np.ones_like(x)])
    S1, S2, S3 = D1.T @ D1, D1.T @ D2, D2.T @ D2
    try:
        T = -sym_inverse(S3) @ S2.T
        M = S1 + S2 @ T
        M = np.array([M[2] / 2.0, -M[1], M[0] / 2.0])  # C1⁻¹ M
        w, V = np.linalg.eig(M)
    except np.linalg.LinAlgError:
        return None
    V = np.real(V)
    cond = 4.0 * V[0] * V[2] - V[1] ** 2
    ok = np.nonzero(cond > 0)[0]
    if len(ok) == 0:
        return None
    a1 = V[:, ok[0]]
    a, b, c = a1
    d, e, f = T @ a1
    C = np.array([[a, b / 2, d / 2], [b / 2, c, e / 2], [d / 2, e / 2, f]])
    # back to pixels: q = (p − mu)/scale, so p̃ᵀ Hᵀ C H p̃ with H mapping p̃ to q̃
    H = np.array([[1 / scale, 0, -mu[0] / scale], [0, 1 / scale, -mu[1] / scale], [0, 0, 1]])
    el = conic_to_ellipse(H.T @ C @ H)
    if el is None or not all(np.isfinite([el.u, el.v, el.a, el.b])) or el.b <= 1e-9 * scale:
        return None
    return el


def ellipse_from_moments(pts: np.ndarray) -> Ellipse | None:
    """Ellipse of a uniformly filled region from its point samples (N, 2): centre = mean,
    semi-axes = 2·sqrt(eigenvalues of the covariance Σ) (a filled ellipse has Σ = diag(a², b²)/4).
    This is the paper's cluster ellipse (Sec. III-B-2, Σ_j), applied to a filled mask."""
    pts = np.asarray(pts, float).reshape(-1, 2)
    if len(pts) < 5:
        return None
    mu = pts.mean(axis=0)
    S = np.cov((pts - mu).T, bias=True)
    w, V = np.linalg.eigh(S)
    if w[0] <= 0:
        return None
    major = V[:, 1]
    return Ellipse(float(mu[0]), float(mu[1]), float(2 * np.sqrt(w[1])), float(2 * np.sqrt(w[0])),
                   math.degrees(math.atan2(major[1], major[0])) % 180.0)


def farthest_per_angle(pts: np.ndarray, centre: np.ndarray, n_bins: int) -> np.ndarray:
    """For each of ``n_bins`` angular sectors about ``centre``, the point farthest from it:
    the outline of a region whose interior may have holes."""
    rel = pts - centre
    ang = np.arctan2(rel[:, 1], rel[:, 0])
    r2 = rel[:, 0] ** 2 + rel[:, 1] ** 2
    b = np.floor((ang + np.pi) / (2 * np.pi) * n_bins).astype(np.int64) % n_bins
    order = np.lexsort((-r2, b))
    bs = b[order]
    first = np.r_[True, bs[1:] != bs[:-1]]
    return pts[order][first]


# Abramowitz & Stegun 4.4.49: atan t ≈ t (a1 + a3 t² + a5 t⁴ + a7 t⁶ + a9 t⁸), |error| < 1.2e-5 rad on
# [0, 1] (with these 7-digit coefficients)
_ATAN_A = (0.9998660, -0.3302995, 0.1801410, -0.0851330, 0.0208351)
# Sector positions closer than this [sectors] to a boundary are recomputed with atan2: with at
# most 120 sectors, 1e-3 sectors is ≥ 5.2e-5 rad, over 4 times the polynomial's error.
_SECTOR_GUARD = 1e-3


@numba.njit(cache=True)
def _angle_sector(rx: float, ry: float, n_bins: int) -> int:
    """Sector ``⌊(atan2(ry, rx) + π) / 2π · n_bins⌋`` (mod ``n_bins``) of an offset, exactly as
    with ``math.atan2``, at a fraction of its cost: the angle from a polynomial arctangent of
    the octant's slope ``min(|rx|, |ry|) / max(|rx|, |ry|)`` (error < 1.2e-5 rad), decided by it
    when it lies farther than ``_SECTOR_GUARD`` sectors from a boundary, else by ``atan2``."""
    ax, ay = abs(rx), abs(ry)
    if ax > 0.0 and ay > 0.0 and n_bins <= 120:
        if ax >= ay:
            t = ay / ax
        else:
            t = ax / ay
        t2 = t * t
        a = t * (_ATAN_A[0] + t2 * (_ATAN_A[1] + t2 * (_ATAN_A[2] + t2 * (_ATAN_A[3] + t2 * _ATAN_A[4]))))
        if ay > ax:
            a = 0.5 * math.pi - a
        if rx < 0.0:
            a = math.pi - a
        if ry < 0.0:
            a = -a
        pos = (a + math.pi) / (2 * math.pi) * n_bins
        b = np.int64(pos)
        frac = pos - b
        if _SECTOR_GUARD < frac < 1.0 - _SECTOR_GUARD:
            return b % n_bins
    ang = math.atan2(ry, rx)
    b = np.int64((ang + np.pi) / (2 * np.pi) * n_bins)  # ≥ 0: truncation is the floor
    if b >= n_bins:  # ang = π exactly
        b -= n_bins
    return b


@numba.njit(cache=True)
def _farthest_per_angle_index(pts: np.ndarray, cx: float, cy: float, n_bins: int, r2_min: float = -1.0) -> np.ndarray:
    """Indices into ``pts`` of :func:`farthest_per_angle`'s points, in sector order (the first
    of equally far points, as the stable sort there). Points closer than ``sqrt(r2_min)`` are
    passed over: a sector whose farthest point is that close then has no entry."""
    best = np.full(n_bins, -1.0)
    idx = np.full(n_bins, -1, np.int64)
    for i in range(pts.shape[0]):
        rx = pts[i, 0] - cx
        ry = pts[i, 1] - cy
        r2 = rx * rx + ry * ry
        if r2 < r2_min:
            continue
        b = _angle_sector(rx, ry, n_bins)
        if r2 > best[b]:
            best[b] = r2
            idx[b] = i
    return idx[idx >= 0]


@numba.njit(cache=True)
def _envelope_kernel(pts, cx, cy, radius0, n_bins, n_iter, tol_px, tol_rel, min_points):
    """:func:`fit_ellipse_envelope`'s iterations, compiled: ``(status, ellipse (u, v, a, b,
    angle_deg), rim indices)``; status 1 = fitted, 0 = none, −1 = the direct fit needs the
    numpy path (complex eigenvalues)."""
    ell = np.zeros(5)
    prev = np.zeros(0, np.int64)
    have = False
    for it in range(n_iter):
        # A sector whose farthest point is dropped below needs no points that close to the centre.
        # First pass: those within 0.75 radius0 (less a relative 1e-9 for the rounding of hypot).
        # Later passes, about the fitted centre: at distance r ≤ ρ b inside the ellipse the conic
        # f = dᵀ M d − 1 has |f| ≥ 1 − ρ² and |∇f| = 2 |M d| ≤ 2 ρ / b, so the Sampson distance is
        # at least (1 − ρ²) b / (2ρ); ρ is the root where that equals τ (widened by 1e-6).
        if not have:
            r2_min = (0.75 * radius0) ** 2 * (1.0 - 1e-9)
        else:
            tau_w = (tol_px + tol_rel * ell[2]) * (1.0 + 1e-6) + 1e-6
            q = tau_w / ell[3]
            rho = (math.sqrt(q * q + 1.0) - q) * (1.0 - 1e-6)
            r2_min = (rho * ell[3]) ** 2 * (1.0 - 1e-9) if rho > 0.0 else -1.0
        sel = _farthest_per_angle_index(pts, cx, cy, n_bins, r2_min)
        keep = np.zeros(len(sel), np.bool_)
        if not have:
            for i in range(len(sel)):
                keep[i] = math.hypot(pts[sel[i], 0] - cx, pts[sel[i], 1] - cy) > 0.75 * radius0
        else:
            A, B, C, D, E, F = _conic_coeffs(ell[0], ell[1], ell[2], ell[3], math.radians(ell[4]))
            tau = tol_px + tol_rel * ell[2]
            for i in range(len(sel)):
                x, y = pts[sel[i], 0], pts[sel[i], 1]
                gx = A * x + B * y + D
                gy = B * x + C * y + E
                f = gx * x + gy * y + (D * x + E * y + F)
                g = max(2.0 * math.sqrt(gx * gx + gy * gy), 1e-12)
                keep[i] = abs(f / g) < tau
        sel = sel[keep]
        if len(sel) < min_points:
            return 0, ell, prev
        if have and len(sel) == len(prev) and np.all(sel == prev):
            break  # the same rim points as the last pass: the same fit, a fixed point
        cand = np.empty((len(sel), 2))
        for i in range(len(sel)):
            cand[i, 0], cand[i, 1] = pts[sel[i], 0], pts[sel[i], 1]
        r = _direct_fit_kernel(cand)
        if r[0] < 0:
            return -1, ell, prev
        if r[0] == 0 or not (np.isfinite(r[1]) and np.isfinite(r[2]) and np.isfinite(r[3]) and np.isfinite(r[4])):
            return 0, ell, prev
        mx, my = 0.0, 0.0
        for i in range(len(cand)):
            mx += cand[i, 0]
            my += cand[i, 1]
        mx /= len(cand)
        my /= len(cand)
        ss = 0.0
        for i in range(len(cand)):
            ss += (cand[i, 0] - mx) ** 2 + (cand[i, 1] - my) ** 2
        if r[4] <= 1e-9 * math.sqrt(ss / len(cand)):
            return 0, ell, prev
        ell = r[1:].copy()
        prev = sel
        have = True
        cx, cy = ell[0], ell[1]
    return 1, ell, prev


def fit_ellipse_envelope(
    pts: np.ndarray, centre0: np.ndarray, radius0: float, n_bins: int = 36, n_iter: int = 4,
    tol_px: float = 1.0, tol_rel: float = 0.06, min_points: int = 8,
) -> tuple[Ellipse, np.ndarray] | None:
    """The outer envelope of a region seen only in patches (a propeller disk whose blades make
    events only where the background behind them has contrast), as an ellipse.

    The farthest point of every angular sector (:func:`farthest_per_angle`) is a rim point
    when the rim is seen in that sector and lies inside the rim otherwise. First pass: the
    sectors whose farthest point is beyond 0.75 ``radius0`` from ``centre0``; then, about the
    fitted centre, the sectors whose farthest point is within ``tol_px + tol_rel·a`` of the
    ellipse (Sampson distance), refitted by the direct least-squares fit (Fitzgibbon).
    Returns the ellipse and the rim points used, or None (too few sectors, degenerate fit).
    """
    pts = np.ascontiguousarray(pts, float).reshape(-1, 2)
    if len(pts) < min_points:
        return None
    c = np.asarray(centre0, float)
    try:
        status, ell, sel = _envelope_kernel(pts, float(c[0]), float(c[1]), float(radius0), int(n_bins), int(n_iter),
                                            float(tol_px), float(tol_rel), int(min_points))
    except (ValueError, np.linalg.LinAlgError):
        status = -1
    if status == 0:
        return None
    if status == 1:
        return Ellipse(*(float(x) for x in ell)), pts[sel]
    return _fit_ellipse_envelope_numpy(pts, c, radius0, n_bins, n_iter, tol_px, tol_rel, min_points)


def _fit_ellipse_envelope_numpy(pts, c, radius0, n_bins, n_iter, tol_px, tol_rel, min_points):
    e = None
    rim = None
    prev = None
    for _ in range(n_iter):
        sel = _farthest_per_angle_index(pts, float(c[0]), float(c[1]), n_bins)
        cand = pts[sel]
        if e is None:
            keep = np.hypot(*(cand - c).T) > 0.75 * radius0
        else:
            res = sampson_distances(e, cand)
            tau = tol_px + tol_rel * e.a
            keep = np.abs(res) < tau
        sel, cand = sel[keep], cand[keep]
        if len(cand) < min_points:
            return None
        if prev is not None and np.array_equal(sel, prev):
            break  # the same rim points as the last pass: the same fit, a fixed point
        e_new = fit_ellipse_direct(cand)
        if e_new is None:
            return None
        e, rim, prev = e_new, cand, sel
        c = np.array([e.u, e.v])
    return e, rim


def fit_ellipse_centre(
    pts: np.ndarray, shape: Ellipse, centre0: np.ndarray, cut: np.ndarray, n_bins: int = 36, n_iter: int = 10,
    tol_px: float = 1.0, tol_rel: float = 0.06, min_points: int = 12, max_outside: float = 0.1,
) -> tuple[Ellipse, np.ndarray, np.ndarray] | None:
    """The centre of an outline of known shape (``shape``'s a, b and angle) from a region seen
    only in part: a propeller disk cut by the image edge, whose envelope there is the edge.

    As :func:`fit_ellipse_envelope`, the farthest point of each angular sector about the
    current centre is the rim's candidate there; candidates flagged in ``cut`` (pixels on the
    image edge, whose sector the edge truncates) are dropped; the first pass keeps those
    beyond 0.75 a, later passes those within ``tol_px + tol_rel·a`` (Sampson distance) times
    6, 3, 2, then 1 (the start, a cut region's centroid, lies several pixels off, too far for
    the final tolerance to find the rim about it). The centre moves by Gauss–Newton on the
    Sampson distances with the shape held (each residual's derivative w.r.t. the centre is
    minus the outline's unit normal there).

    Returns the ellipse, the rim points used and ``JᵀJ`` (2×2; the centre's covariance is
    σ² (JᵀJ)⁻¹ for σ px of rim noise), or None: fewer than ``min_points`` rim points, the
    centre not fixed by them, or more than ``max_outside`` of the region's pixels beyond the
    outline by over 1.5 px (an envelope holds its region; a misplaced one does not). The
    defaults are from validation's cut disks (640x360, hub inside the image): 218 of 259 kept,
    centre error median 0.83 px, max 3.5 px, against 3.4 px median for the region's centroid;
    with 8 points and no outside test, 7 of them were 5–13 px off."""
    pts = np.ascontiguousarray(pts, float).reshape(-1, 2)
    cut = np.asarray(cut, bool).reshape(-1)
    c = np.asarray(centre0, float).copy()
    tau = tol_px + tol_rel * shape.a
    widen = (6.0, 3.0, 2.0)
    e, rim, JtJ = None, None, None
    for it in range(n_iter):
        sel = _farthest_per_angle_index(pts, float(c[0]), float(c[1]), n_bins)
        sel = sel[~cut[sel]]
        cand = pts[sel]
        # the conic form f = [p 1] C [p 1]ᵀ once: √(1 + f) is the radius ratio
        # (ellipse_radius_ratio), f / |∇f| the Sampson distance (sampson_distances)
        P = np.column_stack([cand, np.ones(len(cand))])
        CP = P @ ellipse_to_conic(Ellipse(float(c[0]), float(c[1]), shape.a, shape.b, shape.angle_deg))
        f = np.sum(CP * P, axis=1)
        grad = 2.0 * CP[:, :2]
        g = np.maximum(np.linalg.norm(grad, axis=1), 1e-12)
        r = f / g
        if it == 0:
            keep = np.sqrt(np.maximum(f + 1.0, 0.0)) > 0.75
        else:
            keep = np.abs(r) < tau * (widen[it - 1] if it <= len(widen) else 1.0)
        cand, grad, g, r = cand[keep], grad[keep], g[keep], r[keep]
        if len(cand) < min_points:
            return None
        J = -grad / g[:, None]
        JtJ = J.T @ J
        if np.linalg.eigvalsh(JtJ)[0] < 1e-3 * len(cand):
            return None  # an arc too short to fix the centre across it
        step = -np.linalg.solve(JtJ, J.T @ r)
        c = c + step
        e, rim = Ellipse(float(c[0]), float(c[1]), shape.a, shape.b, shape.angle_deg), cand
        if it > len(widen) and float(np.hypot(*step)) < 1e-3:
            break  # at the final tolerance and no longer moving
    if np.mean(ellipse_radius_ratio(e, pts) > 1.0 + 1.5 / shape.a) > max_outside:
        return None
    return e, rim, JtJ


def ellipse_param_covariance(e: Ellipse, pts: np.ndarray, sigma_px: float) -> np.ndarray:
    """5×5 covariance of ``(u, v, a, b, θ)`` of an ellipse fitted to boundary points with
    independent ``sigma_px`` geometric noise: ``σ² (JᵀJ)⁻¹`` with ``J`` the Jacobian of the
    Sampson distances w.r.t. the parameters (Gauss–Newton at the fit)."""
    pts = np.asarray(pts, float).reshape(-1, 2)
    p0 = e.params()
    steps = np.array([1e-3, 1e-3, 1e-3, 1e-3, 1e-5])
    dP = np.diag(steps)
    f = sampson_distances_batch(conics_from_params(np.vstack([p0 + dP, p0 - dP])), pts)
    J = ((f[:5] - f[5:]) / (2 * steps[:, None])).T
    H = J.T @ J
    H += np.eye(5) * 1e-9 * np.trace(H)
    return sigma_px**2 * sym_inverse(H)


# --------------------------------------------------------------------------- circle from ellipse (G1-G3)


@dataclass(frozen=True)
class CircleSolution:
    """One of the two 3-D circles projecting to an ellipse (camera frame).

    ``normal`` is the unit disk normal oriented towards the camera (``normal · centre < 0``);
    ``centre`` [m] the circle's centre.
    """

    normal: np.ndarray
    centre: np.ndarray


def cone_of_ellipse(camera: CameraConfig, e_ideal: Ellipse) -> np.ndarray:
    """The cone ``Q = Kᵀ C K`` (normalised coordinates) through the camera centre and an ideal-pixel
    ellipse, scaled to unit Frobenius norm."""
    K = camera.K
    Q = K.T @ ellipse_to_conic(e_ideal) @ K
    return Q / np.linalg.norm(Q)


def circles_from_cone(Q: np.ndarray, radius: float) -> list[CircleSolution] | None:
    """The two circles of radius ``radius`` whose image cone is ``Q`` (G1–G3), or None when the
    cone is degenerate (not one negative and two positive eigenvalues up to sign)."""
    Q = 0.5 * (Q + Q.T)
    w, V = np.linalg.eigh(Q)
    if np.sum(w > 0) == 1:  # one positive, two negative: flip the sign
        w, V = -w[::-1], V[:, ::-1]
    if not (w[2] >= w[1] > 0 > w[0]):
        return None
    l1, l2, l3 = w[2], w[1], w[0]
    e1, e3 = V[:, 2], V[:, 0]
    if -l1 * l3 <= 0:
        return None
    s = math.sqrt(max((l1 - l2) / (l1 - l3), 0.0))
    c = math.sqrt(max((l2 - l3) / (l1 - l3), 0.0))
    d = radius * l2 / math.sqrt(-l1 * l3)
    Qinv = (V / w) @ V.T  # from the eigen-decomposition (a LAPACK inverse is slow per call)
    out = []
    for sign in (1.0, -1.0):
        n = sign * s * e1 + c * e3
        m = Qinv @ n
        nm = float(n @ m)
        if abs(nm) < 1e-15:
            return None
        centre = d * m / nm
        if centre[2] < 0:  # the plane on the other side of the camera: same cone, mirrored
            centre = -centre
        normal = n if float(n @ centre) < 0 else -n
        out.append(CircleSolution(normal=normal / np.linalg.norm(normal), centre=centre))
    return out


def circles_from_ellipse(camera: CameraConfig, e_ideal: Ellipse, radius: float) -> list[CircleSolution] | None:
    """Both 3-D circles of known radius projecting to an ideal-pixel ellipse (G1–G3)."""
    if not (e_ideal.b > 0 and np.isfinite(e_ideal.a)):
        return None
    return circles_from_cone(cone_of_ellipse(camera, e_ideal), radius)


def circles_from_params_batch(camera: CameraConfig, params: np.ndarray, radius: float
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`circles_from_ellipse` (G1–G3) for a batch of ideal-pixel ellipses ``(u, v, a, b, θ)``
    (M, 5), vectorised: unit normals (M, 2, 3) and centres (M, 2, 3) of the ``(+, −)`` solutions,
    oriented as there, and a mask (M,) of the ellipses whose cone is non-degenerate."""
    p = np.ascontiguousarray(params, float).reshape(-1, 5)
    return _circles_kernel(p, _camera_constants(camera).K, float(radius))


@numba.njit(cache=True)
def _circles_kernel(p, K, radius):
    M = p.shape[0]
    normals = np.full((M, 2, 3), np.nan)
    centres = np.full((M, 2, 3), np.nan)
    ok = np.zeros(M, np.bool_)
    Ccon = np.empty((3, 3))
    for m in range(M):
        u, v, a, b, th = p[m, 0], p[m, 1], p[m, 2], p[m, 3], p[m, 4]
        if not (a > 0 and b > 0 and np.isfinite(a)):
            continue
        A, B, Cc, D, E, F = _conic_coeffs(u, v, a, b, th)
        Ccon[0, 0], Ccon[0, 1], Ccon[0, 2] = A, B, D
        Ccon[1, 0], Ccon[1, 1], Ccon[1, 2] = B, Cc, E
        Ccon[2, 0], Ccon[2, 1], Ccon[2, 2] = D, E, F
        Q = K.T @ Ccon @ K
        Q = Q / math.sqrt(np.sum(Q * Q))
        Q = 0.5 * (Q + Q.T)
        w, V = np.linalg.eigh(Q)
        if (w[0] > 0) + (w[1] > 0) + (w[2] > 0) == 1:  # one positive, two negative: flip the sign
            w = -w[::-1].copy()
            V = V[:, ::-1].copy()
        l1, l2, l3 = w[2], w[1], w[0]
        if not (l1 >= l2 and l2 > 0 and 0 > l3) or not (-l1 * l3 > 0):
            continue
        sq = math.sqrt(max((l1 - l2) / (l1 - l3), 0.0))
        cq = math.sqrt(max((l2 - l3) / (l1 - l3), 0.0))
        d = radius * l2 / math.sqrt(-l1 * l3)
        Qinv = np.ascontiguousarray(V / w) @ np.ascontiguousarray(V.T)
        good = True
        for j in range(2):
            sign = 1.0 if j == 0 else -1.0
            n = sign * sq * V[:, 2] + cq * V[:, 0]
            mm = Qinv @ n
            nm = n[0] * mm[0] + n[1] * mm[1] + n[2] * mm[2]
            if abs(nm) < 1e-15:
                good = False
                break
            centre = d * mm / nm
            if centre[2] < 0:
                centre = -centre
            if n[0] * centre[0] + n[1] * centre[1] + n[2] * centre[2] >= 0:
                n = -n
            n = n / math.sqrt(n[0] ** 2 + n[1] ** 2 + n[2] ** 2)
            for k in range(3):
                normals[m, j, k] = n[k]
                centres[m, j, k] = centre[k]
        if not good:
            for j in range(2):
                for k in range(3):
                    normals[m, j, k] = np.nan
                    centres[m, j, k] = np.nan
            continue
        ok[m] = True
    return normals, centres, ok


@numba.njit(cache=True)
def _conic_coeffs(u, v, a, b, th):
    """Coefficients ``(A, B, C, D, E, F)`` of the ellipse's conic ``A x² + 2B xy + C y² + 2D x +
    2E y + F = 0`` (centre ``(u, v)``, semi-axes ``a, b``, major axis at ``th`` [rad])."""
    c, s = math.cos(th), math.sin(th)
    ia, ib = 1.0 / a**2, 1.0 / b**2
    A = c * c * ia + s * s * ib
    B = c * s * (ia - ib)
    C = s * s * ia + c * c * ib
    D = -(A * u + B * v)
    E = -(B * u + C * v)
    F = A * u * u + 2.0 * B * u * v + C * v * v - 1.0
    return A, B, C, D, E, F


@numba.njit(cache=True)
def _sampson_into(out, p, pts):
    A, B, C, D, E, F = _conic_coeffs(p[0], p[1], p[2], p[3], p[4])
    for i in range(pts.shape[0]):
        x, y = pts[i, 0], pts[i, 1]
        gx = A * x + B * y + D
        gy = B * x + C * y + E
        f = gx * x + gy * y + (D * x + E * y + F)
        out[i] = f / max(2.0 * math.sqrt(gx * gx + gy * gy), 1e-12)


@numba.njit(cache=True)
def _fit_statistics_kernel(p0, rim, sigma_scale, sigma_min, K, radius):
    n = rim.shape[0]
    res = np.empty(n)
    _sampson_into(res, p0, rim)
    rms = math.sqrt(np.mean(res**2))
    sigma = sigma_scale * max(rms, sigma_min)
    steps = np.array([1e-3, 1e-3, 1e-3, 1e-3, 1e-5])
    J = np.empty((n, 5))
    fp = np.empty(n)
    fm = np.empty(n)
    for k in range(5):
        pp = p0.copy()
        pm = p0.copy()
        pp[k] += steps[k]
        pm[k] -= steps[k]
        _sampson_into(fp, pp, rim)
        _sampson_into(fm, pm, rim)
        for i in range(n):
            J[i, k] = (fp[i] - fm[i]) / (2 * steps[k])
    H = J.T @ J
    tr = 0.0
    for k in range(5):
        tr += H[k, k]
    for k in range(5):
        H[k, k] += 1e-9 * tr
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    wmax = max(w.max(), 1e-300)
    for k in range(5):
        w[k] = max(w[k], 1e-12 * wmax)
    cov5 = sigma**2 * (np.ascontiguousarray(V / w) @ np.ascontiguousarray(V.T))
    w2, V2 = np.linalg.eigh(0.5 * (cov5 + cov5.T))
    pts = np.empty((11, 5))
    pts[0] = p0
    for k in range(5):
        st = math.sqrt(5.0 * max(w2[k], 0.0))
        for j in range(5):
            pts[1 + 2 * k, j] = p0[j] + st * V2[j, k]
            pts[2 + 2 * k, j] = p0[j] - st * V2[j, k]
    normals, centres, ok = _circles_kernel(pts, K, radius)
    return rms, cov5, normals, centres, ok


def ellipse_fit_statistics(camera: CameraConfig, e_ideal: Ellipse, rim: np.ndarray, sigma_scale: float,
                           sigma_min_px: float, radius: float):
    """Everything the measurement needs of a fitted outline, in one compiled pass:
    the RMS Sampson distance of the rim points, the parameter covariance
    :func:`ellipse_param_covariance` with ``σ = sigma_scale · max(rms, sigma_min_px)``, and the
    two circle solutions (G1–G3) of the nominal ellipse and of its 10 unscented sigma points
    (:func:`sigma_point_params`, :func:`circles_from_params_batch`).
    Returns ``(rms, cov5, normals (11, 2, 3), centres (11, 2, 3), ok (11,))``."""
    return _fit_statistics_kernel(e_ideal.params(), np.ascontiguousarray(rim, float), float(sigma_scale),
                                  float(sigma_min_px), _camera_constants(camera).K, float(radius))


def sigma_point_params(e_ideal: Ellipse, cov5: np.ndarray) -> np.ndarray:
    """The 2·5+1 unscented sigma points (11, 5) of ellipse parameters: the nominal ellipse, then
    ±sqrt(5·λ) along each eigen-direction of ``cov5``."""
    p0 = e_ideal.params()
    w, V = np.linalg.eigh(0.5 * (cov5 + cov5.T))
    steps = (np.sqrt(5.0 * np.clip(w, 0.0, None)) * V).T  # row k: step along eigenvector k
    pts = np.empty((11, 5))
    pts[0] = p0
    pts[1::2] = p0 + steps
    pts[2::2] = p0 - steps
    return pts


def normal_samples_from_batch(normals: np.ndarray, ok: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per sigma point, the circle solution's normal (of :func:`circles_from_params_batch`) nearest
    ``reference``, the failed sigma points skipped: :func:`circle_normal_samples` for any
    reference, from one batch."""
    nv = normals[ok]
    if len(nv) == 0:
        return np.zeros((0, 3))
    dots = nv @ np.asarray(reference, float)
    pick = np.where(dots[:, 0] >= dots[:, 1], 0, 1)  # max(), which keeps the first of equals
    return nv[np.arange(len(nv)), pick]


def circle_normal_samples(
    camera: CameraConfig, e_ideal: Ellipse, cov5: np.ndarray, radius: float, reference: np.ndarray
) -> np.ndarray:
    """Normals (2·5+1, 3) of sigma-point ellipses (unscented spread of ``cov5`` along its
    eigen-directions, ±sqrt(5·λ)), each taking the solution nearest ``reference``. Row 0 is the
    nominal ellipse. Sigma points whose back-projection fails are skipped."""
    pts = sigma_point_params(e_ideal, cov5)
    normals, _, ok = circles_from_params_batch(camera, pts, radius)
    return normal_samples_from_batch(normals, ok, reference)


@numba.njit(cache=True)
def _normal_covariance_kernel(normals, ok, n, floor_rad):
    """:func:`normal_samples_from_batch` for reference ``n``, each sample turned to ``n``'s side,
    then :func:`unit_vector_covariance` about ``n``: one compiled pass."""
    nn = math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    m = n / nn
    P = np.eye(3)
    for a in range(3):
        for b in range(3):
            P[a, b] -= m[a] * m[b]
    C = np.zeros((3, 3))
    count = 0
    first = True
    for i in range(normals.shape[0]):
        if not ok[i]:
            continue
        d0 = normals[i, 0, 0] * n[0] + normals[i, 0, 1] * n[1] + normals[i, 0, 2] * n[2]
        d1 = normals[i, 1, 0] * n[0] + normals[i, 1, 1] * n[1] + normals[i, 1, 2] * n[2]
        j = 0 if d0 >= d1 else 1
        dot = d0 if j == 0 else d1
        sgn = 1.0 if dot >= 0 else -1.0
        if first:  # the nominal point: not a spread sample
            first = False
            continue
        d = np.empty(3)
        for a in range(3):
            d[a] = 0.0
            for b in range(3):
                d[a] += (sgn * normals[i, j, b] - m[b]) * P[b, a]
        for a in range(3):
            for b in range(3):
                C[a, b] += d[a] * d[b]
        count += 1
    if count > 0:
        C /= count
    return C + P * floor_rad**2


def normal_covariance_from_batch(normals: np.ndarray, ok: np.ndarray, n: np.ndarray, floor_rad: float) -> np.ndarray:
    """Unscented covariance of the circle normal nearest ``n`` from a sigma-point batch
    (:func:`circles_from_params_batch`): the samples of :func:`normal_samples_from_batch`, each
    turned to ``n``'s side, spread as :func:`unit_vector_covariance`."""
    return _normal_covariance_kernel(normals, ok, np.ascontiguousarray(n, float), float(floor_rad))


def unit_vector_covariance(samples: np.ndarray, mean: np.ndarray, floor_rad: float) -> np.ndarray:
    """3×3 covariance, in the tangent plane of ``mean``, of the unscented sigma-point normals
    ``samples[1:]`` (equal weights; ``samples[0]`` is the nominal point), plus an isotropic
    tangent floor ``floor_rad²``. Rank 2: no variance along ``mean``."""
    mean = mean / np.linalg.norm(mean)
    P = np.eye(3) - np.outer(mean, mean)
    spread = np.asarray(samples, float)[1:]
    if len(spread) == 0:
        return P * floor_rad**2
    d = (spread - mean) @ P
    return d.T @ d / len(spread) + P * floor_rad**2


# --------------------------------------------------------------------------- depth from span (G4, G5)


def span_depth(focal_px: float, diagonal_m: float, span_px: float) -> float:
    """The paper's monocular depth ``Z = f · D / d`` (G4)."""
    return focal_px * diagonal_m / span_px if span_px > 0 else math.nan


def span_depth_sigma(depth_m: float, focal_px: float, diagonal_m: float, sigma_span_px: float) -> float:
    """``σ_Z = Z² σ_d / (f D)`` (G5): first-order noise of (G4) for span noise ``σ_d``."""
    return depth_m**2 * sigma_span_px / (focal_px * diagonal_m)


def quad_diagonals(uv: np.ndarray) -> tuple[tuple[int, int], tuple[int, int]]:
    """Index pairs of the two diagonals of 4 image points: the pairing whose segments are
    longest in sum (for a convex quadrilateral the diagonals beat either pair of opposite
    sides, by the triangle inequality)."""
    uv = np.asarray(uv, float).tolist()
    pairings = [((0, 2), (1, 3)), ((0, 1), (2, 3)), ((0, 3), (1, 2))]

    def dist(i, j):
        return math.hypot(uv[i][0] - uv[j][0], uv[i][1] - uv[j][1])

    lengths = [dist(a, b) + dist(c, d) for (a, b), (c, d) in pairings]
    return pairings[int(np.argmax(lengths))]


def line_intersection(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray | None:
    """Intersection of the lines p0–p1 and q0–q1 (homogeneous cross products), or None if parallel."""
    (a0, a1), (b0, b1), (c0, c1), (d0, d1) = (tuple(float(v) for v in p) for p in (p0, p1, q0, q1))
    l1 = (a1 - b1, b0 - a0, a0 * b1 - a1 * b0)  # [a, 1] × [b, 1]
    l2 = (c1 - d1, d0 - c0, c0 * d1 - c1 * d0)
    x = (l1[1] * l2[2] - l1[2] * l2[1], l1[2] * l2[0] - l1[0] * l2[2], l1[0] * l2[1] - l1[1] * l2[0])
    if abs(x[2]) < 1e-12 * max(1.0, abs(x[0]), abs(x[1]), abs(x[2])):
        return None
    return np.array([x[0] / x[2], x[1] / x[2]])


@dataclass(frozen=True)
class SpanResult:
    """The paper's span measurement in ideal pixels: centre ``uv`` of the hub quadrilateral
    (the diagonals' intersection — the exact image of the layout centre under perspective —
    or the midpoint of the one diagonal seen), mean diagonal length ``span_px`` and how many
    diagonals it averages."""

    centre_uv: np.ndarray
    span_px: float
    n_diagonals: int


def hub_span(hubs_ideal: np.ndarray) -> SpanResult | None:
    """Span and centre from 3 or 4 ideal-pixel hub centres, or None with fewer.

    With 3 hubs, the longest pair is the one diagonal seen (a square's diagonal is √2 times
    its side)."""
    hubs = np.asarray(hubs_ideal, float).reshape(-1, 2)
    if len(hubs) == 4:
        (a, b), (c, d) = quad_diagonals(hubs)
        centre = line_intersection(hubs[a], hubs[b], hubs[c], hubs[d])
        if centre is None:
            centre = hubs.mean(axis=0)
        span = 0.5 * (np.linalg.norm(hubs[a] - hubs[b]) + np.linalg.norm(hubs[c] - hubs[d]))
        return SpanResult(centre, float(span), 2)
    if len(hubs) == 3:
        pairs = [(0, 1), (0, 2), (1, 2)]
        a, b = max(pairs, key=lambda p: np.linalg.norm(hubs[p[0]] - hubs[p[1]]))
        return SpanResult(0.5 * (hubs[a] + hubs[b]), float(np.linalg.norm(hubs[a] - hubs[b])), 1)
    return None


def span_position_camera(camera: CameraConfig, hubs_ideal: np.ndarray, diagonal_m: float) -> np.ndarray | None:
    """Camera-frame target centre from the span: ``Z = f D / d`` (G4) and ``P = Z K⁻¹ ũ``."""
    sr = hub_span(hubs_ideal)
    if sr is None or sr.span_px <= 0:
        return None
    Z = span_depth(camera.focal_px, diagonal_m, sr.span_px)
    xy = normalized_from_ideal(camera, sr.centre_uv)[0]
    return np.array([xy[0] * Z, xy[1] * Z, Z])


def sym_inverse(H: np.ndarray) -> np.ndarray:
    """Inverse of a small symmetric positive-definite matrix by its eigen-decomposition
    (eigenvalues clipped at 1e-12 of the largest); LAPACK's general inverse is needlessly
    slow per call on a busy machine."""
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    w = np.maximum(w, 1e-12 * max(float(w.max()), 1e-300))
    return (V / w) @ V.T


def numeric_jacobian(f, x: np.ndarray, step: float) -> np.ndarray:
    """Central-difference Jacobian of a vector function ``f`` at ``x``."""
    x = np.asarray(x, float)
    f0 = np.asarray(f(x), float)
    J = np.empty((f0.size, x.size))
    for k in range(x.size):
        dx = np.zeros_like(x)
        dx.flat[k] = step
        J[:, k] = (np.asarray(f(x + dx), float) - np.asarray(f(x - dx), float)).ravel() / (2 * step)
    return J


def span_position_covariance(
    camera: CameraConfig, hubs_ideal: np.ndarray, diagonal_m: float, sigma_px: float | np.ndarray
) -> np.ndarray:
    """3×3 camera-frame covariance of :func:`span_position_camera` for independent ``sigma_px``
    noise (one value, or one per hub) on every hub coordinate: ``J diag(σ²) Jᵀ`` with J the Jacobian w.r.t. the hub pixels. Its
    lateral part is ``≈ Z σ/f`` and its depth part ``≈ Z² σ/(f D)`` (G5), along the ray."""
    hubs = np.asarray(hubs_ideal, float).reshape(-1, 2)
    J = numeric_jacobian(lambda h: span_position_camera(camera, h.reshape(-1, 2), diagonal_m), hubs.ravel(), 1e-3)
    s2 = np.repeat(np.broadcast_to(np.asarray(sigma_px, float), (len(hubs),)) ** 2, 2)
    return (J * s2) @ J.T


# --------------------------------------------------------------------------- planar PnP on the hubs (G6)


@dataclass(frozen=True)
class PnPSolution:
    """``T_camera_body`` of one planar-PnP solution and its RMS reprojection error [px]."""

    R: np.ndarray
    t: np.ndarray
    rms_px: float

    @property
    def bz_camera(self) -> np.ndarray:
        return self.R[:, 2]


def solve_planar_pnp(camera: CameraConfig, hubs_uv: np.ndarray, hubs_body: np.ndarray) -> list[PnPSolution]:
    """Both IPPE solutions (``cv2.solvePnPGeneric(..., SOLVEPNP_IPPE)``) for ≥ 4 coplanar
    body points seen at distorted pixels ``hubs_uv``, best reprojection first; [] on failure."""
    uv = np.asarray(hubs_uv, float).reshape(-1, 1, 2)
    X = np.asarray(hubs_body, float).reshape(-1, 3)
    if len(uv) < 4:
        return []
    # The points are solved on the plane z = 0 of a frame shifted by their mean height, and the
    # shift is put back (OpenCV's IPPE re-fits the plane itself and may hand back the plane's
    # mirror image for points off z = 0).
    zm = float(X[:, 2].mean())
    X0 = X - np.array([0.0, 0.0, zm])
    try:
        cc = _camera_constants(camera)
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(X0.reshape(-1, 1, 3), uv, cc.K, cc.dist, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        return []
    out = []
    for k in range(n):
        R, _ = cv2.Rodrigues(rvecs[k])
        t = tvecs[k].ravel().astype(float) - zm * R[:, 2]
        out.append(PnPSolution(R=R, t=t, rms_px=float(np.ravel(errs)[k])))
    return sorted(out, key=lambda s: s.rms_px)


def refine_pnp(camera: CameraConfig, sol: PnPSolution, hubs_uv: np.ndarray, hubs_body: np.ndarray) -> PnPSolution:
    """Levenberg–Marquardt refinement of a PnP solution on the reprojection error."""
    rvec, _ = cv2.Rodrigues(sol.R)
    rvec, tvec = cv2.solvePnPRefineLM(
        np.asarray(hubs_body, float).reshape(-1, 1, 3), np.asarray(hubs_uv, float).reshape(-1, 1, 2),
        camera.K, camera.dist_coeffs, rvec.copy(), sol.t.reshape(3, 1).copy(),
    )
    R, _ = cv2.Rodrigues(rvec)
    proj, _ = cv2.projectPoints(np.asarray(hubs_body, float), rvec, tvec, camera.K, camera.dist_coeffs)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - np.asarray(hubs_uv, float).reshape(-1, 2)) ** 2, 1))))
    return PnPSolution(R=R, t=tvec.ravel().astype(float), rms_px=rms)


def _pose_residual(camera: CameraConfig, sol: PnPSolution, X: np.ndarray):
    def residual(xi: np.ndarray) -> np.ndarray:
        dR, _ = cv2.Rodrigues(xi[:3])
        return project_points(camera, X @ (dR @ sol.R).T + (sol.t + xi[3:])).ravel()
    return residual


def _pose_residual_and_jacobian(camera: CameraConfig, R: np.ndarray, t: np.ndarray, X: np.ndarray
                                ) -> tuple[np.ndarray, np.ndarray]:
    """Distorted projections (2N,) of body points ``X`` under ``(R, t)`` and their Jacobian
    (2N, 6) w.r.t. the pose perturbation ``ξ = (δθ, δt)`` of :func:`pnp_covariance`: with
    ``Y = R X + t``, ``δY = −[R X]× δθ + δt``, chained with the lens Jacobian ``∂uv/∂Y``
    (``cv2.projectPoints``' derivative w.r.t. a translation, at the identity pose)."""
    RX = X @ R.T
    cc = _camera_constants(camera)
    if cc.brown5 is not None:
        uv, Jy = _project_translation_jacobian_kernel(np.ascontiguousarray(RX + t), camera.fx, camera.fy,
                                                      camera.cx, camera.cy, cc.brown5)
    else:
        uv, jac = cv2.projectPoints(RX + t, np.zeros(3), np.zeros(3), cc.K, cc.dist)
        Jy = jac[:, 3:6].reshape(-1, 2, 3)  # ∂uv_i/∂Y_i
    skew = np.zeros((len(X), 3, 3))  # [R X]×
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -RX[:, 2], RX[:, 1], -RX[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = RX[:, 2], -RX[:, 1], RX[:, 0]
    J = np.concatenate([-Jy @ skew, Jy], axis=2).reshape(-1, 6)
    return uv.ravel(), J


def _apply_pose_step(sol: PnPSolution, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dR, _ = cv2.Rodrigues(xi[:3])
    return dR @ sol.R, sol.t + xi[3:]


@numba.njit(cache=True)
def _rodrigues(r):
    """Rotation matrix ``exp([r]×)`` of a rotation vector (Rodrigues' formula, as ``cv2.Rodrigues``):
    ``R = cos θ I + (1 − cos θ) r̂ r̂ᵀ + sin θ [r̂]×``, θ = |r|; the identity below machine epsilon."""
    theta = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    R = np.eye(3)
    if theta < 2.220446049250313e-16:
        return R
    c, s = math.cos(theta), math.sin(theta)
    c1 = 1.0 - c
    itheta = 1.0 / theta if theta else 0.0
    x, y, z = r[0] * itheta, r[1] * itheta, r[2] * itheta
    R[0, 0], R[0, 1], R[0, 2] = c + c1 * x * x, c1 * x * y - s * z, c1 * x * z + s * y
    R[1, 0], R[1, 1], R[1, 2] = c1 * x * y + s * z, c + c1 * y * y, c1 * y * z - s * x
    R[2, 0], R[2, 1], R[2, 2] = c1 * x * z - s * y, c1 * y * z + s * x, c + c1 * z * z
    return R


@numba.njit(cache=True)
def _pose_residual_jacobian_kernel(R, t, X, fx, fy, cx, cy, k):
    """:func:`_pose_residual_and_jacobian` compiled (five-coefficient lens model): projections
    (2N,) and the Jacobian (2N, 6) ``[−∂uv/∂Y [R X]×, ∂uv/∂Y]`` w.r.t. ``ξ = (δθ, δt)``."""
    n = X.shape[0]
    RX = np.empty((n, 3))
    Y = np.empty((n, 3))
    for i in range(n):
        for a in range(3):
            RX[i, a] = R[a, 0] * X[i, 0] + R[a, 1] * X[i, 1] + R[a, 2] * X[i, 2]
            Y[i, a] = RX[i, a] + t[a]
    uv, Jy = _project_translation_jacobian_kernel(Y, fx, fy, cx, cy, k)
    J = np.empty((2 * n, 6))
    proj = np.empty(2 * n)
    for i in range(n):
        px, py, pz = RX[i, 0], RX[i, 1], RX[i, 2]
        for r in range(2):
            j0, j1, j2 = Jy[i, r, 0], Jy[i, r, 1], Jy[i, r, 2]
            row = 2 * i + r
            proj[row] = uv[i, r]
            # −Jy [p]×, [p]× = [[0, −pz, py], [pz, 0, −px], [−py, px, 0]]
            J[row, 0] = -(j1 * pz - j2 * py)
            J[row, 1] = -(-j0 * pz + j2 * px)
            J[row, 2] = -(j0 * py - j1 * px)
            J[row, 3], J[row, 4], J[row, 5] = j0, j1, j2
    return proj, J


@numba.njit(cache=True)
def _sym_inverse_kernel(H):
    """:func:`sym_inverse` compiled."""
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    wmax = max(w.max(), 1e-300)
    for i in range(len(w)):
        w[i] = max(w[i], 1e-12 * wmax)
    return np.ascontiguousarray(V / w) @ np.ascontiguousarray(V.T)


@numba.njit(cache=True)
def _refine_pnp_kernel(R, t, X, uv, w, n_iter, fx, fy, cx, cy, k):
    """:func:`refine_pnp_weighted`'s Gauss–Newton iterations compiled: ``(R, t, rms_px)``."""
    proj, J = _pose_residual_jacobian_kernel(R, t, X, fx, fy, cx, cy, k)
    cost = np.sum(((proj - uv) * w) ** 2)
    for _ in range(n_iter):
        r = (proj - uv) * w
        Jw = J * w.reshape(-1, 1)
        H = Jw.T @ Jw
        tr = 0.0
        for a in range(6):
            tr += H[a, a]
        for a in range(6):
            H[a, a] += 1e-9 * tr
        step = -(_sym_inverse_kernel(H) @ (Jw.T @ r))
        dR = _rodrigues(step[:3])
        R_new = dR @ R
        t_new = t + step[3:]
        proj_new, J_new = _pose_residual_jacobian_kernel(R_new, t_new, X, fx, fy, cx, cy, k)
        cost_new = np.sum(((proj_new - uv) * w) ** 2)
        change = abs(cost - cost_new)
        R, t, proj, J, cost = R_new, t_new, proj_new, J_new, cost_new
        if math.sqrt(np.sum(step * step)) < 1e-10 or change <= 1e-12 * cost:
            break  # converged: no further iteration (each costs a projection)
    d = proj - uv
    rms = math.sqrt(np.sum(d * d) / (len(d) // 2))
    return R, t, rms


def refine_pnp_weighted(
    camera: CameraConfig, sol: PnPSolution, hubs_uv: np.ndarray, hubs_body: np.ndarray,
    sigma_px: np.ndarray, n_iter: int = 8,
) -> PnPSolution:
    """Gauss–Newton on the reprojection error whitened by each point's 1σ (a hub known only to
    a few pixels counts for little), pose perturbed as in :func:`pnp_covariance`."""
    X = np.asarray(hubs_body, float).reshape(-1, 3)
    uv = np.asarray(hubs_uv, float).ravel()
    w = 1.0 / np.repeat(np.broadcast_to(np.asarray(sigma_px, float), (len(X),)), 2)
    cc = _camera_constants(camera)
    if cc.brown5 is not None:
        R, t, rms = _refine_pnp_kernel(np.ascontiguousarray(sol.R, float), np.ascontiguousarray(sol.t, float),
                                       np.ascontiguousarray(X), np.ascontiguousarray(uv), w, int(n_iter),
                                       camera.fx, camera.fy, camera.cx, camera.cy, cc.brown5)
        return PnPSolution(R=R, t=t, rms_px=float(rms))
    R, t = sol.R, sol.t
    proj, J = _pose_residual_and_jacobian(camera, R, t, X)
    cost = float(np.sum(((proj - uv) * w) ** 2))
    for _ in range(n_iter):
        r = (proj - uv) * w
        Jw = J * w[:, None]
        H = Jw.T @ Jw
        step = -sym_inverse(H + np.eye(6) * 1e-9 * np.trace(H)) @ (Jw.T @ r)
        dR, _ = cv2.Rodrigues(step[:3])
        R_new, t_new = dR @ R, t + step[3:]
        proj_new, J_new = _pose_residual_and_jacobian(camera, R_new, t_new, X)
        cost_new = float(np.sum(((proj_new - uv) * w) ** 2))
        change = abs(cost - cost_new)
        R, t, proj, J, cost = R_new, t_new, proj_new, J_new, cost_new
        if np.linalg.norm(step) < 1e-10 or change <= 1e-12 * cost:
            break  # converged: no further iteration (each costs a projection)
    rms = float(np.sqrt(np.mean(np.sum((proj - uv).reshape(-1, 2) ** 2, axis=1))))
    return PnPSolution(R=R, t=t, rms_px=rms)


def pnp_pose_covariance(
    camera: CameraConfig, sol: PnPSolution, hubs_body: np.ndarray, sigma_px: float | np.ndarray
) -> np.ndarray:
    """Covariance (6×6) of the pose ``ξ = (δθ, t)`` of a planar-PnP solution for independent
    ``sigma_px`` pixel noise (one value or one per point): ``Σ_ξ = (Jᵀ W J)⁻¹``,
    ``W = diag(σ⁻²)`` (G6), the rotation perturbed on the left in the camera frame,
    ``R ← exp([δθ]×) R``."""
    X = np.asarray(hubs_body, float).reshape(-1, 3)
    w = 1.0 / np.repeat(np.broadcast_to(np.asarray(sigma_px, float), (len(X),)), 2)
    cc = _camera_constants(camera)
    if cc.brown5 is not None:
        J = _pose_residual_jacobian_kernel(np.ascontiguousarray(sol.R, float), np.ascontiguousarray(sol.t, float),
                                           np.ascontiguousarray(X), camera.fx, camera.fy, camera.cx, camera.cy,
                                           cc.brown5)[1] * w[:, None]
    else:
        J = _pose_residual_and_jacobian(camera, sol.R, sol.t, X)[1] * w[:, None]
    H = J.T @ J
    return sym_inverse(H + np.eye(6) * 1e-12 * np.trace(H))


#: g(x) = −a / (1 + (x / c)^p) of :func:`pnp_range_bias`, fitted by ``bench/pnp_depth_bias.py``.
PNP_RANGE_BIAS_A = 0.62
PNP_RANGE_BIAS_C = 1.27
PNP_RANGE_BIAS_P = 2.7


def pnp_range_bias(tilt_rad, sigma_rel):
    """Expected relative range error E[|t̂|/|t| − 1] of planar PnP (IPPE) on a square layout.

    Near face-on the layout's tilt to the line of sight is poorly observed, so pixel noise
    makes a spurious tilt of order √ρ rad, and a tilted layout images smaller: the range that
    reproduces the hubs' span comes out short. Over tilt θ (between the body z-axis and the
    line of sight), hub noise σ and range, the bias is one curve of x = θ/√ρ,

        E[|t̂|/|t| − 1] = ρ g(θ/√ρ),  g(x) = −a / (1 + (x/c)^p),  ρ = σ / r,

    σ the hubs' 1σ pixel noise, r their mean image distance from their centre [px]; a = 0.62,
    c = 1.27, p = 2.7 from 30 000 Monte Carlo solves (``bench/pnp_depth_bias.py``; the fit is
    within 0.02 ρ of every bin's mean): −0.6 ρ face-on, as large as the solution's own spread
    (0.57 ρ), −0.1 ρ at x = 2, ~0 beyond 30°. Divide the range by (1 + bias) to remove it."""
    rho = np.asarray(sigma_rel, float)
    x = np.abs(np.asarray(tilt_rad, float)) / np.sqrt(rho)
    return -PNP_RANGE_BIAS_A * rho / (1.0 + (x / PNP_RANGE_BIAS_C) ** PNP_RANGE_BIAS_P)


def pnp_covariance_parts(sol: PnPSolution, cov_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """From the pose covariance of :func:`pnp_pose_covariance`: the covariances (camera frame)
    of the body origin ``t`` (3×3) and of ``b_z = R e_z`` (3×3, ``δb_z = δθ × b_z``), and the
    1σ [rad] of the rotation about ``b_z`` (the yaw), ``sqrt(b_zᵀ Σ_θ b_z)``."""
    bz = sol.R[:, 2]
    S = -np.array([[0, -bz[2], bz[1]], [bz[2], 0, -bz[0]], [-bz[1], bz[0], 0]])  # δb = −[b]× δθ
    C_rot = cov_pose[:3, :3]
    return cov_pose[3:, 3:], S @ C_rot @ S.T, float(np.sqrt(max(float(bz @ C_rot @ bz), 0.0)))


def pnp_covariance(
    camera: CameraConfig, sol: PnPSolution, hubs_body: np.ndarray, sigma_px: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Covariances (camera frame) of the body origin ``t`` (3×3) and of ``b_z`` (3×3) for
    independent ``sigma_px`` pixel noise (:func:`pnp_pose_covariance`, :func:`pnp_covariance_parts`)."""
    cov_t, cov_bz, _ = pnp_covariance_parts(sol, pnp_pose_covariance(camera, sol, hubs_body, sigma_px))
    return cov_t, cov_bz


def yaw_in_plane(R_ref_body: np.ndarray) -> float:
    """Heading [rad] of the body x axis in a reference frame, about that frame's z axis."""
    return float(math.atan2(R_ref_body[1, 0], R_ref_body[0, 0]))


# --------------------------------------------------------------------------- unit-vector fusion


def fuse_unit_vectors(a: np.ndarray, Ca: np.ndarray, b: np.ndarray, Cb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Information-weighted fusion of two unit-vector measurements in the tangent plane of ``a``
    (rank-2 covariances), renormalised. Returns the fused unit vector and its covariance."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    P = np.eye(3) - np.outer(a, a)
    U = np.linalg.svd(P)[0][:, :2]  # tangent basis of a
    Ia = sym_inverse(U.T @ Ca @ U)
    Ib = sym_inverse(U.T @ Cb @ U)
    db = U.T @ (b - a)
    C2 = sym_inverse(Ia + Ib)
    x = C2 @ (Ib @ db)
    fused = a + U @ x
    fused /= np.linalg.norm(fused)
    return fused, U @ C2 @ U.T


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Angle [rad] between two vectors (robust near 0 and π)."""
    if len(a) == 3 and len(b) == 3:  # the hot path: plain floats beat numpy on 3-vectors
        a0, a1, a2 = a.tolist() if isinstance(a, np.ndarray) and a.ndim == 1 else (float(a[0]), float(a[1]), float(a[2]))
        b0, b1, b2 = b.tolist() if isinstance(b, np.ndarray) and b.ndim == 1 else (float(b[0]), float(b[1]), float(b[2]))
        cx, cy, cz = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
        return math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), a0 * b0 + a1 * b1 + a2 * b2)
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    return float(math.atan2(np.linalg.norm(np.cross(a, b)), float(a @ b)))
