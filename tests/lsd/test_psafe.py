"""p_safe's prior for rocks below the map's resolution, against the simulator's rock
field (the same Golombek law the terrains are made with)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lorna_geo.core.lander import Lander
from lorna_geo.lsd.config import LsdConfig
from lorna_geo.lsd.psafe import (
    cell_resolved_width_m,
    cell_retention_p10,
    golombek_rock_count,
    p_no_unresolved_rock,
    resolved_width_m,
)
from lorna_geo.sim.terrain import sample_rock_diameters


@pytest.mark.parametrize("k", [0.02, 0.05, 0.15])
def test_rock_count_matches_the_simulators_rock_field(k):
    area = 200.0 * 200.0
    d = sample_rock_diameters(k, area, 0.15, 2.5, np.random.default_rng(1))
    for lo, hi in ((0.2, 0.3), (0.3, 0.6), (0.2, 2.5)):
        n = int(((d >= lo) & (d < hi)).sum())
        exp = golombek_rock_count(k, lo, hi, area)
        assert abs(n - exp) <= max(3.0, 0.02 * exp), (k, lo, hi, n, exp)


def test_p_no_unresolved_rock_matches_random_footprints():
    """exp(−λ) against the share of random 1 m footprints free of hazardous rocks narrower
    than the resolved width, on a sampled rock field."""
    k, gsd, cell = 0.15, 0.075, 0.1
    cfg = LsdConfig(rock_abundance_k=k, resolved_px=4.0)
    lander = Lander(roughness_margin_m=0.065)  # the 30 m margin: the pixel term decides
    L = 120.0
    rng = np.random.default_rng(2)
    d = sample_rock_diameters(k, L * L, 0.15, 2.5, rng)
    xy = rng.random((len(d), 2)) * L
    d_lo = 0.1 / cfg.rock_height_ratio
    d_hi = resolved_width_m(cfg, gsd, cell, lander.detector_max_roughness_m)
    assert d_hi == pytest.approx(4.0 * gsd)
    band = (d >= d_lo) & (d < d_hi)
    from scipy.spatial import cKDTree

    tree = cKDTree(xy[band])
    centres = 5 + rng.random((4000, 2)) * (L - 10)
    free = np.array([not tree.query_ball_point(c, lander.envelope_radius_m) for c in centres])
    p = p_no_unresolved_rock(lander, cfg, gsd, cell)
    assert 0.1 < p < 0.5
    assert free.mean() == pytest.approx(p, abs=0.03)


def _dome_cell_p10(x: float, n: int = 48, offs: int = 8) -> float:
    """10th percentile over placements of the largest cell mean of a dome (1 − ρ²)^0.6 of
    diameter x cells, height 1, sampled n × n per cell."""
    vals = []
    span = int(np.ceil(x / 2)) + 2
    g = (np.arange(-span * n, span * n) + 0.5) / n
    for ox in np.arange(offs) / offs:
        for oy in np.arange(offs) / offs:
            X, Y = np.meshgrid(g - ox, g - oy)
            r2 = (X * X + Y * Y) / (x / 2) ** 2
            z = np.where(r2 < 1, (1 - np.minimum(r2, 1)) ** 0.6, 0.0)
            vals.append(z.reshape(2 * span, n, 2 * span, n).mean(axis=(1, 3)).max())
    return float(np.quantile(vals, 0.1))


@pytest.mark.parametrize("x", [1.0, 1.5, 2.0, 3.0])
def test_cell_retention_matches_a_rasterised_dome(x):
    assert cell_retention_p10(x) == pytest.approx(_dome_cell_p10(x), abs=0.03)


def test_resolved_width_follows_the_cell_and_the_detector_limit():
    """A fine ground pixel read on coarse cells: the cell decides, through how much of
    the rock its cell keeps — not a fixed two cells; without a margin the under-read
    height decides (limit / retention)."""
    cfg = LsdConfig(resolved_px=3.0, rock_retention=0.35)
    w = cell_resolved_width_m(cfg, 0.2, 0.035)
    assert 0.5 * w * cell_retention_p10(w / 0.2) == pytest.approx(0.035, rel=0.03)
    assert 0.22 < w < 0.27  # a 0.2 m cell catches a 0.25 m rock at the 30 m margin
    assert resolved_width_m(cfg, 0.02, 0.2, 0.035) == pytest.approx(w)
    assert resolved_width_m(cfg, 0.02, 0.2) == pytest.approx(0.4)  # the old 2-cell rule
    # without a margin a rock read at 35 % trips the 0.1 m limit from 0.286 m tall
    assert resolved_width_m(cfg, 0.11, 0.2, 0.1) == pytest.approx(0.1 / 0.35 / 0.5)
    lo = p_no_unresolved_rock(Lander(), LsdConfig(rock_abundance_k=0.05), 0.11, 0.2)
    hi = p_no_unresolved_rock(Lander(roughness_margin_m=0.065), LsdConfig(rock_abundance_k=0.05),
                              0.11, 0.2)
    assert lo < hi < 1.0


def test_prior_vanishes_when_every_hazardous_rock_is_resolved_and_grows_with_k():
    lander = Lander(roughness_margin_m=0.065)
    cfg = LsdConfig(rock_abundance_k=0.05, resolved_px=4.0)
    # 4 px of 4 cm = 16 cm < the 20 cm of a rock 10 cm tall: nothing hazardous hides
    assert p_no_unresolved_rock(lander, cfg, 0.04, 0.05) == 1.0
    ps = [p_no_unresolved_rock(lander, LsdConfig(rock_abundance_k=k), 0.1, 0.1)
          for k in (0.0, 0.02, 0.05, 0.15)]
    assert ps[0] == 1.0 and all(a > b for a, b in zip(ps, ps[1:], strict=False))
    assert p_no_unresolved_rock(lander, cfg, math.nan, 0.1) == 1.0


def test_config_rejects_bad_prior_values():
    with pytest.raises(ValueError, match="rock_abundance_k"):
        LsdConfig(rock_abundance_k=0.6)
    with pytest.raises(ValueError, match="min_p_safe"):
        LsdConfig(min_p_safe=1.5)
    with pytest.raises(ValueError, match="resolved_px"):
        LsdConfig(resolved_px=0.0)
    with pytest.raises(ValueError, match="rock_retention"):
        LsdConfig(rock_retention=0.0)
