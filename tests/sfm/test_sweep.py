"""The multi-view plane sweep (sfm/sweep.py) against the true terrain: rendered oblique
flights that look ahead along their track, where no consecutive pair rectifies."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lorna_geo.core.camera import Camera
from lorna_geo.core.dem import Dem
from lorna_geo.dataset.contract import Frame, write_dataset
from lorna_geo.sfm.dense import DegeneratePairError, dense_pair
from lorna_geo.sfm.sweep import BaseSurface, SweepConfig, sparse_point_sigma, sweep_clouds
from lorna_geo.sim.render import Renderer
from lorna_geo.sim.terrain import TerrainConfig, generate_terrain

CAM = Camera(640, 480, 500.0, 500.0, 319.5, 239.5)
WINDOW = (-10.0, -15.0, 10.0, 20.0)


def _oblique(tilt_deg: float, y: float, ground_z: float, height: float = 20.0) -> np.ndarray:
    """A camera tilted ``tilt_deg`` from nadir towards +y (north), image x east."""
    th = np.radians(tilt_deg)
    xc = np.array([1.0, 0.0, 0.0])
    zc = np.array([0.0, np.sin(th), -np.cos(th)])
    T = np.eye(4)
    T[:3, :3] = np.column_stack([xc, np.cross(zc, xc), zc])
    T[:3, 3] = [0.0, y, ground_z + height]
    return T


@pytest.fixture(scope="module")
def world() -> tuple[Renderer, np.ndarray]:
    rng = np.random.default_rng(3)
    ter = generate_terrain(TerrainConfig(size_m=80, resolution_m=0.1, rms_slope_deg=6,
                                         rock_abundance_k=0.05), rng)
    r = Renderer(ter)
    # sparse points as an SfM would give them: on the surface, 3 cm of noise
    xs, ys = rng.uniform(-12, 12, 2000), rng.uniform(-20, 25, 2000)
    zs = np.array([r.height_at(a, b) for a, b in zip(xs, ys, strict=True)])
    return r, np.column_stack([xs, ys, zs + rng.normal(0.0, 0.03, len(xs))])


def _flight(r: Renderer, tilt_deg: float, n: int = 10) -> tuple[list[np.ndarray], list[np.ndarray]]:
    poses = [_oblique(tilt_deg, -30.0 + 2.5 * k, r.height_at(0.0, -30.0 + 2.5 * k)) for k in range(n)]
    imgs = [r.render(CAM, T, np.random.default_rng(k)).image for k, T in enumerate(poses)]
    return [i if i.ndim == 2 else i[..., 0] for i in imgs], poses


def _errors(r: Renderer, clouds: list) -> tuple[np.ndarray, np.ndarray]:
    xyz = np.vstack([c.xyz for c in clouds])
    sig = np.concatenate([c.sigma for c in clouds])
    truth = np.array([r.height_at(a, b) for a, b in xyz[:, :2]])
    return xyz[:, 2] - truth, sig


@pytest.mark.parametrize(("tilt", "mad_max", "cover_min"), [(45.0, 0.06, 0.6), (75.0, 0.10, 0.4)])
def test_oblique_flight_heights_against_truth(world: tuple[Renderer, np.ndarray], tilt: float,
                                              mad_max: float, cover_min: float) -> None:
    r, sparse = world
    imgs, poses = _flight(r, tilt)
    if tilt >= 70.0:  # looking 15° off the track: the epipole lies inside the image
        with pytest.raises(DegeneratePairError):
            dense_pair(imgs[0], imgs[1], CAM, CAM, poses[0], poses[1])
    clouds, summary = sweep_clouds(imgs, poses, CAM, sparse, 0.1, bounds=WINDOW)
    e, sig = _errors(r, clouds)
    n_cells = (WINDOW[2] - WINDOW[0]) * (WINDOW[3] - WINDOW[1]) / 0.01
    assert len(e) >= cover_min * n_cells, summary
    assert abs(np.median(e)) < 0.015
    mad = 1.4826 * np.median(np.abs(e - np.median(e)))
    assert mad < mad_max
    # σ_z is a claim: measured 0.75-0.77 of the cells within 1 σ at both tilts
    assert 0.55 <= float(np.mean(np.abs(e) <= sig)) <= 0.92
    assert summary["check_m"]["median"] < 2 * float(np.median(sig))
    assert all(c.footprint[0] == pytest.approx(0.1) for c in clouds)


def test_tiles_the_held_out_points_contradict_are_refused(world: tuple[Renderer, np.ndarray]
                                                        ) -> None:
    """Images that are not the poses' (the flight reversed) agree with nothing: tiles whose
    held-out sparse points disagree with the swept heights are left out, not mapped."""
    r, sparse = world
    imgs, poses = _flight(r, 45.0)
    good, s_good = sweep_clouds(imgs, poses, CAM, sparse, 0.1, bounds=WINDOW)
    bad, s_bad = sweep_clouds(imgs[::-1], poses, CAM, sparse, 0.1, bounds=WINDOW)
    n_good = sum(len(c) for c in good)
    n_bad = sum(len(c) for c in bad)
    assert n_bad < 0.2 * n_good
    assert s_bad["skipped"].get("disagrees_with_sparse", 0) > s_good["skipped"].get(
        "disagrees_with_sparse", 0)
    if bad:
        e, _ = _errors(r, bad)
        assert np.median(np.abs(e)) < 0.5  # what survives is near the surface


def test_base_surface_is_the_median_per_cell_filled_from_the_nearest() -> None:
    P = np.array([[0.5, 0.5, 1.0], [0.6, 0.4, 3.0], [0.7, 0.2, 2.0],  # cell (0, 0): median 2
                  [3.5, 0.5, 10.0]])  # cell (0, 3); cells (0, 1) and (0, 2) empty
    s = BaseSurface.from_points(P, 1.0)
    assert s.grid.shape == (1, 4)
    np.testing.assert_allclose(s.at(np.array([0.55, 3.6]), np.array([0.3, 0.3])), [2.0, 10.0])
    # an empty cell takes its nearest filled cell's value
    assert s.at(np.array([1.2]), np.array([0.5]))[0] == 2.0
    assert s.at(np.array([2.9]), np.array([0.5]))[0] == 10.0
    assert s.on_grid(np.array([0.5, 3.5]), np.array([0.5])).shape == (1, 2)


def test_bad_input() -> None:
    img = np.zeros((480, 640), np.uint8)
    T = _oblique(45.0, 0.0, 0.0)
    pts = np.zeros((30, 3))
    with pytest.raises(ValueError, match="cell_m"):
        sweep_clouds([img] * 3, [T] * 3, CAM, pts, 0.0)
    with pytest.raises(ValueError, match="3 images but 2 poses"):
        sweep_clouds([img] * 3, [T] * 2, CAM, pts, 0.1)
    with pytest.raises(ValueError, match="min_views"):
        SweepConfig(min_views=1)
    with pytest.raises(ValueError, match="window_cells"):
        SweepConfig(window_cells=4)
    clouds, summary = sweep_clouds([img] * 3, [T] * 3, CAM, pts[:2], 0.1)
    assert clouds == [] and summary["skipped"] == {"too_few_inputs": 1}


def test_reconstruct_maps_an_oblique_photo_set_with_the_sweep(world: tuple[Renderer, np.ndarray],
                                                             tmp_path: Path) -> None:
    """The photo path: SIFT + BA on the rendered photos, no pair rectifies, so the map comes
    from the sweep, centred on the ground ahead of the cameras; its heights match the truth."""
    from lorna_geo.pipeline.reconstruct import reconstruct

    r, _ = world
    imgs, poses = _flight(r, 75.0, n=8)
    frames = [Frame(f"{k:03d}.png", float(k), T) for k, T in enumerate(poses)]
    root = write_dataset(tmp_path / "ds", CAM, frames, {f.image: im for f, im in
                                                         zip(frames, imgs, strict=True)})
    (root / "import_report.json").write_text(json.dumps({"origin": {}}))  # the photo marker
    rep = reconstruct(root, tmp_path / "run")
    ph = rep["photos"]
    assert rep["mode"] == "photos" and ph["registered"] == len(frames)
    assert ph["sweep"]["swept"] > 0, ph.get("sweep")
    assert "no_cloud_reason" not in ph
    # 75° off nadir from 20 m: at the image centres a pixel covers ~15 cm across and ~57 cm
    # along the line of sight (lorna_geo.sfm.oblique), the area of a 30 cm square, so the
    # map's finest layer is 0.4 m (0.1 m from the nadir formula's 4 cm "ground pixel")
    res = rep["resolution"]
    assert res["altitude_source"].startswith("nadir equivalent")
    assert 0.25 < res["ground_pixel_m"] < 0.5 and res["map_finest_m"] == pytest.approx(0.4)
    d = Dem.load_npz(sorted((tmp_path / "run").glob("dem_layer*.npz"))[-1])
    assert d.resolution == pytest.approx(0.4)
    h = np.asarray(d.height, np.float64)
    ok = np.isfinite(h) & np.asarray(d.observed, bool)
    ii, jj = np.nonzero(ok)
    x, y = d.x0 + (jj + 0.5) * d.resolution, d.y0 + (ii + 0.5) * d.resolution
    e = h[ok] - np.array([r.height_at(a, b) for a, b in zip(x, y, strict=True)])
    e = e[np.isfinite(e)]  # (cells past the rendered terrain's edge have no truth)
    assert len(e) > 3000  # ~500 m² at 0.4 m
    # (the photo path's BA frame is the priors', here the true poses: no datum shift);
    # measured: bias 0.058 m, p90 0.56 m against the 0.4 m cells' centres
    assert abs(np.median(e)) < 0.1 and np.percentile(np.abs(e), 90) < 0.75
    assert "multi-view plane sweep" in (tmp_path / "run" / "report.md").read_text()
    # the run folder's config is the one the map had (rerunnable as it stands)
    from lorna_geo.config import load_config

    assert load_config(tmp_path / "run" / "config.yaml").map.size_m == pytest.approx(
        rep["map"]["extent_m"], abs=2 * d.resolution * 8)


def _thin(sparse: np.ndarray, n: int, noise_m: float, seed: int) -> np.ndarray:
    """A survey's thin sparse cloud: n of the points, with noise_m of height noise."""
    rng = np.random.default_rng(seed)
    P = sparse[rng.choice(len(sparse), n, replace=False)].copy()
    P[:, 2] += rng.normal(0.0, noise_m, n)
    return P


def test_thin_noisy_sparse_cloud_with_its_sigma_maps_the_ground(
        world: tuple[Renderer, np.ndarray]) -> None:
    """A survey's sparse cloud (odm_data_lewis: ~0.03 points per m², σ ~0.9 m at 1000 px):
    tiles grow until points lie on them, and the check weighs each point by its own σ.
    The heights are the images', not the sparse points': against the truth they are far
    better than the points' 0.3 m, in every band of distance from the flight."""
    r, sparse = world
    imgs, poses = _flight(r, 45.0)
    thin = _thin(sparse, 120, 0.3, 5)
    clouds, summary = sweep_clouds(imgs, poses, CAM, thin, 0.1, bounds=WINDOW,
                                   point_sigma=np.full(len(thin), 0.3))
    assert summary["tile_cells"] > SweepConfig().tile_cells
    e, sig = _errors(r, clouds)
    xyz = np.vstack([c.xyz for c in clouds])
    n_cells = (WINDOW[2] - WINDOW[0]) * (WINDOW[3] - WINDOW[1]) / 0.01
    assert len(e) >= 0.5 * n_cells, summary
    # bands of distance ahead of the first camera (y = -30): 15-30, 30-40, 40-50 m
    for lo, hi, mad_max in ((15.0, 30.0, 0.06), (30.0, 40.0, 0.08), (40.0, 50.0, 0.12)):
        band = (xyz[:, 1] + 30.0 >= lo) & (xyz[:, 1] + 30.0 < hi)
        assert band.sum() > 0.1 * len(e), (lo, hi)
        eb = e[band]
        assert abs(np.median(eb)) < 0.03, (lo, hi)
        assert 1.4826 * np.median(np.abs(eb - np.median(eb))) < mad_max, (lo, hi)
        assert np.percentile(np.abs(eb), 95) < 4 * mad_max, (lo, hi)


def test_thin_cloud_refuses_wrong_images_and_overclaimed_points(
        world: tuple[Renderer, np.ndarray]) -> None:
    """Bad input the check must catch: the images of another place (the flight reversed)
    and sparse points that claim σ 0 with 0.3 m of noise both leave (nearly) nothing."""
    r, sparse = world
    imgs, poses = _flight(r, 45.0)
    thin = _thin(sparse, 120, 0.3, 5)
    sig = np.full(len(thin), 0.3)
    good, _ = sweep_clouds(imgs, poses, CAM, thin, 0.1, bounds=WINDOW, point_sigma=sig)
    bad, s_bad = sweep_clouds(imgs[::-1], poses, CAM, thin, 0.1, bounds=WINDOW, point_sigma=sig)
    n_good = sum(len(c) for c in good)
    assert sum(len(c) for c in bad) < 0.2 * n_good, s_bad
    assert s_bad["skipped"].get("disagrees_with_sparse", 0) > 0
    over, s_over = sweep_clouds(imgs, poses, CAM, thin, 0.1, bounds=WINDOW)
    assert sum(len(c) for c in over) < 0.2 * n_good, s_over
    with pytest.raises(ValueError, match="point sigmas"):
        sweep_clouds(imgs, poses, CAM, thin, 0.1, point_sigma=sig[:-1])
    with pytest.raises(ValueError, match="point sigmas"):
        sweep_clouds(imgs, poses, CAM, thin, 0.1, point_sigma=-sig)
    with pytest.raises(ValueError, match="check_points_per_tile"):
        SweepConfig(check_points_per_tile=0.0)
    with pytest.raises(ValueError, match="max_tile_cells"):
        SweepConfig(tile_cells=64, max_tile_cells=32)


def test_sparse_point_sigma_is_eq_5_3_over_each_track() -> None:
    P = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 9.0, 0.0]])
    cams = np.array([[-10.0, 0.0, 100.0], [10.0, 0.0, 100.0], [0.0, 0.0, 100.0]])
    # point 0: three views, widest pair 20 m apart; point 1: one view; point 2: none
    obs_point = np.array([0, 0, 0, 1])
    obs_centre = cams[[0, 1, 2, 0]]
    s = sparse_point_sigma(P, obs_point, obs_centre, focal_px=1000.0, sigma_px=2.0)
    R = np.mean(np.linalg.norm(cams - P[0], axis=1))
    assert s[0] == pytest.approx(R * R / (1000.0 * 20.0) * 2.0)
    assert np.isinf(s[1]) and np.isinf(s[2])
    # observations of unknown cameras (nan centres) or out-of-range points are left out
    bad = sparse_point_sigma(P, np.array([0, 0, 7]), np.array([cams[0], [np.nan] * 3, cams[1]]),
                             1000.0, 2.0)
    assert np.isinf(bad).all()
