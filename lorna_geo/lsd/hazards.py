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
  moments are disk-kernel correlations done with one real FFT of the heights and one
  inverse per moment (``scipy.fft``). ``slope_deg`` is exact.
- **Roughness** r(c) = max_d [z(c+d) − a − g·d] is evaluated coarse to fine, each level
  only on the cells the previous one left undecided:
  level 0 (every cell): with M = max_d z(c+d) (grey dilation, ``cv2.dilate`` with the
  disk) and ρ = max |d|, M − a − |g|ρ ≤ r ≤ M − a + |g|ρ;
  optional sector level (``cfg.sectors``): annular sectors with analytic tilt extremes;
  levels 1, 2: the disk is partitioned exactly into squares (largest side 4, then 2; the
  rim into single cells); a square B_k of centre d_k and half-diagonal ρ_k has
  D_k = max over B_k (a b×b dilation read at c + corner), and
  max_k(D_k − g·d_k ∓ |g|·ρ_k) − a bound r;
  exact: offset by offset, only where the bounds do not decide r ≤ limit
  (± ``cfg.exact_band_m``). ``roughness_m`` holds the exact value where
  ``roughness_exact`` and the tightest *upper* bound elsewhere, so the map is
  conservative and ``safe`` is exactly what exact roughness would give.
- **Uncertainty**: the largest cell σ inside the envelope (grey dilation; exact).
- **Footpad model** (``cfg.plane_model == "footpads"``, landers with ≥ 3 pads): for each
  yaw of ``cfg.footpad_yaws_deg`` every pad rests on the highest terrain under its disk
  (dilation with the pad disk, sampled bilinearly at the pad centre), the plane through
  the pads (least squares; exact for 3 pads) gives a slope, and the belly clearance is the
  roughness above that plane over the base plate disk (same coarse-to-fine evaluation). A
  cell is a hazard if the disk plane or any yaw is.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.fft as sfft
from numpy.typing import NDArray

from lorna_geo.core.dem import Dem
from lorna_geo.core.lander import Lander
from lorna_geo.lsd.config import LsdConfig

_NEG = np.float32(-1e30)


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


def disk_offsets(radius_m: float, resolution: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(di, dj) offsets of the cells whose centres lie within ``radius_m`` of a centre
    (the convention of the ground truth: a relative tolerance of 1e-9 on the circle)."""
    m = int(math.floor(radius_m / resolution + 1e-9))
    di, dj = np.mgrid[-m:m + 1, -m:m + 1]
    inside = (di * resolution) ** 2 + (dj * resolution) ** 2 <= radius_m * radius_m * (1 + 1e-9)
    return di[inside].astype(np.int64), dj[inside].astype(np.int64)


def _kernel(di: NDArray[np.int64], dj: NDArray[np.int64], m: int,
            weights: NDArray[np.floating] | None = None, dtype: type = np.float32) -> NDArray:
    k = np.zeros((2 * m + 1, 2 * m + 1), dtype=dtype)
    k[di + m, dj + m] = 1 if weights is None else weights
    return k


def _disk_moments(img: NDArray[np.float32], di: NDArray[np.int64], dj: NDArray[np.int64],
                  weights: tuple[NDArray[np.floating], ...]) -> list[NDArray[np.float32]]:
    """Correlations Σ_d w(d)·img(c+d) over the offsets, zero outside the grid, one per
    weight vector: one real FFT of the image, one product and inverse FFT per weight
    (the grid is zero-padded by the kernel radius, so nothing wraps around). Kernel
    spectra are cached per grid size and kernel."""
    H, W = img.shape
    m = int(max(np.abs(di).max(), np.abs(dj).max()))
    NH = sfft.next_fast_len(H + 2 * m, real=True)
    NW = sfft.next_fast_len(W + 2 * m, real=True)
    F = sfft.rfft2(img, (NH, NW), workers=1)
    out = []
    for w in weights:
        w32 = np.ascontiguousarray(w, dtype=np.float32)
        K = _kernel_spectrum(NH, NW, di.tobytes(), dj.tobytes(), w32.tobytes())
        r = sfft.irfft2(F * K, (NH, NW), workers=1)
        out.append(np.ascontiguousarray(r[:H, :W], dtype=np.float32))
    return out


@functools.lru_cache(maxsize=12)
def _kernel_spectrum(NH: int, NW: int, di_b: bytes, dj_b: bytes, w_b: bytes) -> NDArray[np.complexfloating]:
    di = np.frombuffer(di_b, dtype=np.int64)
    dj = np.frombuffer(dj_b, dtype=np.int64)
    k = np.zeros((NH, NW), np.float32)
    k[(-di) % NH, (-dj) % NW] = np.frombuffer(w_b, dtype=np.float32)
    K = sfft.rfft2(k, workers=1)
    K.setflags(write=False)
    return K


def _partition(di: NDArray[np.int64], dj: NDArray[np.int64], m: int, bmax: int
               ) -> list[tuple[int, int, int]]:
    """Greedy exact partition of the disk offsets into squares (oi, oj, b) of sizes
    bmax, bmax/2, …, 1 (powers of two) wholly inside the disk; the rim ends up in small
    squares and single cells."""
    side = 2 * m + 1
    inside = np.zeros((side, side), bool)
    inside[di + m, dj + m] = True
    return list(_partition_cached(inside.tobytes(), side, bmax))


@functools.lru_cache(maxsize=64)
def _partition_cached(mask: bytes, side: int, bmax: int) -> tuple[tuple[int, int, int], ...]:
    m = side // 2
    inside = np.frombuffer(mask, dtype=bool).reshape(side, side)
    used = np.zeros_like(inside)
    out = []
    b = bmax
    while b >= 1:
        for oi in range(0, side - b + 1):
            for oj in range(0, side - b + 1):
                if inside[oi:oi + b, oj:oj + b].all() and not used[oi:oi + b, oj:oj + b].any():
                    used[oi:oi + b, oj:oj + b] = True
                    out.append((oi - m, oj - m, b))
        b //= 2
    return tuple(out)


class _DiskBlocks:
    """The envelope disk and its coarse-to-fine bounding structures on one height map.

    ``M`` is the grey dilation of the heights with the disk (level 0). Each further level
    is an exact partition of the disk into squares (largest size 4, then 2); ``D[b]`` is
    the dilation with a b×b square anchored at its top-left cell, so D[b](c + o) is the
    maximum over the square with origin o. A square of centre d_k and half-diagonal ρ_b
    bounds max over it of z − g·d within ±|g|·ρ_b of D[b](c + o) − g·d_k.
    """

    def __init__(self, hm: NDArray[np.float32], di: NDArray[np.int64], dj: NDArray[np.int64],
                 m: int, res: float, splits: int, sectors: int = 8) -> None:
        self.di, self.dj, self.m, self.res = di, dj, m, res
        W = hm.shape[1]
        self.omin = -(m * W + m)  # smallest flat offset of any block or cell
        self.M = cv2.dilate(hm, _kernel(di, dj, m, dtype=np.uint8),
                            borderType=cv2.BORDER_CONSTANT, borderValue=float(_NEG))
        self.rho_all = float(np.sqrt((di ** 2 + dj ** 2).max())) * res
        dil: dict[int, NDArray[np.float32]] = {1: hm}
        # Annular sectors: (D, r0, r1) per ring, grouped by sector with its edge directions.
        self.sectors: list[tuple[float, float, float, float,
                                 list[tuple[NDArray[np.float32], float, float]]]] = []
        if sectors > 0 and m >= 2:
            ang = np.arctan2(di, dj)
            rad = np.hypot(di, dj)
            sec = np.floor((ang + np.pi) / (2 * np.pi) * sectors).astype(np.int64) % sectors
            edges = [0.0, math.ceil(m / 2.0), m + 1.0]
            for k in range(sectors):
                p0 = -math.pi + 2 * math.pi * k / sectors
                p1 = -math.pi + 2 * math.pi * (k + 1) / sectors
                rings = []
                for r0, r1 in zip(edges[:-1], edges[1:], strict=True):
                    sel = (sec == k) & (rad >= r0) & (rad < r1)
                    if r0 == 0:
                        sel |= (rad == 0) & (k == 0)
                        sel &= (rad > 0) | (k == 0)
                    if not sel.any():
                        continue
                    Dk = cv2.dilate(hm, _kernel(di[sel], dj[sel], m, dtype=np.uint8),
                                    borderType=cv2.BORDER_CONSTANT, borderValue=float(_NEG))
                    lo_r = float(rad[sel].min()) if r0 > 0 else 0.0
                    rings.append((Dk, lo_r * res, float(rad[sel].max()) * res))
                self.sectors.append((math.cos(p0), math.sin(p0), math.cos(p1), math.sin(p1), rings))
        # level: list of (D, flat offsets, centre dx, centre dy, rho) per block size
        self.levels: list[list[tuple[NDArray[np.float32], NDArray[np.int64], NDArray[np.float32],
                                     NDArray[np.float32], float]]] = []
        bmax = 1
        while bmax * 2 <= max(2, splits):
            bmax *= 2
        while bmax >= 2:
            groups = []
            parts = _partition(di, dj, m, bmax)
            for b in sorted({p[2] for p in parts}, reverse=True):
                if b not in dil:
                    dil[b] = cv2.dilate(hm, np.ones((b, b), np.uint8), anchor=(0, 0),
                                        borderType=cv2.BORDER_CONSTANT, borderValue=float(_NEG))
                sel = [(oi, oj) for oi, oj, bb in parts if bb == b]
                oi = np.array([q[0] for q in sel], np.int64)
                oj = np.array([q[1] for q in sel], np.int64)
                groups.append((dil[b], oi * W + oj, ((oj + (b - 1) / 2.0) * res).astype(np.float32),
                               ((oi + (b - 1) / 2.0) * res).astype(np.float32),
                               math.sqrt(2.0) * (b - 1) / 2.0 * res))
            self.levels.append(groups)
            bmax //= 2


def _clearance(hz: NDArray[np.float32], blocks: _DiskBlocks, a: NDArray[np.float32],
               gx: NDArray[np.float32], gy: NDArray[np.float32], consider: NDArray[np.bool_],
               limit: float, band: float) -> tuple[NDArray[np.float32], NDArray[np.bool_], int]:
    """Coarse-to-fine max_d [z(c+d) − plane_c(d)] (see module doc). Cells outside
    ``consider`` keep the level-0 upper bound. Returns (value, exact mask, n exact)."""
    gn = np.hypot(gx, gy)
    base = blocks.M - a
    up0 = base + gn * np.float32(blocks.rho_all)
    lo0 = base - gn * np.float32(blocks.rho_all)
    value = up0.astype(np.float32)
    vflat = value.ravel()
    exact = np.zeros(hz.shape, dtype=bool)
    idx = np.flatnonzero(consider & (up0 > limit - band) & (lo0 <= limit + band))
    lo_t, up_t = np.float32(limit + band), np.float32(limit - band)
    if blocks.sectors and idx.size:
        idx = _sector_level(blocks, idx, a, gx, gy, gn, vflat, up_t, lo_t)
    for groups in blocks.levels:
        if idx.size == 0:
            return value, exact, 0
        gni, ai = gn.ravel()[idx], a.ravel()[idx]
        up = np.full(idx.size, -np.inf, dtype=np.float32)
        lo = np.full(idx.size, -np.inf, dtype=np.float32)
        for D, offs, cx, cy, rho in groups:
            tmax = _tilted_max(D.ravel(), offs, cx, cy, idx, gx, gy, blocks.omin)
            rg = gni * np.float32(rho)
            np.maximum(up, tmax + rg, out=up)
            np.maximum(lo, tmax - rg, out=lo)
        up -= ai
        lo -= ai
        vflat[idx] = np.minimum(up, vflat[idx])
        keep = (up > up_t) & (lo <= lo_t)
        idx = idx[keep]
    if idx.size == 0:
        return value, exact, 0
    W = hz.shape[1]
    res = np.float32(blocks.res)
    best = _tilted_max(hz.ravel(), blocks.di * W + blocks.dj, (blocks.dj * res).astype(np.float32),
                       (blocks.di * res).astype(np.float32), idx, gx, gy, blocks.omin)
    vflat[idx] = best - a.ravel()[idx]
    exact.ravel()[idx] = True
    return value, exact, int(idx.size)


_CHUNK = 1 << 16


def _tilted_max(src: NDArray[np.float32], offs: NDArray[np.int64], x: NDArray[np.float32],
                y: NDArray[np.float32], idx: NDArray[np.int64], gx: NDArray[np.float32],
                gy: NDArray[np.float32], omin: int) -> NDArray[np.float32]:
    """max_k [src(c + o_k) − gx(c)·x_k − gy(c)·y_k] at the flat cells ``idx``. Chunked
    for the cache; entries grouped by y (one gy·y per row) and gx·x kept per distinct x,
    so each entry costs one gather, one subtraction and one maximum."""
    out = np.empty(idx.size, np.float32)
    rows: dict[float, list[tuple[int, float]]] = {}
    for o, xx, yy in zip(offs.tolist(), x.tolist(), y.tolist(), strict=True):
        rows.setdefault(yy, []).append((o, xx))
    xs = sorted({xx for r in rows.values() for _, xx in r})
    for c0 in range(0, idx.size, _CHUNK):
        ic = idx[c0:c0 + _CHUNK]
        n = ic.size
        i0 = ic + omin
        gxc, gyc = gx.ravel()[ic], gy.ravel()[ic]
        gxx = {xx: gxc * np.float32(xx) for xx in xs}
        best = np.full(n, -np.inf, np.float32)
        rmax = np.empty(n, np.float32)
        t = np.empty(n, np.float32)
        for yy, entries in rows.items():
            rmax.fill(-np.inf)
            for o, xx in entries:
                np.take(src[o - omin:], i0, out=t)
                t -= gxx[xx]
                np.maximum(rmax, t, out=rmax)
            rmax -= gyc * np.float32(yy)
            np.maximum(best, rmax, out=best)
        out[c0:c0 + n] = best
    return out


def _sector_level(blocks: _DiskBlocks, idx: NDArray[np.int64], a: NDArray[np.float32],
                  gx: NDArray[np.float32], gy: NDArray[np.float32], gn: NDArray[np.float32],
                  vflat: NDArray[np.float32], up_t: np.float32, lo_t: np.float32) -> NDArray[np.int64]:
    """Annular-sector bounds at the cells ``idx``: over a piece (radii [r0, r1], angles
    [φ0, φ1]) the tilt term −g·d ranges over |g|·r·cos(φ − ψ), ψ the direction of −g, whose
    extremes are analytic (1 / −1 when ±g points into the wedge, else the edge values).
    Exact extremes over a region containing the piece's cells, so the bounds are sound.
    Updates the upper bounds in ``vflat``; returns the cells still undecided."""
    gxi, gyi, gni, ai = gx.ravel()[idx], gy.ravel()[idx], gn.ravel()[idx], a.ravel()[idx]
    up = np.full(idx.size, -np.inf, np.float32)
    lo = np.full(idx.size, -np.inf, np.float32)
    for c0, s0, c1, s1, rings in blocks.sectors:
        e0 = -(gxi * np.float32(c0) + gyi * np.float32(s0))  # |g|·cos(φ0 − ψ)
        e1 = -(gxi * np.float32(c1) + gyi * np.float32(s1))
        x0 = gxi * np.float32(s0) - gyi * np.float32(c0)     # cross(u0, −g)
        x1 = gyi * np.float32(c1) - gxi * np.float32(s1)     # cross(−g, u1)
        cmax = np.where((x0 >= 0) & (x1 >= 0), gni, np.maximum(e0, e1))
        cmin = np.where((x0 <= 0) & (x1 <= 0), -gni, np.minimum(e0, e1))
        for D, r0, r1 in rings:
            t = D.ravel()[idx]
            mx = np.where(cmax >= 0, cmax * np.float32(r1), cmax * np.float32(r0))
            mn = np.where(cmin <= 0, cmin * np.float32(r1), cmin * np.float32(r0))
            np.maximum(up, t + mx, out=up)
            np.maximum(lo, t + mn, out=lo)
    up -= ai
    lo -= ai
    vflat[idx] = np.minimum(up, vflat[idx])
    return idx[(up > up_t) & (lo <= lo_t)]


def _footpad_planes(hm: NDArray[np.float32], lander: Lander, res: float, yaws_deg: tuple[float, ...]
                    ) -> list[tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]]:
    """(a, gx, gy) of the plane through the resting footpads, one per yaw. A pad rests on
    the highest terrain under its disk; pad centres on the footprint circle."""
    pdi, pdj = disk_offsets(max(lander.footpad_radius_m, 0.5 * res), res)
    pm = int(max(np.abs(pdi).max(), np.abs(pdj).max()))
    pad_max = cv2.dilate(hm, _kernel(pdi, pdj, pm, dtype=np.uint8),
                         borderType=cv2.BORDER_CONSTANT, borderValue=float(_NEG))
    H, W = hm.shape
    jj, ii = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    R = lander.footprint_radius_m
    n = lander.n_footpads
    out = []
    for yaw in yaws_deg:
        th = math.radians(yaw + lander.footpad_angle_deg) + 2 * math.pi * np.arange(n) / n
        a = np.zeros((H, W), np.float32)
        sx = np.zeros((H, W), np.float32)
        sy = np.zeros((H, W), np.float32)
        for t in th:
            ux, uy = math.cos(t), math.sin(t)
            hk = cv2.remap(pad_max, jj + np.float32(R * ux / res), ii + np.float32(R * uy / res),
                           cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float(_NEG))
            a += hk
            sx += hk * np.float32(ux)
            sy += hk * np.float32(uy)
        # Pads equally spaced on a circle: Σ u uᵀ = n/2·I, so the LS gradient is 2/(nR)·Σ h u.
        out.append((a / n, sx * np.float32(2.0 / (n * R)), sy * np.float32(2.0 / (n * R))))
    return out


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


def compute_hazards(dem: Dem, lander: Lander, cfg: LsdConfig | None = None) -> Hazards:
    """Hazard maps of ``dem`` for ``lander`` (see the module doc for what is exact)."""
    cfg = cfg or LsdConfig()
    h = np.asarray(dem.height, dtype=np.float64)
    H, W = h.shape
    res = dem.resolution
    valid = usable_cells(dem)
    filled = valid & ~np.asarray(dem.observed, dtype=bool) if dem.observed is not None else None
    ref = float(np.median(h[valid])) if valid.any() else 0.0
    # Heights relative to the median keep float32 moments accurate on high terrain.
    hz = np.where(valid, h - ref, 0.0).astype(np.float32)
    hm = np.where(valid, hz, _NEG).astype(np.float32)
    R = lander.envelope_radius_m
    di, dj = disk_offsets(R, res)
    m = int(max(np.abs(di).max(), np.abs(dj).max()))
    slim, rlim = lander.detector_max_slope_deg, lander.detector_max_roughness_m
    nanmap = np.full((H, W), np.nan, np.float32)
    if 2 * m + 1 > min(H, W) or not valid.any():
        z = np.zeros((H, W), bool)
        return Hazards(nanmap, nanmap.copy(), z, np.zeros((H, W), np.float32), nanmap.copy(),
                       np.zeros((H, W), np.float32), np.zeros((H, W), np.float32), z, z.copy(),
                       res, R, slim, rlim)
    inv = (~valid).astype(np.uint8)
    complete = cv2.dilate(inv, _kernel(di, dj, m, dtype=np.uint8),
                          borderType=cv2.BORDER_CONSTANT, borderValue=1) == 0
    dx, dy = dj * res, di * res
    n = float(len(di))
    if filled is not None and filled.any():
        (nf,) = _disk_moments(filled.astype(np.float32), di, dj, (np.ones(len(di)),))
        complete &= nf <= np.float32(cfg.max_filled_fraction * n + 0.5)
    a, sx, sy = _disk_moments(hz, di, dj, (np.ones(len(di)), dx, dy))
    a /= np.float32(n)
    gx = sx / np.float32(np.sum(dx * dx))
    gy = sy / np.float32(np.sum(dy * dy))
    slope = np.degrees(np.arctan(np.hypot(gx, gy))).astype(np.float32)
    if dem.sigma is not None:
        sig = np.where(valid, np.nan_to_num(np.asarray(dem.sigma, np.float32), nan=np.inf), 0)
        unc = cv2.dilate(sig.astype(np.float32), _kernel(di, dj, m, dtype=np.uint8),
                         borderType=cv2.BORDER_CONSTANT, borderValue=0.0)
    else:
        unc = np.zeros((H, W), np.float32)
    base_ok = complete & (unc <= lander.max_uncertainty_m)
    blocks = _DiskBlocks(hm, di, dj, m, res, cfg.block_splits, cfg.sectors)
    consider = base_ok & (slope <= slim)
    rough, exact, n_exact = _clearance(hz, blocks, a, gx, gy, consider, rlim, cfg.exact_band_m)
    if cfg.plane_model == "footpads" and lander.n_footpads >= 3:
        pdi, pdj = disk_offsets(lander.footprint_radius_m, res)
        pm = int(max(np.abs(pdi).max(), np.abs(pdj).max()))
        plate = _DiskBlocks(hm, pdi, pdj, pm, res, cfg.block_splits, cfg.sectors)
        for pa, pgx, pgy in _footpad_planes(hm, lander, res, cfg.footpad_yaws_deg):
            ps = np.degrees(np.arctan(np.hypot(pgx, pgy))).astype(np.float32)
            slope = np.fmax(slope, ps)
            consider = base_ok & (slope <= slim) & (rough <= rlim)
            pr, pe, k = _clearance(hz, plate, pa, pgx, pgy, consider, rlim, cfg.exact_band_m)
            exact &= pe | (pr <= rough)
            rough = np.fmax(rough, pr)
            n_exact += k
    slope[~complete] = np.nan
    rough[~complete] = np.nan
    with np.errstate(invalid="ignore"):
        safe = base_ok & (slope <= slim) & (rough <= rlim)
    return Hazards(slope, rough.astype(np.float32), exact & complete, unc.astype(np.float32),
                   (a + np.float32(ref)).astype(np.float32), gx, gy, complete, safe, res, R,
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


def exact_roughness_at(dem: Dem, lander: Lander, i: int, j: int) -> tuple[float, float, float]:
    """(roughness_m, slope_deg, plane_z) of the envelope disk plane at cell (i, j), exact
    in float64; NaN when the envelope leaves the grid or holds unknown cells."""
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
    dx, dy = dj * dem.resolution, di * dem.resolution
    a = z.mean()
    gx = float(np.dot(dx, z) / np.dot(dx, dx))
    gy = float(np.dot(dy, z) / np.dot(dy, dy))
    r = float(np.max(z - a - gx * dx - gy * dy))
    return r, math.degrees(math.atan(math.hypot(gx, gy))), float(a)
