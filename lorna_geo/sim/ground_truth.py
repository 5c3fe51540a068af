"""Exact ground-truth hazard maps of a DEM for a lander (DESIGN §7, §9).

For every cell centre p the lander footprint is the disk of cell centres within
``lander.footprint_radius_m`` of p. Over that whole disk a least-squares plane
z = a + b·dx + c·dy is fitted (dx, dy = offsets from p, metres); its slope is
atan(√(b² + c²)) and the roughness is the highest terrain above the plane inside the disk,
max(z − plane). A cell is safe when its disk lies wholly inside the DEM with no NaN,
slope ≤ ``max_slope_deg`` and roughness ≤ ``max_roughness_m``.

The disk is symmetric, so Σdx = Σdy = Σdx·dy = 0 and the normal equations are diagonal:
a = mean z, b = Σ dx·z / Σ dx², c = Σ dy·z / Σ dy². Both the fit and the maximum are
accumulated offset by offset over row blocks (exact, no approximation, cache-friendly).
This is the independent reference that scores the detector of ``lsd`` — it shares no code
with it on purpose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.dem import Dem
from lorna_geo.core.io import atomic_save_npz
from lorna_geo.core.lander import Lander
from lorna_geo.sim.terrain import Terrain


@dataclass(eq=False)
class HazardMaps:
    """slope_deg, roughness_m (H, W) float32, NaN where the footprint leaves the DEM or
    holds NaN; safe (H, W) bool; plane_z (H, W) height of the fitted plane at the centre."""

    slope_deg: NDArray[np.float32]
    roughness_m: NDArray[np.float32]
    safe: NDArray[np.bool_]
    plane_z: NDArray[np.float32]


def disk_offsets(radius_m: float, resolution: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(di, dj) integer offsets of the cells whose centres lie within ``radius_m`` of a
    cell centre (a relative tolerance of 1e-9 counts centres exactly on the circle)."""
    m = int(math.floor(radius_m / resolution + 1e-9))
    di, dj = np.mgrid[-m:m + 1, -m:m + 1]
    r2 = (di * resolution) ** 2 + (dj * resolution) ** 2
    inside = r2 <= radius_m * radius_m * (1 + 1e-9)
    return di[inside].astype(np.int64), dj[inside].astype(np.int64)


def hazard_maps(dem: Dem, lander: Lander, block_rows: int = 64) -> HazardMaps:
    """True slope / roughness / safe maps of ``dem`` for ``lander`` (see module doc)."""
    h = np.asarray(dem.height, dtype=np.float64)
    H, W = h.shape
    res = dem.resolution
    di, dj = disk_offsets(lander.footprint_radius_m, res)
    m = int(max(np.abs(di).max(), np.abs(dj).max()))
    dx = dj * res
    dy = di * res
    sxx = float(np.sum(dx * dx))
    syy = float(np.sum(dy * dy))
    n = len(di)
    slope = np.full((H, W), np.nan, dtype=np.float32)
    rough = np.full((H, W), np.nan, dtype=np.float32)
    plane = np.full((H, W), np.nan, dtype=np.float32)
    if min(H, W) <= 2 * m:
        return HazardMaps(slope, rough, np.zeros((H, W), bool), plane)
    # Interior cells only: their disk stays inside the DEM.
    Wi = W - 2 * m
    for r0 in range(m, H - m, block_rows):
        r1 = min(r0 + block_rows, H - m)
        nb = r1 - r0
        sz = np.zeros((nb, Wi))
        sxz = np.zeros((nb, Wi))
        syz = np.zeros((nb, Wi))
        for a, b, ox, oy in zip(di, dj, dx, dy, strict=True):
            zs = h[r0 + a:r1 + a, m + b:W - m + b]
            sz += zs
            if ox:
                sxz += ox * zs
            if oy:
                syz += oy * zs
        a0 = sz / n
        bx = sxz / sxx if sxx > 0 else np.zeros_like(sxz)
        cy = syz / syy if syy > 0 else np.zeros_like(syz)
        top = np.full((nb, Wi), -np.inf)
        tmp = np.empty((nb, Wi))
        for a, b, ox, oy in zip(di, dj, dx, dy, strict=True):
            np.subtract(h[r0 + a:r1 + a, m + b:W - m + b], a0, out=tmp)
            if ox:
                tmp -= ox * bx
            if oy:
                tmp -= oy * cy
            np.maximum(top, tmp, out=top)
        # NaN anywhere in the disk propagates into sz and top: that cell stays NaN.
        sl = np.degrees(np.arctan(np.hypot(bx, cy)))
        sl[~np.isfinite(a0)] = np.nan  # offsets with dx = dy = 0 do not reach bx, cy
        slope[r0:r1, m:W - m] = sl
        rough[r0:r1, m:W - m] = top
        plane[r0:r1, m:W - m] = a0
    with np.errstate(invalid="ignore"):
        safe = (np.isfinite(slope) & np.isfinite(rough)
                & (slope <= lander.max_slope_deg) & (rough <= lander.max_roughness_m))
    return HazardMaps(slope, rough, safe, plane)


def dem_with_safe(dem: Dem, lander: Lander) -> tuple[Dem, HazardMaps]:
    """A copy of ``dem`` with its ``safe`` mask filled from :func:`hazard_maps`."""
    hz = hazard_maps(dem, lander)
    return Dem(dem.height, dem.x0, dem.y0, dem.resolution, dem.sigma, dem.observed, hz.safe), hz


def terrain_with_safe(terrain: Terrain, lander: Lander) -> tuple[Terrain, HazardMaps]:
    """The same terrain (albedo, rocks, craters shared) with ``dem.safe`` filled."""
    dem, hz = dem_with_safe(terrain.dem, lander)
    return Terrain(dem, terrain.albedo, terrain.rocks, terrain.craters, dict(terrain.meta)), hz


def save_hazards_npz(path: str | Path, dem: Dem, hz: HazardMaps, lander: Lander) -> None:
    """``slope_deg``, ``roughness_m`` (NaN = footprint leaves the DEM / holds NaN), ``safe``,
    the grid (x0, y0, resolution) and the lander limits, atomically."""
    atomic_save_npz(path, slope_deg=hz.slope_deg, roughness_m=hz.roughness_m, safe=hz.safe,
                    x0=dem.x0, y0=dem.y0, resolution=dem.resolution,
                    footprint_radius_m=lander.footprint_radius_m,
                    max_slope_deg=lander.max_slope_deg, max_roughness_m=lander.max_roughness_m)
