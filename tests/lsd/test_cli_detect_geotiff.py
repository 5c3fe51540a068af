"""``lorna-geo detect`` on a GeoTIFF DEM: read as stored in a metric CRS, reprojected by
rasterio from anything else, the same sites as the same grid given as .npz, and the sites
in WGS84 GeoJSON where pyproj puts them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lorna_geo.cli.main import main
from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import DatasetError
from lorna_geo.dataset.geotiff import read_geotiff_dem
from lorna_geo.sim.scenarios import build_terrain, load_scenario

rasterio = pytest.importorskip("rasterio")
pyproj = pytest.importorskip("pyproj")
from affine import Affine  # noqa: E402  (rasterio's own dependency)

# a point in UTM 33N (EPSG:32633): east 500 km, north 4.65 Mm (~42° N, 15° E)
E0, N0 = 500_000.0, 4_650_000.0


@pytest.fixture(scope="module")
def terrain() -> Dem:
    return build_terrain(load_scenario("jezero"), seed=5, size_m=20.0).dem


def _write(path: Path, bands: list[tuple[str, np.ndarray]], crs: str, transform: Affine,
           nodata: float | None = None) -> Path:
    h, w = bands[0][1].shape
    with rasterio.open(path, "w", driver="GTiff", width=w, height=h, count=len(bands),
                       dtype="float32", crs=crs, transform=transform, nodata=nodata) as dst:
        for k, (name, a) in enumerate(bands, start=1):
            dst.write(a.astype(np.float32), k)
            dst.set_band_description(k, name)
    return path


def _as_utm_tif(dem: Dem, path: Path, sigma: np.ndarray | None = None) -> Path:
    """The DEM (rows north) as a north-up GeoTIFF (rows south) whose SW corner is (E0, N0)."""
    r = dem.resolution
    H = dem.shape[0]
    tr = Affine.translation(E0, N0 + H * r) @ Affine.scale(r, -r)
    bands = [("height", np.asarray(dem.height)[::-1])]
    if sigma is not None:
        bands.append(("sigma", sigma[::-1]))
    return _write(path, bands, "EPSG:32633", tr)


def test_read_as_stored_rows_flipped_nodata_and_sigma(tmp_path: Path) -> None:
    h = np.arange(12, dtype=np.float32).reshape(3, 4)  # raster row 0 = the north edge
    h[0, 0] = -9999.0
    sig = np.full((3, 4), 0.05, np.float32)
    tr = Affine.translation(E0, N0 + 3 * 0.5) @ Affine.scale(0.5, -0.5)
    p = _write(tmp_path / "d.tif", [("height", h), ("sigma", sig)], "EPSG:32633", tr, nodata=-9999.0)
    g = read_geotiff_dem(p)
    d = g.dem
    assert g.epsg == 32633 and g.reprojected is None
    assert (d.x0, d.y0, d.resolution) == (E0, N0, 0.5)
    # DEM row 0 is the south edge: the raster's last row
    np.testing.assert_array_equal(d.height[0], h[2])
    assert np.isnan(d.height[2, 0]) and not d.observed[2, 0] and d.observed.sum() == 11
    np.testing.assert_allclose(d.sigma, 0.05)
    # the cell of a point: row from the south
    i, j = d.world_to_cell(E0 + 0.75, N0 + 1.25)
    assert (int(i), int(j)) == (2, 1) and d.height[2, 1] == h[0, 1]


def test_detect_on_a_geotiff_matches_the_npz_and_maps_the_sites(tmp_path: Path, terrain: Dem
                                                              ) -> None:
    sig = np.full(terrain.shape, 0.02, np.float32)
    tif = _as_utm_tif(terrain, tmp_path / "dem.tif", sig)
    npz = tmp_path / "dem.npz"
    Dem(terrain.height, E0, N0, terrain.resolution, sigma=sig,
        observed=np.ones(terrain.shape, bool)).save_npz(npz)
    assert main(["detect", str(tif), "--out", str(tmp_path / "t")]) == 0
    assert main(["detect", str(npz), "--out", str(tmp_path / "n")]) == 0
    st = json.loads((tmp_path / "t" / "sites.json").read_text())["sites"]
    sn = json.loads((tmp_path / "n" / "sites.json").read_text())["sites"]
    assert len(st) == len(sn) > 0
    for a, b in zip(st, sn, strict=True):
        np.testing.assert_allclose(a["position"], b["position"], atol=1e-6)
        assert a["p_safe"] == pytest.approx(b["p_safe"], abs=1e-9)
    gj = json.loads((tmp_path / "t" / "sites.geojson").read_text())
    assert gj["type"] == "FeatureCollection" and len(gj["features"]) == len(st)
    to_ll = pyproj.Transformer.from_crs("EPSG:32633", "EPSG:4326", always_xy=True)
    for f, s in zip(gj["features"], st, strict=True):
        lon, lat = to_ll.transform(*s["position"][:2])
        assert f["geometry"]["coordinates"][:2] == pytest.approx([lon, lat], abs=1e-9)
        assert f["properties"]["p_safe"] == s["p_safe"]
    rep = json.loads((tmp_path / "t" / "report.json").read_text())
    assert rep["kind"].startswith("GeoTIFF DEM (EPSG:32633")


def test_a_geographic_geotiff_is_reprojected_to_utm(tmp_path: Path, terrain: Dem) -> None:
    """The same terrain in lon/lat degrees (EPSG:4326): warped to UTM 33N, the heights and
    the sites' lon/lat come back within a cell."""
    utm = _as_utm_tif(terrain, tmp_path / "utm.tif")
    geo = tmp_path / "geo.tif"
    from rasterio.warp import Resampling, calculate_default_transform, reproject

    with rasterio.open(utm) as src:
        tr, w, h = calculate_default_transform(src.crs, "EPSG:4326", src.width, src.height, *src.bounds)
        dst = np.full((h, w), np.nan, np.float32)
        reproject(src.read(1), dst, src_transform=src.transform, src_crs=src.crs, dst_transform=tr,
                  dst_crs="EPSG:4326", resampling=Resampling.bilinear, dst_nodata=np.nan)
    _write(geo, [("height", dst)], "EPSG:4326", tr, nodata=float("nan"))
    g = read_geotiff_dem(geo)
    assert g.epsg == 32633 and "reprojected to EPSG:32633" in (g.reprojected or "")
    assert g.dem.resolution == pytest.approx(terrain.resolution, rel=0.05)
    # heights where both are known, away from the edges: bilinear twice
    xs, ys = g.dem.cell_centers()
    X, Y = np.meshgrid(xs, ys)
    inner = (X > E0 + 2) & (X < E0 + 18) & (Y > N0 + 2) & (Y < N0 + 18) & g.dem.observed
    truth = Dem(terrain.height, E0, N0, terrain.resolution).sample(X[inner], Y[inner])
    err = np.abs(g.dem.height[inner] - truth)
    assert inner.sum() > 10_000 and np.nanmedian(err) < 0.01 and np.nanpercentile(err, 95) < 0.05
    assert main(["detect", str(geo), "--out", str(tmp_path / "g")]) == 0
    gj = json.loads((tmp_path / "g" / "sites.geojson").read_text())
    assert gj["features"] and gj["source_crs"] == "EPSG:32633"


def test_bad_geotiffs(tmp_path: Path) -> None:
    h = np.zeros((4, 4), np.float32)
    tr = Affine.translation(E0, N0) @ Affine.scale(1.0, -1.0)
    with rasterio.open(tmp_path / "nocrs.tif", "w", driver="GTiff", width=4, height=4, count=1,
                       dtype="float32", transform=tr) as dst:
        dst.write(h, 1)
    with pytest.raises(DatasetError, match="no CRS"):
        read_geotiff_dem(tmp_path / "nocrs.tif")
    _write(tmp_path / "empty.tif", [("height", np.full((4, 4), -1.0, np.float32))], "EPSG:32633",
           tr, nodata=-1.0)
    with pytest.raises(DatasetError, match="no height"):
        read_geotiff_dem(tmp_path / "empty.tif")
    # a DSM too large to detect on whole is refused with what to do about it (the file is
    # sparse: only its header is read)
    with rasterio.open(tmp_path / "huge.tif", "w", driver="GTiff", width=5000, height=4000,
                       count=1, dtype="float32", crs="EPSG:32633", transform=tr,
                       tiled=True, sparse_ok=True) as dst:
        pass
    with pytest.raises(DatasetError, match="20 M cells.*gdalwarp"):
        read_geotiff_dem(tmp_path / "huge.tif")
    (tmp_path / "junk.tif").write_bytes(b"not a tiff")
    with pytest.raises(DatasetError, match="not a readable GeoTIFF"):
        read_geotiff_dem(tmp_path / "junk.tif")
    assert main(["detect", str(tmp_path / "junk.tif"), "--out", str(tmp_path / "o")]) == 2
