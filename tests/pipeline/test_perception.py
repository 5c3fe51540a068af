"""Close-range checks of the live perception: the touchdown area's roughness and the
emergency fallback, on real detections of a synthetic DEM with one rock."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from lorna_geo.core.dem import Dem
from lorna_geo.core.lander import load_lander
from lorna_geo.lsd import LsdConfig, compute_hazards
from lorna_geo.lsd.detect import detect_sites
from lorna_geo.pipeline.perception import least_rough_cell, touchdown_roughness

RES = 0.1
LANDER = load_lander("default")


@pytest.fixture(scope="module")
def rock_dem() -> Dem:
    """8 m × 8 m of gently tilted ground with mild noise, a 0.25 m rock at (1.0, 0.0) and a
    0.075 m mound at (−1.0, 2.5)."""
    n = 80
    xs = -4.0 + RES * (np.arange(n) + 0.5)
    X, Y = np.meshgrid(xs, xs)
    h = 0.02 * X + np.random.default_rng(0).normal(0.0, 0.004, X.shape)
    h += 0.25 * np.exp(-((X - 1.0) ** 2 + Y ** 2) / (2 * 0.08 ** 2))
    h += 0.075 * np.exp(-((X + 1.0) ** 2 + (Y - 2.5) ** 2) / (2 * 0.15 ** 2))
    return Dem(h.astype(np.float32), -4.0, -4.0, RES, np.full(X.shape, 0.01, np.float32),
               np.ones(X.shape, bool))


def test_touchdown_roughness_is_the_worst_cell_near_the_point(rock_dem: Dem) -> None:
    cfg = LsdConfig(max_filled_fraction=0.0, exact_band_m=0.05)
    det = detect_sites(rock_dem, LANDER, cfg)
    exact = compute_hazards(rock_dem, LANDER, dataclasses.replace(cfg, exact_band_m=1.0))
    r = np.asarray(exact.roughness_m)
    # far from the rock: never below the exact value, and under limit − band (there the
    # detector may keep its conservative bound: it alone decides "safe")
    i, j = (int(v) for v in rock_dem.world_to_cell(-1.5, 0.0))
    far = touchdown_roughness(det, -1.5, 0.0, 0.1)
    assert float(np.nanmax(r[i - 1:i + 2, j - 1:j + 2])) - 1e-6 <= far <= 0.05
    # within the band below the limit the reading is exact, so a margin decides on it
    band = np.argwhere((r > 0.06) & (r < 0.09))
    assert len(band) > 0
    for bi, bj in band[:: max(1, len(band) // 20)]:
        xs, ys = det.safe_map.cell_centers()
        assert touchdown_roughness(det, xs[bj], ys[bi], 0.0) == pytest.approx(r[bi, bj], abs=1e-6)
    # the cell itself is the minimum of a wider radius
    assert touchdown_roughness(det, -1.5, 0.0, 0.0) <= far
    assert touchdown_roughness(det, -1.5, 0.0, 0.3) >= far
    # within a footprint radius of the rock: above the limit
    assert touchdown_roughness(det, 0.3, 0.0, 0.1) > LANDER.max_roughness_m
    # outside the map, or where the footprint leaves the map: unknown
    assert touchdown_roughness(det, 10.0, 0.0, 0.1) == math.inf
    assert touchdown_roughness(det, -3.9, 0.0, 0.1) == math.inf


def test_least_rough_cell_avoids_the_rock_and_needs_known_cells(rock_dem: Dem) -> None:
    det = detect_sites(rock_dem, LANDER, LsdConfig(max_filled_fraction=0.0, exact_band_m=0.05))
    ij = least_rough_cell(det, LANDER)
    assert ij is not None
    xs, ys = det.safe_map.cell_centers()
    assert math.hypot(xs[ij[1]] - 1.0, ys[ij[0]]) > LANDER.footprint_radius_m + 0.08
    assert det.roughness_m[ij] == np.nanmin(np.asarray(det.roughness_m))
    # no cell is known: no spot
    blank = dataclasses.replace(det, roughness_m=np.full_like(det.roughness_m, np.nan))
    assert least_rough_cell(blank, LANDER) is None
    # too steep everywhere: no spot either
    steep = dataclasses.replace(det, slope_deg=np.full_like(det.slope_deg, 30.0))
    assert least_rough_cell(steep, LANDER) is None


def test_least_rough_cell_judges_the_touchdown_area_and_prefers_the_landing_margin(rock_dem: Dem) -> None:
    det = detect_sites(rock_dem, LANDER, LsdConfig(max_filled_fraction=0.0, exact_band_m=0.05))
    i, j = least_rough_cell(det, LANDER)
    # a spike right next to the least rough cell: the cell alone still wins, its touchdown
    # area (0.1 m around it) does not
    r = np.array(det.roughness_m, copy=True)
    r[i, j + 1] = 0.5
    spiked = dataclasses.replace(det, roughness_m=r)
    assert least_rough_cell(spiked, LANDER) == (i, j)
    k = least_rough_cell(spiked, LANDER, touchdown_radius_m=RES)
    assert k is not None and k != (i, j)
    assert max(r[k[0], k[1] - 1:k[1] + 2].max(), r[k[0] - 1:k[0] + 2, k[1]].max()) < 0.5
    # with a landing margin asked for, a cell whose safe area reaches that far is taken
    wide = float(det.distance_m[i, j]) + 0.05  # more than the least rough cell has
    assert np.nanmax(det.distance_m) >= wide
    m = least_rough_cell(det, LANDER, min_safe_radius_m=wide)
    assert m is not None and m != (i, j) and det.distance_m[m] >= wide
    # ... and without any such cell, the least rough cell all the same
    none_wide = dataclasses.replace(det, distance_m=np.zeros_like(det.distance_m))
    assert least_rough_cell(none_wide, LANDER, min_safe_radius_m=wide) == (i, j)


def test_least_rough_cell_over_a_wider_touchdown_radius_keeps_clear_of_rock(rock_dem: Dem) -> None:
    """A spike 0.3 m from the least rough cell: judged over 0.1 m the cell stays, judged
    over the emergency touchdown radius (0.3 m) the choice moves to where no cell within
    0.3 m is the spike."""
    det = detect_sites(rock_dem, LANDER, LsdConfig(max_filled_fraction=0.0, exact_band_m=0.05))
    i, j = least_rough_cell(det, LANDER, touchdown_radius_m=RES)
    r = np.array(det.roughness_m, copy=True)
    r[i, j + 3] = 0.5
    spiked = dataclasses.replace(det, roughness_m=r)
    assert least_rough_cell(spiked, LANDER, touchdown_radius_m=RES) == (i, j)
    k = least_rough_cell(spiked, LANDER, touchdown_radius_m=3 * RES)
    assert k is not None and math.hypot(k[0] - i, k[1] - (j + 3)) > 3.0


def test_least_rough_cell_falls_back_to_the_least_steep_cell_only_when_asked(rock_dem: Dem) -> None:
    """Every known cell steeper than the limit: no spot, or with ``least_steep`` the least
    steep known cell (the least rough of the least steep on a tie), never an unknown one,
    within ``within`` when given; a cell within the limit is still the least rough one."""
    det = detect_sites(rock_dem, LANDER, LsdConfig(max_filled_fraction=0.0, exact_band_m=0.05))
    H, W = det.slope_deg.shape
    # steeper eastwards, 12° to 20°, all over the limit; the least steep known column
    # made unknown too
    ramp = np.broadcast_to(np.linspace(12.0, 20.0, W), (H, W)).copy()
    r = np.array(det.roughness_m, copy=True)
    first = int(np.flatnonzero(np.isfinite(r).any(axis=0))[0])  # the map's edge is unknown
    r[:, first] = np.nan
    steep = dataclasses.replace(det, slope_deg=ramp, roughness_m=r)
    assert least_rough_cell(steep, LANDER) is None
    got = least_rough_cell(steep, LANDER, least_steep=True)
    assert got is not None and np.isfinite(r[got]) and got[1] == first + 1
    assert r[got] == np.nanmin(r[:, first + 1])  # the least rough of the least steep
    assert ramp[got] > LANDER.max_slope_deg  # the caller tells it apart by its slope
    # judged over the touchdown radius, the cell next to the unknown column is unknown too
    wide = least_rough_cell(steep, LANDER, touchdown_radius_m=RES, least_steep=True)
    assert wide is not None and wide[1] == first + 2
    # within a disc of 1 m around the centre: the disc's least steep cell, 1 m west
    xs, ys = det.safe_map.cell_centers()
    c = W // 2
    near = least_rough_cell(steep, LANDER, within=(float(xs[c]), float(ys[c]), 1.0), least_steep=True)
    assert near is not None and near[1] == c - 10 and near[0] == c
    # nothing known at all: None all the same
    blank = dataclasses.replace(steep, roughness_m=np.full_like(r, np.nan))
    assert least_rough_cell(blank, LANDER, least_steep=True) is None
    # one column within the limit: that column, by roughness, least_steep or not
    ok = ramp.copy()
    ok[:, c + 10] = 5.0
    flat = dataclasses.replace(steep, slope_deg=ok)
    k = least_rough_cell(flat, LANDER)
    assert k is not None and k[1] == c + 10 and least_rough_cell(flat, LANDER, least_steep=True) == k


@pytest.mark.parametrize("cruise_m", [30.0, 100.0])
def test_cruise_map_takes_the_products_resolution_choice_and_the_rig_keeps_its_own(cruise_m) -> None:
    """LivePerception's cruise SfM, map and candidate lander are what ``reconstruct``
    would choose for its mono camera at the cruise altitude (resolve_config, profile
    auto); the stereo rig keeps the configured dense settings, the map its finest layer
    (the rig's close-range frames need it), and a knob the config sets stays."""
    from lorna_geo.config import LornaConfig
    from lorna_geo.flight.site_manager import LandingSiteManager
    from lorna_geo.pipeline.perception import LivePerception
    from lorna_geo.sfm.resolution import resolve_config
    from lorna_geo.sim.render import default_camera, stereo_camera

    cfg = LornaConfig()
    rc = dataclasses.replace(cfg.runner, cruise_altitude_m=cruise_m)
    # a config that sets the pair ratio keeps it
    sfm = dataclasses.replace(cfg.sfm, keyframes=dataclasses.replace(cfg.sfm.keyframes,
                                                                      pair_target_ratio=0.3))
    assert resolve_config(default_camera(), cruise_m, LANDER, cfg)[0].sfm.keyframes.pair_target_ratio == 0.4
    cam = default_camera()

    def no_render(*_a: object) -> None:
        raise AssertionError("nothing is rendered at construction")

    p = LivePerception(cam, stereo_camera(), no_render, no_render, LANDER, LandingSiteManager(),
                       cfg.map, sfm, cfg.lsd, rc, np.random.default_rng(0), (0.0, 0.0))
    want, want_lander, res = resolve_config(cam, cruise_m, LANDER,
                                            dataclasses.replace(cfg, sfm=sfm), "auto",
                                            pinned=("map.finest_resolution_m",),
                                            track_length_m=rc.cruise_length_m)
    assert p.resolution == dataclasses.replace(res, altitude_source=p.resolution.altitude_source)
    assert p.resolution.ground_pixel_m == pytest.approx(cruise_m / cam.focal_px)
    assert p.sfm.cfg.keyframes == want.sfm.keyframes and p.sfm.cfg.dense == want.sfm.dense
    assert p.sfm.cfg.keyframes.pair_target_ratio == 0.3  # the config's, not the product's 0.4
    assert p.lsd_cfg == want.lsd and p.lsd_cfg.altitude_cell_ratio == pytest.approx(1 / cam.focal_px)
    # the rig verifies slope and relief: the cruise keeps the lander's own margins
    assert p.candidate_lander.roughness_margin_m == LANDER.roughness_margin_m
    assert p.candidate_lander.slope_margin_deg == LANDER.slope_margin_deg
    assert cruise_m < 45 or want_lander.slope_margin_deg > 0
    assert p.map.cfg.finest_resolution_m == cfg.map.finest_resolution_m
    assert p.rig.dense.downscale == cfg.sfm.dense.downscale
    assert p.rig.dense.block_size == cfg.sfm.dense.block_size
    if cruise_m == 30.0:  # the ×2, 1×1 SGBM is for the cruise camera only
        assert p.sfm.cfg.dense.downscale == 2.0 and want_lander.roughness_margin_m > 0


def test_cruise_hands_over_the_candidates_under_min_p_safe_too(rock_dem: Dem) -> None:
    """A cruise detection whose sites are all under ``lsd.min_p_safe`` (the rock prior
    from cruise altitude) still gives the site manager its candidates to verify, best
    first; a safe area under the landing margin is left out, sites or candidates alike."""
    from lorna_geo.pipeline.perception import cruise_candidates

    cfg = LsdConfig(max_filled_fraction=0.0, exact_band_m=0.05)
    det = detect_sites(rock_dem, LANDER, cfg)
    assert len(det.sites) >= 2 and not det.candidates
    assert cruise_candidates(det, 0.0) == det.sites
    low = [dataclasses.replace(s, p_safe=0.8 * s.p_safe) for s in det.sites]
    held = dataclasses.replace(det, sites=[], candidates=low)
    assert [s.position for s in cruise_candidates(held, 0.0)] == [s.position for s in held.candidates]
    # with both lists filled: the sites first, then the candidates
    both = dataclasses.replace(det, candidates=held.candidates)
    got = cruise_candidates(both, 0.0)
    assert got[:len(det.sites)] == det.sites and got[len(det.sites):] == held.candidates
    # the landing margin drops what cannot hold it
    margin = float(np.median([s.size_m for s in got]))
    kept = cruise_candidates(both, margin)
    assert kept and all(s.size_m >= margin for s in kept)
    assert len(kept) == sum(s.size_m >= margin for s in got) < len(got)


def test_clearance_is_measured_against_the_ground_plane_of_the_cell_means() -> None:
    """A rig map's upper quantile lifts every cell by the noise (here 0.035 m) but reads a
    narrow rock tip at its height: the detector's plane, fitted to that statistic, hides
    the lift of the tip; the clearance over the plane of the cell means does not."""
    from lorna_geo.pipeline.checks import clearance_above_ground

    n = 60
    xs = -3.0 + RES * (np.arange(n) + 0.5)
    X, Y = np.meshgrid(xs, xs)
    rng = np.random.default_rng(3)
    ground = 0.05 * X - 0.02 * Y + rng.normal(0.0, 0.003, X.shape)
    top = ground + 0.035 + rng.normal(0.0, 0.003, X.shape)
    tip = (int(np.argmin(np.abs(xs - 0.6))), int(np.argmin(np.abs(xs + 0.4))))  # (i, j): x -0.4, y 0.6
    top[tip] = ground[tip] + 0.10  # the tip: its top read at full height, not lifted
    sig, seen = np.full(X.shape, 0.005, np.float32), np.ones(X.shape, bool)
    g = Dem(ground.astype(np.float32), -3.0, -3.0, RES, sig, seen)
    u = Dem(top.astype(np.float32), -3.0, -3.0, RES, sig, seen)
    # the detector on the upper quantile alone: the tip reads ~the lift less
    det = detect_sites(u, LANDER, LsdConfig(max_filled_fraction=0.0, exact_band_m=0.2))
    under = touchdown_roughness(det, 0.0, 0.0, 0.1)
    assert under < 0.075
    got = clearance_above_ground(g, u, LANDER, 0.0, 0.0, 0.1)
    assert got == pytest.approx(0.10, abs=0.012)
    # without a tip within the envelope: the lift and the noise, far under the limit
    assert clearance_above_ground(g, u, LANDER, 1.6, -1.5, 0.1) < 0.06
    # the envelope leaving the grid, or an unknown cell in it: no clearance to claim
    assert clearance_above_ground(g, u, LANDER, 2.9, 0.0, 0.1) == math.inf
    holed = Dem(np.where((X > 0.3) & (X < 0.5) & (np.abs(Y) < 0.1), np.nan, ground).astype(np.float32),
                -3.0, -3.0, RES, sig, seen)
    assert clearance_above_ground(holed, u, LANDER, 0.0, 0.0, 0.1) == math.inf
    # two grids that do not match are an error, not a number
    with pytest.raises(ValueError, match="share one grid"):
        clearance_above_ground(g, Dem(top[:-1].astype(np.float32), -3.0, -3.0, RES), LANDER, 0.0, 0.0, 0.1)
