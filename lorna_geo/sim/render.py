"""Ray-cast camera renderer over a :class:`~lorna_geo.sim.terrain.Terrain` (DESIGN §9).

The DEM becomes a triangle mesh (one vertex per cell centre, two triangles per 2×2 block
of finite cells) in an Open3D ``RaycastingScene``, built once per terrain; every frame
casts one ray per pixel through the camera model (distortion included).

Shading is Lambertian with a sun direction, an ambient (sky) term, cast shadows and the
albedo texture. Two modes:

* ``shading="baked"`` (default): Lambertian radiance is view-independent, so it is
  computed once per cell with an occlusion ray from every cell centre towards the sun and
  stored as a radiance map with a mip-map pyramid; each pixel samples it trilinearly at the
  level matching its ground footprint. This keeps the texture consistent from frame to
  frame at any altitude (no aliasing flicker for feature tracking) and costs one ray per
  pixel.
* ``shading="per_pixel"``: normals and albedo sampled at every hit, plus one occlusion ray
  per pixel towards the sun (sharper shadow edges below cell size; twice the rays).

Below the DEM cell size the albedo gets a periodic, high-pass detail texture (sub-cell
grain, wavelengths < 2 cells, mip-mapped so it fades out once a pixel covers a cell):
without it a low-altitude stereo view of 0.1 m cells would be a smooth blur.

Sensor model: DN = gain × radiance, plus Gaussian read noise (σ in DN) when a generator is
given, clipped and quantised to uint8. The gain is fixed per renderer (no per-frame auto
exposure, so brightness is constant along a flight).

Sun azimuth is measured clockwise from north (compass), elevation above the horizon.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import open3d as o3d
from numba import njit
from numpy.typing import NDArray

from lorna_geo.core.camera import Camera, StereoRig
from lorna_geo.core.poses import make_pose
from lorna_geo.sim.terrain import Terrain, spectral_noise

F64 = NDArray[np.float64]


@dataclass(eq=False)
class Rendered:
    """One rendered frame: ``image`` (H, W) uint8 grey; ``depth`` (H, W) float32 metres
    along the optical axis, NaN where no terrain was hit; ``points`` (H, W, 3) float64
    world hit points (NaN where no hit)."""

    image: NDArray[np.uint8]
    depth: NDArray[np.float32]
    points: F64


def default_camera() -> Camera:
    """The default nadir mono camera: 640×480, f = 500 px (≈ 65° × 51° field of view),
    ideal pinhole, principal point at the image centre."""
    return Camera(640, 480, 500.0, 500.0, 319.5, 239.5)


def stereo_camera() -> Camera:
    """The thesis stereo rig (JPL aerial vehicle lab): 640×480, f = 256 px, rectified,
    baseline 0.10 m, right camera at +x of the left."""
    return Camera(640, 480, 256.0, 256.0, 319.5, 239.5, stereo=StereoRig(0.10, "+x"))


def sun_vector(azimuth_deg: float, elevation_deg: float) -> F64:
    """Unit vector towards the sun in ENU (azimuth clockwise from north)."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


def right_wTc(camera: Camera, wTc_left: F64) -> F64:
    """Pose of the right camera of ``camera.stereo``: +baseline (or −) along the left x axis."""
    if camera.stereo is None:
        raise ValueError("camera has no stereo rig (camera.stereo is None)")
    b = camera.stereo.baseline_m * (1.0 if camera.stereo.right_dir == "+x" else -1.0)
    return np.asarray(wTc_left, dtype=float) @ make_pose(np.eye(3), [b, 0.0, 0.0])


def terrain_mesh(height: NDArray[np.floating], x0: float, y0: float,
                 res: float) -> tuple[NDArray[np.float32], NDArray[np.uint32]]:
    """Vertices (H·W, 3) at the cell centres and triangles (M, 3) of every 2×2 block whose
    four heights are finite (NaN cells leave holes)."""
    h = np.asarray(height, dtype=np.float32)
    H, W = h.shape
    xs = (x0 + (np.arange(W) + 0.5) * res).astype(np.float32)
    ys = (y0 + (np.arange(H) + 0.5) * res).astype(np.float32)
    V = np.empty((H, W, 3), dtype=np.float32)
    V[..., 0] = xs[None, :]
    V[..., 1] = ys[:, None]
    V[..., 2] = np.where(np.isfinite(h), h, 0.0)
    idx = np.arange(H * W, dtype=np.uint32).reshape(H, W)
    a, b = idx[:-1, :-1], idx[:-1, 1:]
    c, d = idx[1:, :-1], idx[1:, 1:]
    fin = np.isfinite(h)
    ok = (fin[:-1, :-1] & fin[:-1, 1:] & fin[1:, :-1] & fin[1:, 1:]).reshape(-1)
    t1 = np.stack([a.reshape(-1), b.reshape(-1), d.reshape(-1)], axis=1)[ok]
    t2 = np.stack([a.reshape(-1), d.reshape(-1), c.reshape(-1)], axis=1)[ok]
    return V.reshape(-1, 3), np.concatenate([t1, t2], axis=0)


def dem_normals(height: NDArray[np.floating], res: float) -> NDArray[np.float32]:
    """Unit surface normals (H, W, 3) from central differences of the DEM (NaN → up)."""
    h = np.asarray(height, dtype=np.float32)
    h = np.where(np.isfinite(h), h, np.nanmean(h) if np.isfinite(h).any() else 0.0)
    gy, gx = np.gradient(h, res)
    n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n.astype(np.float32)


class Renderer:
    """Renders nadir (or any) views of one terrain; build once, render many frames.

    sun_azimuth_deg / sun_elevation_deg: sun direction (azimuth clockwise from north).
    shadows: cast shadows with occlusion rays (else only Lambertian n·s).
    ambient: share of the flat-lit radiance a surface in shadow still receives (sky light).
    noise_sigma_dn: Gaussian read noise (DN) added when ``render`` gets a generator.
    brightness_dn: mean DN of a flat, lit, mean-albedo surface (fixes the gain).
    shading: "baked" (per-cell radiance map with mip-maps) or "per_pixel".
    nthreads: Open3D threads for ray casting (0 = all cores).
    detail_contrast: relative std of the sub-cell detail texture (0 = none).
    """

    #: poses whose noise-free radiance :meth:`render_image` keeps (a stereo pair and a mono frame)
    RADIANCE_CACHE_POSES = 3

    def __init__(self, terrain: Terrain, sun_azimuth_deg: float = 135.0,
                 sun_elevation_deg: float = 35.0, shadows: bool = True, ambient: float = 0.2,
                 noise_sigma_dn: float = 1.5, brightness_dn: float = 110.0,
                 shading: Literal["baked", "per_pixel"] = "baked", nthreads: int = 0,
                 detail_contrast: float = 0.15) -> None:
        if not 0 < sun_elevation_deg <= 90:
            raise ValueError(f"sun_elevation_deg must be in (0, 90], got {sun_elevation_deg}")
        if shading not in ("baked", "per_pixel"):
            raise ValueError(f"shading must be 'baked' or 'per_pixel', got {shading!r}")
        if not 0 <= ambient < 1:
            raise ValueError(f"ambient must be in [0, 1), got {ambient}")
        self.terrain = terrain
        self.dem = terrain.dem
        self.sun = sun_vector(sun_azimuth_deg, sun_elevation_deg)
        self.shadows = shadows
        self.ambient = float(ambient)
        self.noise_sigma_dn = float(noise_sigma_dn)
        self.shading = shading
        self.nthreads = int(nthreads)
        alb = np.asarray(terrain.albedo, dtype=np.float32)
        mean_alb = float(np.nanmean(alb)) if alb.size else 0.25
        flat_lit = self.ambient + (1 - self.ambient) * float(self.sun[2])
        self.gain = float(brightness_dn) / max(mean_alb * flat_lit, 1e-6)
        d = self.dem
        V, T = terrain_mesh(d.height, d.x0, d.y0, d.resolution)
        self.n_triangles = int(T.shape[0])
        self.scene = o3d.t.geometry.RaycastingScene(nthreads=self.nthreads)
        self.scene.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(T))
        self._vertices = V
        self.normals = dem_normals(d.height, d.resolution)
        self._rays_cache: dict[Camera, NDArray[np.float64]] = {}
        # (camera, wTc bytes) → (noise-free radiance, hit mask) of the last poses rendered
        # by render_image, oldest first
        self._radiance_cache: dict[tuple[Camera, bytes], tuple[NDArray[np.float32], NDArray[np.bool_]]] = {}
        self.lit: NDArray[np.float32] | None = None
        if shading == "baked":
            cos_i = np.clip(self.normals @ self.sun.astype(np.float32), 0.0, None)
            if shadows:
                self.lit = self._cell_lit()
                cos_i = cos_i * self.lit
            radiance = alb * (self.ambient + (1 - self.ambient) * cos_i)
            radiance[~np.isfinite(np.asarray(d.height))] = 0.0
            self._levels = _pyramid(radiance.astype(np.float32))
        else:
            self._levels = _pyramid(alb)
        self.detail_contrast = float(detail_contrast)
        self._detail_res = d.resolution / 4.0
        self._detail: list[NDArray[np.float32]] | None = None
        if self.detail_contrast > 0:
            n = 1024
            # Wavelengths below two DEM cells only (8 detail cells): k ≥ n/8 cycles per tile.
            tile = spectral_noise((n, n), 2.0, np.random.default_rng(20261213), k_min=n / 8)
            self._detail = _pyramid(tile * np.float32(self.detail_contrast))

    # ---- precomputation -------------------------------------------------------------------
    def _cell_lit(self) -> NDArray[np.float32]:
        """1 where the cell centre sees the sun, 0 where the terrain occludes it."""
        d = self.dem
        eps = max(1e-3, 0.05 * d.resolution)
        o = self._vertices.copy()
        o[:, 2] += eps
        rays = np.empty((o.shape[0], 6), dtype=np.float32)
        rays[:, :3] = o
        rays[:, 3:] = self.sun.astype(np.float32)
        occ = self.scene.test_occlusions(o3d.core.Tensor(rays), nthreads=self.nthreads).numpy()
        return (~occ).reshape(d.shape).astype(np.float32)

    def _camera_rays(self, camera: Camera) -> NDArray[np.float64]:
        r = self._rays_cache.get(camera)
        if r is None:
            r = camera.rays()
            self._rays_cache[camera] = r
        return r

    # ---- rendering ------------------------------------------------------------------------
    def cast(self, camera: Camera, wTc: F64) -> tuple[NDArray[np.float32], F64, F64]:
        """Ray-cast only: depth (H, W) float32 (NaN no hit), world points (H, W, 3),
        world ray directions (H, W, 3) with unit camera-z component."""
        T = _pose(wTc)
        d_c = self._camera_rays(camera)
        d_w = d_c @ T[:3, :3].T
        o = T[:3, 3]
        rays = _ray_table(o, d_w)
        ans = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        # Depth is t itself: the camera-frame direction has z = 1.
        depth, pts = _hit_points(ans["t_hit"].numpy(), d_w, o)
        return depth, pts, d_w

    def boresight_range(self, wTc: F64) -> float:
        """Distance (m) from the camera centre of ``wTc`` along its optical axis to the
        terrain (what a boresighted laser range finder measures); NaN without a hit."""
        T = np.asarray(wTc, dtype=float)
        ray = np.concatenate([T[:3, 3], T[:3, 2]]).astype(np.float32).reshape(1, 6)
        t = float(self.scene.cast_rays(o3d.core.Tensor.from_numpy(ray))["t_hit"].numpy()[0])
        return t if math.isfinite(t) else float("nan")

    def _texture(self, camera: Camera, depth: NDArray[np.float32], pts: F64,
                 d_w: F64) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
        """The sampled texture (H, W) (baked: the radiance) of a cast frame, and the DEM
        cell coordinates (u, v) it was sampled at."""
        d = self.dem
        # Ground footprint of a pixel, in cells: range / f.
        u, v, level, ud, vd, lvl_d = _texel_coords(
            pts, depth, d_w, d.x0, d.y0, d.resolution, camera.focal_px * d.resolution,
            d.resolution / self._detail_res, camera.focal_px * self._detail_res)
        tex = _sample_trilinear(self._levels, u, v, level)
        if self._detail is not None:
            det = _sample_trilinear(self._detail, ud, vd, lvl_d, wrap=True)
            tex = _detailed(tex, det)
        return tex, u, v

    def render(self, camera: Camera, wTc: F64, rng: np.random.Generator | None = None) -> Rendered:
        """Render one frame from pose ``wTc`` (camera→world). Noise only when ``rng`` is given."""
        depth, pts, d_w = self.cast(camera, wTc)
        hit = np.isfinite(depth)
        tex, u, v = self._texture(camera, depth, pts, d_w)
        if self.shading == "baked":
            return Rendered(self._baked_sensor(tex, hit, rng), depth, pts)
        else:
            nrm = np.stack([cv2.remap(self.normals[..., k], u, v, cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REPLICATE) for k in range(3)], axis=-1)
            cos_i = np.clip(nrm @ self.sun.astype(np.float32), 0.0, None)
            if self.shadows:
                cos_i = cos_i * self._pixel_lit(pts, nrm, hit)
            radiance = tex * (self.ambient + (1 - self.ambient) * cos_i)
        dn = self.gain * radiance
        if rng is not None and self.noise_sigma_dn > 0:
            dn = dn + rng.normal(0.0, self.noise_sigma_dn, dn.shape)
        dn = np.where(hit, dn, 0.0)
        img = np.clip(np.rint(dn), 0, 255).astype(np.uint8)
        return Rendered(img, depth, pts)

    def render_image(self, camera: Camera, wTc: F64,
                     rng: np.random.Generator | None = None) -> NDArray[np.uint8]:
        """``render(camera, wTc, rng).image``, bit for bit, without the depth and points.

        The noise-free radiance of the last few poses is kept (baked shading): frames of
        one instant — a hovering rig's several frames from the same pose — cast their rays
        once and differ by their read noise alone, drawn from ``rng`` as ``render`` draws it."""
        if self.shading != "baked":
            return self.render(camera, wTc, rng).image
        T = _pose(wTc)
        key = (camera, T.tobytes())
        got = self._radiance_cache.pop(key, None)
        if got is None:
            depth, pts, d_w = self.cast(camera, T)
            got = (self._texture(camera, depth, pts, d_w)[0], np.isfinite(depth))
        self._radiance_cache[key] = got  # the most recent last (dicts keep insertion order)
        while len(self._radiance_cache) > self.RADIANCE_CACHE_POSES:
            del self._radiance_cache[next(iter(self._radiance_cache))]
        return self._baked_sensor(*got, rng)

    def _baked_sensor(self, tex: NDArray[np.float32], hit: NDArray[np.bool_],
                      rng: np.random.Generator | None) -> NDArray[np.uint8]:
        """The sensor's image of a baked radiance: gain, read noise drawn from ``rng``
        (none without it), no-hit pixels black."""
        if rng is not None and self.noise_sigma_dn > 0:
            noise = rng.normal(0.0, self.noise_sigma_dn, tex.shape)
        else:
            noise = np.zeros((0, 0))
        return _sensor(tex, np.float32(self.gain), noise, hit)

    def render_stereo_images(self, camera: Camera, wTc_left: F64, rng: np.random.Generator | None = None
                             ) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        """The images of :meth:`render_stereo`, bit for bit (see :meth:`render_image`)."""
        wTc_r = right_wTc(camera, wTc_left)
        return self.render_image(camera, wTc_left, rng), self.render_image(camera, wTc_r, rng)

    def _pixel_lit(self, pts: F64, nrm: NDArray[np.float32], hit: NDArray[np.bool_]) -> NDArray[np.float32]:
        eps = max(1e-3, 0.05 * self.dem.resolution)
        o = np.where(hit[..., None], pts + eps * nrm, 0.0)
        rays = np.empty(pts.shape[:2] + (6,), dtype=np.float32)
        rays[..., :3] = o
        rays[..., 3:] = self.sun.astype(np.float32)
        occ = self.scene.test_occlusions(o3d.core.Tensor(rays), nthreads=self.nthreads).numpy()
        return (~occ).astype(np.float32)

    def render_stereo(self, camera: Camera, wTc_left: F64,
                      rng: np.random.Generator | None = None) -> tuple[Rendered, Rendered]:
        """Left and right frames of ``camera.stereo`` (right at +baseline along left x)."""
        wTc_r = right_wTc(camera, wTc_left)
        return self.render(camera, wTc_left, rng), self.render(camera, wTc_r, rng)

    def height_at(self, x: float, y: float) -> float:
        """True terrain height (bilinear) at world (x, y); NaN outside."""
        return float(self.dem.sample(np.array([x]), np.array([y]))[0])


def _pose(wTc: F64) -> F64:
    T = np.asarray(wTc, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"wTc must be a finite 4x4 pose, got shape {T.shape}")
    return T


def _pyramid(img: NDArray[np.float32], max_levels: int = 8) -> list[NDArray[np.float32]]:
    levels = [np.ascontiguousarray(img, dtype=np.float32)]
    while len(levels) < max_levels and min(levels[-1].shape) >= 16:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def _sample_trilinear(levels: list[NDArray[np.float32]], u: NDArray[np.float32],
                      v: NDArray[np.float32], level: NDArray[np.float32],
                      wrap: bool = False) -> NDArray[np.float32]:
    """Sample a mip pyramid at level-0 pixel coordinates (u, v) and fractional ``level``.

    Level l pixel centres sit at level-0 coordinates 2^l·(i + ½) − ½ (pyrDown halves)."""
    lv = np.clip(level, 0.0, len(levels) - 1.0).astype(np.float32)
    out = np.zeros(u.shape, dtype=np.float32)
    if lv.size == 0:
        return out
    # Trilinear weight of level k: max(0, 1 − |lv − k|).
    for k in range(int(np.floor(lv.min())), min(int(np.ceil(lv.max())), len(levels) - 1) + 1):
        hk, wk = levels[k].shape
        if wrap and (hk & (hk - 1) or wk & (wk - 1)):
            raise ValueError(f"a wrapped texture level must be a power of two in size, got {hk}×{wk}")
        # a periodic tile (wrap) folds the coordinates into range
        uk, vk = _level_coords(u, v, np.float32(2.0 ** k), wrap, np.float32(wk), np.float32(hk))
        val = cv2.remap(levels[k], uk, vk, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_WRAP if wrap else cv2.BORDER_REPLICATE)
        _accumulate_level(out, val, lv, np.float32(k))
    return out


# The per-pixel arithmetic around the ray cast and the texture lookups, one pass each in
# numba: as numpy expressions its temporaries cost as much as the ray cast itself (70 of
# 139 ms of a 640×480 frame). Each kernel does numpy's operations in numpy's order and
# precision (no fastmath, so no fused multiply-adds): the frames are the same bits
# (tests/sim/test_render.py).

@njit(cache=True, nogil=True)
def _ray_table(o: F64, d_w: F64) -> NDArray[np.float32]:
    """Open3D's ray layout (H, W, 6) float32: origin, direction."""
    H, W, _ = d_w.shape
    rays = np.empty((H, W, 6), dtype=np.float32)
    o32 = o.astype(np.float32)
    for i in range(H):
        for j in range(W):
            for k in range(3):
                rays[i, j, k] = o32[k]
                rays[i, j, 3 + k] = np.float32(d_w[i, j, k])
    return rays


@njit(cache=True, nogil=True)
def _hit_points(t: NDArray[np.float32], d_w: F64, o: F64) -> tuple[NDArray[np.float32], F64]:
    """Depth (H, W) float32, NaN off the terrain, and world hit points o + t·d (H, W, 3)."""
    H, W = t.shape
    depth = np.empty((H, W), dtype=np.float32)
    pts = np.empty((H, W, 3), dtype=np.float64)
    for i in range(H):
        for j in range(W):
            tij = t[i, j]
            if np.isfinite(tij):
                depth[i, j] = tij
                tt = np.float64(tij)
                for k in range(3):
                    pts[i, j, k] = o[k] + tt * d_w[i, j, k]
            else:
                depth[i, j] = np.nan
                for k in range(3):
                    pts[i, j, k] = np.nan
    return depth, pts


@njit(cache=True, nogil=True)
def _texel_coords(pts: F64, depth: NDArray[np.float32], d_w: F64, x0: float, y0: float,
                  res: float, f_res: float, s_detail: float, f_res_detail: float
                  ) -> tuple[NDArray[np.float32], ...]:
    """Per pixel: DEM cell coordinates (u, v) (−10 off the terrain), the mip level of its
    ground footprint (log2 of range / f in cells, ≥ 0), and the same two for the detail
    texture (``s_detail`` detail cells per DEM cell)."""
    H, W = depth.shape
    u = np.empty((H, W), dtype=np.float32)
    v = np.empty((H, W), dtype=np.float32)
    level = np.empty((H, W), dtype=np.float32)
    ud = np.empty((H, W), dtype=np.float32)
    vd = np.empty((H, W), dtype=np.float32)
    level_d = np.empty((H, W), dtype=np.float32)
    half = np.float32(0.5)
    sd = np.float32(s_detail)
    for i in range(H):
        for j in range(W):
            dx, dy, dz = d_w[i, j, 0], d_w[i, j, 1], d_w[i, j, 2]
            nrm = np.sqrt(dx * dx + dy * dy + dz * dz)
            if np.isfinite(depth[i, j]):
                uu = np.float32((pts[i, j, 0] - x0) / res - 0.5)
                vv = np.float32((pts[i, j, 1] - y0) / res - 0.5)
                r = np.float64(depth[i, j]) * nrm
            else:
                uu = np.float32(-10.0)
                vv = np.float32(-10.0)
                r = np.float64(np.float32(0.0)) * nrm
            u[i, j] = uu
            v[i, j] = vv
            level[i, j] = _log2_at_least_1(r / f_res)
            level_d[i, j] = _log2_at_least_1(r / f_res_detail)
            ud[i, j] = (uu + half) * sd - half
            vd[i, j] = (vv + half) * sd - half
    return u, v, level, ud, vd, level_d


@njit(cache=True, nogil=True)
def _log2_at_least_1(x: float) -> np.float32:
    """float32(log2(max(x, 1))); most pixels of a low view need no logarithm (log2(1) = 0)."""
    return np.float32(0.0) if x <= 1.0 else np.float32(np.log2(x))


@njit(cache=True, nogil=True)
def _fold(x: np.float32, n: np.float32) -> np.float32:
    """numpy's float32 ``mod`` for a power of two n > 0: the result in [0, n). x − ⌊x/n⌋·n
    is exact here (dividing and multiplying by 2^k only moves the exponent, and the
    difference lies on x's own grid), so it equals fmod's answer without its cost."""
    m = np.float32(np.float64(x) - np.floor(np.float64(x) / np.float64(n)) * np.float64(n))
    return m if m != 0 else np.float32(0.0)


@njit(cache=True, nogil=True)
def _level_coords(u: NDArray[np.float32], v: NDArray[np.float32], s: np.float32, wrap: bool,
                  wk: np.float32, hk: np.float32) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Level-0 pixel coordinates → coordinates in a level of pixel size ``s`` (a power of
    two: dividing by it is multiplying by 1/s, exactly); ``wrap`` folds them into a
    periodic tile of wk × hk pixels (powers of two)."""
    H, W = u.shape
    uk = np.empty((H, W), dtype=np.float32)
    vk = np.empty((H, W), dtype=np.float32)
    half = np.float32(0.5)
    inv_s = np.float32(1.0) / s
    for i in range(H):
        for j in range(W):
            a = (u[i, j] + half) * inv_s - half
            b = (v[i, j] + half) * inv_s - half
            if wrap:
                a = _fold(a, wk)
                b = _fold(b, hk)
            uk[i, j] = a
            vk[i, j] = b
    return uk, vk


@njit(cache=True, nogil=True)
def _accumulate_level(out: NDArray[np.float32], val: NDArray[np.float32],
                      lv: NDArray[np.float32], k: np.float32) -> None:
    """out += max(0, 1 − |lv − k|) · val (the trilinear weight of level k)."""
    H, W = out.shape
    one = np.float32(1.0)
    for i in range(H):
        for j in range(W):
            w = max(one - abs(lv[i, j] - k), np.float32(0.0))
            out[i, j] += w * val[i, j]


@njit(cache=True, nogil=True)
def _detailed(tex: NDArray[np.float32], det: NDArray[np.float32]) -> NDArray[np.float32]:
    """tex · (1 + det)."""
    out = np.empty_like(tex)
    one = np.float32(1.0)
    H, W = tex.shape
    for i in range(H):
        for j in range(W):
            out[i, j] = tex[i, j] * (one + det[i, j])
    return out


@njit(cache=True, nogil=True)
def _sensor(radiance: NDArray[np.float32], gain: np.float32, noise: F64,
            hit: NDArray[np.bool_]) -> NDArray[np.uint8]:
    """DN = gain × radiance (+ noise, when ``noise`` is not empty), 0 off the terrain,
    rounded half to even and clipped to uint8."""
    H, W = radiance.shape
    img = np.empty((H, W), dtype=np.uint8)
    noisy = noise.size > 0
    for i in range(H):
        for j in range(W):
            dn = np.float64(gain * radiance[i, j])
            if noisy:
                dn = dn + noise[i, j]
            if not hit[i, j]:
                dn = 0.0
            dn = min(max(np.rint(dn), 0.0), 255.0)
            img[i, j] = np.uint8(dn)
    return img
