"""Georeferenced outputs (DESIGN §4): dem.tif (GeoTIFF, UTM), sites.geojson (WGS84) and
the cloud as LAS/LAZ, checked against the ENU truth they were made from, read back with
rasterio / laspy and, where installed, GDAL's own tools."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from lorna_geo.core.dem import Dem
from lorna_geo.core.landing_site import LandingSite
from lorna_geo.dataset.contract import GeodeticOrigin
from lorna_geo.dataset.geo import LocalEnu

rasterio = pytest.importorskip("rasterio", reason="the 'geo' extra (rasterio) is not installed")
laspy = pytest.importorskip("laspy", reason="the 'geo' extra (laspy) is not installed")
pytest.importorskip("pyproj", reason="the 'geo' extra (pyproj) is not installed")

from lorna_geo.pipeline import georef  # noqa: E402 - after the extras' skips

ORIGIN = GeodeticOrigin(46.8426, -91.9945, 158.5)  # brighton_beach, UTM 15N
ENU = LocalEnu.of(ORIGIN)


def _plane_dem(res: float = 0.5) -> Dem:
    """z = 0.1 x − 0.05 y + 2 over [−40, 40] × [−30, 30] m; σ = 0.01·(x + 50); a hole."""
    H, W = int(60 / res), int(80 / res)
    x0, y0 = -40.0, -30.0
    xs = x0 + (np.arange(W) + 0.5) * res
    ys = y0 + (np.arange(H) + 0.5) * res
    X, Y = np.meshgrid(xs, ys)
    h = (0.1 * X - 0.05 * Y + 2.0).astype(np.float32)
    obs = np.ones((H, W), bool)
    obs[(np.abs(X - 10) < 5) & (np.abs(Y) < 5)] = False
    return Dem(np.where(obs, h, np.nan).astype(np.float32), x0, y0, res,
               sigma=(0.01 * (X + 50)).astype(np.float32), observed=obs)


def _site(x: float, y: float, z: float, p: float = 0.95) -> LandingSite:
    return LandingSite((x, y, z), 3.0, 0.02, 4.0, 0.05, 0.5, p, 2, 40.0, 12.0)


def test_dem_geotiff_heights_sigma_and_crs(tmp_path: Path) -> None:
    dem = _plane_dem()
    info = georef.write_dem_geotiff(tmp_path / "dem.tif", dem, ENU, layer=3)
    assert info["crs"] == "EPSG:32615"
    with rasterio.open(tmp_path / "dem.tif") as src:
        assert src.crs.to_epsg() == 32615 and src.count == 2
        assert src.descriptions == ("height", "sigma")
        assert src.transform.b == 0 and src.transform.d == 0  # north-up
        assert src.res == (0.5, 0.5)
        h, s = src.read(1), src.read(2)
        # sample ENU points away from the hole and the edges through their UTM position
        rng = np.random.default_rng(1)
        p = np.column_stack([rng.uniform(-35, 35, 300), rng.uniform(-25, 25, 300)])
        p = p[np.hypot(p[:, 0] - 10, p[:, 1]) > 9]
        z = 0.1 * p[:, 0] - 0.05 * p[:, 1] + 2.0
        u = ENU.enu_to_utm(np.column_stack([p, z]))
        rows, cols = rasterio.transform.rowcol(src.transform, u[:, 0], u[:, 1])
        got_h, got_s = h[rows, cols], s[rows, cols]
    true_h = ENU.to_geodetic(np.column_stack([p, z]))[2]
    # nearest-cell resampling: within one cell's slope change (0.5 m · ~0.11 · √2) of truth
    assert np.all(np.abs(got_h - true_h) < 0.09)
    assert np.median(np.abs(got_h - true_h)) < 0.04
    assert np.all(np.abs(got_s - 0.01 * (p[:, 0] + 50)) < 0.011)
    # the unobserved hole is nodata (NaN) in both bands
    u = ENU.enu_to_utm([[10.0, 0.0, 2.0]])
    with rasterio.open(tmp_path / "dem.tif") as src:
        r, c = rasterio.transform.rowcol(src.transform, u[:, 0], u[:, 1])
        assert np.isnan(src.read(1)[r, c]).all() and np.isnan(src.read(2)[r, c]).all()
        assert np.isnan(src.nodata)


def test_dem_geotiff_carries_the_absolute_sigma_as_a_third_band(tmp_path: Path) -> None:
    import dataclasses

    dem = _plane_dem()
    dem = dataclasses.replace(dem, sigma_abs=np.hypot(dem.sigma, 0.3).astype(np.float32))
    georef.write_dem_geotiff(tmp_path / "dem.tif", dem, ENU, layer=3)
    with rasterio.open(tmp_path / "dem.tif") as src:
        assert src.count == 3 and src.descriptions == ("height", "sigma", "sigma_abs")
        s, sa = src.read(2), src.read(3)
    ok = np.isfinite(s)
    assert ok.sum() > 1000 and np.array_equal(ok, np.isfinite(sa))
    assert np.allclose(sa[ok], np.hypot(s[ok], 0.3), atol=1e-6)
    # and it reads back as a DEM (``lorna-geo detect run/dem.tif``): UTM as stored, the
    # three bands by name, rows flipped to the DEM convention
    from lorna_geo.dataset.geotiff import read_geotiff_dem

    g = read_geotiff_dem(tmp_path / "dem.tif")
    assert g.epsg == 32615 and g.reprojected is None and g.dem.resolution == 0.5
    np.testing.assert_array_equal(g.dem.height, src_h := _read_band(tmp_path / "dem.tif", 1))
    assert np.allclose(g.dem.sigma_abs[g.dem.observed], np.hypot(g.dem.sigma, 0.3)[g.dem.observed],
                       atol=1e-6)
    assert g.dem.observed.sum() == np.isfinite(src_h).sum()


def _read_band(path: Path, k: int) -> np.ndarray:
    """Band k of a GeoTIFF, rows flipped to run north."""
    with rasterio.open(path) as src:
        return src.read(k)[::-1]


def test_sites_geojson_positions_and_properties(tmp_path: Path) -> None:
    sites = [_site(12.0, -7.0, 3.1), _site(-20.0, 15.5, 0.2, p=0.91)]
    georef.write_sites_geojson(tmp_path / "sites.geojson", sites, ENU)
    fc = json.loads((tmp_path / "sites.geojson").read_text())
    assert fc["type"] == "FeatureCollection" and len(fc["features"]) == 2
    for k, (f, s) in enumerate(zip(fc["features"], sites, strict=True)):
        lon, lat, h = f["geometry"]["coordinates"]
        assert -180 <= lon <= 180 and -90 <= lat <= 90  # RFC 7946: lon first
        np.testing.assert_allclose(ENU.to_enu(lat, lon, h)[0], s.position, atol=1e-6)
        props = f["properties"]
        for key, v in s.to_dict().items():
            if key != "position":
                assert props[key] == pytest.approx(v), key
        assert props["position_enu"] == pytest.approx(list(s.position))
        assert props["rank"] == k + 1


def test_cloud_las_round_trip(tmp_path: Path) -> None:
    dem = _plane_dem(1.0)
    xyz, sig = georef.dem_cells(dem)
    rgb = np.tile(np.array([[10, 20, 30]], np.uint8), (len(xyz), 1))
    georef.write_cloud_las(tmp_path / "cloud.laz", xyz, ENU, sig, rgb)
    las = laspy.read(tmp_path / "cloud.laz")
    assert las.header.parse_crs().to_epsg() == 32615
    assert len(las.points) == len(xyz) == int(dem.observed.sum())
    back = ENU.utm_to_enu(np.column_stack([las.x, las.y, las.z]))
    np.testing.assert_allclose(back, xyz, atol=2e-3)  # 1 mm LAS scale
    np.testing.assert_allclose(np.asarray(las.sigma), sig, rtol=1e-6)
    assert int(las.red[0]) == 10 * 257


def test_write_georeferenced_and_gdal_opens_it(tmp_path: Path) -> None:
    layers = [_plane_dem(2.0), _plane_dem(1.0), _plane_dem(0.5)]
    rep = georef.write_georeferenced(tmp_path, ORIGIN, layers, [_site(0, 0, 2.0)], cloud_layer=1)
    assert rep["dem_tif"]["layer"] == 2 and rep["dem_tif"]["resolution_m"] == 0.5  # finest
    # a finest layer with a few cells only (points too coarse for it) is not "the DEM"
    sparse = Dem(np.full((240, 320), np.nan, np.float32), -40.0, -30.0, 0.25,
                 observed=np.zeros((240, 320), bool))
    sparse.height[100:110, 100:110] = 1.0
    sparse.observed[100:110, 100:110] = True
    assert georef.finest_layer([*layers, sparse]) == 2
    assert georef.finest_layer([sparse]) == 0
    assert rep["cloud_las"]["points"] == int(layers[1].observed.sum())
    assert not rep["skipped"]
    for f in ("dem.tif", "sites.geojson", rep["cloud_las"]["file"]):
        assert (tmp_path / f).is_file()
    if shutil.which("gdalinfo"):
        out = subprocess.run(["gdalinfo", str(tmp_path / "dem.tif")], capture_output=True,
                             text=True, check=True).stdout
        assert "UTM zone 15N" in out and "Description = height" in out
        assert "Description = sigma" in out
    if shutil.which("ogrinfo"):
        out = subprocess.run(["ogrinfo", "-al", "-so", str(tmp_path / "sites.geojson")],
                             capture_output=True, text=True, check=True).stdout
        assert "Feature Count: 1" in out and "p_safe" in out and "WGS 84" in out


def test_missing_extra_is_a_logged_skip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(georef, "optional", lambda mod, what, extra=None: None
                        if mod == "rasterio" else __import__(mod))
    rep = georef.write_georeferenced(tmp_path, ORIGIN, [_plane_dem(1.0)], [], cloud_layer=0)
    assert "rasterio" in rep["skipped"]["dem.tif"] and not (tmp_path / "dem.tif").exists()
    assert (tmp_path / "sites.geojson").is_file() and "cloud_las" in rep
    monkeypatch.setattr(georef, "optional", lambda *a, **k: None)
    rep = georef.write_georeferenced(tmp_path / "none", ORIGIN, [_plane_dem(1.0)], [])
    assert "pyproj" in rep["skipped"]["all"]


def test_no_observed_layer(tmp_path: Path) -> None:
    empty = Dem(np.full((4, 4), np.nan, np.float32), 0.0, 0.0, 1.0,
                observed=np.zeros((4, 4), bool))
    rep = georef.write_georeferenced(tmp_path, ORIGIN, [empty], [])
    assert "no layer" in rep["skipped"]["dem.tif"]
    assert json.loads((tmp_path / "sites.geojson").read_text())["features"] == []


def test_reconstruct_writes_the_georeferenced_outputs(tmp_path: Path) -> None:
    """A small rendered stereo pair with origin.yaml: reconstruct writes dem.tif (the finest
    layer), sites.geojson (the sites of sites.json) and the cloud as LAZ; without
    origin.yaml none of them."""
    from lorna_geo.config import load_config
    from lorna_geo.core.camera import StereoRig
    from lorna_geo.core.poses import nadir_wTc
    from lorna_geo.dataset.contract import Frame, write_dataset
    from lorna_geo.pipeline.reconstruct import reconstruct
    from lorna_geo.sim.render import default_camera, right_wTc
    from lorna_geo.sim.scenarios import build_terrain, load_scenario, make_renderer

    scn = load_scenario("flat")
    ter = build_terrain(scn, seed=2, size_m=30.0)
    ren = make_renderer(scn, ter)
    c = default_camera().scaled(0.5)
    cam = type(c)(c.width, c.height, c.fx, c.fy, c.cx, c.cy, stereo=StereoRig(0.10))
    z0 = float(np.nanmedian(ter.dem.height))
    rng = np.random.default_rng(0)
    frames, left, right = [], {}, {}
    for k, x in enumerate((0.0, 1.0)):
        T = nadir_wTc([x, 0.0, z0 + 3.0])
        left[f"{k}.png"] = ren.render(cam, T, rng).image
        right[f"{k}.png"] = ren.render(cam, right_wTc(cam, T), rng).image
        frames.append(Frame(f"{k}.png", float(k), T))
    cfg = load_config(None, {"map": {"size_m": 20.0}})
    reps = {}
    for name, origin in (("geo", ORIGIN), ("local", None)):
        ds = write_dataset(tmp_path / name, cam, frames, left, images_right=right, origin=origin)
        reps[name] = reconstruct(ds, tmp_path / f"run_{name}", cfg)
    run = tmp_path / "run_geo"
    g = reps["geo"]["georef"]
    assert not g["skipped"] and g["dem_tif"]["cells_with_height"] > 1000
    with rasterio.open(run / "dem.tif") as src:
        assert src.crs.to_epsg() == 32615
        h = src.read(1)
    layers = sorted(run.glob("dem_layer*.npz"))
    fin = Dem.load_npz(layers[g["dem_tif"]["layer"]])
    # heights: the ENU map's μ + the origin height (tangent-plane drop < 1 mm over 20 m)
    assert np.nanmedian(h) == pytest.approx(np.nanmedian(fin.height) + ORIGIN.height_m, abs=0.05)
    sites = json.loads((run / "sites.json").read_text())["sites"]
    feats = json.loads((run / "sites.geojson").read_text())["features"]
    assert len(feats) == len(sites)
    for f, s in zip(feats, sites, strict=True):
        lon, lat, hh = f["geometry"]["coordinates"]
        np.testing.assert_allclose(ENU.to_enu(lat, lon, hh)[0], s["position"], atol=1e-6)
    las = laspy.read(run / g["cloud_las"]["file"])
    assert las.header.parse_crs().to_epsg() == 32615 and len(las.points) > 1000
    assert (run / "cloud.ply").is_file()
    assert "georef" not in reps["local"]
    assert not any((tmp_path / "run_local" / f).exists()
                   for f in ("dem.tif", "sites.geojson", "cloud.laz", "cloud.las"))
