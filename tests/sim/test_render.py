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


def test_boresight_range_is_the_distance_along_the_optical_axis(flat):
    """A boresighted range finder: 10 m straight down onto the plane; tilted 20°, the
    slant 10/cos 20° (the depth at the principal point); off the terrain, no hit."""
    assert flat.boresight_range(nadir_wTc([0.3, -0.4, 11.25], 0.7)) == pytest.approx(10.0, abs=1e-4)
    th = np.radians(20.0)
    Rx = np.array([[1, 0, 0], [0, np.cos(th), -np.sin(th)], [0, np.sin(th), np.cos(th)]])
    wTc = nadir_wTc([0, 0, 11.25]) @ make_pose(Rx, [0, 0, 0])
    assert flat.boresight_range(wTc) == pytest.approx(10.0 / np.cos(th), abs=1e-4)
    assert np.isnan(flat.boresight_range(nadir_wTc([500.0, 0.0, 11.25])))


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


# ---- the numba kernels do numpy's arithmetic, bit for bit --------------------------------

def _numpy_render(R: Renderer, camera: Camera, wTc: np.ndarray,
                  rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The baked-shading frame as the numpy expressions the kernels replaced (reference)."""
    import cv2

    T = np.asarray(wTc, dtype=float)
    d_w = camera.rays() @ T[:3, :3].T
    o = T[:3, 3]
    rays = np.empty(d_w.shape[:2] + (6,), dtype=np.float32)
    rays[..., :3] = o.astype(np.float32)
    rays[..., 3:] = d_w
    import open3d as o3d

    t = R.scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)["t_hit"].numpy()
    hit = np.isfinite(t)
    depth = np.where(hit, t, np.nan).astype(np.float32)
    pts = o[None, None, :] + t[..., None].astype(np.float64) * d_w
    pts[~hit] = np.nan
    d = R.dem
    u = np.where(hit, (pts[..., 0] - d.x0) / d.resolution - 0.5, -10.0).astype(np.float32)
    v = np.where(hit, (pts[..., 1] - d.y0) / d.resolution - 0.5, -10.0).astype(np.float32)
    rng_m = np.where(hit, depth, 0.0) * np.linalg.norm(d_w, axis=-1)

    def trilinear(levels, u, v, level, wrap=False):  # noqa: ANN001, ANN202
        lv = np.clip(level, 0.0, len(levels) - 1.0).astype(np.float32)
        out = np.zeros(u.shape, dtype=np.float32)
        for k in range(int(np.floor(lv.min())), min(int(np.ceil(lv.max())), len(levels) - 1) + 1):
            w = np.abs(lv - np.float32(k))
            np.subtract(np.float32(1.0), w, out=w)
            np.maximum(w, 0.0, out=w)
            s = np.float32(2.0 ** k)
            uk = (u + np.float32(0.5)) / s - np.float32(0.5)
            vk = (v + np.float32(0.5)) / s - np.float32(0.5)
            if wrap:
                hk, wk = levels[k].shape
                uk, vk = np.mod(uk, np.float32(wk)), np.mod(vk, np.float32(hk))
            val = cv2.remap(levels[k], uk, vk, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_WRAP if wrap else cv2.BORDER_REPLICATE)
            out += w * val
        return out

    level = np.log2(np.maximum(rng_m / (camera.focal_px * d.resolution), 1.0)).astype(np.float32)
    tex = trilinear(R._levels, u, v, level)
    s = d.resolution / R._detail_res
    lvl_d = np.log2(np.maximum(rng_m / (camera.focal_px * R._detail_res), 1.0))
    det = trilinear(R._detail, (u + 0.5) * s - 0.5, (v + 0.5) * s - 0.5,
                    lvl_d.astype(np.float32), wrap=True)
    dn = R.gain * (tex * (1.0 + det))
    if rng is not None:
        dn = dn + rng.normal(0.0, R.noise_sigma_dn, dn.shape)
    img = np.clip(np.rint(np.where(hit, dn, 0.0)), 0, 255).astype(np.uint8)
    return img, depth, pts


@pytest.mark.parametrize("camera", [default_camera(), stereo_camera()])
def test_frames_are_the_numpy_expressions_bit_for_bit(camera):
    """Relief, shadows, every mip level (1.5–150 m), tilt, the edge of the terrain."""
    from lorna_geo.sim.terrain import spectral_noise

    rng = np.random.default_rng(11)
    n = 400
    h = 3.0 * spectral_noise((n, n), 3.0, rng) + 0.4 * spectral_noise((n, n), 1.5, rng)
    terrain = Terrain(Dem(h.astype(np.float32), -20.0, -20.0, 0.1), albedo_texture((n, n), rng))
    R = Renderer(terrain, 210.0, 30.0, nthreads=1)
    for agl, xy, yaw, tilt in [(1.5, (1, 2), 0.3, 0.0), (5.0, (-4, 3), 2.0, 0.05),
                               (20.0, (6, -5), 4.0, -0.1), (60.0, (0, 0), 1.0, 0.0),
                               (150.0, (15, 18), 5.5, 0.2)]:
        wTc = nadir_wTc([xy[0], xy[1], float(terrain.dem.sample(*xy)) + agl], yaw)
        wTc = wTc @ make_pose(_rot_x(tilt), [0.0, 0.0, 0.0])
        for noisy in (False, True):
            got = R.render(camera, wTc, np.random.default_rng(5) if noisy else None)
            img, depth, pts = _numpy_render(R, camera, wTc, np.random.default_rng(5) if noisy else None)
            assert np.array_equal(got.image, img), (agl, noisy, int((got.image != img).sum()))
            assert np.array_equal(got.depth, depth, equal_nan=True)
            assert np.array_equal(got.points, pts, equal_nan=True)


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def test_wrapped_texture_folds_as_numpy_mod():
    from lorna_geo.sim.render import _level_coords

    rng = np.random.default_rng(2)
    u = rng.uniform(-5000, 5000, (64, 64)).astype(np.float32)
    u[0, :4] = [-1024.0, 0.0, -0.0, 1023.9999]
    v = rng.uniform(-3, 3000, (64, 64)).astype(np.float32)
    for k, size in ((0, 1024.0), (2, 256.0), (5, 32.0)):
        s = np.float32(2.0 ** k)
        uk, vk = _level_coords(u, v, s, True, np.float32(size), np.float32(size / 2))
        ref_u = np.mod((u + np.float32(0.5)) / s - np.float32(0.5), np.float32(size))
        ref_v = np.mod((v + np.float32(0.5)) / s - np.float32(0.5), np.float32(size / 2))
        assert np.array_equal(uk, ref_u) and np.array_equal(vk, ref_v)
        assert np.all(np.signbit(uk) == np.signbit(ref_u))


def test_frames_do_not_depend_on_the_thread_count():
    terrain = flat_terrain(z=0.5)
    wTc = nadir_wTc([1.0, -2.0, 6.0], 0.4)
    a = Renderer(terrain, nthreads=1).render(stereo_camera(), wTc, np.random.default_rng(1))
    b = Renderer(terrain, nthreads=0).render(stereo_camera(), wTc, np.random.default_rng(1))
    assert np.array_equal(a.image, b.image) and np.array_equal(a.depth, b.depth)


def test_render_image_is_the_frame_bit_for_bit_and_casts_a_repeated_pose_once():
    """render_image / render_stereo_images give render's images for the same draws of
    the generator, whether the pose's radiance is cached (a rig's frames of one instant)
    or not (new poses, evicted ones); only a pose not among the last few is cast."""
    from lorna_geo.sim.terrain import spectral_noise

    rng = np.random.default_rng(4)
    n = 200
    h = 2.0 * spectral_noise((n, n), 3.0, rng)
    terrain = Terrain(Dem(h.astype(np.float32), -10.0, -10.0, 0.1), albedo_texture((n, n), rng))
    R = Renderer(terrain, 120.0, 40.0, nthreads=1)
    cam, mono = stereo_camera(), default_camera()
    poses = [nadir_wTc([x, y, float(terrain.dem.sample(x, y)) + agl], yaw)
             for x, y, agl, yaw in [(1.0, 2.0, 3.0, 0.3), (-2.0, 1.0, 5.0, 1.2), (0.5, -3.0, 8.0, 2.5)]]
    casts = [0]
    cast = R.cast

    def counting_cast(c: Camera, T: np.ndarray) -> tuple:
        casts[0] += 1
        return cast(c, T)

    # the same pose four times (a verification), the others, then the first again (evicted)
    seq = [0, 0, 0, 0, 1, 1, 2, 0]
    ra, rb = np.random.default_rng(9), np.random.default_rng(9)
    for k in seq:
        R.cast = counting_cast  # type: ignore[method-assign]
        left, right = R.render_stereo_images(cam, poses[k], ra)
        img = R.render_image(mono, poses[k], None)
        R.cast = cast  # type: ignore[method-assign]
        want_l, want_r = R.render_stereo(cam, poses[k], rb)
        assert np.array_equal(left, want_l.image) and np.array_equal(right, want_r.image)
        assert np.array_equal(img, R.render(mono, poses[k]).image)
    # a left, right and mono frame for each of the four runs of new (or evicted) poses
    assert casts[0] == 3 * 4
    # the generator advanced by the same draws
    assert ra.random() == rb.random()
    # per-pixel shading has no radiance to keep: the frame as render makes it
    P = Renderer(terrain, 120.0, 40.0, shading="per_pixel", nthreads=1)
    assert np.array_equal(P.render_image(cam, poses[1], np.random.default_rng(2)),
                          P.render(cam, poses[1], np.random.default_rng(2)).image)
    with pytest.raises(ValueError, match="4x4"):
        R.render_image(cam, np.eye(3))
    with pytest.raises(ValueError, match="4x4"):
        R.render_image(cam, np.full((4, 4), np.nan))
