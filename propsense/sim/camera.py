"""The simulated camera: an IMX636 (1280x720, 4.86 µm pixels) behind a 5 mm lens.

f = 5 mm / 4.86 µm ≈ 1030 px; mild barrel distortion (OpenCV k1, k2, p1, p2, k3); mounted
looking down under the observer's FCU (``R_FCU_CAMERA_DOWNWARD``) 6 cm ahead of and 9 cm
below its origin. Other resolutions scale the intrinsics (a binned or cropped sensor).
"""

from __future__ import annotations

import cv2
import numpy as np

from ..config import CameraConfig
from ..frames import R_FCU_CAMERA_DOWNWARD, RigidTransform

NATIVE_RESOLUTION = (1280, 720)
_NATIVE = dict(fx=1030.5, fy=1029.2, cx=641.3, cy=358.4)
_DISTORTION = (-0.085, 0.045, 0.0003, -0.0002, 0.0)

T_FCU_CAMERA = RigidTransform(R_FCU_CAMERA_DOWNWARD.copy(), np.array([0.06, 0.0, -0.09]))


def default_camera(resolution: tuple[int, int] = NATIVE_RESOLUTION) -> CameraConfig:
    w, h = resolution
    sx, sy = w / NATIVE_RESOLUTION[0], h / NATIVE_RESOLUTION[1]
    return CameraConfig(
        width=int(w), height=int(h), fx=_NATIVE["fx"] * sx, fy=_NATIVE["fy"] * sy,
        cx=(_NATIVE["cx"] + 0.5) * sx - 0.5, cy=(_NATIVE["cy"] + 0.5) * sy - 0.5, distortion=_DISTORTION,
    )


def project(cam: CameraConfig, P_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) of camera-frame points (N, 3) through the distorted lens.

    Returns (uv, in_front); uv is NaN for points at or behind the camera.
    """
    P = np.atleast_2d(np.asarray(P_cam, float))
    z = P[:, 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    x, y = P[:, 0] / zs, P[:, 1] / zs
    k1, k2, p1, p2, k3 = (list(cam.distortion) + [0.0] * 5)[:5]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    uv = np.stack([cam.fx * xd + cam.cx, cam.fy * yd + cam.cy], axis=1)
    uv[~front] = np.nan
    return uv, front


def pixel_rays(cam: CameraConfig) -> np.ndarray:
    """Undistorted normalised ray (x/z, y/z) of every pixel centre, (H, W, 2) float32."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)
    und = cv2.undistortPointsIter(pts, cam.K, cam.dist_coeffs, None, None, criteria)
    return und.reshape(cam.height, cam.width, 2).astype(np.float32)
