"""Dense heights of a whole survey by a multi-view plane sweep, for views no pair rectifies.

Why: the rectified pairs of :func:`lorna_geo.sfm.dense.dense_pair` need each pair's
epipoles outside both images. An oblique camera carried along its viewing direction (a
kite or a pole survey looking ahead, odm_data_lewis: 50–83° off nadir) moves towards the
ground it sees, so every consecutive pair has its epipole inside the image and no pair
rectifies. A plane sweep in the world frame does not care how the cameras moved: each
ground cell's height is the one at which all the views that see it agree (Collins 1996;
Furukawa & Hernández, *Multi-View Stereo: A Tutorial*, 2015, §2–3).

How (:func:`sweep_clouds`):

1. the ground window is cut into square tiles of ``tile_cells`` cells of ``cell_m``, wider
   (up to ``max_tile_cells``) where the sparse cloud is thin, so that ``check_points_per_tile``
   points lie on a tile on average;
2. the tiles fall in four folds by the parity of their row and column; the base surface of a
   tile is the sparse points' heights *off its fold*, gridded on cells of ``base_cell_m``
   (:class:`BaseSurface`: median per cell, empty cells filled from the nearest one), so no
   point on the tile shapes it;
3. a tile's sweep spans the heights of those points over it and one base cell round it (or
   its ring of neighbour tiles), relative to that base (2nd to 98th percentile, widened to
   the base's own spread over the tile, ± ``pad_m``); tiles with fewer than ``min_sparse``
   such points are left out (no evidence of where the ground is);
4. :func:`lorna_geo.sfm.sweep_field.tile_height_field` sweeps the tile in the views that see
   all of it (up to ``max_views``, spread evenly): window-normalised photo-consistency, each
   view read at the pyramid level of its ground pixel, the height step from the slant range;
5. a tile is kept when the sparse points on it, on the cells it resolves, agree with the
   swept heights: the median of |z_swept − z_point| / √(σ_z² + σ_point² + (cell/2)²) is at
   most ``check_sigmas`` (feature triangulation and photo-consistency are two independent
   measures of one surface; σ_point is the point's own, :func:`sparse_point_sigma`, when the
   caller gives it); its resolved cells (least cost clearly below the mean cost over the
   sweep, not at either end of the span) become one point cloud, each point with σ_z of
   eq. 5.3 for the widest pair of the views that see the tile at their slant range
   (:func:`_sigma_z`), or the spread of the tile's residuals beyond its points' own σ when
   that is larger (the map's σ must hold what the check measured).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.core.pointcloud import PointCloud
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.sfm.config import MultiViewConfig
from lorna_geo.sfm.multiview import views_seeing

log = logging.getLogger(__name__)
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class SweepConfig:
    """Settings of :func:`sweep_clouds` (module docstring). Lengths in metres.

    tile_cells: side of a tile in cells. base_cell_m: cell of the sparse base surface.
    pad_m: added below and above the sparse heights' span of a tile. min_sparse: fewest
    sparse points over a tile for it to be swept. window_cells / step_px / min_views /
    max_views / min_contrast / median_cells: as :class:`~lorna_geo.sfm.config.MultiViewConfig`.
    sigma_px: the matching precision behind each point's σ_z. max_offset_m: the widest
    sweep either side of the base (caps the cost of a tile with stray sparse points).
    min_check_points / check_sigmas: a swept tile is kept only where at least this many
    sparse points off the tile's base (module docstring, step 2) lie on its resolved cells
    and the median of their distances to the swept heights over √(σ_z² + σ_point² +
    (cell/2)²) is at most check_sigmas (a Gaussian residual's median is 0.67 σ: 2 × is
    three times what a right sweep gives).
    check_points_per_tile / max_tile_cells: tiles grow (up to max_tile_cells) until the
    window's mean sparse density puts this many points on each. min_window_px: the sweep's
    cell is the output cell doubled until window_cells cells hold this many pixels along
    the views' lines of sight (:func:`_pixel_along_m`): a window of fewer matches noise
    (odm_data_lewis at 0.1 m, 4.5 px: 58 tiles kept, MAD 0.94 m against COLMAP's points
    within 150 m; at 0.2 m, 9 px: 97 tiles, 0.57 m; the rendered flight 75° off nadir
    holds 5.0 px at 0.1 m and is 0.07 m MAD from the truth there, tests/sfm/test_sweep.py);
    its points carry that cell as footprint.
    """

    tile_cells: int = 48
    base_cell_m: float = 4.0
    pad_m: float = 0.5
    min_sparse: int = 5
    window_cells: int = 5
    step_px: float = 0.5
    min_views: int = 3
    max_views: int = 8
    min_contrast: float = 0.8
    median_cells: int = 3
    sigma_px: float = 0.35
    max_offset_m: float = 10.0
    min_check_points: int = 5
    check_sigmas: float = 2.0
    check_points_per_tile: float = 10.0
    max_tile_cells: int = 160
    min_window_px: float = 5.0

    def __post_init__(self) -> None:
        if self.tile_cells < 8 or self.max_tile_cells < self.tile_cells:
            raise ValueError("sweep: need 8 <= tile_cells <= max_tile_cells, got "
                             f"{self.tile_cells}, {self.max_tile_cells}")
        if not (math.isfinite(self.min_window_px) and self.min_window_px >= 0):
            raise ValueError(f"sweep.min_window_px must be >= 0, got {self.min_window_px}")
        if not (math.isfinite(self.check_points_per_tile) and self.check_points_per_tile > 0):
            raise ValueError("sweep.check_points_per_tile must be positive, got "
                             f"{self.check_points_per_tile}")
        for k in ("base_cell_m", "pad_m", "step_px", "sigma_px", "max_offset_m"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"sweep.{k} must be positive, got {v}")
        if self.min_views < 2 or self.max_views < self.min_views:
            raise ValueError("sweep: need 2 <= min_views <= max_views, got "
                             f"{self.min_views}, {self.max_views}")
        if self.window_cells < 1 or self.window_cells % 2 == 0:
            raise ValueError(f"sweep.window_cells must be odd and >= 1, got {self.window_cells}")


@dataclass(frozen=True)
class BaseSurface:
    """The sparse points' heights gridded once: the median z of the points in each
    ``cell_m`` square of a grid anchored at their minimum x and y, empty squares taking
    their nearest filled square's value (so neighbouring tiles read one surface)."""

    grid: F64
    x0: float
    y0: float
    cell_m: float

    @classmethod
    def from_points(cls, points: F64, cell_m: float) -> BaseSurface:
        from scipy.ndimage import distance_transform_edt, median

        P = np.asarray(points, np.float64).reshape(-1, 3)
        x0, y0 = float(P[:, 0].min()), float(P[:, 1].min())
        nx = int(math.floor((float(P[:, 0].max()) - x0) / cell_m)) + 1
        ny = int(math.floor((float(P[:, 1].max()) - y0) / cell_m)) + 1
        j = np.minimum(((P[:, 0] - x0) / cell_m).astype(np.int64), nx - 1)
        i = np.minimum(((P[:, 1] - y0) / cell_m).astype(np.int64), ny - 1)
        grid = np.full((ny, nx), np.nan)
        flat = i * nx + j
        cells = np.unique(flat)
        grid.flat[cells] = median(P[:, 2], labels=flat, index=cells)
        empty = ~np.isfinite(grid)
        if empty.any():
            _, (ii, jj) = distance_transform_edt(empty, return_indices=True)
            grid = grid[ii, jj]
        return cls(grid, x0, y0, float(cell_m))

    def at(self, x: F64, y: F64) -> F64:
        """Heights at the positions (x, y) (any equal shapes)."""
        ny, nx = self.grid.shape
        gi = np.clip(np.floor((np.asarray(y) - self.y0) / self.cell_m).astype(np.int64), 0, ny - 1)
        gj = np.clip(np.floor((np.asarray(x) - self.x0) / self.cell_m).astype(np.int64), 0, nx - 1)
        return self.grid[gi, gj]

    def on_grid(self, x: F64, y: F64) -> F64:
        """(len(y), len(x)) heights at the cells (x[j], y[i])."""
        X, Y = np.meshgrid(np.asarray(x, np.float64), np.asarray(y, np.float64))
        return self.at(X, Y)


def sparse_point_sigma(points: F64, obs_point: NDArray[np.int64], obs_centre: F64,
                       focal_px: float, sigma_px: float) -> F64:
    """Each sparse point's depth σ (m), eq. 5.3 over its own track: R²/(f·B)·σ_px with B
    the widest separation of the cameras that observed it (``obs_centre``: (M, 3), one row
    per observation, beside ``obs_point``), R their mean range, f (px) and σ_px the
    reprojection precision at the observations' pixel size. inf for a point seen once.
    odm_data_lewis (our SfM at 1000 px, σ_px = the 68th percentile of the reprojection
    errors, 1.84 px at 4000 px): 0.70 of the points within 1 σ of COLMAP's nearest point."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    out = np.full(len(P), np.inf)
    op = np.asarray(obs_point, np.int64)
    C = np.asarray(obs_centre, np.float64).reshape(-1, 3)
    ok = np.isfinite(C).all(axis=1) & (op >= 0) & (op < len(P))
    op, C = op[ok], C[ok]
    if not len(op):
        return out
    order = np.argsort(op, kind="stable")
    op, C = op[order], C[order]
    u, st = np.unique(op, return_index=True)
    for p, c in zip(u, np.split(C, st[1:]), strict=True):
        if len(c) < 2:
            continue
        B = float(np.max(np.linalg.norm(c[:, None, :] - c[None, :, :], axis=-1)))
        if B > 0:
            R = float(np.mean(np.linalg.norm(c - P[p], axis=1)))
            out[p] = R * R / (focal_px * B) * sigma_px
    return out


def _tile_folds(P: F64, x_min: float, y_min: float, side: float) -> NDArray[np.int64]:
    """The fold (0–3) of each point: the parity of the tile it lies on, (row % 2)·2 + col % 2."""
    tj = np.floor((P[:, 0] - x_min) / side).astype(np.int64)
    ti = np.floor((P[:, 1] - y_min) / side).astype(np.int64)
    return (ti % 2) * 2 + tj % 2


def sweep_clouds(images: Sequence[NDArray[Any]], wTcs: Sequence[F64], camera: Camera,
                 points: F64, cell_m: float, cfg: SweepConfig | None = None,
                 bounds: tuple[float, float, float, float] | None = None,
                 progress: ProgressFn = null_progress, timestamp: float = 0.0,
                 point_sigma: F64 | None = None
                 ) -> tuple[list[PointCloud], dict[str, Any]]:
    """Point clouds (world frame, one per swept tile) of the ground the views see.

    images: grey images of the views; wTcs: their poses (camera → world, the sparse
    points' frame); points: (N, 3) sparse world points (the base surface and each tile's
    sweep span); cell_m: the output cell (m); bounds: (x_min, y_min, x_max, y_max) of the
    window (default: the sparse points' 2nd–98th percentiles); point_sigma: (N,) each
    sparse point's own σ (m, :func:`sparse_point_sigma`; default 0: exact points). Returns
    the clouds and a summary (tiles swept / skipped and why, points)."""
    from lorna_geo.sfm.sweep_field import FieldConfig, ViewPyramid, tile_height_field

    cfg = cfg or SweepConfig()
    if not (math.isfinite(cell_m) and cell_m > 0):
        raise ValueError(f"sweep: cell_m must be positive, got {cell_m}")
    P = np.asarray(points, np.float64).reshape(-1, 3)
    if point_sigma is None:
        S = np.zeros(len(P))
    else:
        S = np.asarray(point_sigma, np.float64).reshape(-1)
        if len(S) != len(P):
            raise ValueError(f"sweep: {len(P)} points but {len(S)} point sigmas")
        if (S < 0).any() or np.isnan(S).any():
            raise ValueError("sweep: point sigmas must be >= 0 (inf: unknown)")
    keep = np.isfinite(P).all(axis=1)
    P, S = P[keep], S[keep]
    skipped: dict[str, int] = {}
    summary: dict[str, Any] = {"tiles": 0, "swept": 0, "skipped": skipped, "points": 0,
                               "cell_m": float(cell_m)}
    if len(P) < cfg.min_sparse or len(images) < cfg.min_views:
        skipped["too_few_inputs"] = 1
        return [], summary
    if len(images) != len(wTcs):
        raise ValueError(f"sweep: {len(images)} images but {len(wTcs)} poses")
    if bounds is None:
        lo = np.percentile(P[:, :2], 2.0, axis=0)
        hi = np.percentile(P[:, :2], 98.0, axis=0)
        bounds = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    x_min, y_min, x_max, y_max = bounds
    in_win = ((P[:, 0] >= x_min) & (P[:, 0] < x_max) & (P[:, 1] >= y_min) & (P[:, 1] < y_max))
    n_in = int(in_win.sum())
    # the sweep's cell: the output cell, doubled until the window holds min_window_px
    # pixels along the line of sight of the views (median over the window's sparse points)
    pix = _pixel_along_m(camera, wTcs, P[in_win])
    summary["pixel_along_m"] = pix
    out_cell = float(cell_m)
    if math.isfinite(pix):
        while cfg.window_cells * cell_m < cfg.min_window_px * pix and cell_m < 64 * out_cell:
            cell_m *= 2.0
    summary["cell_m"] = float(cell_m)
    # tiles of at least tile_cells, wider where the sparse cloud is thin: on average
    # check_points_per_tile points on each (a survey's cloud, ~0.03 points per m² on
    # odm_data_lewis, puts under one on a 48-cell tile of 0.1 m)
    area = max((x_max - x_min) * (y_max - y_min), cell_m * cell_m)
    t = cfg.tile_cells
    if n_in > 0:
        want = math.sqrt(cfg.check_points_per_tile * area / n_in) / cell_m
        t = int(min(max(t, math.ceil(want)), cfg.max_tile_cells))
    side = t * cell_m
    summary["tile_cells"] = t
    nx = max(1, int(math.ceil((x_max - x_min) / side)))
    ny = max(1, int(math.ceil((y_max - y_min) / side)))
    fcfg = FieldConfig(window_cells=cfg.window_cells, step_px=cfg.step_px,
                       min_views=cfg.min_views, max_views=cfg.max_views,
                       min_contrast=cfg.min_contrast, median_cells=cfg.median_cells)
    mv = MultiViewConfig(window_cells=cfg.window_cells, step_px=cfg.step_px,
                         min_views=cfg.min_views, max_views=cfg.max_views,
                         min_contrast=cfg.min_contrast, median_cells=cfg.median_cells,
                         align_iterations=0)
    # Each tile is checked against every sparse point on it, and none of those shaped its
    # base or its sweep span: the tiles fall in four folds by the parity of their row and
    # column, and a tile's base surface is made from the points off the tiles of its fold
    # (its eight neighbours are of the other three). A sweep that stayed near a base made
    # from its own check points would agree with them whatever the images say; holding out
    # every fifth point instead left a survey's thin sparse cloud (odm_data_lewis: ~1 point
    # per 30 m²) with under 5 check points on nearly every tile.
    fold = _tile_folds(P, x_min, y_min, side)
    surfaces: dict[int, BaseSurface | None] = {}
    for f in range(4):
        off = fold != f
        surfaces[f] = (BaseSurface.from_points(P[off], cfg.base_cell_m)
                       if off.sum() >= cfg.min_sparse else None)
    pyr: ViewPyramid | None = None
    clouds: list[PointCloud] = []
    chk: list[float] = []  # check points' median distance to the swept heights, a tile each
    sig_tiles: list[float] = []  # the σ each kept tile's points carry
    summary["tiles"] = nx * ny
    done = 0
    for ti in range(ny):
        for tj in range(nx):
            done += 1
            progress(done, nx * ny, f"sweep tile {done}/{nx * ny}")
            x = x_min + (tj * t + np.arange(t) + 0.5) * cell_m
            y = y_min + (ti * t + np.arange(t) + 0.5) * cell_m
            f = (ti % 2) * 2 + tj % 2
            surface = surfaces[f]
            # the sparse points round the tile (one base cell out), off its fold
            mrg = 0.5 * cell_m + cfg.base_cell_m
            near = ((P[:, 0] >= x[0] - mrg - side) & (P[:, 0] < x[-1] + mrg + side)
                    & (P[:, 1] >= y[0] - mrg - side) & (P[:, 1] < y[-1] + mrg + side))
            inside = near & (fold != f) & (P[:, 0] >= x[0] - mrg) & (P[:, 0] < x[-1] + mrg) \
                & (P[:, 1] >= y[0] - mrg) & (P[:, 1] < y[-1] + mrg)
            ring = near & (fold != f)
            if surface is None or int(ring.sum()) < cfg.min_sparse:
                skipped["few_sparse_points"] = skipped.get("few_sparse_points", 0) + 1
                continue
            # (before the sweep: a tile that cannot be checked is not swept)
            own = ((P[:, 0] >= x[0] - 0.5 * cell_m) & (P[:, 0] < x[-1] + 0.5 * cell_m)
                   & (P[:, 1] >= y[0] - 0.5 * cell_m) & (P[:, 1] < y[-1] + 0.5 * cell_m)
                   & np.isfinite(S))
            if int(own.sum()) < cfg.min_check_points:
                skipped["few_sparse_points_to_check"] = skipped.get("few_sparse_points_to_check", 0) + 1
                continue
            base = surface.on_grid(x, y)
            # the span: the heights of the points round the tile relative to the base (the
            # ring of neighbour tiles when fewer than min_sparse lie within a base cell)
            sel = inside if int(inside.sum()) >= cfg.min_sparse else ring
            resid = P[sel, 2] - surface.at(P[sel, 0], P[sel, 1])
            # and the base's own spread over the tile (it is extrapolated from the neighbours)
            r_lo, r_hi = np.percentile(resid, [2.0, 98.0])
            r_lo = min(float(r_lo), float(np.min(base) - np.max(base)))
            r_hi = max(float(r_hi), float(np.max(base) - np.min(base)))
            lo_off = float(np.clip(r_lo - cfg.pad_m, -cfg.max_offset_m, -cfg.step_px * 1e-3))
            hi_off = float(np.clip(r_hi + cfg.pad_m, cfg.step_px * 1e-3, cfg.max_offset_m))
            lo_off, hi_off = min(lo_off, -1e-3), max(hi_off, 1e-3)
            if pyr is None:
                pyr = ViewPyramid(images)
            hf, _ = tile_height_field(pyr, wTcs, camera, x, y, base, lo_off, hi_off, fcfg)
            if hf.n_views < cfg.min_views:
                skipped["few_views"] = skipped.get("few_views", 0) + 1
                continue
            if not hf.resolved.any():
                skipped["no_cell_resolved"] = skipped.get("no_cell_resolved", 0) + 1
                continue
            tile_cfg = dataclasses.replace(mv, min_offset_m=lo_off, max_offset_m=hi_off)
            sig = _sigma_z(camera, wTcs, x, y, base, tile_cfg, cfg.sigma_px)
            if not math.isfinite(sig):
                skipped["no_parallax"] = skipped.get("no_parallax", 0) + 1
                continue
            # the sweep must agree with the features triangulated over the tile: two
            # independent measures of one surface (a wrong minimum over low or repeated
            # texture, or trees seen edge-on, makes the photo-consistency surface wander),
            # each residual in units of both measures' σ and the cell's half width
            # (only on the cells it maps: an unresolved cell keeps the base, which is made
            # of sparse points and agrees with its neighbours' whatever the images say)
            ci = np.clip(((P[own, 1] - y[0]) / cell_m).astype(np.int64), 0, t - 1)
            cj = np.clip(((P[own, 0] - x[0]) / cell_m).astype(np.int64), 0, t - 1)
            on = hf.resolved[ci, cj]
            if int(on.sum()) < cfg.min_check_points:
                skipped["few_check_points_on_swept_cells"] = skipped.get(
                    "few_check_points_on_swept_cells", 0) + 1
                continue
            d = np.abs(hf.z[ci[on], cj[on]] - P[own][on, 2])
            tol = np.sqrt(sig * sig + S[own][on] ** 2 + (0.5 * cell_m) ** 2)
            chk.append(float(np.median(d)))
            if not float(np.median(d / tol)) <= cfg.check_sigmas:
                skipped["disagrees_with_sparse"] = skipped.get("disagrees_with_sparse", 0) + 1
                continue
            # the tile's σ: eq. 5.3's, or the spread of its residuals that the sparse points'
            # own σ does not explain, when larger (odm_data_lewis: tiles ~300 m away agree
            # with their points to 2-3 m MAD against eq. 5.3's 0.1-0.3 m — pose error and
            # trees grow with the range as the disparity term does, and are not in it)
            r = hf.z[ci[on], cj[on]] - P[own][on, 2]
            spread = 1.4826 * float(np.median(np.abs(r - np.median(r))))
            excess = spread * spread - float(np.median(S[own][on] ** 2))
            sig = max(sig, math.sqrt(excess) if excess > 0 else 0.0)
            sig_tiles.append(sig)
            X, Y = np.meshgrid(x, y)
            m = hf.resolved & np.isfinite(hf.z)
            n = int(m.sum())
            xyz = np.column_stack([X[m], Y[m], hf.z[m]])
            clouds.append(PointCloud(xyz, np.full(n, sig), np.full(n, cell_m),
                                     timestamp=float(timestamp)))
            summary["swept"] += 1
            summary["points"] += n
    summary["check_m"] = ({"tiles": len(chk), "median": float(np.median(chk)),
                           "p90": float(np.percentile(chk, 90))} if chk else None)
    summary["sigma_m"] = ({"median": float(np.median(sig_tiles)),
                           "p90": float(np.percentile(sig_tiles, 90))} if sig_tiles else None)
    log.info("plane sweep: %d of %d tiles swept, %d points at %.3f m", summary["swept"],
             nx * ny, summary["points"], cell_m)
    return clouds, summary


def _pixel_along_m(camera: Camera, wTcs: Sequence[F64], points: F64, n_max: int = 2000) -> float:
    """Median over ``points`` (at most ``n_max``, evenly taken) of the finest ground pixel
    along the line of sight among the views that see each: R/(f·|cos θ|), θ between the
    ray and the normal of the plane through the points (capped at 85°); nan without any."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    if len(P) < 3 or not len(wTcs):
        return float("nan")
    P = P[np.linspace(0, len(P) - 1, min(n_max, len(P))).astype(np.int64)]
    n = np.linalg.svd(P - P.mean(axis=0), full_matrices=False)[2][-1]
    best = np.full(len(P), np.inf)
    cmin = math.cos(math.radians(85.0))
    for T in wTcs:
        T = np.asarray(T, np.float64)
        pc = (P - T[:3, 3]) @ T[:3, :3]
        front = pc[:, 2] > 0
        uv = np.full((len(P), 2), -1.0)
        if front.any():
            uv[front] = camera.project(pc[front])
        seen = front & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) \
            & (uv[:, 1] < camera.height)
        ray = P - T[:3, 3]
        R = np.linalg.norm(ray, axis=1)
        c = np.maximum(np.abs(ray @ n) / np.maximum(R, 1e-9), cmin)
        best = np.where(seen, np.minimum(best, R / (camera.focal_px * c)), best)
    ok = np.isfinite(best)
    return float(np.median(best[ok])) if ok.any() else float("nan")


def _sigma_z(camera: Camera, wTcs: Sequence[F64], x: F64, y: F64, base: F64,
             cfg: MultiViewConfig, sigma_px: float) -> float:
    """σ_z (m) of a swept tile's cells, eq. 5.3 for the widest pair of the views that see
    it: σ_z = Z²/(f·B)·σ_d with B their largest horizontal separation, Z the median range
    from those views to the tile's centre (the slant range: an oblique view sees the
    ground farther than its height above it) and σ_d = ``sigma_px``; inf without parallax.
    On rendered oblique flights (45° and 75° off nadir, 20 m up) the share of cells within
    1 σ_z is 0.75 and 0.76 at the default σ_d = 0.35 px (tests/sfm/test_sweep.py)."""
    zc = float(np.median(base))
    corners = np.array([[x[a], y[b], zc + o] for a in (0, -1) for b in (0, -1)
                        for o in (cfg.min_offset_m, cfg.max_offset_m)])
    seen = views_seeing(camera, wTcs, corners)
    if len(seen) < 2:
        return float("inf")
    cams = np.array([wTcs[k][:3, 3] for k in seen])
    centre = np.array([float(np.mean(x)), float(np.mean(y)), zc])
    rng = float(np.median(np.linalg.norm(cams - centre, axis=1)))
    spread = float(np.max(np.linalg.norm(cams[:, None, :2] - cams[None, :, :2], axis=-1)))
    if not spread > 0:
        return float("inf")
    return float(rng * rng / (camera.focal_px * spread) * sigma_px)


__all__ = ["BaseSurface", "SweepConfig", "sparse_point_sigma", "sweep_clouds"]
