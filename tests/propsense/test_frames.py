"""Frame conventions: quaternions, transforms and the paper's yaw-free decomposition."""

import numpy as np

from propsense.frames import (
    R_FCU_CAMERA_DOWNWARD, RigidTransform, bz_from_roll_pitch, quat_multiply, quat_to_rotmat,
    roll_pitch_from_bz, rotmat_from_rpy, rotmat_to_quat, slerp_quat,
)


def test_quaternion_matrix_round_trip_and_product():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = quat_to_rotmat(q)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(quat_to_rotmat(rotmat_to_quat(R)), R, atol=1e-12)
    # Hamilton product composes rotations: R(a ⊗ b) = R(a) R(b)
    np.testing.assert_allclose(quat_to_rotmat(quat_multiply(q[:25], q[25:])), R[:25] @ R[25:], atol=1e-12)


def test_quaternion_scalar_last_convention():
    # 90° about +z: x axis goes to y axis.
    q = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    np.testing.assert_allclose(quat_to_rotmat(q) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_downward_camera_axes():
    # optical axis points down the FCU's -z, image right is the FCU's right (-y), image down is backwards (-x)
    np.testing.assert_allclose(R_FCU_CAMERA_DOWNWARD @ [0, 0, 1], [0, 0, -1])
    np.testing.assert_allclose(R_FCU_CAMERA_DOWNWARD @ [1, 0, 0], [0, -1, 0])
    np.testing.assert_allclose(R_FCU_CAMERA_DOWNWARD @ [0, 1, 0], [-1, 0, 0])
    assert np.isclose(np.linalg.det(R_FCU_CAMERA_DOWNWARD), 1.0)


def test_yaw_free_decomposition_matches_paper_and_inverts():
    # With zero yaw, the decomposition returns the ZYX roll and pitch exactly.
    for roll, pitch in [(0.1, -0.2), (-0.4, 0.3), (0.0, 0.0)]:
        bz = rotmat_from_rpy(roll, pitch, 0.0)[:, 2]
        r, p = roll_pitch_from_bz(bz)
        np.testing.assert_allclose([r, p], [roll, pitch], atol=1e-12)
        np.testing.assert_allclose(bz_from_roll_pitch(r, p), bz, atol=1e-12)


def test_rigid_transform_compose_inverse():
    T_ab = RigidTransform(rotmat_from_rpy(0.1, 0.2, 0.3), np.array([1.0, 2.0, 3.0]))
    T_bc = RigidTransform(rotmat_from_rpy(-0.3, 0.1, 1.0), np.array([-1.0, 0.5, 0.0]))
    p_c = np.array([0.3, -0.2, 5.0])
    np.testing.assert_allclose(T_ab.compose(T_bc).apply(p_c), T_ab.apply(T_bc.apply(p_c)), atol=1e-12)
    np.testing.assert_allclose(T_ab.inverse().apply(T_ab.apply(p_c)), p_c, atol=1e-12)


def test_slerp_midpoint():
    q0 = np.array([0.0, 0.0, 0.0, 1.0])
    q1 = np.array([0.0, 0.0, np.sin(0.5), np.cos(0.5)])  # 1 rad about z
    q = slerp_quat(np.array([0.5]), np.array([0.0, 1.0]), np.stack([q0, q1]))
    np.testing.assert_allclose(q[0], [0, 0, np.sin(0.25), np.cos(0.25)], atol=1e-12)
