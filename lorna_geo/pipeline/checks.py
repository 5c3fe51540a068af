"""What the close-range checks read and from where: the touchdown roughness of a check's
landing map, the least rough spot of a look, and the check altitudes and limits that
follow from the stereo rig and the lander (its view must hold the lander's envelope)."""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
from scipy import ndimage

from lorna_geo.core.camera import Camera
from lorna_geo.core.dem import Dem
from lorna_geo.core.lander import Lander
from lorna_geo.lsd.detect import Detection
from lorna_geo.lsd.hazards import exact_roughness_at
from lorna_geo.pipeline.config import RunnerConfig
from lorna_geo.sfm.config import DenseConfig

log = logging.getLogger(__name__)


def clearance_above_ground(ground: Dem, top: Dem, lander: Lander, x: float, y: float,
                           radius_m: float) -> float:
    """Belly clearance (m) the lander needs at world (x, y): the highest ``top`` cell (the
    map's per-cell upper height quantile, :meth:`MultiResMap.upper_dem`) above the plane
    fitted over the lander's envelope disk to ``ground`` (the cell means, same grid), the
    worst over the cells within ``radius_m`` of (x, y); inf where a disk leaves the grid or
    holds an unknown cell.

    Why the plane comes from the means: fitted to the upper quantile, as the detector does
    on the close-range map, it sits 0.025-0.045 m above the true ground plane (the quantile
    lifts every cell by the rig's noise and the cell's own relief), while a narrow rock tip
    reads at its full height in that statistic: against the lifted plane the tip loses
    the lift. Monte Carlo trial 36 (jezero) landed over a tip 0.1005 m above the true
    plane that the final check read 0.054 m; this reads it 0.091-0.102 m. Over 48 points
    of jezero and rocky at 1.6 m (true pose) it read 0.006 m under the truth at worst and
    0.024 m over it at the median (docs/flight.md, "The final check's clearance")."""
    if ground.shape != top.shape or ground.resolution != top.resolution:
        raise ValueError(f"clearance_above_ground: ground {ground.shape} at {ground.resolution} m "
                         f"and top {top.shape} at {top.resolution} m must share one grid")
    # the window the disks of the cells near (x, y) reach, heights only (a known height is
    # usable here: the check's map was made of the rig's own frames)
    h = lander.envelope_radius_m + radius_m + 2.0 * ground.resolution
    try:
        g, t = (d.crop(x - h, x + h, y - h, y + h) for d in (ground, top))
    except ValueError:
        return math.inf
    g, t = (Dem(d.height, d.x0, d.y0, d.resolution) for d in (g, t))
    cells = cells_near(g, x, y, radius_m)
    if cells is None:
        return math.inf
    worst = -math.inf
    for i, j in cells:
        r = exact_roughness_at(g, lander, i, j, top=t)[0]
        if not math.isfinite(r):
            return math.inf
        worst = max(worst, r)
    return worst


def cells_near(grid: Dem, x: float, y: float, radius_m: float) -> list[tuple[int, int]] | None:
    """(row, col) of ``grid``'s cells whose centres lie within ``radius_m`` of world (x, y),
    and always the cell holding (x, y); None when (x, y) is off the grid."""
    xs, ys = grid.cell_centers()
    i, j = (int(v) for v in grid.world_to_cell(x, y))
    H, W = grid.shape
    if not (0 <= i < H and 0 <= j < W):
        return None
    k = int(math.ceil(radius_m / grid.resolution))
    i0, i1, j0, j1 = max(0, i - k), min(H, i + k + 1), max(0, j - k), min(W, j + k + 1)
    dx = xs[j0:j1][None, :] - x
    dy = ys[i0:i1][:, None] - y
    near = dx * dx + dy * dy <= radius_m * radius_m
    near[i - i0, j - j0] = True
    return [(int(a) + i0, int(b) + j0) for a, b in np.argwhere(near)]


def touchdown_roughness(det: Detection, x: float, y: float, radius_m: float) -> float:
    """Largest roughness (m) of ``det``'s landing-map cells within ``radius_m`` of world
    (x, y) — where the lander may actually touch down — and at least the cell at (x, y)
    itself; inf outside the map or where one of them is unknown. Exact only where the
    detection evaluated roughness exactly (``LsdConfig.exact_band_m``): elsewhere the map
    holds the detector's conservative bound."""
    cells = cells_near(det.safe_map, x, y, radius_m)
    if cells is None:
        return math.inf
    vals = np.asarray(det.roughness_m)[tuple(np.array(cells).T)]
    return float(vals.max()) if np.isfinite(vals).all() else math.inf


def least_rough_cell(det: Detection, lander: Lander, touchdown_radius_m: float = 0.0,
                     min_safe_radius_m: float = 0.0,
                     within: tuple[float, float, float] | None = None,
                     least_steep: bool = False) -> tuple[int, int] | None:
    """(row, col) of the landing-map cell with the lowest roughness among those whose
    footprint the map covers (finite roughness) and whose slope is within the lander's
    limit — the spot least likely to hurt when nothing passes; None if there is none.

    ``least_steep``: when every known cell is steeper than the limit, the least steep of
    them (the least rough on a tie) instead of None, logged as such; the caller tells it
    apart by its slope (``det.slope_deg`` over ``lander.max_slope_deg``). It is a last
    resort's place, for an emergency that has nowhere else left to look: a tilt is what
    tips a lander over, so the least tilted ground is the least bad.

    ``touchdown_radius_m`` > 0 judges each cell by the worst cell within that radius (as
    :func:`touchdown_roughness` does: where the lander may actually touch down);
    ``min_safe_radius_m`` > 0 prefers, when there are any, the cells whose safe area
    (``det.distance_m``) reaches that far; ``within`` = (x, y, r) keeps to the cells within
    r (m) of world (x, y), and at least the cell there."""
    r = np.asarray(det.roughness_m, dtype=float)
    r = np.where(np.isfinite(r), r, np.inf)
    k = int(math.floor(touchdown_radius_m / det.safe_map.resolution + 1e-9))
    if k > 0:
        di, dj = np.mgrid[-k:k + 1, -k:k + 1]
        disk = di * di + dj * dj <= k * k
        # outside the map counts as unknown (inf): a spot at the map's edge is not judged
        r = ndimage.grey_dilation(r, footprint=disk, mode="constant", cval=np.inf)
    slope = np.asarray(det.slope_deg, dtype=float)
    known = np.isfinite(r)
    if within is not None:
        xs, ys = det.safe_map.cell_centers()
        x, y, rad = within
        near = (xs[None, :] - x) ** 2 + (ys[:, None] - y) ** 2 <= rad * rad
        i, j = det.safe_map.world_to_cell(x, y)
        if 0 <= i < r.shape[0] and 0 <= j < r.shape[1]:
            near[int(i), int(j)] = True
        known &= near
    ok = known & (slope <= lander.max_slope_deg)
    if min_safe_radius_m > 0:
        wide = ok & (np.asarray(det.distance_m) >= min_safe_radius_m)
        ok = wide if wide.any() else ok
    if not ok.any():
        known &= np.isfinite(slope)
        if not least_steep or not known.any():
            return None
        # lexicographic (slope, roughness): the least tilted, then the least rough of those
        order = np.lexsort((np.where(known, r, np.inf).ravel(), np.where(known, slope, np.inf).ravel()))
        i, j = np.unravel_index(int(order[0]), r.shape)
        log.info("every known cell is steeper than %.1f°: the least steep, %.1f° at cell (%d, %d)",
                 lander.max_slope_deg, slope[i, j], i, j)
        return int(i), int(j)
    i, j = np.unravel_index(int(np.argmin(np.where(ok, r, np.inf))), r.shape)
    return int(i), int(j)


def rig_view_m(camera: Camera, dense: DenseConfig, altitude_m: float) -> tuple[float, float]:
    """(width, height) in metres of the ground a nadir rig at ``altitude_m`` over flat
    ground measures depth on: the left image less the columns SGBM cannot match (its
    disparity band) and the block's border."""
    w = camera.width - dense.num_disparities - dense.block_size
    h = camera.height - dense.block_size
    return (w * altitude_m / camera.focal_px, h * altitude_m / camera.focal_px)


def view_altitude_m(camera: Camera, dense: DenseConfig, lander: Lander, margin_m: float) -> float:
    """The lowest altitude (m above flat ground) from which the rig's view
    (:func:`rig_view_m`) holds the lander's envelope with ``margin_m`` all round in its
    short direction: below it no cell near the view's centre has its footprint measured."""
    w, h = rig_view_m(camera, dense, 1.0)
    return 2.0 * (lander.envelope_radius_m + margin_m) / min(w, h)


def check_altitudes(camera: Camera, dense: DenseConfig, lander: Lander, cfg: RunnerConfig,
                    z_max: float) -> tuple[float, float]:
    """(verification, final check) altitudes of the close-range checks: the fractions of
    the rig's z_max the depth error asks for (``verification_margin``,
    ``final_check_margin``), raised where the view would not hold the lander's envelope,
    the landing margin around the touchdown point and the centring error of the check
    (``verify_centring_m`` / ``final_centring_m``): the final check at 0.3·z_max ≈ 1.65 m
    sees 3.7 × 3.1 m, less than the 3.9 m envelope of the jpl2015 lander, and every one of
    its final checks failed on an incomplete footprint. The default lander (Ø 2 m) is
    within its fractions of z_max (2.2 and 1.5 m needed), so its altitudes do not move."""
    verify = max(cfg.verification_margin * z_max,
                 view_altitude_m(camera, dense, lander, cfg.landing_margin_m + cfg.verify_centring_m))
    final = max(cfg.final_check_margin * z_max,
                view_altitude_m(camera, dense, lander, cfg.landing_margin_m + cfg.final_centring_m))
    return verify, final


def clearance_sigma_gate_m(cfg: RunnerConfig, z_max: float, verify_altitude_m: float) -> float:
    """The clearance statistic's σ gate (``clearance_max_sigma_m``) for the check
    altitudes in use: the gate passes the rig points seen from a little above the nominal
    verification altitude (0.45·z_max), and rig σ_z grows as z² (eq. 5.3), so a
    verification flown higher for a larger lander gets the gate scaled by the square of
    the altitude ratio (the same points, from the same relative height); unchanged at the
    nominal altitude."""
    nominal = cfg.verification_margin * z_max
    return cfg.clearance_max_sigma_m * max(1.0, verify_altitude_m / nominal) ** 2


def close_range_lander(lander: Lander, cfg: RunnerConfig) -> Lander:
    """The lander as the close-range checks judge it: its roughness margin is the rig's
    own (``verify_roughness_margin_m``) and its slope margin at most
    ``verify_slope_margin_deg``. The default lander has no margins, so it is judged as
    before."""
    return dataclasses.replace(
        lander, slope_margin_deg=min(lander.slope_margin_deg, cfg.verify_slope_margin_deg),
        roughness_margin_m=cfg.verify_roughness_margin_m)
