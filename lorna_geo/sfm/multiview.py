"""Multi-view height field of a small patch of ground, and the landing-site check built on it.

Why: a dense pair keeps only part of a rock a few pixels wide (SGBM's cost aggregation and
smoothness spread its parallax over the ground around it), and the fused map averages the
pairs, so a rock at the lander's roughness limit can read well under it. Every keyframe
that sees a candidate site, with its bundle-adjusted pose, adds parallax: at 30 m the
17–23 keyframes over a site span a baseline of about the altitude, 2.5 × that of one
acceptance dense pair (0.4), and their noise averages. The height of each ground cell is
the one that makes all those views agree (photo-consistency, a plane sweep over a height
field: Collins 1996; Furukawa & Hernández, *Multi-View Stereo: A Tutorial*, 2015, §2–3).

Height field (:func:`height_field`): a grid of ground cells (world x, y; ENU, metres) with
a base surface z₀(x, y) (the fused map). First each view's footprint is registered to the
mean of all on the base surface (phase correlation): the poses agree to a fraction of a
pixel, and over a patch this small their error is a shift. For every height offset h of
a sweep the 3-D points (x, y, z₀ + h) are projected into every view that sees the whole
patch (pinhole with the camera's distortion), the images sampled bilinearly and each view's samples normalised
to zero mean and unit variance over the patch (gain and exposure differ between frames);
the cost of a cell is the variance of its samples across views, box-averaged over
``window_cells`` × ``window_cells`` cells. Each cell takes the offset of least cost, refined
to a fraction of a step by a parabola through its neighbours. Cells whose least cost is not
clearly below their mean cost over the sweep (textureless ground) keep the base height; a
median filter then removes the one- or two-cell spikes of a wrong minimum.

Site check (:class:`MultiViewSiteCheck`): the roughness of the lander's envelope (highest
terrain above the least-squares plane over the envelope disk, DESIGN §7; the detector's
:func:`~lorna_geo.lsd.hazards.exact_roughness_at`), read from the height field sampled at
the map's cell centres; a site is rejected when it exceeds
``max_roughness_m × retention``: the share of a rock's height the height field keeps
(measured on calibration flights, see :func:`lorna_geo.bench.sfm.multiview_retention`).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.core.dem import Dem
from lorna_geo.core.lander import Lander
from lorna_geo.core.landing_site import LandingSite
from lorna_geo.lsd.hazards import exact_roughness_at
from lorna_geo.sfm.config import MultiViewConfig

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]


@dataclass
class HeightField:
    """Result of :func:`height_field` on a (H, W) grid.

    z: (H, W) heights (world z, m); resolved: (H, W) cells that took a swept height (the
    rest keep the base); n_views: views used."""

    z: F64
    resolved: NDArray[np.bool_]
    n_views: int


def _project(camera: Camera, cTw: F64, P: F64) -> tuple[F64, F64, F64]:
    pc = P @ cTw[:3, :3].T + cTw[:3, 3]
    zc = pc[:, 2]
    uv = camera.project(pc)
    return uv[:, 0], uv[:, 1], zc


def views_seeing(camera: Camera, wTcs: Sequence[F64], corners: F64, border_px: float = 2.0
                 ) -> list[int]:
    """Indices of the poses ``wTcs`` whose image holds all of ``corners`` ((N, 3) world
    points) in front of the camera, ``border_px`` inside the image."""
    out = []
    for k, wTc in enumerate(wTcs):
        u, v, zc = _project(camera, np.linalg.inv(wTc), corners)
        if (zc > 0).all() and (u >= border_px).all() and (v >= border_px).all() \
                and (u <= camera.width - 1 - border_px).all() and (v <= camera.height - 1 - border_px).all():
            out.append(k)
    return out


def _sweep_costs(imgs: Sequence[F32], camera: Camera, pc0: F32, rz: F32, offsets: F64,
                 shape: tuple[int, int], win: tuple[int, int]) -> F32:
    """The sweep's cost volume (len(offsets), H, W): for each height offset h the variance
    across the views of their normalised samples at the cells' points pc0 + h·rz, box-averaged
    over ``win``. imgs: the views' float32 images; pc0: (nv, H·W, 3) float32 camera-frame
    points of the cells on the base surface; rz: (nv, 3) float32, the world z axis in each
    view's frame.

    All views of an offset at once, on contiguous coordinate planes: the same float32
    operations in the same order as one view at a time (so the same samples and costs);
    per view only the remap and its mean and deviation remain, which were a fifth of the
    time — the rest was numpy's per-call overhead on (H·W,) arrays, ~60 offsets × ~20
    views per site."""
    H, W = shape
    nv = len(imgs)
    fx, fy = np.float32(camera.fx), np.float32(camera.fy)
    cx, cy = np.float32(camera.cx), np.float32(camera.cy)
    cost = np.empty((len(offsets), H, W), np.float32)
    x0, y0, z0 = (np.ascontiguousarray(pc0[..., c]) for c in range(3))
    px, py, pz = (np.empty_like(x0) for _ in range(3))
    samples = np.empty((nv, H, W), np.float32)
    mean = np.empty((nv, 1, 1), np.float32)
    inv_sd = np.empty((nv, 1, 1), np.float32)
    for d, h in enumerate(offsets):
        hr = np.float32(h) * rz
        np.add(x0, hr[:, 0:1], out=px)
        np.add(y0, hr[:, 1:2], out=py)
        np.add(z0, hr[:, 2:3], out=pz)
        if camera.has_distortion:
            uv = camera.project(np.stack([px, py, pz], axis=-1).reshape(-1, 3))
            mu = uv[:, 0].astype(np.float32).reshape(nv, H, W)
            mv = uv[:, 1].astype(np.float32).reshape(nv, H, W)
        else:  # the ideal pinhole in float32: u = (x · (1/z)) · fx + cx
            np.divide(np.float32(1.0), pz, out=pz)
            np.multiply(px, pz, out=px)
            np.multiply(px, fx, out=px)
            np.add(px, cx, out=px)
            np.multiply(py, pz, out=py)
            np.multiply(py, fy, out=py)
            np.add(py, cy, out=py)
            mu, mv = px.reshape(nv, H, W), py.reshape(nv, H, W)
        for k in range(nv):
            cv2.remap(imgs[k], mu[k], mv[k], cv2.INTER_LINEAR, dst=samples[k])
            m, sd = cv2.meanStdDev(samples[k])
            mean[k] = np.float32(m[0, 0])
            inv_sd[k] = np.float32(1.0 / max(float(sd[0, 0]), 1e-6))
        np.subtract(samples, mean, out=samples)
        np.multiply(samples, inv_sd, out=samples)
        # (a sum over the leading axis adds the views one after the other)
        s1 = samples.sum(axis=0)
        np.multiply(samples, samples, out=samples)
        s2 = samples.sum(axis=0)
        var = (s2 - s1 * s1 / nv) / nv
        cost[d] = cv2.boxFilter(var, -1, win, borderType=cv2.BORDER_REFLECT)
    return cost


def least_cost(cost: NDArray[np.floating], min_contrast: float
               ) -> tuple[NDArray[np.intp], NDArray[np.bool_], NDArray[np.bool_], NDArray[np.float64]]:
    """Per cell of a sweep's cost volume (S, H, W): the step of least cost, whether it is
    resolved (below ``min_contrast`` × the cell's mean cost), whether it lies inside the
    span with a convex neighbourhood, and the sub-step from the parabola through it and
    its two neighbours (0 where not inside)."""
    S, H, W = cost.shape
    best = np.argmin(cost, axis=0)
    ii, jj = np.indices((H, W))
    cmin = cost[best, ii, jj]
    resolved = cmin < min_contrast * cost.mean(axis=0)
    b0, b2 = np.clip(best - 1, 0, S - 1), np.clip(best + 1, 0, S - 1)
    c0, c2 = cost[b0, ii, jj].astype(np.float64), cost[b2, ii, jj].astype(np.float64)
    den = c0 - 2 * cmin + c2
    inner = (best > 0) & (best < S - 1) & (den > 0)
    frac = np.where(inner, 0.5 * (c0 - c2) / np.where(inner, den, 1.0), 0.0)
    return best, resolved, inner, frac


def height_field(images: Sequence[NDArray], wTcs: Sequence[F64], camera: Camera,
                 x: F64, y: F64, base: F64, cfg: MultiViewConfig | None = None) -> HeightField:
    """Heights of the ground cells (x[j], y[i]) that make the views agree.

    images: grey images (H_img, W_img) of the views (any numeric dtype); wTcs: their poses
    (4, 4, camera → world); camera: the pinhole camera of all views; x: (W,) and y: (H,)
    cell centres (world, m); base: (H, W) base heights (world z, m; finite). Views that do
    not see the whole patch are left out; ``n_views`` says how many remain (the heights are
    the base, unswept, when fewer than ``cfg.min_views`` do).
    """
    cfg = cfg or MultiViewConfig()
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    base = np.asarray(base, np.float64)
    if base.shape != (len(y), len(x)):
        raise ValueError(f"base must be (len(y), len(x)) = {(len(y), len(x))}, got {base.shape}")
    if not np.isfinite(base).all():
        raise ValueError("base heights must be finite")
    if len(images) != len(wTcs):
        raise ValueError(f"{len(images)} images but {len(wTcs)} poses")
    X, Y = np.meshgrid(x, y)
    lo, hi = base.min() + cfg.min_offset_m, base.max() + cfg.max_offset_m
    corners = np.array([[x[a], y[b], z] for a in (0, -1) for b in (0, -1) for z in (lo, hi)])
    seen = views_seeing(camera, wTcs, corners)
    if len(seen) > cfg.max_views:
        seen = [seen[int(round(t))] for t in np.linspace(0, len(seen) - 1, cfg.max_views)]
    nv = len(seen)
    if nv < cfg.min_views:
        return HeightField(base.copy(), np.zeros(base.shape, bool), nv)
    # step: the parallax of a height change in the widest pair of views
    centre = np.array([x.mean(), y.mean(), float(np.median(base))])
    cams = np.array([wTcs[k][:3, 3] for k in seen])
    depth = float(np.median(np.abs(cams[:, 2] - centre[2])))
    spread = float(np.max(np.linalg.norm(cams[:, None, :2] - cams[None, :, :2], axis=-1)))
    px_per_m = camera.focal_px * max(spread, 1e-3) / depth ** 2
    step = cfg.step_px / px_per_m
    offsets = np.arange(cfg.min_offset_m, cfg.max_offset_m + 0.5 * step, step)
    H, W = base.shape
    cTws = [np.linalg.inv(wTcs[k]) for k in seen]
    imgs = [np.asarray(images[k], np.float32) for k in seen]
    win = (cfg.window_cells, cfg.window_cells)
    fx, fy = np.float32(camera.fx), np.float32(camera.fy)
    cx, cy = np.float32(camera.cx), np.float32(camera.cy)
    cell = float(abs(x[1] - x[0])) if len(x) > 1 else 1.0

    def cam_points(k: int, z: F64, shift: F64) -> F64:
        """(H·W, 3) camera-frame coordinates of the cells at heights z in view k."""
        P = np.column_stack([X.ravel() + shift[0], Y.ravel() + shift[1], z.ravel()])
        return P @ cTws[k][:3, :3].T + cTws[k][:3, 3]

    def sample(k: int, pc: NDArray[np.floating]) -> F32:
        """View k's image at the camera-frame points pc (N, 3), normalised over the patch."""
        if camera.has_distortion:
            uv = camera.project(pc).astype(np.float32)
            mu, mv = uv[:, 0], uv[:, 1]
        else:  # the ideal pinhole in float32: the sweep's inner loop
            pc = pc.astype(np.float32, copy=False)
            iz = np.float32(1.0) / pc[:, 2]
            mu = (pc[:, 0] * iz) * fx + cx
            mv = (pc[:, 1] * iz) * fy + cy
        s = cv2.remap(imgs[k], mu.reshape(H, W), mv.reshape(H, W), cv2.INTER_LINEAR)
        m, sd = cv2.meanStdDev(s)
        return (s - np.float32(m[0, 0])) * np.float32(1.0 / max(float(sd[0, 0]), 1e-6))

    shifts = np.zeros((nv, 2))
    if cfg.align_iterations:
        # The poses agree to a fraction of a pixel, not to the hundredth a 3-px rock needs;
        # over a patch this small their error is a shift of the view's footprint. Each
        # view is registered to the mean of all on the base surface (phase correlation);
        # a shift common to all views is a height offset of the whole patch, which the
        # roughness (relative to a plane) does not see.
        hann = cv2.createHanningWindow((W, H), cv2.CV_64F)
        for _ in range(cfg.align_iterations):
            warps = [sample(k, cam_points(k, base, shifts[k])).astype(np.float64) for k in range(nv)]
            ref = np.mean(warps, axis=0)
            for k in range(nv):
                (dx, dy), _ = cv2.phaseCorrelate(ref, warps[k], hann)
                # the view's content sits (dx, dy) cells off the mean: sample it there
                shifts[k] += np.array([dx, dy]) * cell
            shifts -= shifts.mean(axis=0)
    # a height offset h moves a cell's camera-frame point along the world z axis seen from
    # the camera: pc(h) = pc(0) + h·R[:, 2], so each view projects its base points once
    pc0 = np.stack([cam_points(k, base, shifts[k]).astype(np.float32) for k in range(nv)])
    rz = np.stack([cTws[k][:3, 2].astype(np.float32) for k in range(nv)])
    cost = _sweep_costs(imgs, camera, pc0, rz, offsets, (H, W), win)
    best, resolved, _, frac = least_cost(cost, cfg.min_contrast)
    z = base + offsets[best] + np.clip(frac, -0.5, 0.5) * step
    z = np.where(resolved, z, base)
    if cfg.median_cells > 1:
        # a wrong minimum (repeated texture) is a spike a cell or two wide; a rock the
        # check must keep is several cells wide
        z = base + cv2.medianBlur((z - base).astype(np.float32), cfg.median_cells).astype(np.float64)
    return HeightField(z, resolved, nv)


@dataclass
class SiteCheck:
    """What :class:`MultiViewSiteCheck` found at one site."""

    ok: bool
    roughness_m: float | None
    n_views: int
    reason: str = ""


class MultiViewSiteCheck:
    """Check candidate sites against a multi-view height field (see the module docstring).

    images / wTcs: the keyframes (grey images and bundle-adjusted poses, in the map's
    frame); lander: its envelope and roughness limit. The roughness is read at the
    detection layer's cell centres, as the detector reads it.
    Call it with a :class:`LandingSite` and the layer it was found on (the
    ``verify`` hook of :func:`~lorna_geo.lsd.detect.detect_sites`): it returns True to keep
    the site. ``checks`` keeps what each call found.
    """

    def __init__(self, images: Sequence[NDArray], wTcs: Sequence[F64], camera: Camera,
                 lander: Lander, cfg: MultiViewConfig | None = None) -> None:
        self.cfg = cfg or MultiViewConfig()
        self.images, self.wTcs, self.camera = images, list(wTcs), camera
        # the sweep samples float32 images: converted once here, not per site and view
        # (~30 sites x ~10-20 views of a flight's check)
        self._images_f32 = [np.asarray(im, np.float32) for im in images]
        self.lander = lander
        self.limit_m = lander.max_roughness_m * self.cfg.retention
        self.checks: list[tuple[LandingSite, SiteCheck]] = []
        self.seconds = 0.0  # wall time spent in the checks

    def field_at(self, dem: Dem, xy: tuple[float, float], half_m: float, fallback_z: float
                 ) -> tuple[HeightField, F64, F64]:
        """The height field over the square of half side ``half_m`` (+ margin) round
        ``xy``, on cells of ``cell_gsd`` ground pixels, swept round ``dem``'s surface
        (``fallback_z`` where the layer has no height); returns (field, x (W,), y (H,))."""
        depth = float(np.median([abs(T[2, 3] - fallback_z) for T in self.wTcs])) if self.wTcs else 1.0
        cell = self.cfg.cell_gsd * depth / self.camera.focal_px
        n = int(math.ceil((half_m + self.cfg.margin_m) / cell))
        x = xy[0] + np.arange(-n, n + 1) * cell
        y = xy[1] + np.arange(-n, n + 1) * cell
        X, Y = np.meshgrid(x, y)
        base = dem.sample(X, Y)
        base[~np.isfinite(base)] = fallback_z
        return height_field(self._images_f32, self.wTcs, self.camera, x, y, base, self.cfg), x, y

    def on_layer(self, dem: Dem, xy: tuple[float, float], half_m: float, fallback_z: float
                 ) -> tuple[HeightField, F64, F64, F64]:
        """The height field round ``xy`` read where the detector reads the map: at
        ``dem``'s cell centres within ``half_m``; returns (field, z (h, w), xc (w,), yc (h,))."""
        hf, x, y = self.field_at(dem, xy, half_m, fallback_z)
        res = dem.resolution

        def span(c: float, o: float) -> NDArray[np.int64]:
            return np.arange(math.floor((c - half_m - o) / res), math.ceil((c + half_m - o) / res) + 1)

        jc, ic = span(xy[0], dem.x0), span(xy[1], dem.y0)
        xc, yc = dem.x0 + (jc + 0.5) * res, dem.y0 + (ic + 0.5) * res
        XC, YC = np.meshgrid(xc, yc)
        zc = cv2.remap(hf.z.astype(np.float32), ((XC - x[0]) / (x[1] - x[0])).astype(np.float32),
                       ((YC - y[0]) / (y[1] - y[0])).astype(np.float32), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
        return hf, zc, xc, yc

    def __call__(self, site: LandingSite, dem: Dem) -> bool:
        t0 = time.perf_counter()
        sx, sy, sz = site.position
        R = self.lander.envelope_radius_m
        hf, zc, xc, yc = self.on_layer(dem, (sx, sy), R, sz)
        if hf.n_views < self.cfg.min_views:
            keep = self.cfg.keep_undecided
            chk = SiteCheck(keep, None, hf.n_views,
                            f"{hf.n_views} views see the site (< {self.cfg.min_views}): "
                            + ("kept as mapped" if keep else "dropped unchecked"))
        else:
            # the detector's own envelope roughness, on the field read at its cell centres
            res = dem.resolution
            local = Dem(zc.astype(np.float32), float(xc[0] - 0.5 * res), float(yc[0] - 0.5 * res), res)
            i, j = local.world_to_cell(sx, sy)
            rough = exact_roughness_at(local, self.lander, int(i), int(j))[0]
            ok = rough <= self.limit_m
            chk = SiteCheck(ok, rough, hf.n_views, "" if ok else
                            f"multi-view roughness {rough:.3f} m > {self.limit_m:.3f} m")
        self.checks.append((site, chk))
        self.seconds += time.perf_counter() - t0
        if not chk.ok:
            log.info("multi-view check rejects the site at (%.2f, %.2f): %s", sx, sy, chk.reason)
        return chk.ok
