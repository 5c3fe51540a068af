"""Scenario presets, build_terrain overrides, simulate → a valid dataset, the CLI."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lorna_geo.cli.main import main
from lorna_geo.core.errors import ConfigError
from lorna_geo.core.poses import transform_points
from lorna_geo.dataset.contract import read_dataset
from lorna_geo.sim.scenarios import (
    RangefinderConfig,
    ScenarioConfig,
    TrajectoryConfig,
    build_terrain,
    clear_terrain_cache,
    load_scenario,
    scenario_names,
    simulate,
)
from lorna_geo.sim.terrain import TerrainConfig
from tests.conftest import shared_data

REQUIRED = {"flat", "jezero", "rocky", "cratered", "slope", "jpl_challenge"}


def test_presets_load():
    names = set(scenario_names())
    assert names >= REQUIRED
    for n in names:
        scn = load_scenario(n)
        assert scn.name == n and scn.description
    assert load_scenario("jezero").terrain.rock_abundance_k == 0.05
    assert load_scenario("rocky").terrain.rock_abundance_k == 0.15
    assert load_scenario("slope").terrain.rms_slope_deg == 8.0
    assert load_scenario("jpl_challenge").source == "challenge"
    with pytest.raises(ConfigError, match="unknown scenario"):
        load_scenario("atlantis")
    with pytest.raises(ConfigError, match="terrain.rock_abundance_k"):
        load_scenario("jezero", {"terrain": {"rock_abundance_k": "lots"}})


def test_build_terrain_overrides_and_cache():
    t = build_terrain("jezero", 3, size_m=20.0, resolution_m=0.2)
    assert t.dem.shape == (100, 100) and t.dem.resolution == pytest.approx(0.2)
    assert build_terrain("jezero", 3, size_m=20.0, resolution_m=0.2) is t
    assert build_terrain("jezero", 4, size_m=20.0, resolution_m=0.2) is not t
    # once forgotten, the terrain is built again: a new object, the same heights
    clear_terrain_cache()
    again = build_terrain("jezero", 3, size_m=20.0, resolution_m=0.2)
    assert again is not t and np.array_equal(again.dem.height, t.dem.height)


def small(kind: str = "cruise", stereo: bool = False, **traj) -> ScenarioConfig:
    return ScenarioConfig(
        name=f"small_{kind}", terrain=TerrainConfig(size_m=40.0, resolution_m=0.1, rock_abundance_k=0.05),
        camera="stereo" if stereo else "default", stereo=stereo,
        trajectory=TrajectoryConfig(kind=kind, n_frames=3, altitude_m=12.0, speed_mps=2.0, **traj))


def test_simulate_writes_valid_dataset(tmp_path):
    out = simulate(small(), tmp_path / "ds", seed=1)
    ds = read_dataset(out)
    assert len(ds.frames) == 3 and ds.true_frames is not None
    assert ds.has_true_dem and ds.has_true_depth and not ds.is_stereo
    dem = ds.true_dem()
    assert dem.safe is not None and 0 < dem.safe.mean() < 1
    # True depth is consistent with the true pose and the true DEM.
    d = ds.load_depth(1, true=True)
    pts_c, mask = ds.camera.depth_to_points(d)
    assert mask.mean() > 0.99
    pw = transform_points(ds.true_frames[1].wTc, pts_c[::97])
    assert np.nanmax(np.abs(dem.sample(pw[:, 0], pw[:, 1]) - pw[:, 2])) < 0.05
    # Priors drift from the truth, but only a little.
    dp = [np.linalg.norm(f.wTc[:3, 3] - g.wTc[:3, 3]) for f, g in zip(ds.frames, ds.true_frames, strict=True)]
    assert dp[0] == 0 and 0 < dp[-1] < 0.5
    img = ds.load_image(0)
    assert img.dtype == np.uint8 and img.shape == (480, 640) and img.std() > 5
    # Same seed → the same dataset.
    out2 = simulate(small(), tmp_path / "ds2", seed=1)
    assert np.array_equal(read_dataset(out2).load_image(2), ds.load_image(2))


@pytest.mark.parametrize("kind", ["hover", "descent"])
def test_simulate_stereo(tmp_path, kind):
    extra = {"end_altitude_m": 6.0} if kind == "descent" else {"hover_jitter_m": 0.02}
    ds = read_dataset(simulate(small(kind, stereo=True, **extra), tmp_path / kind, seed=2))
    assert ds.is_stereo and ds.camera.stereo.baseline_m == 0.10 and ds.camera.fx == 256.0
    left, right = ds.load_image(0), ds.load_image(0, right=True)
    assert left.shape == right.shape and not np.array_equal(left, right)
    z = [f.wTc[2, 3] for f in ds.true_frames]
    if kind == "descent":
        assert z[0] > z[-1]
    # The right camera sits 0.10 m along the left x axis: the right image is the left one
    # shifted left by the disparity f·b/z (≈ 2 px here), not by 0.
    zc = float(np.median(ds.load_depth(0, true=True)))
    disp = round(256.0 * 0.10 / zc)
    assert disp >= 2
    a, b = left[:, 40:-40].astype(float), right.astype(float)

    def diff(s: int) -> float:
        return float(np.mean(np.abs(a - b[:, 40 - s:b.shape[1] - 40 - s])))

    assert diff(disp) < diff(0) and diff(disp) < diff(-disp)


def test_cli_simulate(tmp_path, capsys):
    scn = tmp_path / "tiny.yaml"
    scn.write_text("description: tiny\nterrain: {size_m: 30.0, resolution_m: 0.1}\n"
                   "trajectory: {kind: cruise, n_frames: 2, altitude_m: 10.0}\n")
    assert main(["simulate", "--scenario", str(scn), "--out", str(tmp_path / "o"),
                 "--seed", "5", "--frames", "3", "--altitude", "9.0"]) == 0
    ds = read_dataset(tmp_path / "o")
    assert len(ds.frames) == 3
    assert ds.true_frames[0].wTc[2, 3] == pytest.approx(9.0, abs=0.05)
    assert (tmp_path / "o" / "config.yaml").is_file() and (tmp_path / "o" / "scenario.json").is_file()
    assert "tiny" in capsys.readouterr().out
    assert ds.ranges == {}
    assert main(["simulate", "--scenario", str(scn), "--out", str(tmp_path / "r"), "--seed", "5",
                 "--frames", "3", "--rangefinder"]) == 0
    assert len(read_dataset(tmp_path / "r").ranges) == 3
    assert "with range finder" in capsys.readouterr().out


@pytest.mark.realdata
def test_jpl_challenge_scenario_renders(tmp_path):
    shared_data("jpl_hazard_2015")
    scn = load_scenario("jpl_challenge")
    scn = dataclasses.replace(scn, trajectory=dataclasses.replace(scn.trajectory, n_frames=2),
                              terrain=dataclasses.replace(scn.terrain, resolution_m=0.2))
    ds = read_dataset(simulate(scn, tmp_path / "jpl", seed=0))
    dem = ds.true_dem()
    assert dem.shape == (500, 500) and dem.resolution == pytest.approx(0.2)
    assert 0.3 < dem.safe.mean() < 1.0
    assert ds.load_image(0).std() > 10


def test_simulate_writes_hazards_and_rocks(tmp_path):
    out = simulate(small(), tmp_path / "h", seed=4)
    z = np.load(out / "ground_truth" / "hazards.npz")
    dem = read_dataset(out).true_dem()
    assert np.array_equal(z["safe"], dem.safe) and z["slope_deg"].shape == dem.shape
    assert float(z["footprint_radius_m"]) == 1.0
    rocks = np.loadtxt(out / "ground_truth" / "rocks.csv", delimiter=",", skiprows=1, ndmin=2)
    assert rocks.shape[1] == 4 and len(rocks) > 100


def test_cli_simulate_list_and_missing_out(capsys):
    assert main(["simulate", "--list"]) == 0
    out = capsys.readouterr().out
    assert all(n in out for n in REQUIRED)
    assert main(["simulate", "--scenario", "flat"]) == 2
    assert main(["simulate", "--scenario", "nowhere", "--out", "/tmp/x_never"]) == 2


def test_rangefinder_returns_are_the_boresight_depth_with_noise(tmp_path):
    """The range finder reads the true depth at the principal point within its σ; its
    noise has its own random stream, so the images and priors do not change with it."""
    rf = RangefinderConfig(enabled=True, sigma_m=0.03, sigma_rel=0.001)
    scn = dataclasses.replace(small(), rangefinder=rf,
                              trajectory=dataclasses.replace(small().trajectory, n_frames=6))
    ds = read_dataset(simulate(scn, tmp_path / "rf", seed=5))
    plain = read_dataset(simulate(dataclasses.replace(scn, rangefinder=RangefinderConfig()),
                                  tmp_path / "plain", seed=5))
    assert plain.ranges == {} and len(ds.ranges) == 6
    z = []
    for k in range(6):
        d = ds.load_depth(k, true=True)
        cx, cy = ds.camera.cx, ds.camera.cy
        true = float(d[int(round(cy)), int(round(cx))])
        r, sg = ds.range_of(k)
        assert sg == pytest.approx(0.03 + 0.001 * r, rel=1e-3)
        # within 4σ plus the step to the nearest pixel centre on this relief
        assert abs(r - true) < 4 * sg + 0.02
        z.append((r - true) / sg)
        assert np.array_equal(ds.load_image(k), plain.load_image(k))
        np.testing.assert_array_equal(ds.frames[k].wTc, plain.frames[k].wTc)
    assert np.std(z) > 0.1  # noisy, not the truth
    # out of range: no return
    far = dataclasses.replace(scn, rangefinder=dataclasses.replace(rf, max_range_m=5.0))
    assert read_dataset(simulate(far, tmp_path / "far", seed=5)).ranges == {}
    with pytest.raises(ConfigError, match="rangefinder"):
        load_scenario("jezero", {"rangefinder": {"sigma_m": -1.0}})


def test_challenge_surface_texture_changes_the_albedo_only():
    shared_data("jpl_hazard_2015")
    plain = load_scenario("jpl_challenge", {"surface_texture": 0.0, "terrain": {"resolution_m": 0.2}})
    tex = dataclasses.replace(plain, surface_texture=0.24)
    a, b = build_terrain(plain, 1), build_terrain(tex, 1)
    # the heights, and so the ground truth, are the challenge's; the albedo gains texture
    assert np.array_equal(np.asarray(a.dem.height), np.asarray(b.dem.height))
    hp = np.abs(np.diff(b.albedo, axis=1))
    flat = np.abs(np.diff(a.albedo, axis=1)) < 1e-6  # the descent image's textureless ground
    assert flat.mean() > 0.2 and np.median(hp[flat]) > 0.01
    assert np.median(b.albedo / np.maximum(a.albedo, 1e-6)) == pytest.approx(1.0, abs=0.05)
    assert build_terrain(tex, 2).albedo.tobytes() != b.albedo.tobytes()  # seeded by the terrain seed
    assert load_scenario("jpl_challenge").surface_texture > 0
    with pytest.raises(ConfigError, match="surface_texture"):
        build_terrain(dataclasses.replace(plain, surface_texture=-0.1), 1)


def test_cli_simulate_with_another_camera(tmp_path):
    """--focal-px and --image-size: camera.yaml, the images and the true depth follow; the
    ground under the image centre is the altitude away, its footprint altitude · W / f."""
    scn = tmp_path / "tiny.yaml"
    scn.write_text("description: tiny\nterrain: {size_m: 40.0, resolution_m: 0.1}\n"
                   "trajectory: {kind: cruise, n_frames: 2, altitude_m: 10.0}\n")
    assert main(["simulate", "--scenario", str(scn), "--out", str(tmp_path / "o"), "--seed", "2",
                 "--focal-px", "400", "--image-size", "320x240"]) == 0
    ds = read_dataset(tmp_path / "o")
    cam = ds.camera
    assert (cam.width, cam.height, cam.fx, cam.fy) == (320, 240, 400.0, 400.0)
    assert (cam.cx, cam.cy) == (159.5, 119.5)
    img = ds.load_image(0, grayscale=True)
    assert img.shape == (240, 320)
    depth = np.load(tmp_path / "o" / "ground_truth" / "depth" / f"{ds.frames[0].image.rsplit('.', 1)[0]}.npy")
    assert depth.shape == (240, 320)
    assert np.nanmedian(depth) == pytest.approx(10.0, rel=0.1)
    # the focal length alone: the default image size keeps
    assert main(["simulate", "--scenario", str(scn), "--out", str(tmp_path / "f"), "--frames", "1",
                 "--focal-px", "250"]) == 0
    c2 = read_dataset(tmp_path / "f").camera
    assert (c2.width, c2.height, c2.fx) == (640, 480, 250.0)


def test_cli_simulate_refuses_a_bad_camera(tmp_path, capsys):
    scn = tmp_path / "tiny.yaml"
    scn.write_text("terrain: {size_m: 30.0, resolution_m: 0.1}\ntrajectory: {n_frames: 1}\n")
    assert main(["simulate", "--scenario", str(scn), "--out", str(tmp_path / "a"),
                 "--image-size", "640"]) == 2
    assert "--image-size '640'" in capsys.readouterr().err
    assert main(["simulate", "--scenario", str(scn), "--out", str(tmp_path / "b"),
                 "--focal-px", "-5"]) == 2
    assert "focal_px" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="image_width"):
        ScenarioConfig(image_width=8)


def test_cli_simulate_with_a_distorted_lens(tmp_path, capsys):
    """--distortion: camera.yaml carries the lens, and the true depth is the lens's: a
    pixel's depth, back-projected through the lens from the true pose, lands on the terrain."""
    scn = tmp_path / "tiny.yaml"
    scn.write_text("description: tiny\nterrain: {size_m: 40.0, resolution_m: 0.1}\n"
                   "trajectory: {kind: cruise, n_frames: 1, altitude_m: 10.0}\n")
    k = (-0.25, 0.08, 0.001, -0.0005)
    assert main(["simulate", "--scenario", str(scn), "--out", str(tmp_path / "o"), "--seed", "2",
                 "--distortion=" + ",".join(str(v) for v in k)]) == 0
    ds = read_dataset(tmp_path / "o")
    assert ds.camera.dist == k and (ds.camera.width, ds.camera.fx) == (640, 500.0)
    depth = np.load(tmp_path / "o" / "ground_truth" / "depth" / f"{ds.frames[0].image.rsplit('.', 1)[0]}.npy")
    tdem = ds.true_dem()
    T = ds.true_frames[0].wTc
    uv = np.array([[5.0, 5.0], [634.0, 474.0], [320.0, 240.0], [600.0, 30.0]])  # corners too
    z = depth[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    p = ds.camera.backproject(uv, z) @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(p[:, 2], tdem.sample(p[:, 0], p[:, 1]), atol=0.02)
    # the ideal pinhole would put the corner pixels' ground a metre off (10 m up)
    xy = (uv - [ds.camera.cx, ds.camera.cy]) / ds.camera.fx
    q = np.column_stack([xy * z[:, None], z]) @ T[:3, :3].T + T[:3, 3]
    assert np.linalg.norm(q[:2, :2] - p[:2, :2], axis=1).min() > 0.5
    assert main(["simulate", "--scenario", str(scn), "--out", str(tmp_path / "b"),
                 "--distortion=0.1,0.2"]) == 2
    assert "four numbers" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="distortion"):
        ScenarioConfig(distortion=(0.1, float("nan"), 0.0, 0.0))
