"""Image propeller ids are mapped to motor ids through the camera geometry, not by guesswork."""

import numpy as np
import pytest

from propsense.config import CameraConfig, Motor, VehicleConfig
from propsense.frames import R_FCU_CAMERA_DOWNWARD, rotmat_from_rpy
from propsense.motors import assign_motors, heading_of, image_offsets_to_world_azimuths

CAMERA = CameraConfig(1280, 720, 1000.0, 1000.0, 640.0, 360.0)
A = 0.177
VEHICLE = VehicleConfig(
    2.0, 1e-5, 1e-7, -1e-3, 1e-3, 0.5, 0.127, 2,
    (Motor(1, (A, -A, 0), "ccw"), Motor(2, (-A, A, 0), "ccw"), Motor(3, (A, A, 0), "cw"), Motor(4, (-A, -A, 0), "cw")),
)


def project_hubs(R_world_body, p_world_body, R_world_camera, p_world_camera):
    hubs_body = np.array([m.position_m for m in VEHICLE.motors])
    p_world = hubs_body @ R_world_body.T + p_world_body
    p_cam = (p_world - p_world_camera) @ R_world_camera  # R_camera_world = R_world_camera^T
    return np.column_stack([CAMERA.fx * p_cam[:, 0] / p_cam[:, 2] + CAMERA.cx, CAMERA.fy * p_cam[:, 1] / p_cam[:, 2] + CAMERA.cy])


@pytest.mark.parametrize("observer_yaw, target_yaw_offset", [(0.0, 0.0), (1.2, 0.2), (-2.5, -0.3), (3.0, 0.6)])
def test_motors_recovered_when_heading_is_close(observer_yaw, target_yaw_offset):
    R_world_fcu = rotmat_from_rpy(0.03, -0.02, observer_yaw)
    R_world_camera = R_world_fcu @ R_FCU_CAMERA_DOWNWARD
    p_cam = np.array([0.0, 0.0, 10.0])
    R_world_body = rotmat_from_rpy(0.2, -0.1, observer_yaw + target_yaw_offset)
    uv = project_hubs(R_world_body, np.array([0.3, -0.2, 5.0]), R_world_camera, p_cam)
    centre = uv.mean(axis=0)
    az = image_offsets_to_world_azimuths(uv, centre, CAMERA, R_world_camera)
    mapping = assign_motors(np.array([11, 12, 13, 14]), az, VEHICLE, heading_of(R_world_fcu))
    assert mapping == {11: 1, 12: 2, 13: 3, 14: 4}


def test_partial_set_of_propellers():
    az = np.array([np.arctan2(-A, A), np.arctan2(A, A)])  # front-right and front-left at heading 0
    assert assign_motors(np.array([7, 8]), az, VEHICLE, 0.0) == {7: 1, 8: 3}
