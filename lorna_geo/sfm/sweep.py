"""Dense heights of a whole survey by a multi-view plane sweep, for views no pair rectifies.

Why: the rectified pairs of :func:`lorna_geo.sfm.dense.dense_pair` need each pair's
epipoles outside both images. An oblique camera carried along its viewing direction (a
kite or a pole survey looking ahead, odm_data_lewis: 50–83° off nadir) moves towards the
ground it sees, so every consecutive pair has its epipole inside the image and no pair
rectifies. A plane sweep in the world frame does not care how the cameras moved: each
ground cell's height is the one at which all the views that see it agree (Collins 1996;
Furukawa & Hernández, *Multi-View Stereo: A Tutorial*, 2015, §2–3).

How (:func:`sweep_clouds`):

1. the ground window is cut into square tiles of ``tile_cells`` cells of ``cell_m``;
2. the base surface is the sparse points' heights, gridded on cells of ``base_cell_m``
   (:class:`BaseSurface`: median per cell, empty cells filled from the nearest one);
3. a tile's sweep spans the heights of the sparse points over it and one base cell round
   it, relative to that base (2nd to 98th percentile, ± ``pad_m``); tiles with fewer than
   ``min_sparse`` such points are left out (no evidence of where the ground is);
4. :func:`lorna_geo.sfm.multiview.height_field` sweeps the tile in the views that see all
   of it (up to ``max_views``, spread evenly), without the per-patch registration the
   site check uses (it would absorb a base-height error as a shift between views);
5. a tile is kept when the sparse points held out of steps 2–3 (every fifth) agree with
   the swept heights (median distance ≤ ``check_sigmas`` × √(σ_z² + (cell/2)²): feature
   triangulation and photo-consistency are two independent measures of one surface);
   its swept cells (least cost clearly below the
   mean cost over the sweep) become one point cloud, each point with σ_z of eq. 5.3 for
   the widest pair of the views that see the tile at their slant range (:func:`_sigma_z`).

Cells stay unswept where fewer than ``min_views`` views see the whole tile, on textureless
ground, and where occluders (trees, buildings seen from the side) break photo-consistency:
their least cost is not clearly below the mean.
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
from lorna_geo.sfm.multiview import height_field, views_seeing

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
    held-out sparse points (every fifth, left out of the base and the span) lie on it and
    their median distance to the swept heights is at most check_sigmas × √(σ_z² + (cell/2)²)
    (a Gaussian residual's median is 0.67 σ: 2 × is three times what a right sweep gives).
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

    def __post_init__(self) -> None:
        if self.tile_cells < 8:
            raise ValueError(f"sweep.tile_cells must be >= 8, got {self.tile_cells}")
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


def sweep_clouds(images: Sequence[NDArray[Any]], wTcs: Sequence[F64], camera: Camera,
                 points: F64, cell_m: float, cfg: SweepConfig | None = None,
                 bounds: tuple[float, float, float, float] | None = None,
                 progress: ProgressFn = null_progress, timestamp: float = 0.0
                 ) -> tuple[list[PointCloud], dict[str, Any]]:
    """Point clouds (world frame, one per swept tile) of the ground the views see.

    images: grey images of the views; wTcs: their poses (camera → world, the sparse
    points' frame); points: (N, 3) sparse world points (the base surface and each tile's
    sweep span); cell_m: the output cell (m); bounds: (x_min, y_min, x_max, y_max) of the
    window (default: the sparse points' 2nd–98th percentiles). Returns the clouds and a
    summary (tiles swept / skipped and why, points)."""
    cfg = cfg or SweepConfig()
    if not (math.isfinite(cell_m) and cell_m > 0):
        raise ValueError(f"sweep: cell_m must be positive, got {cell_m}")
    P = np.asarray(points, np.float64).reshape(-1, 3)
    P = P[np.isfinite(P).all(axis=1)]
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
    t = cfg.tile_cells
    nx = max(1, int(math.ceil((x_max - x_min) / (t * cell_m))))
    ny = max(1, int(math.ceil((y_max - y_min) / (t * cell_m))))
    mv = MultiViewConfig(window_cells=cfg.window_cells, step_px=cfg.step_px,
                         min_views=cfg.min_views, max_views=cfg.max_views,
                         min_contrast=cfg.min_contrast, median_cells=cfg.median_cells,
                         align_iterations=0)
    # every fifth sparse point is held out of the base and the sweep span: the tiles are
    # checked against them (a sweep that stayed near a base made from the same points
    # would agree with those points whatever the images say)
    held = np.arange(len(P)) % 5 == 4
    if (~held).sum() >= cfg.min_sparse:
        P, Pc = P[~held], P[held]
    else:
        Pc = P
    surface = BaseSurface.from_points(P, cfg.base_cell_m)
    clouds: list[PointCloud] = []
    chk: list[float] = []  # held-out points' median distance to the swept heights, a tile each
    summary["tiles"] = nx * ny
    done = 0
    for ti in range(ny):
        for tj in range(nx):
            done += 1
            progress(done, nx * ny, f"sweep tile {done}/{nx * ny}")
            x = x_min + (tj * t + np.arange(t) + 0.5) * cell_m
            y = y_min + (ti * t + np.arange(t) + 0.5) * cell_m
            # the sparse points over the tile and one base cell round it (a survey's
            # sparse cloud is thin: ~1 point per 10 m² on odm_data_lewis)
            mrg = 0.5 * cell_m + cfg.base_cell_m
            inside = ((P[:, 0] >= x[0] - mrg) & (P[:, 0] < x[-1] + mrg)
                      & (P[:, 1] >= y[0] - mrg) & (P[:, 1] < y[-1] + mrg))
            if int(inside.sum()) < cfg.min_sparse:
                skipped["few_sparse_points"] = skipped.get("few_sparse_points", 0) + 1
                continue
            # (before the sweep: a tile that cannot be checked is not swept)
            own = ((Pc[:, 0] >= x[0] - 0.5 * cell_m) & (Pc[:, 0] < x[-1] + 0.5 * cell_m)
                   & (Pc[:, 1] >= y[0] - 0.5 * cell_m) & (Pc[:, 1] < y[-1] + 0.5 * cell_m))
            if int(own.sum()) < cfg.min_check_points:
                skipped["few_sparse_points_to_check"] = skipped.get("few_sparse_points_to_check", 0) + 1
                continue
            base = surface.on_grid(x, y)
            resid = P[inside, 2] - surface.at(P[inside, 0], P[inside, 1])
            r_lo, r_hi = np.percentile(resid, [2.0, 98.0])
            lo_off = float(np.clip(r_lo - cfg.pad_m, -cfg.max_offset_m, -cfg.step_px * 1e-3))
            hi_off = float(np.clip(r_hi + cfg.pad_m, cfg.step_px * 1e-3, cfg.max_offset_m))
            tile_cfg = dataclasses.replace(mv, min_offset_m=min(lo_off, -1e-3),
                                           max_offset_m=max(hi_off, 1e-3))
            hf = height_field(images, wTcs, camera, x, y, base, tile_cfg)
            if hf.n_views < cfg.min_views:
                skipped["few_views"] = skipped.get("few_views", 0) + 1
                continue
            if not hf.resolved.any():
                skipped["no_cell_resolved"] = skipped.get("no_cell_resolved", 0) + 1
                continue
            sig = _sigma_z(camera, wTcs, x, y, base, tile_cfg, cfg.sigma_px)
            if not math.isfinite(sig):
                skipped["no_parallax"] = skipped.get("no_parallax", 0) + 1
                continue
            # the sweep must agree with the features triangulated over the tile: two
            # independent measures of one surface (a wrong minimum over low or repeated
            # texture, or trees seen edge-on, makes the photo-consistency surface wander)
            ci = np.clip(((Pc[own, 1] - y[0]) / cell_m + 0.5).astype(np.int64), 0, t - 1)
            cj = np.clip(((Pc[own, 0] - x[0]) / cell_m + 0.5).astype(np.int64), 0, t - 1)
            disagree = float(np.median(np.abs(hf.z[ci, cj] - Pc[own, 2])))
            chk.append(disagree)
            if not disagree <= cfg.check_sigmas * math.hypot(sig, 0.5 * cell_m):
                skipped["disagrees_with_sparse"] = skipped.get("disagrees_with_sparse", 0) + 1
                continue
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
    log.info("plane sweep: %d of %d tiles swept, %d points at %.3f m", summary["swept"],
             nx * ny, summary["points"], cell_m)
    return clouds, summary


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


__all__ = ["BaseSurface", "SweepConfig", "sweep_clouds"]
