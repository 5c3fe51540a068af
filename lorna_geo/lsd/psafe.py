"""The prior part of p_safe (DESIGN §7): hazards too small for the map to resolve.

With Golombek & Rapp's (1997) rock abundance k, the cumulative fractional area covered by
rocks of diameter ≥ D is F(D) = k·exp(−q·D), q = 1.79 + 0.152/k, so rocks of diameter D
per unit area number n(D) = −F'(D) / (π D²/4) = (4 k q / π)·exp(−q D) / D². A rock is a
hazard when its height h = ``rock_height_ratio`` · D exceeds the lander's roughness limit
(D ≥ D_haz). The detector sees it when the height the map keeps of it trips the
detector's limit (the lander's limit minus its roughness margin). Three things decide
the narrowest rock it sees, D_res (:func:`resolved_width_m`):

- the ground pixel: a rock under ``resolved_px`` pixels wide leaves no relief in the
  dense depth;
- the detection layer's cell: the cell holding the rock averages it with the ground
  around it (:func:`cell_retention_p10`); the rock is seen once h × that share reaches
  the detector's limit;
- the dense step's retention: a rock a few pixels wide keeps only ``rock_retention`` of
  its height (10th percentile), so only a rock of height ≥ limit / retention is sure to
  trip the detector: with a roughness margin that is the lander's limit itself, without
  one (from higher up) it is ~3 × the limit.

The hazardous rocks the map cannot see have diameters in [D_haz, D_res); their count in
the envelope disk (area A) is Poisson with mean λ = A ∫ n(D) dD, so the footprint holds
none of them with probability exp(−λ). That factor multiplies the map's own probability
(its heights' σ).
"""

from __future__ import annotations

import math

import numpy as np

from lorna_geo.core.lander import Lander
from lorna_geo.lsd.config import LsdConfig

#: 10th percentile over rock positions within a cell of the largest cell mean of a rock
#: dome z = h·(1 − ρ²)^0.6 (the simulator's and a typical boulder profile) as a share of
#: its height h, against the rock's diameter in cells (144 sub-cell positions, 64² samples
#: per cell; tests/lsd/test_psafe.py rasterises it again). A cell is the mean of its points.
_CELL_X = np.array([0.0, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0, 2.5, 3.0, 4.0, 6.0, 8.0])
_CELL_P10 = np.array([0.0, 0.061, 0.129, 0.209, 0.303, 0.412, 0.527, 0.638, 0.791, 0.862,
                      0.925, 0.968, 0.982])


def cell_retention_p10(diameter_cells: float) -> float:
    """Share of a rock's height its map cell keeps (10th percentile over positions)."""
    x = float(diameter_cells)
    if x >= _CELL_X[-1]:
        return float(1.0 - (1.0 - _CELL_P10[-1]) * _CELL_X[-1] / x)
    return float(np.interp(x, _CELL_X, _CELL_P10))


def golombek_rock_count(k: float, d_lo: float, d_hi: float, area_m2: float) -> float:
    """Expected number of rocks with diameter in [d_lo, d_hi) m on ``area_m2`` (Golombek
    abundance k)."""
    if k <= 0 or d_hi <= d_lo * (1.0 + 1e-9) or area_m2 <= 0:  # (rounding of limit / retention)
        return 0.0
    q = 1.79 + 0.152 / k
    d = np.geomspace(max(d_lo, 1e-3), d_hi, 257)
    dens = 4.0 * k * q / math.pi * np.exp(-q * d) / (d * d)
    return float(area_m2 * np.sum(0.5 * (dens[1:] + dens[:-1]) * np.diff(d)))


def cell_resolved_width_m(cfg: LsdConfig, cell_m: float, detector_limit_m: float) -> float:
    """The narrowest rock whose cell keeps enough of it to trip the detector's roughness
    limit: ratio · D · cell_retention_p10(D / cell) ≥ limit."""
    if not (cell_m > 0 and detector_limit_m > 0):
        return 0.0
    d = np.geomspace(0.05 * cell_m, 100.0 * cell_m, 600)
    read = cfg.rock_height_ratio * d * np.array([cell_retention_p10(x) for x in d / cell_m])
    ok = np.nonzero(read >= detector_limit_m)[0]
    return float(d[ok[0]]) if len(ok) else float(d[-1])


def resolved_width_m(cfg: LsdConfig, ground_pixel_m: float, cell_m: float,
                     detector_limit_m: float | None = None) -> float:
    """The narrowest rock the map resolves (module docstring): ``resolved_px`` ground
    pixels; and, with the detector's roughness limit, the width at which the detection
    cell keeps enough of the rock and the height limit / ``rock_retention``. Without
    the limit, two detection cells (the rule before the cell and height terms)."""
    w = cfg.resolved_px * ground_pixel_m
    if detector_limit_m is None:
        return max(w, 2.0 * cell_m)
    w_cell = cell_resolved_width_m(cfg, cell_m, detector_limit_m)
    w_height = detector_limit_m / cfg.rock_retention / cfg.rock_height_ratio
    return max(w, w_cell, w_height)


def hazard_rock_diameter_m(lander: Lander, cfg: LsdConfig) -> float:
    """The narrowest rock tall enough to touch the lander's belly."""
    return lander.max_roughness_m / cfg.rock_height_ratio


def p_no_unresolved_rock(lander: Lander, cfg: LsdConfig, ground_pixel_m: float,
                         cell_m: float) -> float:
    """P(no hazardous rock below the map's resolution in the lander's envelope disk), for
    a map of ground pixel ``ground_pixel_m`` read on cells of ``cell_m`` by the detector
    with the lander's (margin-reduced) roughness limit."""
    if not (math.isfinite(ground_pixel_m) and ground_pixel_m > 0):
        return 1.0
    d_lo = hazard_rock_diameter_m(lander, cfg)
    d_hi = resolved_width_m(cfg, ground_pixel_m, cell_m, lander.detector_max_roughness_m)
    lam = golombek_rock_count(cfg.rock_abundance_k, d_lo, d_hi,
                              math.pi * lander.envelope_radius_m ** 2)
    return float(math.exp(-lam))
