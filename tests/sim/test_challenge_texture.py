"""The surface texture put on a challenge DEM's descent-image albedo has the procedural
scenarios' contrast, in its bright half too (it was once drawn at mean albedo 1 and clipped
to 0.98, which halved it and left jpl_challenge's cruise map metres off)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lorna_geo.sim.scenarios import build_terrain, load_scenario
from lorna_geo.sim.terrain import TerrainConfig, albedo_texture
from tests.conftest import shared_data


def _relative_texture(contrast: float) -> np.ndarray:
    """The factor the texture multiplied into the challenge albedo (where the descent image
    is lit and nothing was clipped), on the 0.2 m grid."""
    shared_data("jpl_hazard_2015")
    plain = load_scenario("jpl_challenge", {"surface_texture": 0.0, "terrain": {"resolution_m": 0.2}})
    a = build_terrain(plain, 3).albedo
    b = build_terrain(dataclasses.replace(plain, surface_texture=contrast), 3).albedo
    keep = (a > 0.05) & (b > 0.0) & (b < 1.0)
    return (b[keep] / a[keep]).astype(np.float64)


def test_challenge_texture_has_the_procedural_contrast_in_both_halves():
    ratio = _relative_texture(0.24)
    # the procedural background drawn the same way (mean 0.25, std 0.06: relative 0.24)
    cfg = TerrainConfig()
    proc = albedo_texture((500, 500), np.random.default_rng(3), cfg.albedo_mean, cfg.albedo_contrast)
    proc = proc / proc.mean()
    assert np.median(ratio) == pytest.approx(1.0, abs=0.03)
    assert np.std(ratio) == pytest.approx(np.std(proc), rel=0.2)
    # not clipped on the bright side: as many factors above 1.15 as below 0.85
    hi, lo = np.mean(ratio > 1.15), np.mean(ratio < 0.85)
    assert lo > 0.1 and hi == pytest.approx(lo, rel=0.3)
    # half the setting: the procedural background of half the contrast
    half = albedo_texture((500, 500), np.random.default_rng(3), cfg.albedo_mean, 0.5 * cfg.albedo_contrast)
    assert np.std(_relative_texture(0.12)) == pytest.approx(np.std(half / half.mean()), rel=0.2)
