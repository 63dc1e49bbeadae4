"""Which tracked propeller is which motor.

The frontend numbers propellers by image quadrant (the paper's IDs 1–4); the estimators need
motor identities (which are right, left, front, rear in the body frame) for the RPM
differential. Yaw is unobservable from the propeller ellipses alone, so the assignment takes a
target heading: the frontend's yaw measurement (planar PnP on the hubs with the spin senses,
passed by :mod:`propsense.estimation`) where there is one, else the observer's own heading (the
paper's leader–follower formation, both vehicles facing the same way). Each propeller's offset from the quadrotor centre in the
image is turned into a horizontal world direction through the camera intrinsics, the
extrinsics ``T_fcu_camera`` and the observer attitude ``R_world_fcu``; the motor whose body
azimuth (rotated by the assumed heading) is nearest is chosen, jointly for all propellers.
Ground truth is never used here (evaluation matches by hub pixels instead).
"""

from __future__ import annotations

import itertools

import numpy as np

from .config import CameraConfig, VehicleConfig


def heading_of(R_world_x: np.ndarray) -> float:
    """Yaw [rad] of a frame's x axis projected on the world's horizontal plane."""
    return float(np.arctan2(R_world_x[1, 0], R_world_x[0, 0]))


def image_offsets_to_world_azimuths(
    uv: np.ndarray, centre_uv: np.ndarray, camera: CameraConfig, R_world_camera: np.ndarray
) -> np.ndarray:
    """Azimuths [rad] in world (ENU, from +x east towards +y north) of image offsets from the centre.

    The offsets are taken on the plane through the centre perpendicular to the optical axis,
    which is exact for the direction when the disk plane is parallel to the image plane and
    off by at most the tilt's foreshortening otherwise.
    """
    uv = np.atleast_2d(np.asarray(uv, float))
    d_cam = np.zeros((len(uv), 3))
    d_cam[:, 0] = (uv[:, 0] - centre_uv[0]) / camera.fx
    d_cam[:, 1] = (uv[:, 1] - centre_uv[1]) / camera.fy
    d_world = d_cam @ R_world_camera.T
    return np.arctan2(d_world[:, 1], d_world[:, 0])


def assign_motors(
    prop_ids: np.ndarray,
    prop_azimuths_world: np.ndarray,
    vehicle: VehicleConfig,
    target_heading: float,
) -> dict[int, int]:
    """Map image propeller ids to motor ids by the best joint azimuth match (exhaustive, ≤ 4!)."""
    motors = vehicle.motors
    motor_az = np.array([np.arctan2(m.position_m[1], m.position_m[0]) for m in motors]) + target_heading
    n = len(prop_ids)
    if n == 0:
        return {}
    cost = np.abs(np.angle(np.exp(1j * (prop_azimuths_world[:, None] - motor_az[None, :]))))
    best, best_cost = None, np.inf
    for perm in itertools.permutations(range(len(motors)), n):
        c = cost[np.arange(n), perm].sum()
        if c < best_cost:
            best, best_cost = perm, c
    return {int(p): motors[j].id for p, j in zip(prop_ids, best)}
