"""Depth → cloud → map on rendered simulator frames; the ``fuse`` command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lorna_geo.cli.main import main
from lorna_geo.core.camera import Camera
from lorna_geo.core.dem import Dem
from lorna_geo.dataset.contract import Frame, write_dataset
from lorna_geo.map import MapConfig, MultiResMap
from lorna_geo.map.fuse import dem_error, depth_to_cloud

# A crop of the default camera (f = 500 px, 0.06 m pixels at 30 m) keeps the test fast.
CAM = Camera(240, 180, 500.0, 500.0, 119.5, 89.5)


@pytest.fixture(scope="module")
def jezero_frames() -> tuple[Dem, list[tuple[float, np.ndarray, np.ndarray]], np.ndarray]:
    """True depth of 20 rendered frames of the jezero scenario at 30 m (small terrain)."""
    from lorna_geo.sim.scenarios import build_terrain, load_scenario, make_renderer, scenario_trajectory

    scn = load_scenario("jezero")
    terrain = build_terrain(scn, seed=3, size_m=50.0, resolution_m=0.1)
    renderer = make_renderer(scn, terrain)
    traj = scenario_trajectory(scn, float(np.nanmedian(terrain.dem.height)))
    assert len(traj) == 20 and abs(traj[0][1][2, 3] - np.nanmedian(terrain.dem.height) - 30) < 1e-6
    frames = []
    for ts, T in traj:
        depth, _, _ = renderer.cast(CAM, T)
        frames.append((ts, T, depth))
    images = renderer.render(CAM, traj[0][1]).image
    return terrain.dem, frames, images


def test_true_depth_accuracy_on_jezero(jezero_frames) -> None:  # noqa: ANN001
    """Issue 4: 20 frames, 30 m, σ = 0.05 m depth noise: finest-layer RMSE ≤ 0.03 m over
    observed cells, share within 2σ in [85 %, 99.5 %]."""
    truth, frames, _ = jezero_frames
    rng = np.random.default_rng(7)
    m = MultiResMap(MapConfig())
    for ts, T, depth in frames:
        noisy = depth + rng.normal(0.0, 0.05, depth.shape)
        cloud = depth_to_cloud(CAM, noisy, T, sigma=0.05)
        m.recenter(T[:2, 3])
        st = m.fuse(cloud, timestamp=ts)
        assert st.per_layer[-1] == st.accepted  # 0.06 m pixels → the 0.1 m layer
    e = dem_error(m.layer_dem(-1), truth)
    assert e["n_cells"] > 20000
    assert e["rmse_m"] <= 0.03, e
    assert 0.85 <= e["share_within_2sigma"] <= 0.995, e
    # Coarser layers are pooled from the finest and agree with the truth too.
    e0 = dem_error(m.layer_dem(0), truth)
    assert e0["rmse_m"] <= 0.05 and e0["share_within_2sigma"] >= 0.85


def test_noise_free_true_depth_is_nearly_exact(jezero_frames) -> None:  # noqa: ANN001
    truth, frames, _ = jezero_frames
    m = MultiResMap(MapConfig())
    for ts, T, depth in frames[::4]:
        m.recenter(T[:2, 3])
        m.fuse(depth_to_cloud(CAM, depth, T, sigma=0.01), timestamp=ts)
    e = dem_error(m.layer_dem(-1), truth)
    assert e["rmse_m"] < 0.01 and abs(e["mean_m"]) < 0.003


def test_depth_to_cloud_geometry_and_sensor_sigma() -> None:
    cam = Camera(4, 3, 2.0, 2.0, 1.5, 1.0)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # nadir
    T[:3, 3] = [1.0, 2.0, 10.0]
    depth = np.full((3, 4), 10.0)
    depth[0, 0] = np.nan
    c = depth_to_cloud(cam, depth, T)
    assert len(c) == 11
    np.testing.assert_allclose(c.xyz[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(c.footprint, 5.0)
    np.testing.assert_allclose(c.sigma, 0.02 + 0.001 * 100)
    assert len(depth_to_cloud(cam, depth, T, sigma=0.1, stride=2)) == 3


def _write_small_dataset(root: Path, jezero_frames, n: int = 5, depth_folder: bool = False) -> Path:  # noqa: ANN001
    truth, frames, image = jezero_frames
    names = [f"{k:06d}.png" for k in range(n)]
    fr = [Frame(nm, ts, T) for nm, (ts, T, _) in zip(names, frames[:n], strict=True)]
    depth = {nm: d for nm, (_, _, d) in zip(names, frames[:n], strict=True)}
    return write_dataset(root, CAM, fr, {nm: image for nm in names}, true_frames=fr,
                         true_depth=depth, depth=depth if depth_folder else None, true_dem=truth)


def _small_map_config(tmp_path: Path) -> str:
    p = tmp_path / "cfg.yaml"
    p.write_text("map:\n  size_m: 30.0\n")  # a 30 m map keeps the outputs small
    return str(p)


def test_fuse_command_writes_run_outputs(tmp_path: Path, jezero_frames) -> None:  # noqa: ANN001
    ds = _write_small_dataset(tmp_path / "ds", jezero_frames)
    out = tmp_path / "run"
    assert main(["-q", "fuse", str(ds), "--out", str(out), "--true-depth",
                 "--depth-noise", "0.05", "--config", _small_map_config(tmp_path)]) == 0
    for name in ("dem_layer0.npz", "dem_layer3.npz", "cloud.ply", "mesh.ply", "debug.png",
                 "report.json", "report.md", "config.yaml", "map_state.npz"):
        assert (out / name).is_file(), name
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 5 and rep["points"]["accepted"] > 100000
    e = rep["dem_error_finest"]
    assert e["rmse_m"] < 0.03 and 0.8 < e["share_within_2sigma"] <= 1.0
    d3 = Dem.load_npz(out / "dem_layer3.npz")
    assert d3.resolution == pytest.approx(0.1) and d3.observed.any()
    cfg_text = (out / "config.yaml").read_text()
    assert "depth_noise_m: 0.05" in cfg_text and "size_m: 30.0" in cfg_text
    import open3d as o3d

    pcd = o3d.t.io.read_point_cloud(str(out / "cloud.ply"))
    assert len(pcd.point["positions"]) == int(d3.observed.sum())
    # The map state reloads to the same layers.
    m = MultiResMap.load(out / "map_state.npz")
    np.testing.assert_array_equal(m.layer_dem(3).observed, d3.observed)


def test_fuse_command_sensor_depth_and_errors(tmp_path: Path, jezero_frames,  # noqa: ANN001
                                             capsys: pytest.CaptureFixture[str]) -> None:
    ds = _write_small_dataset(tmp_path / "ds", jezero_frames, n=3, depth_folder=True)
    assert main(["-q", "fuse", str(ds), "--out", str(tmp_path / "run"),
                 "--config", _small_map_config(tmp_path)]) == 0
    rep = json.loads((tmp_path / "run" / "report.json").read_text())
    assert rep["points"]["accepted"] > 50000 and rep["dem_error_finest"]["rmse_m"] < 0.03
    no_depth = _write_small_dataset(tmp_path / "nodepth", jezero_frames, n=2)
    capsys.readouterr()
    assert main(["fuse", str(no_depth), "--out", str(tmp_path / "r2")]) == 2
    assert "no depth/ folder" in capsys.readouterr().err
    assert main(["fuse", str(ds), "--out", str(tmp_path / "r3"), "--true-depth",
                 "--depth-noise", "-1"]) == 2
    assert "depth noise" in capsys.readouterr().err
    assert main(["fuse", str(tmp_path / "missing"), "--out", str(tmp_path / "r4")]) == 2
