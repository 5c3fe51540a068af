"""Procedural Mars terrain (DESIGN §9) and real DEMs loaded as terrain.

A :class:`Terrain` is a true DEM on the cell convention of DESIGN §4 (cell (i, j) centre at
(x0 + (j + ½)r, y0 + (i + ½)r), rows north, columns east, heights = world z in metres) plus
an albedo texture on the same grid and the lists of craters and rocks that were placed.

Generation (:func:`generate_terrain`), all from one seeded ``numpy.random.Generator``:

* fractal relief: spectral synthesis (power spectrum ∝ k^-(2H+2), Hurst exponent H),
  scaled so that the RMS slope measured over ``slope_baseline_m`` is ``rms_slope_deg``;
* craters: cumulative size distribution N(>D) ∝ D⁻² between ``crater_d_min_m`` and
  ``crater_d_max_m`` with ``crater_density_per_km2`` craters of D > d_min per km²;
  depth/diameter uniform in ``crater_depth_ratio``, raised rims (height ``rim_ratio``·D)
  decaying as (R/r)³ outside;
* rocks after Golombek & Rapp (1997): cumulative fractional area covered by rocks of
  diameter ≥ D is F(D) = k·exp(−q·D), q = 1.79 + 0.152/k. The number density per unit
  diameter follows as n(D) = −F'(D) / (π D²/4) = (4kq/π)·exp(−qD)/D². Counts per
  diameter bin are stratified (expected count, the fraction drawn as a Bernoulli) so that
  even a small terrain follows F(D) closely; heights ≈ 0.5·D, darker albedo;
* albedo: multi-octave 1/f noise (feature-rich at every scale from one cell to the whole
  terrain, so that ORB finds corners at 30 m and at 100 m), darker rocks, bright crater
  rims / ejecta and slightly darker floors.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import scipy.fft
from numpy.typing import NDArray

from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import DatasetError

log = logging.getLogger(__name__)

F32 = NDArray[np.float32]


@dataclass(frozen=True)
class TerrainConfig:
    """Parameters of a procedural terrain. Lengths in metres, angles in degrees.

    size_m: side of the square terrain (centred on the world origin).
    resolution_m: cell size.
    rms_slope_deg: RMS slope of the fractal relief over ``slope_baseline_m`` (0 = flat).
    hurst: Hurst exponent of the relief (0.5–0.9 is typical of Mars at metre scales).
    tilt_deg / tilt_azimuth_deg: a regional plane added to the relief; the azimuth is the
        direction of the uphill gradient, from east counter-clockwise.
    crater_density_per_km2: craters with D ≥ crater_d_min_m per km² (0 = none).
    crater_depth_ratio: (min, max) depth/diameter, rim crest to floor.
    crater_rim_ratio: rim height / diameter.
    rock_abundance_k: Golombek k (fraction of area covered by all rocks; 0 = no rocks).
    rock_d_min_m / rock_d_max_m: diameters of rocks placed.
    rock_height_ratio: rock height / diameter (≈ 0.5).
    albedo_mean / albedo_contrast: mean and standard deviation of the background albedo.
    rock_albedo_factor: rock albedo = background × this.
    """

    size_m: float = 150.0
    resolution_m: float = 0.1
    rms_slope_deg: float = 3.0
    slope_baseline_m: float = 1.0
    hurst: float = 0.75
    tilt_deg: float = 0.0
    tilt_azimuth_deg: float = 0.0
    crater_density_per_km2: float = 0.0
    crater_d_min_m: float = 2.0
    crater_d_max_m: float = 30.0
    crater_depth_ratio: tuple[float, float] = (0.1, 0.2)
    crater_rim_ratio: float = 0.04
    rock_abundance_k: float = 0.0
    rock_d_min_m: float = 0.15
    rock_d_max_m: float = 2.5
    rock_height_ratio: float = 0.5
    albedo_mean: float = 0.25
    albedo_contrast: float = 0.06
    rock_albedo_factor: float = 0.55

    def __post_init__(self) -> None:
        if not (self.size_m > 0 and self.resolution_m > 0):
            raise ValueError(f"size_m and resolution_m must be positive, got {self.size_m}, "
                             f"{self.resolution_m}")
        if self.size_m / self.resolution_m > 20000:
            raise ValueError(f"terrain of {self.size_m} m at {self.resolution_m} m is too many cells")
        if not 0 <= self.rms_slope_deg < 60:
            raise ValueError(f"rms_slope_deg must be in [0, 60), got {self.rms_slope_deg}")
        if not 0 < self.hurst < 1:
            raise ValueError(f"hurst must be in (0, 1), got {self.hurst}")
        if not 0 <= self.rock_abundance_k < 0.5:
            raise ValueError(f"rock_abundance_k must be in [0, 0.5), got {self.rock_abundance_k}")
        if not 0 < self.rock_d_min_m < self.rock_d_max_m:
            raise ValueError("need 0 < rock_d_min_m < rock_d_max_m")
        if not 0 < self.crater_d_min_m < self.crater_d_max_m:
            raise ValueError("need 0 < crater_d_min_m < crater_d_max_m")
        if self.crater_density_per_km2 < 0:
            raise ValueError("crater_density_per_km2 must be >= 0")
        lo, hi = self.crater_depth_ratio
        if not 0 < lo <= hi < 0.5:
            raise ValueError(f"crater_depth_ratio must be 0 < min <= max < 0.5, got {lo, hi}")


@dataclass(frozen=True)
class Rock:
    """A placed rock: centre (x, y) world m, diameter m, height above its base m."""

    x: float
    y: float
    diameter: float
    height: float


@dataclass(frozen=True)
class Crater:
    """A placed crater: centre (x, y) world m, rim-crest diameter m, depth (rim to floor) m."""

    x: float
    y: float
    diameter: float
    depth: float


@dataclass(eq=False)
class Terrain:
    """True terrain: ``dem`` (heights = world z, DESIGN §4 cells; ``safe`` filled once
    ground truth was computed), ``albedo`` (H, W) float32 in [0, 1] on the same grid, and
    what was placed. ``meta`` says where it came from."""

    dem: Dem
    albedo: F32
    rocks: list[Rock] = field(default_factory=list)
    craters: list[Crater] = field(default_factory=list)
    meta: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.albedo.shape != self.dem.shape:
            raise ValueError(f"albedo {self.albedo.shape} and DEM {self.dem.shape} differ in shape")


# --------------------------------------------------------------------------------------
# building blocks
# --------------------------------------------------------------------------------------
def spectral_noise(shape: tuple[int, int], beta: float, rng: np.random.Generator,
                   k_min: float = 1.0) -> F32:
    """Zero-mean, unit-std Gaussian random field with isotropic power spectrum ∝ k^-beta.

    ``k_min``: frequencies below this (in cycles per field) are cut, so the field does not
    hold a single tilt across the whole terrain.
    """
    H, W = shape
    n = max(H, W)
    ky = scipy.fft.fftfreq(H, d=1.0 / H)[:, None] * (n / H)
    kx = scipy.fft.rfftfreq(W, d=1.0 / W)[None, :] * (n / W)
    k = np.sqrt((kx * kx).astype(np.float32) + (ky * ky).astype(np.float32))
    # Below k_min the amplitude is 0: inf ** (negative) = 0.
    k[k < k_min] = np.inf
    amp = k ** np.float32(-beta / 2.0)
    spec = np.empty(k.shape, dtype=np.complex64)
    spec.real = rng.standard_normal(k.shape, dtype=np.float32)
    spec.imag = rng.standard_normal(k.shape, dtype=np.float32)
    spec *= amp
    f = scipy.fft.irfft2(spec, s=(H, W), workers=1).astype(np.float32, copy=False)
    f -= f.mean()
    s = float(f.std())
    return f / s if s > 0 else f


def rms_slope_deg(height: NDArray[np.floating], resolution: float, baseline_m: float) -> float:
    """RMS slope (deg) = atan of the RMS gradient magnitude from differences over
    ``baseline_m`` (at least one cell)."""
    s = max(1, round(baseline_m / resolution))
    h = np.asarray(height, dtype=np.float32)
    gx = h[:, s:] - h[:, :-s]
    gy = h[s:, :] - h[:-s, :]
    if gx.size == 0 or gy.size == 0:
        return 0.0
    mx = float(np.square(gx, out=gx).sum(dtype=np.float64)) / gx.size
    my = float(np.square(gy, out=gy).sum(dtype=np.float64)) / gy.size
    return math.degrees(math.atan(math.sqrt(mx + my) / (s * resolution)))


def golombek_q(k: float) -> float:
    """Golombek exponent q = 1.79 + 0.152/k."""
    return 1.79 + 0.152 / k


def golombek_cfa(d: NDArray[np.floating] | float, k: float) -> NDArray[np.float64]:
    """Cumulative fractional area F(D) = k·exp(−q·D) of rocks with diameter ≥ D (m)."""
    return k * np.exp(-golombek_q(k) * np.asarray(d, dtype=float))


def rock_cfa(diameters: NDArray[np.floating], area_m2: float,
             d: NDArray[np.floating] | float) -> NDArray[np.float64]:
    """Cumulative fractional area of a set of rocks: Σ π D²/4 over rocks with D ≥ d, / area."""
    diam = np.sort(np.asarray(diameters, dtype=float))
    a = np.pi * diam * diam / 4.0
    tail = np.concatenate([np.cumsum(a[::-1])[::-1], [0.0]])
    idx = np.searchsorted(diam, np.asarray(d, dtype=float), side="left")
    return tail[idx] / area_m2


def sample_rock_diameters(k: float, area_m2: float, d_min: float, d_max: float,
                          rng: np.random.Generator) -> NDArray[np.float64]:
    """Rock diameters (m) for ``area_m2`` following Golombek's model with abundance k.

    Stratified sampling of the cumulative count: with N(>D) = A·∫_D^d_max n(t) dt and
    n(D) = (4kq/π)·exp(−qD)/D², the i-th rock (largest first) has N(>Dᵢ) = i + uᵢ,
    uᵢ ~ U(0, 1). So the cumulative count, and hence F(D), is followed to within one rock
    at every D, even on a small terrain.
    """
    if k <= 0 or area_m2 <= 0:
        return np.zeros(0)
    q = golombek_q(k)
    t = np.geomspace(d_max, d_min, 4097)  # descending
    dens = 4.0 * k * q / np.pi * np.exp(-q * t) / (t * t)
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * -np.diff(t))]) * area_m2
    total = cum[-1]
    c = np.arange(int(math.ceil(total))) + rng.random(int(math.ceil(total)))
    c = c[c < total]
    return np.interp(c, cum, t)


def _stamp_max(target: F32, ii: NDArray[np.int64], jj: NDArray[np.int64],
               vals: NDArray[np.floating]) -> None:
    """target[ii, jj] = max(target[ii, jj], vals) for in-bounds, finite entries."""
    H, W = target.shape
    ok = (ii >= 0) & (jj >= 0) & (ii < H) & (jj < W) & np.isfinite(vals)
    flat = target.reshape(-1)
    np.maximum.at(flat, ii[ok] * W + jj[ok], vals[ok].astype(np.float32))


def place_rocks(height: F32, albedo: F32, x0: float, y0: float, res: float,
                diameters: NDArray[np.float64], cfg: TerrainConfig,
                rng: np.random.Generator) -> list[Rock]:
    """Rasterise rocks (in place) at uniform random positions. Each is a slightly
    elongated, rotated dome z = h·(1 − ρ²)^0.6 on the ground height at its centre (partly
    sunk: the dome starts at the lowest ground under it), ρ the normalised elliptic radius;
    the terrain takes the maximum of ground and rock. Rock albedo = background × factor."""
    H, W = height.shape
    n = len(diameters)
    if n == 0:
        return []
    xs = x0 + rng.random(n) * W * res
    ys = y0 + rng.random(n) * H * res
    hs = diameters * cfg.rock_height_ratio * rng.uniform(0.8, 1.2, n)
    elong = rng.uniform(0.8, 1.25, n)
    ang = rng.uniform(0, np.pi, n)
    shade = rng.uniform(0.85, 1.15, n)
    # Rocks of similar size are stamped together on one offset window.
    half = np.ceil(diameters * 0.5 * np.maximum(elong, 1 / elong) / res).astype(int) + 1
    base_i = np.floor((ys - y0) / res).astype(np.int64)
    base_j = np.floor((xs - x0) / res).astype(np.int64)
    ground = height[np.clip(base_i, 0, H - 1), np.clip(base_j, 0, W - 1)].astype(np.float64)
    rock_mask = np.zeros(H * W, dtype=np.float32)
    for w in np.unique(half):
        sel = np.nonzero(half == w)[0]
        off = np.arange(-w, w + 1)
        di, dj = np.meshgrid(off, off, indexing="ij")
        ii = base_i[sel, None, None] + di[None]
        jj = base_j[sel, None, None] + dj[None]
        cx = x0 + (jj + 0.5) * res - xs[sel, None, None]
        cy = y0 + (ii + 0.5) * res - ys[sel, None, None]
        c, s = np.cos(ang[sel])[:, None, None], np.sin(ang[sel])[:, None, None]
        a = diameters[sel, None, None] * 0.5 * elong[sel, None, None]
        b = diameters[sel, None, None] * 0.5 / elong[sel, None, None]
        u = (c * cx + s * cy) / a
        v = (-s * cx + c * cy) / b
        rho2 = u * u + v * v
        inside = rho2 < 1.0
        z = np.where(inside, ground[sel, None, None] - 0.1 * hs[sel, None, None]
                     + 1.1 * hs[sel, None, None] * np.clip(1 - rho2, 0, 1) ** 0.6, np.nan)
        _stamp_max(height, ii, jj, z)
        sh = np.where(inside, shade[sel, None, None], np.nan)
        tmp = rock_mask.reshape(H, W)
        _stamp_max(tmp, ii, jj, sh)
    rm = rock_mask.reshape(H, W)
    on = rm > 0
    albedo[on] = albedo[on] * cfg.rock_albedo_factor * rm[on]
    return [Rock(float(x), float(y), float(d), float(h))
            for x, y, d, h in zip(xs, ys, diameters, hs, strict=True)]


def place_craters(height: F32, albedo: F32, x0: float, y0: float, res: float,
                  cfg: TerrainConfig, rng: np.random.Generator) -> list[Crater]:
    """Add craters (in place): bowl interior, raised rim, (R/r)³ ejecta apron tapered to
    zero at 3R; brighter rims, slightly darker floors."""
    H, W = height.shape
    area_km2 = H * W * res * res / 1e6
    n = int(rng.poisson(cfg.crater_density_per_km2 * area_km2))
    if n == 0:
        return []
    dmin, dmax = cfg.crater_d_min_m, cfg.crater_d_max_m
    # Truncated Pareto with N(>D) ∝ D^-2, by inverse CDF.
    u = rng.random(n)
    a = 1.0 - (dmin / dmax) ** 2
    diam = dmin * (1.0 - u * a) ** -0.5
    xs = x0 + rng.random(n) * W * res
    ys = y0 + rng.random(n) * H * res
    ratio = rng.uniform(*cfg.crater_depth_ratio, n)
    out = []
    for x, y, d, dr in sorted(zip(xs, ys, diam, ratio, strict=True), key=lambda t: -t[2]):
        R = d / 2
        depth = dr * d
        rim = cfg.crater_rim_ratio * d
        w = int(math.ceil(3 * R / res))
        ci, cj = int((y - y0) / res), int((x - x0) / res)
        i0, i1 = max(0, ci - w), min(H, ci + w + 1)
        j0, j1 = max(0, cj - w), min(W, cj + w + 1)
        if i0 >= i1 or j0 >= j1:
            continue
        yy = y0 + (np.arange(i0, i1) + 0.5) * res - y
        xx = x0 + (np.arange(j0, j1) + 0.5) * res - x
        r = np.sqrt(yy[:, None] ** 2 + xx[None, :] ** 2) / R
        inner = rim - depth * (1 - np.minimum(r, 1.0) ** 2)
        taper = np.clip((3.0 - r) / 2.0, 0.0, 1.0)
        outer = rim * np.minimum(1.0, 1.0 / np.maximum(r, 1e-6)) ** 3 * taper
        dz = np.where(r < 1.0, inner, outer).astype(np.float32)
        height[i0:i1, j0:j1] += dz
        ring = np.exp(-((r - 1.05) / 0.15) ** 2) * 0.25 + np.where(r < 0.8, -0.08, 0.0)
        albedo[i0:i1, j0:j1] *= (1.0 + ring).astype(np.float32)
        out.append(Crater(float(x), float(y), float(d), float(depth)))
    return out


def albedo_texture(shape: tuple[int, int], rng: np.random.Generator, mean: float = 0.25,
                   contrast: float = 0.06) -> F32:
    """Background albedo: 1/f (β = 2) noise, equal contrast in every octave, plus a little
    cell-scale grain and a few large-scale dust patches; clipped to [0.02, 0.98]."""
    pink = spectral_noise(shape, 2.0, rng, k_min=1.0)
    grain = rng.standard_normal(shape, dtype=np.float32)
    patches = spectral_noise(shape, 4.0, rng, k_min=1.0)
    a = mean * (1.0 + (contrast / mean) * (0.85 * pink + 0.25 * grain) + 0.08 * patches)
    return np.clip(a, 0.02, 0.98).astype(np.float32)


# --------------------------------------------------------------------------------------
# public generators / loaders
# --------------------------------------------------------------------------------------
def generate_terrain(cfg: TerrainConfig, rng: np.random.Generator) -> Terrain:
    """A procedural terrain of ``cfg.size_m`` square centred on the world origin."""
    n = max(2, round(cfg.size_m / cfg.resolution_m))
    res = cfg.size_m / n
    x0 = y0 = -cfg.size_m / 2.0
    height = np.zeros((n, n), dtype=np.float32)
    if cfg.rms_slope_deg > 0:
        relief = spectral_noise((n, n), 2.0 * cfg.hurst + 2.0, rng, k_min=1.0)
        s = rms_slope_deg(relief, res, cfg.slope_baseline_m)
        target = math.tan(math.radians(cfg.rms_slope_deg))
        height += relief * np.float32(target / max(math.tan(math.radians(s)), 1e-12))
    if cfg.tilt_deg != 0:
        xc = x0 + (np.arange(n) + 0.5) * res
        az = math.radians(cfg.tilt_azimuth_deg)
        g = math.tan(math.radians(cfg.tilt_deg))
        height += (g * (math.cos(az) * xc[None, :] + math.sin(az) * xc[:, None])).astype(np.float32)
    albedo = albedo_texture((n, n), rng, cfg.albedo_mean, cfg.albedo_contrast)
    craters = place_craters(height, albedo, x0, y0, res, cfg, rng) if cfg.crater_density_per_km2 else []
    rocks: list[Rock] = []
    if cfg.rock_abundance_k > 0:
        diam = sample_rock_diameters(cfg.rock_abundance_k, (n * res) ** 2, cfg.rock_d_min_m,
                                     cfg.rock_d_max_m, rng)
        rocks = place_rocks(height, albedo, x0, y0, res, diam, cfg, rng)
    np.clip(albedo, 0.0, 1.0, out=albedo)
    log.debug("terrain %dx%d at %.3f m: %d craters, %d rocks", n, n, res, len(craters), len(rocks))
    return Terrain(Dem(height, x0, y0, res), albedo, rocks, craters,
                   {"source": "procedural", "size_m": cfg.size_m})


def _resample(a: NDArray[np.floating], factor: float, interp: int) -> F32:
    H, W = a.shape
    return cv2.resize(np.asarray(a, np.float32), (round(W * factor), round(H * factor)),
                      interpolation=interp)


def load_challenge_terrain(raw_path: str | Path, resolution_m: float | None = None,
                           image_path: str | Path | None = None) -> Terrain:
    """A 2015 JPL/UIUC challenge DEM (500×500 big-endian float32, 0.2 m, rows top = north)
    as terrain centred on the origin; the descent image (``*.pgm`` beside it, 1000×1000 at
    0.1 m) is the albedo. ``resolution_m`` resamples (bicubic heights, area-averaged or
    bilinear albedo); default the native 0.2 m."""
    raw_path = Path(raw_path)
    if not raw_path.is_file():
        raise DatasetError(raw_path, "challenge DEM .raw not found")
    data = np.fromfile(raw_path, dtype=">f4")
    if data.size != 500 * 500:
        raise DatasetError(raw_path, f"expected 500x500 big-endian float32 ({500 * 500 * 4} bytes), "
                           f"got {data.size * 4} bytes")
    dem = data.reshape(500, 500).astype(np.float32)[::-1].copy()  # row 0 → south
    if image_path is None:
        # The sets name their DEMs NAME_500by500_dem.raw or NAME-500by500_dem.raw.
        stem = re.split(r"[_-]500by500", raw_path.name)[0]
        image_path = raw_path.with_name(stem + ".pgm")
    image_path = Path(image_path)
    img = cv2.imread(str(image_path), cv2.IMREAD_GRAYSCALE) if image_path.is_file() else None
    if img is None:
        raise DatasetError(image_path, "challenge descent image (.pgm) not found or unreadable")
    alb = (img[::-1].astype(np.float32) / 255.0).copy()
    res = 0.2 if resolution_m is None else float(resolution_m)
    if abs(res - 0.2) > 1e-9:
        dem = _resample(dem, 0.2 / res, cv2.INTER_CUBIC)
    n_h, n_w = dem.shape
    alb = cv2.resize(alb, (n_w, n_h), interpolation=cv2.INTER_AREA if res >= 0.1 else cv2.INTER_LINEAR)
    size_x, size_y = n_w * res, n_h * res
    offset = float(np.nanmedian(dem))
    dem = dem - np.float32(offset)
    return Terrain(Dem(dem, -size_x / 2, -size_y / 2, res), np.clip(alb, 0, 1), [], [],
                   {"source": "jpl_challenge", "path": str(raw_path), "z_offset_m": offset})


def load_hirise_terrain(npy_path: str | Path, resolution_m: float = 0.1,
                        native_resolution_m: float = 1.01, seed: int = 0) -> Terrain:
    """The HiRISE DTM crop (float32 (H, W), ≈ 1.01 m/px, rows top = north) resampled
    bicubically (and lightly smoothed when upsampled) to ``resolution_m``, centred on the
    origin, median height subtracted; the albedo is procedural 1/f texture (seeded by
    ``seed``) modulated by the slope."""
    npy_path = Path(npy_path)
    if not npy_path.is_file():
        raise DatasetError(npy_path, "HiRISE DTM .npy not found")
    try:
        a = np.load(npy_path).astype(np.float32)
    except Exception as e:  # noqa: BLE001
        raise DatasetError(npy_path, f"not a readable .npy ({e})") from e
    if a.ndim != 2:
        raise DatasetError(npy_path, f"expected a 2-D height array, got shape {a.shape}")
    a = a[::-1].copy()
    offset = float(np.nanmedian(a))
    a -= np.float32(offset)
    factor = native_resolution_m / resolution_m
    h = _resample(a, factor, cv2.INTER_CUBIC)
    if factor > 1.5:
        # Bicubic upsampling leaves curvature kinks on the native 1 m grid that shading
        # shows as stripes; a Gaussian of ~0.4 native cells removes them (the DTM's
        # effective resolution is a few native cells anyway).
        h = cv2.GaussianBlur(h, (0, 0), 0.4 * factor)
    rng = np.random.default_rng(seed)
    alb = albedo_texture(h.shape, rng)
    gy, gx = np.gradient(h, resolution_m)
    alb = np.clip(alb * (1.0 - 0.3 * np.tanh(np.hypot(gx, gy))), 0, 1).astype(np.float32)
    Hh, Ww = h.shape
    return Terrain(Dem(h, -Ww * resolution_m / 2, -Hh * resolution_m / 2, resolution_m), alb, [], [],
                   {"source": "hirise", "path": str(npy_path), "z_offset_m": offset})
