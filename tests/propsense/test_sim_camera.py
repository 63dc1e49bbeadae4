"""The simulated lens: pixel rays invert the projection; the tilted mount keeps a proper rotation."""

import numpy as np

from propsense.sim.camera import T_FCU_CAMERA, camera_mount, default_camera, pixel_rays, project


def test_pixel_rays_reproject_onto_their_pixel_centres():
    """Undistorted rays go back through the distorted lens to the pixel they came from (float32 rays: 1e-4 px)."""
    for res in ((1280, 720), (320, 180)):
        cam = default_camera(res)
        rays = pixel_rays(cam)
        assert rays.shape == (res[1], res[0], 2)
        P = np.concatenate([rays.reshape(-1, 2).astype(float), np.ones((res[0] * res[1], 1))], axis=1)
        uv, front = project(cam, P)
        v, u = np.mgrid[0:res[1], 0:res[0]]
        assert front.all()
        assert np.abs(uv - np.stack([u.ravel(), v.ravel()], axis=1)).max() < 1e-4
        # the lens really distorts: the corner ray differs from the pinhole one by pixels
        pinhole = (res[0] - 1 - cam.cx) / cam.fx
        assert abs(rays[-1, -1, 0] - pinhole) * cam.fx > 5.0


def test_tilted_mount_points_the_optical_axis_forward_and_down():
    assert camera_mount(0.0) is T_FCU_CAMERA
    T = camera_mount(45.0)
    assert np.allclose(T.R.T @ T.R, np.eye(3)) and np.isclose(np.linalg.det(T.R), 1.0)
    # optical axis (camera z) in the FCU frame: 45 degrees between straight down and forward (+x)
    assert np.allclose(T.R[:, 2], [np.sqrt(0.5), 0.0, -np.sqrt(0.5)])
    assert np.allclose(T.t, T_FCU_CAMERA.t)
