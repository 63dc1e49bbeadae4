"""The simulated camera: an IMX636 (1280x720, 4.86 µm pixels) behind a 5 mm lens.

f = 5 mm / 4.86 µm ≈ 1030 px; mild barrel distortion (OpenCV k1, k2, p1, p2, k3); mounted
looking down under the observer's FCU (``R_FCU_CAMERA_DOWNWARD``) 6 cm ahead of and 9 cm
below its origin. Other resolutions scale the intrinsics (a binned or cropped sensor).
"""

from __future__ import annotations

import numba
import numpy as np

from ..config import CameraConfig
from ..frames import R_FCU_CAMERA_DOWNWARD, RigidTransform

NATIVE_RESOLUTION = (1280, 720)
_NATIVE = dict(fx=1030.5, fy=1029.2, cx=641.3, cy=358.4)
_DISTORTION = (-0.085, 0.045, 0.0003, -0.0002, 0.0)

T_FCU_CAMERA = RigidTransform(R_FCU_CAMERA_DOWNWARD.copy(), np.array([0.06, 0.0, -0.09]))


def camera_mount(pitch_forward_deg: float = 0.0) -> RigidTransform:
    """The camera under the FCU, its optical axis tilted forward from nadir by ``pitch_forward_deg``.

    0 gives ``T_FCU_CAMERA`` (straight down); a positive tilt turns the axis towards the FCU's
    +x (a rotation about the FCU's y axis), so the image's top looks further ahead.
    """
    if pitch_forward_deg == 0.0:
        return T_FCU_CAMERA
    a = np.deg2rad(pitch_forward_deg)
    R_y = np.array([[np.cos(a), 0.0, -np.sin(a)], [0.0, 1.0, 0.0], [np.sin(a), 0.0, np.cos(a)]])
    return RigidTransform(R_y @ R_FCU_CAMERA_DOWNWARD, T_FCU_CAMERA.t.copy())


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
    """Undistorted normalised ray (x/z, y/z) of every pixel centre, (H, W, 2) float32.

    The inverse of ``project``'s lens model by Newton's method on the distortion, until the ray
    reprojects within 1e-9 px (three or four steps; the same rays as
    ``cv2.undistortPointsIter`` to float32 rounding, in a third of its time).
    """
    k1, k2, p1, p2, k3 = (list(cam.distortion) + [0.0] * 5)[:5]
    return _undistort_grid(cam.width, cam.height, float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy),
                           float(k1), float(k2), float(p1), float(p2), float(k3))


@numba.njit(cache=True)
def _undistort_grid(W, H, fx, fy, cx, cy, k1, k2, p1, p2, k3):
    out = np.empty((H, W, 2), np.float32)
    for v in range(H):
        for u in range(W):
            x0 = (u - cx) / fx
            y0 = (v - cy) / fy
            x, y = x0, y0
            for _ in range(20):
                r2 = x * x + y * y
                rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                drad = k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3)  # d rad / d r2
                ex = x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - x0
                ey = y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - y0
                if (fx * ex) ** 2 + (fy * ey) ** 2 < 1e-18:
                    break
                j11 = rad + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x
                j12 = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
                j21 = j12
                j22 = rad + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x
                det = j11 * j22 - j12 * j21
                x -= (j22 * ex - j12 * ey) / det
                y -= (j11 * ey - j21 * ex) / det
            out[v, u, 0] = x
            out[v, u, 1] = y
    return out
