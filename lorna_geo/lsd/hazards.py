"""Fast hazard maps of a lander on a DEM: slope, roughness (belly clearance), uncertainty.

For every cell centre c the lander's *envelope* is the disk of cell centres within
``lander.envelope_radius_m`` of c (the footprint circle plus footpads centred on it; the
same disk convention as :mod:`lorna_geo.sim.ground_truth`). A cell is safe when its
envelope lies wholly inside the grid on known cells (:func:`usable_cells`; at most
``cfg.max_filled_fraction`` of them filled from a parent layer rather than observed), the
slope of the plane fitted over it is ≤ ``lander.detector_max_slope_deg``, the
highest terrain above that plane inside it (roughness) is ≤
``lander.detector_max_roughness_m`` and the largest height 1-σ inside it is ≤
``lander.max_uncertainty_m``.

What is exact and what is a bound:

- **Plane** (exact, to float32 rounding): the disk is symmetric, so the least-squares plane
  z = a + gx·dx + gy·dy has a = mean z, gx = Σ dx·z / Σ dx², gy = Σ dy·z / Σ dy²; the three
  moments are disk-kernel correlations done with one real DFT of the heights and one
  inverse per moment (``cv2.dft``). ``slope_deg`` is exact.
- **Roughness** r(c) = max_d [z(c+d) − a − g·d] is decided against the limit by branch and
  bound, each level only on the cells the previous one left undecided:
  level 0 (every cell): one grey dilation with the disk whose keys pack the quantised
  height with the cell index (:func:`_argmax_dilate`) gives M ≥ max_d z(c+d) and the cell
  p* holding it, so M − a + |g|ρ ≥ r ≥ z(p*) − a − g·(p* − c) (ρ = max |d|; the lower
  bound is an exact value);
  optional sector level (``cfg.sectors``): annular sectors with analytic tilt extremes;
  then a tree of pieces of the disk (:func:`_piece_tree`): a 3 × 3 grid of blocks, each
  the bounding box of the disk cells in it (it may hold cells outside the disk, so it
  gives an upper bound only), covered by rectangles inside the disk (sides ≤
  ``cfg.block_splits``), each rectangle split into quadrants down to single cells. A
  piece P of box centre d_P and half extents (ex, ey) has D_P = max over P (one rectangle
  dilation per shape, read at c + offset) and D_P − g·d_P ∓ (|gx|·ex + |gy|·ey) − a
  bound the maximum over P. Only the
  pieces whose upper bound exceeds the limit (− ``cfg.exact_band_m``) are split; a cell
  is decided when a lower bound exceeds the limit (+ band) or no such piece is left;
  single cells are exact values. ``roughness_m`` holds the exact value where
  ``roughness_exact`` and the tightest *upper* bound found elsewhere, so the map is
  conservative and ``safe`` is exactly what exact roughness would give (cells within the
  band of the limit are always exact).
- **Compiled loops**: the plane from the moments, the argmax keys, level 0 and the levels
  ≥ 1 of the branch and bound (cell by cell, level by level) are numba kernels
  (``cache=True, nogil=True``: compiled once per machine into ``__pycache__``, ≈ 3 s; a
  process then loads them in ≈ 0.4 s). Their float32 arithmetic is operation for
  operation that of the numpy / OpenCV formulation they replaced, multiply-adds rounded
  once (:func:`_fma32`, as OpenCV's float32 ``scaleAdd`` / ``addWeighted`` do in their
  SIMD loops; their scalar loops may round twice, so OpenCV is not the reference: the
  exact value rounded once is). Loops over many cells keep few arrays each, or one work
  array at fixed row offsets, so that the compiler vectorises them; level 2 of the branch
  and bound runs over whole runs of cells, masked (per cell the same operations on the
  same values: the same bits).
- **Uncertainty**: the largest cell σ inside the envelope (grey dilation; exact).
- **Footpad model** (``cfg.plane_model == "footpads"``, landers with ≥ 3 pads): for each
  yaw of ``cfg.footpad_yaws_deg`` every pad rests on the highest terrain under its disk
  (dilation with the pad disk, sampled bilinearly at the pad centre), the plane through
  the pads (least squares; exact for 3 pads) gives a slope, and the belly clearance is the
  roughness above that plane over the base plate disk (same coarse-to-fine evaluation). A
  cell is a hazard if the disk plane or any yaw is.

Modules: this one is the entry (:class:`Hazards`, :func:`compute_hazards`,
:func:`refine_exact`, :func:`exact_roughness_at`; the private names of the others stay
importable from here); :mod:`~lorna_geo.lsd.hazards_plane` the moments and planes,
:mod:`~lorna_geo.lsd.hazards_dilate` the grey dilations (disk, boxes, argmax keys),
:mod:`~lorna_geo.lsd.hazards_tree` the piece tree and its maps (:class:`_DiskBlocks`),
:mod:`~lorna_geo.lsd.hazards_bnb` the branch and bound, :mod:`~lorna_geo.lsd._work` the
per-thread work arrays and the rounded-once multiply-add.
"""

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from lorna_geo.core.dem import Dem
from lorna_geo.core.lander import Lander
from lorna_geo.lsd import _work
from lorna_geo.lsd._work import _NEG, _fma32, _scratch
from lorna_geo.lsd.config import LsdConfig
from lorna_geo.lsd.hazards_bnb import (
    _bnb_cells,
    _clearance,
    _level0_cells,
    _offset_lut,
    _refine,
    _sector_level,
)
from lorna_geo.lsd.hazards_dilate import (
    _argmax_dilate,
    _box_maxima,
    _centred_rects,
    _disk_dilate,
    _kernel,
    _pack_keys,
    _ring_plan,
)
from lorna_geo.lsd.hazards_plane import (
    _disk_moments,
    _div_rows,
    _footpad_planes,
    _hypot_rows,
    _kernel_spectrum,
    _moment_stream,
    disk_offsets,
)
from lorna_geo.lsd.hazards_tree import _DiskBlocks, _piece_tree, _sector_maps

__all__ = ["Hazards", "compute_hazards", "disk_offsets", "exact_roughness_at", "refine_exact",
           "release_work_arrays", "usable_cells"]
# (the private names above stay importable from here: tests and tools use them)
_REEXPORTED = (_NEG, _fma32, _scratch, _bnb_cells, _level0_cells, _refine, _sector_level, _argmax_dilate,
               _box_maxima, _centred_rects, _kernel, _pack_keys, _kernel_spectrum, _piece_tree, _sector_maps)


def release_work_arrays(caches: bool = False) -> int:
    """Drop this thread's work arrays (≈ 100 MiB after a 1000 × 1000 map, kept for the
    next call); returns the bytes released. ``caches``: also the per-size caches (kernel
    spectra, piece trees, offset tables, disk plans), as before a first call on a new map
    size. The next call allocates them again."""
    n = _work.release_work_arrays()
    if caches:
        for f in (_kernel_spectrum, _piece_tree, _offset_lut, _centred_rects, _ring_plan):
            f.cache_clear()
    return n


@dataclass(eq=False)
class Hazards:
    """Hazard maps of one DEM layer, all (H, W) on the DEM's grid.

    slope_deg: plane slope (deg), NaN where the envelope is incomplete.
    roughness_m: highest terrain above the plane inside the envelope (m); exact where
        ``roughness_exact``, a conservative upper bound elsewhere; NaN where incomplete.
    uncertainty_m: largest height 1-σ inside the envelope (m); 0 without a σ map.
    plane_z: height of the fitted plane at the cell centre (world z, m).
    gx, gy: plane gradient dz/dx, dz/dy.
    complete: envelope inside the grid on known cells only.
    safe: the landing map.
    n_exact: cells whose roughness evaluation reached single cells (exact values).
    """

    slope_deg: NDArray[np.float32]
    roughness_m: NDArray[np.float32]
    roughness_exact: NDArray[np.bool_]
    uncertainty_m: NDArray[np.float32]
    plane_z: NDArray[np.float32]
    gx: NDArray[np.float32]
    gy: NDArray[np.float32]
    complete: NDArray[np.bool_]
    safe: NDArray[np.bool_]
    resolution: float
    radius_m: float
    max_slope_deg: float
    max_roughness_m: float
    n_exact: int = 0


def usable_cells(dem: Dem) -> NDArray[np.bool_]:
    """Cells whose height may be used: finite, and observed — or, in a map, filled from a
    parent layer (finite but not observed) *with* a finite σ, which then enters the
    uncertainty limit and p_safe. Everything else is unknown and never safe."""
    ok = np.isfinite(np.asarray(dem.height))
    if dem.observed is not None:
        obs = np.asarray(dem.observed, dtype=bool)
        if dem.sigma is not None:
            ok &= obs | np.isfinite(np.asarray(dem.sigma))
        else:
            ok &= obs
    return ok


# ulps of the largest |height − ref| that the float32 plane and roughness may be off by
# (observed: 1 ulp; the DFT moments and the tilt terms each round a few times)
_GUARD_ULPS = 16


def _rounding_guards(hz: NDArray[np.float32], radius_m: float,
                     extremes: tuple[float, float] | None = None) -> tuple[float, float]:
    """How far inside the roughness limit (m) and the slope limit (deg) a float32 value must
    be for the exact value to be inside too: ``_GUARD_ULPS`` ulps of the largest height
    above or below the reference (at least 1 m), and that over the envelope radius as a
    tilt. Micrometres and 1e-4 degrees on the terrains here: no usable cell is lost.
    ``extremes``: (max, min) of ``hz`` when known."""
    # max |hz| as max(max, −min, 0): the same value without an |hz| map (unknown cells
    # hold 0 here; abs and negation are exact)
    hi, lo = extremes if extremes is not None else (float(hz.max(initial=0.0)), float(hz.min(initial=0.0)))
    big = max(hi, -lo, 0.0)
    e = _GUARD_ULPS * float(np.finfo(np.float32).eps) * max(big, 1.0)
    return e, math.degrees(e / max(radius_m, 1e-6))


@njit(cache=True, nogil=True)
def _considered(base_ok, slope, slim):  # noqa: ANN001, ANN201
    """base_ok & (slope <= slim) (float32 comparison, as numpy's with a weak scalar)."""
    out = np.empty(base_ok.shape, np.bool_)
    b, s, o = base_ok.ravel(), slope.ravel(), out.ravel()
    for k in range(np.uint64(b.size)):
        o[k] = b[k] & (s[k] <= slim)
    return out


@njit(cache=True, nogil=True)
def _finish(complete, base_ok, slope, rough, exact, slim, rlim, safe):  # noqa: ANN001, ANN201
    """In one pass: slope and roughness NaN where the envelope is incomplete, exact only
    where complete, safe = base_ok & slope <= slim & rough <= rlim (NaN compares false):
    the numpy expressions' values, without their eight passes over the grid."""
    c, b, o = complete.ravel(), base_ok.ravel(), safe.ravel()
    s, r, e = slope.ravel(), rough.ravel(), exact.ravel()
    nan = np.float32(np.nan)
    for k in range(np.uint64(c.size)):
        ck = c[k]
        sk = s[k] if ck else nan
        rk = r[k] if ck else nan
        s[k] = sk
        r[k] = rk
        e[k] = e[k] & ck
        o[k] = b[k] & (sk <= slim) & (rk <= rlim)


def compute_hazards(dem: Dem, lander: Lander, cfg: LsdConfig | None = None) -> Hazards:
    """Hazard maps of ``dem`` for ``lander`` (see the module doc for what is exact)."""
    cfg = cfg or LsdConfig()
    h = np.asarray(dem.height)
    H, W = h.shape
    res = dem.resolution
    valid = usable_cells(dem)
    all_valid = bool(valid.all())
    filled = valid & ~np.asarray(dem.observed, dtype=bool) if dem.observed is not None else None
    # Heights relative to a central value keep float32 moments accurate on high terrain
    # (any central value will do: the median of a subsample).
    sample = h.ravel()[::61] if all_valid else h.ravel()[::61][valid.ravel()[::61]]
    if sample.size == 0 and valid.any():
        sample = h[valid]
    ref = float(np.median(sample)) if sample.size else 0.0
    # (hz, a and |g| live in this thread's work arrays: nothing returned holds them)
    hz = (np.subtract(h, np.float32(ref), out=_scratch("hz", h.shape, np.float32)) if h.dtype == np.float32
          else (h.astype(np.float64) - ref).astype(np.float32))
    if all_valid:
        hm = hz
    else:
        hz[~valid] = 0.0
        hm = np.where(valid, hz, _NEG).astype(np.float32)
    R = lander.envelope_radius_m
    # (the extremes serve the guards and, where hm is hz, the argmax keys' quantum)
    ext = (float(hz.max()), float(hz.min())) if hz.size else None
    rg, sg = _rounding_guards(hz, R, ext)
    di, dj = disk_offsets(R, res)
    m = int(max(np.abs(di).max(), np.abs(dj).max()))
    slim, rlim = lander.detector_max_slope_deg, lander.detector_max_roughness_m
    # float32 rounding can put a value a few ulps of the heights on the safe side of a
    # limit that the exact (float64) value exceeds: the tests below keep that far inside
    # (the branch and bound decides against the same guarded limit)
    slim_g, rlim_g = slim - sg, rlim - rg
    if 2 * m + 1 > min(H, W) or not valid.any():
        nanmap = np.full((H, W), np.nan, np.float32)
        z = np.zeros((H, W), bool)
        return Hazards(nanmap, nanmap.copy(), z, np.zeros((H, W), np.float32), nanmap.copy(),
                       np.zeros((H, W), np.float32), np.zeros((H, W), np.float32), z, z.copy(),
                       res, R, slim, rlim)
    if all_valid:
        # the disk reaches m cells along the axes, nowhere further
        complete = np.zeros((H, W), bool)
        complete[m:H - m, m:W - m] = True
    else:
        inv = (~valid).astype(np.uint8)
        complete = _disk_dilate(inv, _kernel(di, dj, m, dtype=np.uint8), 1) == 0
    dx, dy = dj * res, di * res
    n = float(len(di))
    if filled is not None and filled.any():
        (nf,) = _disk_moments(filled.astype(np.float32), di, dj, (np.ones(len(di)),), "mom")
        complete &= nf <= np.float32(cfg.max_filled_fraction * n + 0.5)
    # the plane a = Σz / n, g = Σ d·z / Σ d² from the moments, each used as soon as it is
    # made (one shared work array for the three)
    gx, gy = np.empty((H, W), np.float32), np.empty((H, W), np.float32)
    a, gn = _scratch("plane_a", (H, W), np.float32), _scratch("plane_gn", (H, W), np.float32)
    coef = ((np.float32(n), a), (np.float32(np.sum(dx * dx)), gx), (np.float32(np.sum(dy * dy)), gy))
    for k, mom in _moment_stream(hz, di, dj, (np.ones(len(di)), dx, dy), "mom"):
        _div_rows(mom, coef[k][0], coef[k][1])
    _hypot_rows(gx, gy, gn)
    slope = np.arctan(gn)
    slope *= np.float32(180.0 / math.pi)
    if dem.sigma is not None:
        sig = np.where(valid, np.nan_to_num(np.asarray(dem.sigma, np.float32), nan=np.inf), 0)
        unc = _disk_dilate(sig.astype(np.float32), _kernel(di, dj, m, dtype=np.uint8), 0.0)
        base_ok = complete & (unc <= lander.max_uncertainty_m)
    else:
        unc = np.zeros((H, W), np.float32)
        base_ok = complete & (lander.max_uncertainty_m >= 0.0)
    # (the box maps in work arrays: the blocks live only inside this call)
    blocks = _DiskBlocks(hm, di, dj, m, res, cfg.block_splits, cfg.sectors, "box_env",
                         ext if hm is hz else None)
    consider = _considered(base_ok, slope, np.float32(slim_g))
    rough, exact, n_exact = _clearance(blocks, a, gx, gy, consider, rlim_g, cfg.exact_band_m, gn)
    footpads = cfg.plane_model == "footpads" and lander.n_footpads >= 3
    if footpads:
        pdi, pdj = disk_offsets(lander.footprint_radius_m, res)
        pm = int(max(np.abs(pdi).max(), np.abs(pdj).max()))
        plate = _DiskBlocks(hm, pdi, pdj, pm, res, cfg.block_splits, cfg.sectors, "box_plate")
        for pa, pgx, pgy in _footpad_planes(hm, lander, res, cfg.footpad_yaws_deg):
            ps = np.degrees(np.arctan(np.hypot(pgx, pgy))).astype(np.float32)
            slope = np.fmax(slope, ps)
            consider = base_ok & (slope <= slim_g) & (rough <= rlim_g)
            pr, pe, k = _clearance(plate, pa, pgx, pgy, consider, rlim_g, cfg.exact_band_m)
            exact &= pe | (pr <= rough)
            rough = np.fmax(rough, pr)
            n_exact += k
    rough = rough.astype(np.float32, copy=False)
    safe = np.empty((H, W), bool)
    _finish(complete, base_ok, slope, rough, exact, np.float32(slim_g), np.float32(rlim_g), safe)
    return Hazards(slope, rough, exact,
                   unc.astype(np.float32, copy=False), a + np.float32(ref), gx, gy, complete, safe, res, R,
                   slim, rlim, n_exact)


def refine_exact(hz: Hazards, dem: Dem, lander: Lander, where: NDArray[np.bool_]) -> int:
    """Make ``hz.roughness_m`` exact (in place) at the complete cells of ``where`` that
    hold only a bound (same envelope and plane as :func:`compute_hazards`). Returns the
    number of cells evaluated."""
    todo = where & hz.complete & ~hz.roughness_exact
    idx = np.flatnonzero(todo)
    if idx.size == 0:
        return 0
    # Relative to the plane height at the centre, so float32 keeps sub-mm precision.
    h = np.asarray(dem.height, dtype=np.float32).ravel()
    W = dem.shape[1]
    di, dj = disk_offsets(lander.envelope_radius_m, dem.resolution)
    gx = hz.gx.ravel()[idx]
    gy = hz.gy.ravel()[idx]
    pz = hz.plane_z.ravel()[idx]
    res = np.float32(dem.resolution)
    best = np.full(idx.size, -np.inf, dtype=np.float32)
    for a, b in zip(di, dj, strict=True):
        v = h[idx + (a * W + b)]
        v -= pz
        v -= gx * (np.float32(b) * res)
        v -= gy * (np.float32(a) * res)
        np.maximum(best, v, out=best)
    hz.roughness_m.ravel()[idx] = best
    hz.roughness_exact.ravel()[idx] = True
    return int(idx.size)


def exact_roughness_at(dem: Dem, lander: Lander, i: int, j: int,
                       top: Dem | None = None) -> tuple[float, float, float]:
    """(roughness_m, slope_deg, plane_z) of the envelope disk plane at cell (i, j), exact
    in float64; NaN when the envelope leaves the grid or holds unknown cells. With
    ``top`` (same grid): the plane is still ``dem``'s, the roughness the highest ``top``
    cell above it (a map's upper height quantile over the plane of its cell means)."""
    h = np.asarray(dem.height, dtype=np.float64)
    H, W = h.shape
    di, dj = disk_offsets(lander.envelope_radius_m, dem.resolution)
    ii, jj = i + di, j + dj
    if ii.min() < 0 or jj.min() < 0 or ii.max() >= H or jj.max() >= W:
        return math.nan, math.nan, math.nan
    z = h[ii, jj]
    if not usable_cells(dem)[ii, jj].all():
        return math.nan, math.nan, math.nan
    if not np.isfinite(z).all():
        return math.nan, math.nan, math.nan
    up = z
    if top is not None:
        up = np.asarray(top.height, dtype=np.float64)[ii, jj]
        if not np.isfinite(up).all():
            return math.nan, math.nan, math.nan
    dx, dy = dj * dem.resolution, di * dem.resolution
    a = z.mean()
    gx = float(np.dot(dx, z) / np.dot(dx, dx))
    gy = float(np.dot(dy, z) / np.dot(dy, dy))
    r = float(np.max(up - a - gx * dx - gy * dy))
    return r, math.degrees(math.atan(math.hypot(gx, gy))), float(a)
