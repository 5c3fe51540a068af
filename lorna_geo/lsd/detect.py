"""Landing-site detection (DESIGN §7): layer choice → hazard maps → landing map → distance
transform → non-maximum suppression → mean shift → site properties and p_safe → Open3D
RANSAC re-check of the top candidates → ranked :class:`LandingSite` list.

``detect_sites`` works on any :class:`Dem` (``sigma``/``observed`` optional; unknown or NaN
cells are never safe) or on the layers of a multi-resolution map (k = 0 coarsest).
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.dem import Dem
from lorna_geo.core.lander import Lander
from lorna_geo.core.landing_site import LandingSite
from lorna_geo.lsd.config import LsdConfig
from lorna_geo.lsd.hazards import Hazards, compute_hazards, disk_offsets
from lorna_geo.lsd.peaks import _distance_m, _mean_shift_all, _nms, release_dt_buffers

log = logging.getLogger(__name__)


@dataclass(eq=False)
class Detection:
    """Result of :func:`detect_sites`.

    sites: best first (ranked by p_safe × size), each with p_safe ≥ ``lsd.min_p_safe``.
    candidates: the sites under ``lsd.min_p_safe`` (to verify, not to land on), best first,
        at most ``max_sites``; they pass no RANSAC or ``verify`` check.
    safe_map: the chosen layer's grid with ``safe`` = the landing map.
    slope_deg, roughness_m, uncertainty_m: hazard maps of that layer (see ``hazards``).
    distance_m: metres from each cell centre to the nearest unsafe/unknown cell centre.
    layer: index of the chosen layer (0 = coarsest), -1 when none could be used.
    reason: why there are no sites ("" when there are).
    rejected_ransac: candidates the RANSAC re-check discarded.
    rejected_verify: candidates the caller's ``verify`` check discarded.
    timings_s: wall seconds per step.
    """

    sites: list[LandingSite]
    safe_map: Dem
    slope_deg: NDArray[np.float32]
    roughness_m: NDArray[np.float32]
    uncertainty_m: NDArray[np.float32]
    distance_m: NDArray[np.float32]
    layer: int
    reason: str = ""
    rejected_ransac: int = 0
    rejected_verify: int = 0
    hazards: Hazards | None = None
    timings_s: dict[str, float] = field(default_factory=dict)
    candidates: list[LandingSite] = field(default_factory=list)
    p_subres: float = 1.0  # the sub-resolution prior's factor of every site's p_safe


def _known(dem: Dem) -> NDArray[np.bool_]:
    k = np.isfinite(np.asarray(dem.height))
    if dem.observed is not None:
        k &= np.asarray(dem.observed, bool)
    return k


def known_counts(layers: Sequence[Dem]) -> list[int]:
    """Known (finite and observed) cells of each layer."""
    return [int(np.count_nonzero(_known(d))) for d in layers]


def choose_layer(layers: Sequence[Dem], lander: Lander, cfg: LsdConfig,
                 altitude_m: float | None = None, counts: Sequence[int] | None = None
                 ) -> tuple[int, str]:
    """The finest layer that (1) resolves the hazard size — envelope radius ≥
    ``min_cells_per_radius`` cells, (2) is not finer than the camera resolves from the
    altitude — cell ≥ (altitude above the terrain) × ``altitude_cell_ratio``, and (3) has
    ≥ ``min_observed_fraction`` observed cells. Without such a layer the hazard-size rule
    is dropped (the finest layer the altitude allows), then the layer with most observed
    cells that holds the footprint is taken. Returns (k, reason); k = -1 when no layer
    has a known cell. ``counts``: :func:`known_counts` of the layers, when already known."""
    if counts is None:
        counts = known_counts(layers)
    if sum(counts) == 0:
        return -1, "the map has no observed cells"
    ground = None
    if altitude_m is not None:
        k_best = int(np.argmax(counts))
        ground = float(np.median(np.asarray(layers[k_best].height)[_known(layers[k_best])]))

    def fits(k: int) -> bool:
        # the footprint inside the grid, and wide enough for a plane: a cell coarser than
        # the envelope radius leaves the disk one cell, with no slope to fit
        d = layers[k]
        return (2 * lander.envelope_radius_m / d.resolution + 1 <= min(d.shape)
                and d.resolution <= lander.envelope_radius_m and counts[k] > 0)

    def seen_from_altitude(k: int) -> bool:
        return (ground is None or altitude_m is None
                or layers[k].resolution >= (altitude_m - ground) * cfg.altitude_cell_ratio)

    def enough_data(k: int) -> bool:
        return counts[k] / max(1, layers[k].height.size) >= cfg.min_observed_fraction

    finest_first = range(len(layers) - 1, -1, -1)
    for k in finest_first:
        if (lander.envelope_radius_m / layers[k].resolution >= cfg.min_cells_per_radius
                and seen_from_altitude(k) and enough_data(k) and fits(k)):
            return k, ""
    # No layer meets all three: drop the hazard-size rule, then take the most data.
    for k in finest_first:
        if seen_from_altitude(k) and enough_data(k) and fits(k):
            return k, ""
    ok = [k for k in range(len(layers)) if fits(k)]
    if not ok:
        return -1, ("no layer holds the lander footprint (envelope radius "
                    f"{lander.envelope_radius_m:g} m) both inside its grid and over more than "
                    "one cell")
    return max(ok, key=lambda k: counts[k]), ""


def release_buffers() -> None:
    """Drop this thread's distance-transform buffers and the per-size disk cache (see
    :func:`lorna_geo.lsd.hazards.release_work_arrays` for the hazard ones)."""
    release_dt_buffers()
    _disk.cache_clear()


@functools.lru_cache(maxsize=16)
def _disk(radius_m: float, resolution: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """:func:`disk_offsets`, cached (read-only arrays)."""
    di, dj = disk_offsets(radius_m, resolution)
    di.setflags(write=False)
    dj.setflags(write=False)
    return di, dj


def _phi(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


@dataclass
class _SiteStats:
    roughness: float
    slope_deg: float
    z: float
    grad: float
    uncertainty: float
    p_safe: float


def site_stats_at(dem: Dem, lander: Lander, cfg: LsdConfig, i: int, j: int, hz: Hazards,
                  p_subres: float = 1.0) -> _SiteStats | None:
    """Exact (float64) plane, roughness, mean σ and the ALHAT-style probability of safety
    of a lander centred on cell (i, j) of ``dem`` (None when its footprint leaves the grid
    or holds unknown cells; also how a caller evaluates one given position, e.g. a site
    being verified): heights with independent N(0, σ²) errors; the plane gradient has per
    axis σ_g = σ̄/√Σdx²; the roughness the σ of its highest cell plus the plane's;
    p_safe = P(|g| ≤ tan θmax) · P(r ≤ rmax) with normal approximations, times
    ``p_subres``: the probability that no hazard below the map's resolution lies in the
    footprint (:func:`lorna_geo.lsd.psafe.p_no_unresolved_rock`)."""
    h = np.asarray(dem.height)
    di, dj = _disk(lander.envelope_radius_m, dem.resolution)
    ii, jj = i + di, j + dj
    H, W = h.shape
    if ii.min() < 0 or jj.min() < 0 or ii.max() >= H or jj.max() >= W:
        return None
    z = h[ii, jj].astype(np.float64)
    if not np.isfinite(z).all():
        return None
    dx, dy = dj * dem.resolution, di * dem.resolution
    a = float(z.mean())
    sxx, syy = float(np.dot(dx, dx)), float(np.dot(dy, dy))
    gx, gy = float(np.dot(dx, z)) / sxx, float(np.dot(dy, z)) / syy
    above = z - a - gx * dx - gy * dy
    k = int(np.argmax(above))
    r = float(above[k])
    g = math.hypot(gx, gy)
    if dem.sigma is not None:
        sig = np.nan_to_num(np.asarray(dem.sigma)[ii, jj].astype(np.float64), nan=np.inf)
    else:
        sig = np.zeros(len(di))
    sig = np.maximum(sig, cfg.sigma_floor_m)
    sbar = float(np.sqrt(np.mean(sig ** 2)))
    sg = sbar / math.sqrt(min(sxx, syy))
    sr = math.sqrt(float(sig[k]) ** 2 + sbar ** 2 / len(di) + (lander.envelope_radius_m * sg) ** 2)
    # against the lander's physical limits, not the detector's (limits minus margins): the
    # margins make the landing map reject relief the map under-reads, the prior
    # ``p_subres`` counts what it cannot resolve; testing the read roughness against the
    # margin-reduced limit as well counted the under-reading twice (candidates at 30 m read
    # 0.025-0.034 m against 0.035 m: p 0.6-0.8 while 97 % of them were truly safe)
    tmax = math.tan(math.radians(lander.max_slope_deg))
    rmax = lander.max_roughness_m
    if not math.isfinite(sbar):
        p = 0.0
    else:
        ps = _phi((tmax - g) / sg) if sg > 0 else float(g <= tmax)
        pr = _phi((rmax - r) / sr) if sr > 0 else float(r <= rmax)
        p = ps * pr * p_subres
    return _SiteStats(r, math.degrees(math.atan(g)), a, g, float(np.mean(sig)), float(min(max(p, 0.0), 1.0)))


def _ransac_ok(xyz: NDArray[np.float64], lander: Lander, hz: Hazards, cfg: LsdConfig
               ) -> tuple[bool, float, float]:
    """Open3D ``segment_plane`` on the points of the envelope: (ok, slope_deg, roughness_m)
    with roughness = highest point above the RANSAC plane (vertical distance)."""
    import open3d as o3d

    if len(xyz) < 3:
        return True, math.nan, math.nan
    o3d.utility.random.seed(cfg.ransac_seed)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, np.float64)))
    (a, b, c, d), _ = pc.segment_plane(distance_threshold=cfg.ransac_distance_m, ransac_n=3,
                                       num_iterations=cfg.ransac_iterations)
    if abs(c) < 1e-9:
        return False, 90.0, math.inf
    slope = math.degrees(math.acos(min(1.0, abs(c) / math.sqrt(a * a + b * b + c * c))))
    zp = -(a * xyz[:, 0] + b * xyz[:, 1] + d) / c
    rough = float(np.max(xyz[:, 2] - zp))
    return (slope <= hz.max_slope_deg and rough <= hz.max_roughness_m), slope, rough


def _empty(dem: Dem | None, layer: int, reason: str, t: dict[str, float]) -> Detection:
    shape = dem.shape if dem is not None else (0, 0)
    grid = dem if dem is not None else Dem(np.zeros((1, 1), np.float32), 0.0, 0.0, 1.0)
    safe = np.zeros(grid.shape, bool)
    nanm = np.full(shape, np.nan, np.float32)
    log.info("no landing sites: %s", reason)
    return Detection([], Dem(grid.height, grid.x0, grid.y0, grid.resolution, grid.sigma,
                             grid.observed, safe), nanm, nanm.copy(), nanm.copy(),
                     np.zeros(shape, np.float32), layer, reason, timings_s=t)


def _noise_max_m(dem: Dem, hz: Hazards) -> tuple[float, float, int]:
    """(the cell σ of the quietest tenth of the complete footprints' cells (10th
    percentile), the expected largest of a footprint's cells above its plane from that
    noise alone, cells per footprint): the expected maximum of n independent N(0, σ²)
    heights, σ·Φ⁻¹(n / (n + 1)), for a reason that says when noise, not relief, reads
    rough even where the map is best."""
    from statistics import NormalDist

    if dem.sigma is None:
        return math.nan, math.nan, 0
    di, _ = _disk(hz.radius_m, dem.resolution)
    n = int(len(di))
    s = np.asarray(dem.sigma, np.float64)[hz.complete]
    s = s[np.isfinite(s)]
    if not len(s) or n < 2:
        return math.nan, math.nan, n
    sigma = float(np.percentile(s, 10.0))
    return sigma, sigma * NormalDist().inv_cdf(n / (n + 1.0)), n


def _no_safe_reason(hz: Hazards, lander: Lander, dem: Dem | None = None) -> str:
    c = hz.complete
    n = max(1, int(c.sum()))
    if not c.any():
        return "no cell has its whole lander footprint on known terrain"
    with np.errstate(invalid="ignore"):
        steep = float(np.mean(hz.slope_deg[c] > hz.max_slope_deg))
        rough = float(np.mean(hz.roughness_m[c] > hz.max_roughness_m))
        unc = float(np.mean(hz.uncertainty_m[c] > lander.max_uncertainty_m))
    why = (f"no safe cell: of {n} cells with a complete footprint {100 * steep:.0f}% are steeper "
           f"than {hz.max_slope_deg:g} deg, {100 * rough:.0f}% rougher than {hz.max_roughness_m:g} m, "
           f"{100 * unc:.0f}% more uncertain than {lander.max_uncertainty_m:g} m")
    if dem is not None and rough > 0.5:
        sigma, noise, cells = _noise_max_m(dem, hz)
        if noise > hz.max_roughness_m:
            why += (f"; even the quietest tenth of the map (σ ≤ {sigma:.3f} m a cell) reads "
                    f"{noise:.3f} m at the highest of a footprint's {cells} cells from its "
                    "noise alone: the map is too noisy to certify that limit")
    return why


def detect_sites(dem: Dem | Sequence[Dem], lander: Lander, cfg: LsdConfig | None = None,
                 altitude_m: float | None = None, timestamp: float = 0.0,
                 points: NDArray[np.floating] | None = None,
                 verify: Callable[[LandingSite, Dem], bool] | None = None,
                 ground_pixel_m: float | None = None) -> Detection:
    """Landing sites on a DEM or on map layers (k = 0 coarsest).

    altitude_m: vehicle altitude (world z, ENU m) at detection time, or None; it steers the
        layer choice and gives each site's ``detection_altitude_m`` (altitude − site z; 0
        when unknown).
    points: optional (N, 3) world points (e.g. the latest cloud) for the RANSAC re-check;
        without them the chosen layer's cell centres are used.
    verify: optional last check of a candidate (the site, the layer it was found on), after
        the RANSAC re-check, in rank order until ``max_sites`` pass: False drops it (e.g.
        :class:`~lorna_geo.sfm.multiview.MultiViewSiteCheck`).
    ground_pixel_m: the camera's ground sample distance (m per pixel) the map was made
        with; with it each site's p_safe also carries the prior for rocks too small for
        the map to resolve (``lsd.rock_abundance_k``, ``lsd.resolved_px``); None (a DEM
        from elsewhere, e.g. ground truth) = no such prior.
    """
    cfg = cfg or LsdConfig()
    t: dict[str, float] = {}
    t0 = time.perf_counter()
    layers = [dem] if isinstance(dem, Dem) else list(dem)
    if not layers:
        return _empty(None, -1, "no map layers were given", t)
    counts = known_counts(layers)
    k, why = choose_layer(layers, lander, cfg, altitude_m, counts)
    if k < 0:
        return _empty(layers[-1], -1, why, t)
    d = layers[k]
    from lorna_geo.lsd.psafe import p_no_unresolved_rock

    p_sub = (1.0 if ground_pixel_m is None else
             p_no_unresolved_rock(lander, cfg, ground_pixel_m, d.resolution))
    hz = compute_hazards(d, lander, cfg)
    t["hazards"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    res = d.resolution
    dist = _distance_m(hz.safe, res)
    safe_map = Dem(d.height, d.x0, d.y0, res, d.sigma, d.observed, hz.safe)
    det = Detection([], safe_map, hz.slope_deg, hz.roughness_m, hz.uncertainty_m, dist, k,
                    hazards=hz, timings_s=t, p_subres=p_sub)
    if not hz.safe.any():
        det.reason = _no_safe_reason(hz, lander, d)
        t["total"] = time.perf_counter() - t0
        return det
    n_cand = max(1, cfg.max_sites * cfg.candidates_factor)
    cands = _nms(dist, res, cfg.nms_radius_factor * lander.envelope_radius_m, cfg.min_size_m, n_cand)
    t["distance_nms"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    finest = next((lay for lay, c in zip(reversed(layers), reversed(counts), strict=True) if c > 0), d)
    fh = np.asarray(finest.height)
    fobs = None if finest.observed is None else np.asarray(finest.observed, bool)
    scored: list[tuple[float, int, int, LandingSite]] = []
    # (without a σ map every uncertainty factor is exactly 1, x · 1 = x: skipped)
    umax = lander.max_uncertainty_m
    shifted = np.empty((len(cands), 2), np.int64)
    _mean_shift_all(np.array(cands, np.int64).reshape(-1, 2), hz.safe, dist, hz.roughness_m, hz.uncertainty_m,
                    np.float32(hz.max_roughness_m), np.float32(float(dist.max()) or 1.0), np.float32(umax),
                    not (umax > 0 and not hz.uncertainty_m.any()), float(res),
                    float(cfg.mean_shift_radius_factor), int(cfg.mean_shift_iterations), shifted)
    for i, j in shifted.tolist():
        st = site_stats_at(d, lander, cfg, i, j, hz, p_sub)
        if st is None:
            continue
        x = d.x0 + (j + 0.5) * res
        y = d.y0 + (i + 0.5) * res
        ro = cfg.obstacle_radius_factor * lander.envelope_radius_m
        oi, oj = finest.world_to_cell(np.array([x - ro, x + ro]), np.array([y - ro, y + ro]))
        fi0, fi1 = max(0, int(oi[0])), min(finest.shape[0], int(oi[1]) + 1)
        fj0, fj1 = max(0, int(oj[0])), min(finest.shape[1], int(oj[1]) + 1)
        top = st.z
        if fi1 > fi0 and fj1 > fj0:
            yy = finest.y0 + (np.arange(fi0, fi1) + 0.5) * finest.resolution
            xx = finest.x0 + (np.arange(fj0, fj1) + 0.5) * finest.resolution
            near = (yy[:, None] - y) ** 2 + (xx[None, :] - x) ** 2 <= ro * ro
            if fobs is not None:
                near &= fobs[fi0:fi1, fj0:fj1]
            win = np.where(near & np.isfinite(fh[fi0:fi1, fj0:fj1]), fh[fi0:fi1, fj0:fj1], -np.inf)
            if np.isfinite(win).any():
                top = max(top, float(win.max()))
        site = LandingSite(
            position=(x, y, st.z), size_m=float(dist[i, j]), roughness_m=st.roughness,
            slope_deg=st.slope_deg, uncertainty_m=st.uncertainty,
            obstacle_altitude_m=max(0.0, top - st.z), p_safe=st.p_safe, layer=k,
            detection_altitude_m=(altitude_m - st.z) if altitude_m is not None else 0.0,
            timestamp=float(timestamp))
        scored.append((st.p_safe * site.size_m, i, j, site))
    # Mean shift may pull two candidates onto one cell: keep the first.
    scored.sort(key=lambda s: -s[0])
    seen: set[tuple[int, int]] = set()
    uniq = []
    for s in scored:
        if (s[1], s[2]) not in seen:
            seen.add((s[1], s[2]))
            uniq.append(s)
    t["sites"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    out: list[LandingSite] = []
    rejected = 0
    # under min_p_safe: candidates to verify (e.g. from lower down), not sites
    det.candidates = [s[3] for s in uniq if s[3].p_safe < cfg.min_p_safe][: cfg.max_sites]
    uniq = [s for s in uniq if s[3].p_safe >= cfg.min_p_safe]
    pts = None if points is None else np.asarray(points, np.float64).reshape(-1, 3)
    for rank, (_, i, j, site) in enumerate(uniq):
        if len(out) >= cfg.max_sites:
            break
        if rank < cfg.ransac_top_k + rejected + det.rejected_verify:  # the top k reported
            R = lander.envelope_radius_m
            if pts is not None:
                sel = (pts[:, 0] - site.position[0]) ** 2 + (pts[:, 1] - site.position[1]) ** 2 <= R * R
                xyz = pts[sel & np.isfinite(pts).all(axis=1)]
            else:
                di, dj = _disk(R, res)
                zz = np.asarray(d.height)[i + di, j + dj].astype(np.float64)
                xyz = np.column_stack([d.x0 + (j + dj + 0.5) * res, d.y0 + (i + di + 0.5) * res, zz])
            ok, rs, rr = _ransac_ok(xyz, lander, hz, cfg)
            if not ok:
                rejected += 1
                log.debug("RANSAC re-check rejects site at (%.2f, %.2f): slope %.1f deg, "
                          "roughness %.3f m", site.position[0], site.position[1], rs, rr)
                continue
        if verify is not None and not verify(site, d):
            det.rejected_verify += 1
            continue
        out.append(site)
    t["ransac"] = time.perf_counter() - t3
    det.sites = out
    det.rejected_ransac = rejected
    if not out:
        if not uniq and det.candidates:
            det.reason = (f"every site's p_safe is under lsd.min_p_safe = {cfg.min_p_safe:g} "
                          f"(best {det.candidates[0].p_safe:.2f}; sub-resolution rock prior "
                          f"{p_sub:.2f}): {len(det.candidates)} candidates to verify")
        elif rejected and not det.rejected_verify:
            det.reason = "every candidate failed the RANSAC re-check"
        else:
            det.reason = "no candidate site passed the checks"
    t["total"] = time.perf_counter() - t0
    return det
