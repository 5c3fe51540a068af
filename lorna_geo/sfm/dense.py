"""Dense depth of an image pair: rectification from the relative pose, cv2.StereoSGBM,
depth → world cloud with per-point uncertainty (DESIGN §5, thesis eq. 5.3).

The pair may be any two calibrated views with a lateral baseline (a moving camera or a
fixed rig). ``cv2.stereoRectify`` turns it into a horizontal or vertical rectified pair;
vertical pairs are transposed so SGBM always searches along rows. SGBM runs with its
left-right consistency check (``disp12MaxDiff``) and speckle filter. Depth of every valid
pixel is z = f·b/d in the rectified reference camera (``cv2.reprojectImageTo3D``), its
1-σ uncertainty σ_z = z²/(f·b)·σ_d and its ground footprint z/f (m per pixel).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.core.pointcloud import PointCloud
from lorna_geo.core.poses import inverse
from lorna_geo.sfm.config import DenseConfig

log = logging.getLogger(__name__)
# the outer pixels of a distorted camera's images that dense pairs leave out (see dense_pair)
DISTORTED_BORDER_PX = 2

F64 = NDArray[np.float64]


class DegeneratePairError(ValueError):
    """The pair cannot give depth (no lateral baseline, or nothing in range)."""


@dataclass(eq=False)
class DenseResult:
    """Depth of one pair.

    cloud: world points (ENU) with footprint z/f and sigma = eq. 5.3 (cfg.sigma_model
    "disparity", the default: per-point noise as DESIGN §5) or sigma_z
    ("disparity+pose").
    ref: 0 if the first image of the call was the reference (left) view, 1 otherwise.
    points_cam: (N, 3) the same points in the reference camera frame (OpenCV optical,
    unrectified), for evaluation against a depth image of that camera.
    depth: (N,) depth along the rectified optical axis (m); sigma_z: (N,) m, the predicted
    depth error including the pair's relative-pose uncertainty (a baseline error scales
    all depths of the pair alike: common-mode, not per-point noise); sigma_z_disparity:
    (N,) m, eq. 5.3 alone.
    baseline_m, focal_px: b and f of the rectified pair (f in processed pixels).
    disparity: rectified disparity image (px, NaN invalid), rows along the baseline.
    n_candidates: pixels SGBM was asked about (inside the search band).
    """

    cloud: PointCloud
    ref: int
    points_cam: F64
    depth: F64
    sigma_z: F64
    sigma_z_disparity: F64
    baseline_m: float
    focal_px: float
    disparity: NDArray[np.float32]
    n_candidates: int
    seconds: float


class DenseScratch:
    """Reusable working arrays of :func:`dense_pair` for one thread (not thread-safe: one
    per worker). A ×2 pair's temporaries (coordinate and index images, its points before
    the rotation, σ's intermediates) are ~80 MB; fresh each pair, every byte was a page
    fault, and with numpy's huge-page advice the kernel compacted and zeroed 2 MiB per
    fault: half of ``dense_pair``'s system time on an auto reconstruct. The results never
    live here (they are fresh arrays): only what a call drops before it returns."""

    def __init__(self) -> None:
        self._bufs: dict[str, NDArray[Any]] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype: type | np.dtype) -> NDArray[Any]:
        """An uninitialised (shape, dtype) array, the same memory as the last ``name``'s
        when that was as large."""
        n = math.prod(shape)
        dt = np.dtype(dtype)
        b = self._bufs.get(name)
        if b is None or b.dtype != dt or b.size < n:
            b = self._bufs[name] = np.empty(max(n, 1), dt)
        return b[:n].reshape(shape)


def _grey(img: ArrayLike) -> NDArray[np.uint8]:
    a = np.asarray(img)
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY if a.shape[2] == 3 else cv2.COLOR_RGBA2GRAY)
    if a.dtype != np.uint8:
        a = np.clip(a * (255.0 if a.dtype.kind == "f" and a.max() <= 1.0 else 1.0), 0, 255)
        a = a.astype(np.uint8)
    return np.ascontiguousarray(a)


def _matcher(cfg: DenseConfig, min_disp: int, num_disp: int) -> cv2.StereoSGBM:
    bs = cfg.block_size
    return cv2.StereoSGBM.create(
        minDisparity=min_disp, numDisparities=num_disp, blockSize=bs,
        P1=int(cfg.p1_per_area * bs * bs), P2=int(cfg.p2_per_area * bs * bs),
        disp12MaxDiff=cfg.disp12_max_diff,
        preFilterCap=cfg.pre_filter_cap, uniquenessRatio=cfg.uniqueness_ratio,
        speckleWindowSize=cfg.speckle_window, speckleRange=cfg.speckle_range,
        mode=cv2.StereoSGBM_MODE_SGBM_3WAY,
    )


def _prepass_band(L: NDArray[np.uint8], R: NDArray[np.uint8], in_l: NDArray[np.bool_],
                  cfg: DenseConfig, min_disp: int, num: int) -> tuple[int, int]:
    """(min_disp, num) of the full-size search from a half-size SGBM pass over the band
    [min_disp, min_disp + num): the disparities found (0.05–99.95 percentiles, inside the
    reference's source image) widened by ``cfg.band_prepass_margin_px`` each side; the
    band as given when the pass finds too few."""
    h, w = L.shape[0] // 2, L.shape[1] // 2
    Ls = cv2.resize(L, (w, h), interpolation=cv2.INTER_AREA)
    Rs = cv2.resize(R, (w, h), interpolation=cv2.INTER_AREA)
    lo2 = min_disp // 2
    n2 = int(np.ceil((num / 2 + 2) / 16.0)) * 16
    pre = dataclasses.replace(cfg, block_size=3, p1_per_area=DenseConfig.p1_per_area,
                              p2_per_area=DenseConfig.p2_per_area)
    d = _matcher(pre, lo2, n2).compute(Ls, Rs).astype(np.float32) / 16.0
    inside = cv2.resize(in_l.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
    ok = (d > lo2) & (d < lo2 + n2 - 1) & inside
    if ok.sum() < 0.05 * ok.size:
        return min_disp, num
    a, b = np.percentile(2.0 * d[ok], [0.05, 99.95])
    m = cfg.band_prepass_margin_px
    new_lo = max(min_disp, int(np.floor(a - m)))
    new_hi = min(min_disp + num, int(np.ceil(b + m)))
    if new_hi <= new_lo:
        return min_disp, num
    return new_lo, int(np.ceil((new_hi - new_lo) / 16.0)) * 16


def _valid_points(disp: NDArray[np.float32], L: NDArray[np.uint8], in_l: NDArray[np.bool_],
                  in_r: NDArray[np.bool_], Q: F64, is_vert: bool, min_disp: int, num: int,
                  min_valid: float, depth_range_m: tuple[float, float] | None,
                  scratch: DenseScratch | None = None
                  ) -> tuple[NDArray[np.float32], F64, NDArray[np.uint8], int]:
    """SGBM's disparity (rectified rows along the baseline, px) → (disparity with NaN where
    invalid, back in the rectified image's orientation; the valid pixels' points (N, 3) in
    the rectified reference frame, row-major; their grey levels; the candidate count).
    A pixel is valid with a disparity ≥ ``min_valid`` inside the reference's source image
    whose match lies inside the other's, a finite point in front and, with
    ``depth_range_m``, a depth within (0.5 z_min, 2 z_max).

    Whole-image masks and one index instead of gathers over the valid pixels: a ×2 pair
    has ~1 M of them and the gathers were half its time. The points come in ``scratch``'s
    memory when one is given (the caller's to copy out before its next use)."""
    sc = scratch if scratch is not None else DenseScratch()
    good = (disp >= min_valid) & in_l
    # the match in the right image must lie inside its source image too (exact in float32:
    # columns and disparities in 1/16 px are far below 2^20)
    h, w = disp.shape
    xr = np.subtract(np.arange(w, dtype=np.float32)[None, :], disp, out=sc.get("xr", (h, w), np.float32))
    np.rint(xr, out=xr)
    good &= xr >= 0
    # the match's pixel as one flat index into the right mask (take_along_axis built a
    # row index of the image's size again: 9.5 ms of a ×2 pair against 2 ms)
    np.clip(xr, 0, w - 1, out=xr)
    idx = sc.get("idx", (h, w), np.intp)
    np.copyto(idx, xr, casting="unsafe")  # xr.astype(np.intp)
    idx += (np.arange(h, dtype=np.intp) * w)[:, None]
    good &= np.ascontiguousarray(in_r).reshape(-1).take(idx)
    del idx, xr
    # columns left of the search band never get a match; do not count them as candidates
    n_cand = int(in_l[:, min_disp + num:].sum())
    disp[~good] = np.nan
    if is_vert:
        disp = np.ascontiguousarray(disp.T)
        good = good.T
    # every pixel's point is its own disparity's: the invalid ones (NaN) give NaN points,
    # which ``keep`` leaves out with the rest of ~good
    xyz = cv2.reprojectImageTo3D(disp, Q, sc.get("xyz", (*disp.shape, 3), np.float32))
    # finite and in front, tested on the float32 image (the float64 points are its exact
    # widening), then the depth range on the points
    zi = xyz[..., 2]
    keep = good & np.isfinite(xyz[..., 0]) & np.isfinite(xyz[..., 1]) & np.isfinite(zi) & (zi > 0)
    at = np.flatnonzero(keep)  # one index for the points and their grey (a take is 4× a mask)
    # (mode "clip": the indices are valid, and "raise" would buffer ``out`` anew)
    p32 = xyz.reshape(-1, 3).take(at, axis=0, out=sc.get("p32", (at.size, 3), np.float32),
                                  mode="clip")
    p_rect = sc.get("p_rect", (at.size, 3), np.float64)
    np.copyto(p_rect, p32)  # p32.astype(np.float64)
    del p32
    grey = (np.ascontiguousarray(L.T) if is_vert else L).reshape(-1).take(at)
    if depth_range_m is not None and len(p_rect):
        z = p_rect[:, 2]
        lo, hi = 0.5 * depth_range_m[0], 2.0 * depth_range_m[1]
        # the usual case, every point in range, from two reductions (z is finite)
        if not (z.min() > lo and z.max() < hi):
            near = (z > lo) & (z < hi)
            p_rect, grey = p_rect[near], grey[near]
    return disp, p_rect, grey, n_cand


def _rotate(R: F64, p: F64, t: F64 | None = None) -> F64:
    """R·p (+ t) for points (N, 3) via cv2.transform (one pass; a BLAS call on a thin
    (N, 3) matrix is slow when other processes hold the cores)."""
    m = np.zeros((3, 4))
    m[:, :3] = R
    if t is not None:
        m[:, 3] = t
    return cv2.transform(np.ascontiguousarray(p, dtype=np.float64).reshape(-1, 1, 3), m).reshape(-1, 3)


def relative_baseline(wTc_a: ArrayLike, wTc_b: ArrayLike) -> F64:
    """Position (3,) of camera b in camera a's frame (m)."""
    return (inverse(wTc_a) @ np.asarray(wTc_b, dtype=float))[:3, 3]


def dense_pair(
    img_a: ArrayLike,
    img_b: ArrayLike,
    cam_a: Camera,
    cam_b: Camera,
    wTc_a: ArrayLike,
    wTc_b: ArrayLike,
    cfg: DenseConfig | None = None,
    depth_range_m: tuple[float, float] | None = None,
    timestamp: float | None = None,
    pose_sigmas: tuple[float, float] | None = None,
    scratch: DenseScratch | None = None,
) -> DenseResult:
    """Dense depth of a calibrated pair with known poses → world cloud.

    img_a, img_b: (H, W) grey or (H, W, 3) RGB images of cam_a and cam_b.
    wTc_a, wTc_b: (4, 4) camera→world poses (only their relative pose shapes the
    rectification; the world cloud uses them as given).
    depth_range_m: (z_min, z_max) expected depths; sets the SGBM search band (else
    [0, cfg.num_disparities) px). Raises :class:`DegeneratePairError` when the pair has no
    lateral baseline or either camera's centre projects into the other's image.
    pose_sigmas: (σ_b m, σ_θ rad) of the pair's relative pose (see
    :func:`lorna_geo.sfm.ba.relative_pose_sigmas`). Without them σ_z is eq. 5.3 alone
    (a calibrated rig); with them σ_z² = (z²/(f·b))²·(σ_d² + (f·σ_θ)²) + (z·σ_b/b)², since
    a baseline error scales depth and a rotation error shifts disparity.
    scratch: working arrays to reuse (:class:`DenseScratch`, one per thread); the result
    is the same with or without.
    """
    t0 = time.perf_counter()
    cfg = cfg or DenseConfig()
    A, B = np.asarray(wTc_a, dtype=float), np.asarray(wTc_b, dtype=float)
    t = relative_baseline(A, B)
    lateral = float(np.hypot(t[0], t[1]))
    if not np.isfinite(lateral) or lateral < 1e-6 or lateral < 0.2 * abs(t[2]):
        raise DegeneratePairError(
            f"pair has no usable lateral baseline (lateral {lateral:.3g} m, along the optical "
            f"axis {t[2]:.3g} m)")
    for cam, e in ((cam_a, t), (cam_b, relative_baseline(B, A))):
        # the other camera's centre projects inside this image (forward motion of a tilted
        # camera): planar rectification would have to map it to infinity
        if e[2] > 1e-9:
            u, v = cam.project(e)[0]
            if -0.5 <= u <= cam.width - 0.5 and -0.5 <= v <= cam.height - 0.5:
                raise DegeneratePairError(
                    f"the epipole lies inside the image at ({u:.0f}, {v:.0f}) px: the cameras "
                    "move along their view, which planar rectification cannot hold")
    vertical = abs(t[1]) > abs(t[0])
    # the reference (left/top) view is the one the other lies at +x (or +y) of
    swap = (t[1] < 0) if vertical else (t[0] < 0)
    imgs = [_grey(img_a), _grey(img_b)]
    cams, poses = [cam_a, cam_b], [A, B]
    for k, (im, c) in enumerate(zip(imgs, cams, strict=True)):
        if im.shape != (c.height, c.width):
            raise ValueError(f"image {k} is {im.shape[1]}x{im.shape[0]}, its camera is "
                             f"{c.width}x{c.height}")
    if swap:
        imgs, cams, poses = imgs[::-1], cams[::-1], poses[::-1]
    s = cfg.downscale
    if s != 1.0:
        cams = [c.scaled(s) for c in cams]
        imgs = [cv2.resize(im, (c.width, c.height), interpolation=cv2.INTER_AREA)
                for im, c in zip(imgs, cams, strict=True)]
    cl, cr = cams
    rTl = inverse(poses[1]) @ poses[0]
    size = (cl.width, cl.height)
    args = (cl.K, np.asarray(cl.dist), cr.K, np.asarray(cr.dist), size, rTl[:3, :3],
            rTl[:3, 3].reshape(3, 1))
    R1 = cv2.stereoRectify(*args, flags=cv2.STEREO_ZERO_DISPARITY, alpha=0)[0]
    # Rectification turns the views about their optical axes to put the baseline along a
    # row; a fixed-size crop would then zoom in. Keep the focal length instead: an output
    # big enough for the turned image, with every source pixel retained (alpha = 1).
    th = abs(np.arctan2(R1[1, 0], R1[0, 0]))
    th = min(th, abs(np.pi / 2 - th)) if th > np.pi / 4 else th
    new_size = (int(np.ceil(cl.width * np.cos(th) + cl.height * np.sin(th))),
                int(np.ceil(cl.width * np.sin(th) + cl.height * np.cos(th))))
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        *args, flags=cv2.STEREO_ZERO_DISPARITY, alpha=1, newImageSize=new_size)
    f = float(P1[0, 0])
    if not (np.isfinite(f) and f > 0):
        raise DegeneratePairError(f"stereo rectification gave a focal length of {f:.3g} px")
    if cl.has_distortion or cr.has_distortion:
        # undistorted, a barrel lens's corners reach farther out than the image's size:
        # alpha = 1 then shrinks the focal length to fit them (k1 = -0.25 at 640 px: 500 →
        # 419 px, a sixth of the depth resolution lost). Grow the output instead, to at
        # most twice its size a side: a pair turned far from its images (a tilted photo
        # pair) would otherwise ask for a canvas of any size.
        base = new_size
        for _ in range(3):
            if f >= cl.focal_px * (1.0 - 1e-6):
                break
            s_up = cl.focal_px / f
            grown = (min(int(np.ceil(new_size[0] * s_up)), 2 * base[0]),
                     min(int(np.ceil(new_size[1] * s_up)), 2 * base[1]))
            if grown == new_size:
                break
            trial = cv2.stereoRectify(*args, flags=cv2.STEREO_ZERO_DISPARITY, alpha=1,
                                      newImageSize=grown)
            if not (np.isfinite(trial[2][0, 0]) and trial[2][0, 0] > 0):
                break
            new_size, (R1, R2, P1, P2, Q) = grown, trial[:5]
            f = float(P1[0, 0])
    b = float(np.linalg.norm(rTl[:3, 3]))
    m1 = cv2.initUndistortRectifyMap(cl.K, np.asarray(cl.dist), R1, P1, new_size, cv2.CV_16SC2)
    m2 = cv2.initUndistortRectifyMap(cr.K, np.asarray(cr.dist), R2, P2, new_size, cv2.CV_16SC2)
    L = cv2.remap(imgs[0], m1[0], m1[1], cv2.INTER_LINEAR)
    R = cv2.remap(imgs[1], m2[0], m2[1], cv2.INTER_LINEAR)
    # pixels that came from inside both source images (SGBM must not match the borders)
    ones = np.full((cl.height, cl.width), 255, np.uint8)
    ones_r = np.full((cr.height, cr.width), 255, np.uint8)
    if cl.has_distortion or cr.has_distortion:
        # undistorted and rectified, the outermost source pixels blend with the black
        # beyond them along a curved edge the 1-px erosion below does not cover; there
        # matches went wrong by metres (k1 = -0.25, jezero 30 m: 200 points a flight at
        # depths up to 33 % long, the DEM's RMSE 0.26-1.0 m). Leaving out the outer
        # DISTORTED_BORDER_PX removed all of them (2, 4 and 8 px alike)
        e = DISTORTED_BORDER_PX
        for o in (ones, ones_r):
            o[:e], o[-e:], o[:, :e], o[:, -e:] = 0, 0, 0, 0
    kern = np.ones((cfg.block_size + 2, cfg.block_size + 2), np.uint8)
    in_l = cv2.erode(cv2.remap(ones, m1[0], m1[1], cv2.INTER_NEAREST), kern) > 0
    in_r = cv2.erode(cv2.remap(ones_r, m2[0], m2[1], cv2.INTER_NEAREST), kern) > 0
    # what stereoRectify decided is authoritative (it may differ from our guess)
    is_vert = abs(P2[1, 3]) > abs(P2[0, 3])
    if is_vert:
        L, R = np.ascontiguousarray(L.T), np.ascontiguousarray(R.T)
        in_l, in_r = in_l.T, in_r.T

    if depth_range_m is not None:
        z0, z1 = depth_range_m
        if not (0 < z0 < z1):
            raise ValueError(f"depth_range_m must be 0 < z_min < z_max, got {depth_range_m}")
        d_lo = max(0.0, f * b / z1)
        d_hi = f * b / z0
        min_disp = int(np.floor(d_lo)) - 2
        num = int(np.ceil((d_hi + 2 - min_disp) / 16.0)) * 16
        num = min(max(num, 16), int(np.ceil(cfg.num_disparities / 16.0)) * 16 * 2)
    else:
        min_disp, num = 0, int(np.ceil(cfg.num_disparities / 16.0)) * 16
    min_disp = max(min_disp, 0)
    if cfg.band_prepass_margin_px > 0 and num > 4 * cfg.band_prepass_margin_px:
        min_disp, num = _prepass_band(L, R, in_l, cfg, min_disp, num)
    sc = scratch if scratch is not None else DenseScratch()
    # SGBM's 1/16 px as float32 px: the int16 → float32 cast and the division in one pass
    disp = np.divide(_matcher(cfg, min_disp, num).compute(L, R), np.float32(16.0),
                     dtype=np.float32)
    disp, p_rect, grey, n_cand = _valid_points(disp, L, in_l, in_r, Q, is_vert, min_disp, num,
                                               max(min_disp, cfg.min_disparity_px), depth_range_m,
                                               sc)
    z = np.ascontiguousarray(p_rect[:, 2])
    if cfg.max_points and z.size > cfg.max_points:
        sel = np.linspace(0, z.size - 1, cfg.max_points).astype(np.int64)
        p_rect, z, grey = p_rect[sel], z[sel], grey[sel]
    p_cam = _rotate(R1.T, p_rect)  # R1 maps unrectified → rectified, so R1ᵀ back
    wTc_ref = poses[0]
    p_w = _rotate(wTc_ref[:3, :3], p_cam, wTc_ref[:3, 3])
    # q = z²/(f·b); σ_z = sqrt(q²·(σ_d² + (f·σ_θ)²) + (z·σ_b/b)²): the same operations in
    # the same order, in place (each fresh array of a ×2 pair's ~1 M points page-faults
    # 8 MB anew)
    q = np.multiply(z, z, out=sc.get("q", z.shape, np.float64))
    np.divide(q, f * b, out=q)
    sigma_zd = q * cfg.sigma_d_px
    if pose_sigmas is not None:
        s_b, s_t = pose_sigmas
        sigma_z = np.square(q)
        np.multiply(sigma_z, cfg.sigma_d_px**2 + (f * s_t) ** 2, out=sigma_z)
        t = np.multiply(z, s_b, out=sc.get("t", z.shape, np.float64))
        np.divide(t, b, out=t)
        np.square(t, out=t)
        np.add(sigma_z, t, out=sigma_z)
        np.sqrt(sigma_z, out=sigma_z)
        del t
    else:
        sigma_z = sigma_zd
    # every point is finite with z > 0, so sigma and footprint are positive: no filtering
    sig_cloud = sigma_z if cfg.sigma_model == "disparity+pose" else sigma_zd
    cloud = PointCloud(p_w, sig_cloud, z / f, np.repeat(grey[:, None], 3, axis=1), baseline_m=b,
                       timestamp=timestamp)
    res = DenseResult(cloud=cloud, ref=1 if swap else 0, points_cam=p_cam, depth=z,
                      sigma_z=sigma_z, sigma_z_disparity=sigma_zd, baseline_m=b, focal_px=f, disparity=disp,
                      n_candidates=n_cand, seconds=time.perf_counter() - t0)
    log.debug("dense: b=%.3f m f=%.1f px, disparities [%d, %d), %d points, %.3f s", b, f,
              min_disp, min_disp + num, len(cloud), res.seconds)
    return res


def true_depth_at(res: DenseResult, camera_ref: Camera, true_depth: ArrayLike
                  ) -> tuple[F64, NDArray[np.bool_]]:
    """The true depth image of the reference camera at each point of ``res`` (nearest
    pixel; NaN where none) and the mask of the points that have one (they project inside
    the image onto finite truth)."""
    td = np.asarray(true_depth, dtype=float)
    H, W = td.shape
    # per coordinate, not (N, 2) arrays and their .all(axis=1): a ×2 pair has ~1 M points;
    # in place where the arrays are this function's own (each fresh one page-faults 8 MB)
    p = np.asarray(res.points_cam, dtype=float).reshape(-1, 3)
    if camera_ref.has_distortion:
        uv = camera_ref.project(p)
        pu, pv = uv[:, 0].copy(), uv[:, 1].copy()
        front = None  # project gave NaN behind the camera
    else:  # Camera.project's pinhole, f·(x/z) + c, without its (N, 2) copies
        with np.errstate(divide="ignore", invalid="ignore"):
            pu = np.divide(p[:, 0], p[:, 2])
            pv = np.divide(p[:, 1], p[:, 2])
        for a, f, c in ((pu, camera_ref.fx, camera_ref.cx), (pv, camera_ref.fy, camera_ref.cy)):
            np.multiply(a, f, out=a)
            np.add(a, c, out=a)
        front = p[:, 2] > 0
    # the nearest pixel; NaN and ±inf fail a bound, so the bounds hold only for finite
    # pixels (as with an isfinite test first), and rint's integers are exact in float64
    np.rint(pu, out=pu)
    np.rint(pv, out=pv)
    ok = (pu >= 0) & (pv >= 0) & (pu < W) & (pv < H)
    if front is not None:
        ok &= front
    every = bool(ok.all())
    # the flat index v·W + u, exact in float64 (integers far below 2^53); the points
    # outside (±inf, NaN) are zeroed before the cast
    with np.errstate(invalid="ignore"):
        np.multiply(pv, W, out=pv)
        np.add(pv, pu, out=pv)
    del pu
    if not every:
        pv[~ok] = 0.0
    tz = td.reshape(-1).take(pv.astype(np.int64))
    if not every:
        tz[~ok] = np.nan
    return tz, ok & np.isfinite(tz)


def depth_errors(res: DenseResult, camera_ref: Camera, true_depth: ArrayLike) -> tuple[F64, F64]:
    """Signed depth errors (N,) of the points of ``res`` against a true depth image of the
    reference camera (nearest pixel), and the matching predicted σ_z (N,). Points that
    project outside the image or onto NaN truth are dropped (:func:`true_depth_at`)."""
    tz, ok = true_depth_at(res, camera_ref, true_depth)
    return res.points_cam[ok, 2] - tz[ok], res.sigma_z[ok]


def depth_image(res: DenseResult, camera_ref: Camera) -> NDArray[np.float32]:
    """Depth (H, W) in the reference camera (m, NaN where no point), each point splatted
    to its nearest pixel (the nearest point wins)."""
    out = np.full((camera_ref.height, camera_ref.width), np.inf, dtype=np.float32)
    uv = camera_ref.project(res.points_cam)
    fin = np.isfinite(uv).all(axis=1)
    uvr = np.rint(np.where(fin[:, None], uv, -1.0)).astype(np.int64)
    ok = fin & (uvr[:, 0] >= 0) & (uvr[:, 1] >= 0) & (uvr[:, 0] < camera_ref.width) \
        & (uvr[:, 1] < camera_ref.height)
    np.minimum.at(out, (uvr[ok, 1], uvr[ok, 0]), res.points_cam[ok, 2].astype(np.float32))
    out[~np.isfinite(out)] = np.nan
    return out
