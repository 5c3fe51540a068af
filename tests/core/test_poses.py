import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lorna_geo.core import poses as P  # noqa: N812

angles = st.floats(-np.pi, np.pi, allow_nan=False)
coords = st.floats(-1e3, 1e3, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(angles, angles, angles, coords, coords, coords)
def test_inverse_and_compose_are_consistent(a, b, c, x, y, z):
    T = P.make_pose(P.so3_exp([a, b, c]), [x, y, z])
    np.testing.assert_allclose(P.compose(T, P.inverse(T)), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(P.inverse(P.inverse(T)), T, atol=1e-9)
    np.testing.assert_allclose(P.cTw_from_wTc(T), np.linalg.inv(T), atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(angles, angles, angles)
def test_quaternion_round_trip(a, b, c):
    R = P.so3_exp([a, b, c])
    q = P.matrix_to_quat(R)
    assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[3] >= 0
    np.testing.assert_allclose(P.quat_to_matrix(q), R, atol=1e-12)


def test_quaternion_convention_is_xyzw():
    # 90 degrees about z: q = (0, 0, sin 45, cos 45)
    q = np.array([0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    R = P.quat_to_matrix(q)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_nadir_camera_looks_down_with_image_x_east():
    T = P.nadir_wTc([10, 20, 30])
    assert P.is_rotation(T[:3, :3])
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [0, 0, -1])  # optical axis down
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [1, 0, 0])  # image x east
    np.testing.assert_allclose(P.transform_points(T, [[0, 0, 30]]), [[10, 20, 0]])
    T90 = P.nadir_wTc([0, 0, 1], yaw=np.pi / 2)
    np.testing.assert_allclose(T90[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_rotation_angle():
    assert abs(P.rotation_angle_deg(P.so3_exp([0, 0, np.radians(30)])) - 30) < 1e-9
    assert P.rotation_angle_deg(np.eye(3)) == 0.0


def test_zero_quaternion_is_an_error():
    import pytest

    with pytest.raises(ValueError, match="no direction"):
        P.quat_to_matrix([0, 0, 0, 0])
