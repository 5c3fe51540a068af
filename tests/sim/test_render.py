"""Renderer: exact depth and geometry on a flat plane, stereo, shadows, noise, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from lorna_geo.core.camera import Camera, StereoRig
from lorna_geo.core.dem import Dem
from lorna_geo.core.poses import inverse, make_pose, nadir_wTc, transform_points
from lorna_geo.sim.render import Renderer, default_camera, right_wTc, stereo_camera, sun_vector
from lorna_geo.sim.terrain import Terrain, albedo_texture


def flat_terrain(size_m: float = 40.0, res: float = 0.1, z: float = 0.0) -> Terrain:
    n = round(size_m / res)
    rng = np.random.default_rng(3)
    return Terrain(Dem(np.full((n, n), z, np.float32), -size_m / 2, -size_m / 2, res),
                   albedo_texture((n, n), rng))


@pytest.fixture(scope="module")
def flat() -> Renderer:
    return Renderer(flat_terrain(z=1.25))


@pytest.mark.parametrize("camera", [
    default_camera(),
    stereo_camera(),
    Camera(320, 240, 300.0, 310.0, 150.2, 121.7, dist=(-0.12, 0.03, 0.001, -0.0005)),
])
@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_flat_plane_depth_exact_and_reprojection(flat, camera, yaw):
    h = 8.0
    wTc = nadir_wTc([0.3, -0.4, 1.25 + h], yaw)
    r = flat.render(camera, wTc)
    assert r.depth.dtype == np.float32 and r.depth.shape == (camera.height, camera.width)
    assert np.all(np.isfinite(r.depth))
    assert np.max(np.abs(r.depth - h)) < 1e-3
    # True hit points re-project to their own pixel centres.
    u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    p_c = transform_points(inverse(wTc), r.points.reshape(-1, 3))
    uv = camera.project(p_c)
    err = np.hypot(uv[:, 0] - u.ravel(), uv[:, 1] - v.ravel())
    assert err.max() < 0.01
    assert np.allclose(r.points[..., 2], 1.25, atol=1e-4)


def test_tilted_camera_depth_is_along_optical_axis(flat):
    cam = default_camera()
    # Camera pitched 20° about its x axis: depth along the axis, not range.
    th = np.radians(20.0)
    Rx = np.array([[1, 0, 0], [0, np.cos(th), -np.sin(th)], [0, np.sin(th), np.cos(th)]])
    wTc = nadir_wTc([0, 0, 11.25]) @ make_pose(Rx, [0, 0, 0])
    r = flat.render(cam, wTc)
    p_c = transform_points(inverse(wTc), r.points.reshape(-1, 3))
    ok = np.isfinite(r.depth.ravel())
    assert ok.mean() > 0.99
    assert np.max(np.abs(p_c[ok, 2] - r.depth.ravel()[ok])) < 1e-3


def test_stereo_right_camera_offset_and_disparity(flat):
    cam = stereo_camera()
    wTc = nadir_wTc([0, 0, 6.25], 0.3)
    left, right = flat.render_stereo(cam, wTc)
    T_r = right_wTc(cam, wTc)
    assert np.allclose(inverse(wTc) @ T_r[:, 3], [0.1, 0, 0, 1])
    assert np.max(np.abs(right.depth - 5.0)) < 1e-3
    # A ground point seen at column x_l in the left image is at x_l − f·b/z in the right.
    p = left.points[240, 320]
    uv_r = cam.project(transform_points(inverse(T_r), p[None]))[0]
    assert abs((320 - uv_r[0]) - 256.0 * 0.1 / 5.0) < 1e-3
    with pytest.raises(ValueError, match="stereo"):
        flat.render_stereo(default_camera(), wTc)
    assert cam.stereo == StereoRig(0.10, "+x") and cam.fx == 256.0


def test_no_hit_is_nan_and_black(flat):
    cam = default_camera()
    # Looking straight up (optical axis = world +z): nothing is hit.
    wTc = make_pose(np.eye(3), [0, 0, 50])
    r = flat.render(cam, wTc)
    assert np.all(np.isnan(r.depth)) and np.all(r.image == 0) and np.all(np.isnan(r.points))


def test_noise_is_seeded(flat):
    cam = default_camera()
    wTc = nadir_wTc([0, 0, 11.25])
    a = flat.render(cam, wTc, np.random.default_rng(7)).image
    b = flat.render(cam, wTc, np.random.default_rng(7)).image
    c = flat.render(cam, wTc).image
    assert np.array_equal(a, b)
    assert 0.5 < np.std(a.astype(float) - c) < 3.0


@pytest.mark.parametrize("shading", ["baked", "per_pixel"])
def test_box_casts_shadow_away_from_sun(shading):
    t = flat_terrain(20.0, 0.1)
    h = np.asarray(t.dem.height)
    t.albedo[:] = 0.3
    h[95:105, 95:105] = 1.0  # 1 m box at the centre
    az, el = 90.0, 30.0  # sun in the east → shadow to the west
    R = Renderer(t, az, el, ambient=0.2, shading=shading, detail_contrast=0.0)
    cam = default_camera()
    r = R.render(cam, nadir_wTc([0, 0, 10.0]))
    # Ground 1 m west of the box (inside the ≈1.7 m shadow) vs 1 m east.
    west = transform_points(inverse(nadir_wTc([0, 0, 10.0])), np.array([[-1.5, 0.0, 0.0]]))
    east = transform_points(inverse(nadir_wTc([0, 0, 10.0])), np.array([[1.5, 0.0, 0.0]]))
    uw, ue = cam.project(west)[0], cam.project(east)[0]
    iw = float(r.image[round(uw[1]), round(uw[0])])
    ie = float(r.image[round(ue[1]), round(ue[0])])
    assert iw < 0.5 * ie
    assert abs(iw / ie - 0.2 / (0.2 + 0.8 * sun_vector(az, el)[2])) < 0.1
    # Without shadows both sides are alike.
    R2 = Renderer(t, az, el, ambient=0.2, shading=shading, shadows=False, detail_contrast=0.0)
    r2 = R2.render(cam, nadir_wTc([0, 0, 10.0]))
    assert abs(float(r2.image[round(uw[1]), round(uw[0])]) - ie) < 3


def test_sun_vector_convention():
    assert np.allclose(sun_vector(0, 0), [0, 1, 0], atol=1e-12)  # north
    assert np.allclose(sun_vector(90, 0), [1, 0, 0], atol=1e-12)  # east
    assert np.allclose(sun_vector(0, 90), [0, 0, 1], atol=1e-12)


def test_bad_input(flat):
    with pytest.raises(ValueError, match="4x4"):
        flat.render(default_camera(), np.eye(3))
    with pytest.raises(ValueError, match="elevation"):
        Renderer(flat.terrain, sun_elevation_deg=0.0)
    with pytest.raises(ValueError, match="shading"):
        Renderer(flat.terrain, shading="raytraced")  # type: ignore[arg-type]
