import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lorna_geo.core.camera import Camera, StereoRig

CAM = Camera(640, 480, 500.0, 505.0, 320.5, 239.2, (-0.2, 0.05, 0.001, -0.0005))


def test_project_backproject_round_trip_with_distortion(rng):
    uv = rng.uniform([0, 0], [639, 479], size=(500, 2))
    depth = rng.uniform(1, 100, size=500)
    p = CAM.backproject(uv, depth)
    np.testing.assert_allclose(p[:, 2], depth)
    np.testing.assert_allclose(CAM.project(p), uv, atol=1e-6)


@settings(max_examples=50, deadline=None)
@given(st.floats(-0.5, 0.5), st.floats(-0.4, 0.4))
def test_undistort_inverts_distort(x, y):
    xy = np.array([[x, y]])
    np.testing.assert_allclose(CAM.undistort_normalized(CAM.distort_normalized(xy)), xy, atol=1e-8)


def test_pinhole_projection_matches_K():
    cam = Camera(100, 80, 50, 60, 49.5, 39.5)
    uv = cam.project([[1.0, -2.0, 10.0]])
    np.testing.assert_allclose(uv, [[49.5 + 5.0, 39.5 - 12.0]])
    assert np.isnan(cam.project([[0, 0, -1.0]])).all()


def test_depth_to_points_shape_check():
    cam = Camera(10, 8, 10, 10, 4.5, 3.5)
    d = np.full((8, 10), 5.0)
    d[0, 0] = np.nan
    pts, mask = cam.depth_to_points(d)
    assert pts.shape == (79, 3) and not mask[0, 0]
    with pytest.raises(ValueError, match="10x8"):
        cam.depth_to_points(np.ones((10, 8)))


def test_scaled_keeps_pixel_centre_convention():
    cam = Camera(640, 480, 500, 500, 319.5, 239.5)
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (320, 240)
    assert half.cx == pytest.approx(159.5) and half.fx == pytest.approx(250)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"fx": -1.0}, "fx"),
        ({"fy": 0.0}, "fy"),
        ({"cx": 700.0}, "cx"),
        ({"cy": -3.0}, "cy"),
        ({"width": 0}, "size"),
        ({"dist": (np.nan, 0, 0, 0)}, "dist"),
    ],
)
def test_invalid_camera_is_rejected(kwargs, match):
    base = dict(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        Camera(**base)


def test_dict_round_trip_with_stereo():
    cam = Camera(64, 48, 30, 30, 31.5, 23.5, (0.1, 0, 0, 0), StereoRig(0.1))
    assert Camera.from_dict(cam.to_dict()) == cam
    with pytest.raises(ValueError, match="unknown field"):
        Camera.from_dict({**cam.to_dict(), "fov": 3})
    with pytest.raises(ValueError, match="baseline_m"):
        StereoRig(-0.1)
