"""Procedural terrain statistics (Golombek rocks, crater SFD, RMS slope), determinism,
real DEM loaders, and feature richness of rendered frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lorna_geo.core.errors import DatasetError
from lorna_geo.sim.render import Renderer, default_camera
from lorna_geo.sim.scenarios import build_terrain, load_scenario, scenario_trajectory
from lorna_geo.sim.terrain import (
    TerrainConfig,
    generate_terrain,
    golombek_cfa,
    load_challenge_terrain,
    load_hirise_terrain,
    rms_slope_deg,
    rock_cfa,
    spectral_noise,
)
from tests.conftest import shared_data


@pytest.mark.parametrize("k", [0.05, 0.15])
def test_golombek_cumulative_fractional_area_within_20_percent(k):
    # Coarse cells: the rock list does not depend on the resolution, rasterising is cheap.
    cfg = TerrainConfig(size_m=200.0, resolution_m=0.5, rms_slope_deg=0.0, rock_abundance_k=k)
    t = generate_terrain(cfg, np.random.default_rng(11))
    diam = np.array([r.diameter for r in t.rocks])
    area = 200.0 ** 2
    for d in np.linspace(0.2, 1.0, 9):
        got, want = rock_cfa(diam, area, d), golombek_cfa(d, k)
        assert abs(got / want - 1) < 0.2, (d, got, want)
    heights = np.array([r.height for r in t.rocks])
    assert np.allclose(np.median(heights / diam), 0.5, atol=0.05)


def test_rocks_raise_terrain_and_darken_albedo():
    cfg = TerrainConfig(size_m=30.0, resolution_m=0.05, rms_slope_deg=0.0, rock_abundance_k=0.15)
    t = generate_terrain(cfg, np.random.default_rng(2))
    h = np.asarray(t.dem.height)
    on = h > 0.02
    # Rasterised cover ≈ F(d_min) (overlaps and the dome's low rim take a little away).
    frac = on.mean()
    assert 0.6 * golombek_cfa(cfg.rock_d_min_m, 0.15) < frac < 1.1 * golombek_cfa(cfg.rock_d_min_m, 0.15)
    assert t.albedo[on].mean() < 0.8 * t.albedo[~on].mean()
    big = max(t.rocks, key=lambda r: r.diameter)
    i, j = t.dem.world_to_cell(big.x, big.y)
    assert h[i, j] == pytest.approx(big.height, rel=0.25)


def test_crater_size_distribution_power_law():
    cfg = TerrainConfig(size_m=100.0, resolution_m=0.5, rms_slope_deg=0.0,
                        crater_density_per_km2=20000.0, crater_d_min_m=2.0, crater_d_max_m=40.0)
    t = generate_terrain(cfg, np.random.default_rng(5))
    d = np.array([c.diameter for c in t.craters])
    assert 150 < len(d) < 250
    assert np.all((d >= 2.0) & (d <= 40.0))
    # N(>D) ∝ D^-2: a quarter of the craters above 2 m are above 4 m.
    assert np.mean(d > 4.0) == pytest.approx(0.25 * (1 - (4 / 40) ** 2) / (1 - (2 / 40) ** 2), abs=0.07)
    ratio = np.array([c.depth / c.diameter for c in t.craters])
    assert ratio.min() >= 0.1 and ratio.max() <= 0.2


@pytest.mark.parametrize("target", [3.0, 8.0])
def test_relief_rms_slope(target):
    cfg = TerrainConfig(size_m=60.0, resolution_m=0.1, rms_slope_deg=target)
    t = generate_terrain(cfg, np.random.default_rng(1))
    assert rms_slope_deg(t.dem.height, 0.1, 1.0) == pytest.approx(target, rel=1e-3)


def test_deterministic_and_valid():
    cfg = TerrainConfig(size_m=20.0, resolution_m=0.1, rock_abundance_k=0.05,
                        crater_density_per_km2=3000)
    a = generate_terrain(cfg, np.random.default_rng(4))
    b = generate_terrain(cfg, np.random.default_rng(4))
    c = generate_terrain(cfg, np.random.default_rng(5))
    assert np.array_equal(a.dem.height, b.dem.height) and np.array_equal(a.albedo, b.albedo)
    assert not np.array_equal(a.dem.height, c.dem.height)
    assert a.dem.shape == (200, 200) and a.albedo.dtype == np.float32
    assert a.albedo.min() >= 0 and a.albedo.max() <= 1
    assert a.dem.extent == pytest.approx((-10, 10, -10, 10))
    f = spectral_noise((64, 80), 3.0, np.random.default_rng(0))
    assert f.shape == (64, 80) and abs(f.mean()) < 1e-5 and f.std() == pytest.approx(1, rel=1e-4)


def test_bad_config():
    with pytest.raises(ValueError, match="rock_abundance_k"):
        TerrainConfig(rock_abundance_k=0.7)
    with pytest.raises(ValueError, match="positive"):
        TerrainConfig(size_m=0.0)
    with pytest.raises(ValueError, match="crater_depth_ratio"):
        TerrainConfig(crater_depth_ratio=(0.2, 0.1))


@pytest.mark.realdata
def test_challenge_dem_loads_with_descent_image():
    folder = shared_data("jpl_hazard_2015") / "terrainS0C0R10_100"
    raw = folder / "terrainS0C0R10_100_500by500_dem.raw"
    t = load_challenge_terrain(raw)
    assert t.dem.shape == (500, 500) and t.dem.resolution == 0.2
    assert t.dem.extent == pytest.approx((-50, 50, -50, 50))
    src = np.fromfile(raw, ">f4").reshape(500, 500)
    # Row 0 of the file is the north edge; our row 0 is the south edge.
    assert np.allclose(t.dem.height[0] + t.meta["z_offset_m"], src[-1], atol=1e-4)
    img = cv2.imread(str(folder / "terrainS0C0R10_100.pgm"), cv2.IMREAD_GRAYSCALE)
    fine = load_challenge_terrain(raw, resolution_m=0.1)
    assert fine.dem.shape == (1000, 1000)
    assert np.allclose(fine.albedo, img[::-1] / 255.0, atol=1e-6)
    with pytest.raises(DatasetError, match="not found"):
        load_challenge_terrain(folder / "missing.raw")


@pytest.mark.realdata
def test_hirise_crop_resampled():
    npy = shared_data("mars_hirise_dtm_crop") / "mars_dtm.npy"
    t = load_hirise_terrain(npy, resolution_m=0.25)
    src = np.load(npy)
    assert t.dem.shape == (round(120 * 1.01 / 0.25), round(70 * 1.01 / 0.25))
    assert np.nanmax(t.dem.height) - np.nanmin(t.dem.height) == pytest.approx(
        float(src.max() - src.min()), rel=0.05)
    assert t.meta["source"] == "hirise"


@pytest.fixture(scope="module")
def jezero_renderer() -> Renderer:
    scn = load_scenario("jezero")
    return Renderer(build_terrain(scn, 0), scn.sun_azimuth_deg, scn.sun_elevation_deg)


@pytest.mark.parametrize(("scenario", "altitude"), [("jezero", 30.0), ("jezero_survey", 100.0)])
def test_orb_finds_500_keypoints_on_jezero_frames(jezero_renderer, scenario, altitude):
    scn = load_scenario(scenario)
    assert scn.terrain == load_scenario("jezero").terrain and scn.trajectory.altitude_m == altitude
    poses = [T for _, T in scenario_trajectory(scn)]
    cam = default_camera()
    orb = cv2.ORB_create(nfeatures=2000)
    rng = np.random.default_rng(0)
    for T in poses[::max(1, len(poses) // 5)]:
        r = jezero_renderer.render(cam, T, rng)
        assert np.isfinite(r.depth).all()  # the footprint stays on the terrain
        kps = orb.detect(r.image, None)
        assert len(kps) >= 500, (scenario, T[:3, 3], len(kps))


@pytest.mark.realdata
@pytest.mark.parametrize(("name", "sep"), [("terrainS0C0R10_100", "_"), ("terrainS4C4R10_100", "-")])
def test_challenge_orientation_agrees_with_invhazard_truth(name, sep):
    """Our exact whole-disk ground truth for the challenge lander agrees with the
    challenge's own truth map in our orientation (and clearly less when flipped)."""
    from lorna_geo.core.lander import load_lander
    from lorna_geo.sim.ground_truth import hazard_maps

    folder = shared_data("jpl_hazard_2015") / name
    t = load_challenge_terrain(folder / f"{name}{sep}500by500_dem.raw")
    safe = hazard_maps(t.dem, load_lander("jpl2015")).safe
    inv = cv2.imread(str(folder / f"{name}.invHazard.pgm"), cv2.IMREAD_UNCHANGED)
    truth = (inv[::-1] > 127).reshape(500, 2, 500, 2).all(axis=(1, 3))
    acc, acc_flipped = (safe == truth).mean(), (safe == truth[::-1]).mean()
    assert acc > 0.85 and acc > acc_flipped + 0.05


def test_orb_matches_between_frames_are_true_correspondences(jezero_renderer):
    """The texture is view-consistent: cross-checked ORB matches between two frames 3 m
    apart at 30 m land within 2 px of where the true geometry puts them."""
    from lorna_geo.core.poses import inverse, nadir_wTc, transform_points

    cam = default_camera()
    rng = np.random.default_rng(1)
    T1, T2 = nadir_wTc([0.0, 0.0, 30.0], 0.0), nadir_wTc([3.0, 0.5, 30.0], 0.05)
    a, b = jezero_renderer.render(cam, T1, rng), jezero_renderer.render(cam, T2, rng)
    orb = cv2.ORB_create(2000)
    k1, d1 = orb.detectAndCompute(a.image, None)
    k2, d2 = orb.detectAndCompute(b.image, None)
    m = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d1, d2)
    assert len(m) > 500
    p1 = np.array([k1[x.queryIdx].pt for x in m])
    p2 = np.array([k2[x.trainIdx].pt for x in m])
    iu = np.clip(np.rint(p1).astype(int), 0, [cam.width - 1, cam.height - 1])
    pred = cam.project(transform_points(inverse(T2), a.points[iu[:, 1], iu[:, 0]]))
    err = np.linalg.norm(pred - p2, axis=1)
    assert np.mean(err < 2.0) > 0.75
