"""Georeferenced outputs of a run whose dataset has a geodetic origin (DESIGN §4):

- ``dem.tif``: GeoTIFF of the finest map layer (the finest whose observed area is at least
  half the best-covered layer's: from high up the finest layers get only the few points
  whose footprint is that small), band 1 ``height`` and band 2 ``sigma``
  (float32, metres, NaN = unobserved), cropped to the observed cells, north-up in the
  origin's UTM zone (EPSG 326zz / 327zz), resampled from the ENU grid (nearest cell: the
  ENU and UTM grids differ by the meridian convergence, a degree or two, and by UTM's
  scale factor), written with rasterio;
- ``sites.geojson``: RFC 7946 points (WGS84 longitude, latitude, height) carrying every
  property of ``sites.json`` plus the rank and the ENU position;
- ``cloud.laz`` (``cloud.las`` without the lazrs backend): the same points as
  ``cloud.ply`` (cell centres of ``map.export_layer``), UTM easting/northing/height with
  the CRS in the header, the colour of the PLY (σ) and an extra dimension ``sigma``.

Heights are in the vertical datum of the origin's height (``origin.yaml``). Every file is
written atomically. pyproj, rasterio and laspy are the optional extra ``geo``: without
them the outputs are skipped, logged, and the report says which and why.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lorna_geo.core.dem import Dem
from lorna_geo.core.extras import optional, require
from lorna_geo.core.io import atomic_path, atomic_write_json
from lorna_geo.core.landing_site import LandingSite
from lorna_geo.dataset.contract import GeodeticOrigin
from lorna_geo.dataset.geo import LocalEnu

log = logging.getLogger(__name__)
F64 = NDArray[np.float64]

DEM_TIF = "dem.tif"
SITES_GEOJSON = "sites.geojson"


def observed_cells(dem: Dem) -> NDArray[np.bool_]:
    ok = np.isfinite(np.asarray(dem.height, float))
    return ok & np.asarray(dem.observed, bool) if dem.observed is not None else ok


def finest_layer(layers: Sequence[Dem], min_area_share: float = 0.5) -> int | None:
    """Index of the finest layer (layers coarsest → finest) whose observed area is at
    least ``min_area_share`` of the best-covered layer's; None when nothing is observed."""
    area = [float(observed_cells(d).sum()) * d.resolution ** 2 for d in layers]
    if not area or max(area) <= 0:
        return None
    return max(k for k, a in enumerate(area) if a >= min_area_share * max(area))


def crop_to_observed(dem: Dem) -> Dem:
    """The DEM cut to the bounding box of its observed cells (the map window is usually
    far larger than what the flight saw)."""
    ok = observed_cells(dem)
    if not ok.any():
        return dem
    xs, ys = dem.cell_centers()
    i, j = np.flatnonzero(ok.any(axis=1)), np.flatnonzero(ok.any(axis=0))
    return dem.crop(xs[j[0]], xs[j[-1]], ys[i[0]], ys[i[-1]])


def utm_grid_of(dem: Dem, enu: LocalEnu) -> tuple[float, float, int, int]:
    """North-up UTM grid (west, north edge, columns, rows) at the DEM's resolution that
    covers the DEM's ENU extent, its edges on multiples of the resolution."""
    r = dem.resolution
    x0, x1, y0, y1 = dem.extent
    corners = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x0, y1, 0.0], [x1, y1, 0.0]])
    u = enu.enu_to_utm(corners)
    west, east = np.floor(u[:, 0].min() / r) * r, np.ceil(u[:, 0].max() / r) * r
    south, north = np.floor(u[:, 1].min() / r) * r, np.ceil(u[:, 1].max() / r) * r
    return float(west), float(north), int(round((east - west) / r)), int(round((north - south) / r))


def dem_to_utm(dem: Dem, enu: LocalEnu, extra: Sequence[ArrayLike] = ()
               ) -> tuple[F64, F64, tuple[float, float, int, int], list[F64]]:
    """The DEM's height (origin datum) and σ on the north-up UTM grid of
    :func:`utm_grid_of`: each UTM cell takes the ENU cell its centre falls in; cells that
    are unobserved or outside are NaN. ``extra``: more (H, W) arrays of the DEM's grid
    resampled the same way (the last item returned)."""
    r = dem.resolution
    west, north, nx, ny = grid = utm_grid_of(dem, enu)
    E = west + (np.arange(nx) + 0.5) * r
    N = north - (np.arange(ny) + 0.5) * r
    EE, NN = np.meshgrid(E, N)
    z_mid = float(np.nanmedian(dem.height)) if np.isfinite(dem.height).any() else 0.0
    xyz = enu.utm_to_enu(np.column_stack([EE.ravel(), NN.ravel(),
                                          np.full(EE.size, enu.h0 + z_mid)]))
    i, j = dem.world_to_cell(xyz[:, 0], xyz[:, 1])
    H, W = dem.shape
    inside = (i >= 0) & (i < H) & (j >= 0) & (j < W)
    ii, jj = np.where(inside, i, 0), np.where(inside, j, 0)
    h = np.asarray(dem.height, float)[ii, jj]
    ok = inside & np.isfinite(h)
    if dem.observed is not None:
        ok &= np.asarray(dem.observed, bool)[ii, jj]

    def band(a: ArrayLike | None) -> F64:
        return np.where(ok, np.asarray(a, float)[ii, jj], np.nan).reshape(ny, nx) \
            if a is not None else np.full((ny, nx), np.nan)

    height = np.full(len(ii), np.nan)
    # the cell's height above the origin's datum: ENU z is along the origin's normal, so
    # the terrain point's geodetic height also carries the tangent plane's drop (d²/2R)
    pts = np.column_stack([xyz[ok, 0], xyz[ok, 1], h[ok]])
    if len(pts):
        height[ok] = enu.to_geodetic(pts)[2]
    return height.reshape(ny, nx), band(dem.sigma), grid, [band(a) for a in extra]


def write_dem_geotiff(path: str | Path, dem: Dem, enu: LocalEnu, layer: int | None = None
                      ) -> dict[str, Any]:
    """Write ``dem`` as a float32 GeoTIFF in the origin's UTM zone: bands height, sigma and,
    when the DEM has it, sigma_abs. Returns what was written (CRS, size, transform)."""
    rasterio = require("rasterio", "dem.tif (GeoTIFF)", "geo")
    from affine import Affine  # rasterio's own dependency

    dem = crop_to_observed(dem)
    extra = () if dem.sigma_abs is None else (dem.sigma_abs,)
    height, sigma, (west, north, nx, ny), more = dem_to_utm(dem, enu, extra)
    bands = [("height", "terrain height (m, origin datum)", height),
             ("sigma", "height 1-sigma of the relief (m)", sigma)]
    if more:
        bands.append(("sigma_abs", "absolute height 1-sigma, pair poses included (m)", more[0]))
    epsg = enu.utm_epsg()
    transform = Affine.translation(west, north) @ Affine.scale(dem.resolution, -dem.resolution)
    profile = {"driver": "GTiff", "width": nx, "height": ny, "count": len(bands), "dtype": "float32",
               "crs": f"EPSG:{epsg}", "transform": transform, "nodata": float("nan"),
               "compress": "deflate", "predictor": 3}
    if nx >= 256 and ny >= 256:
        profile.update(tiled=True, blockxsize=256, blockysize=256)
    with atomic_path(path) as tmp, rasterio.open(tmp, "w", **profile) as dst:
        for b, (name, desc, band) in enumerate(bands, start=1):
            dst.write(band.astype(np.float32), b)
            dst.set_band_description(b, name)
            dst.set_band_unit(b, "metre")
            dst.update_tags(b, long_name=desc)
        dst.update_tags(ENU_ORIGIN=f"lat {enu.lat0:.9f} lon {enu.lon0:.9f} h {enu.h0:.4f}",
                        MAP_LAYER=str(layer) if layer is not None else "",
                        HEIGHT_DATUM="the origin's height datum (origin.yaml)")
    return {"file": Path(path).name, "crs": f"EPSG:{epsg}", "width": nx, "height": ny,
            "resolution_m": dem.resolution, "layer": layer,
            "cells_with_height": int(np.isfinite(height).sum())}


def _point_features(sites: Sequence[LandingSite], lon: ArrayLike, lat: ArrayLike,
                    h: ArrayLike, position_key: str, height_prop: bool) -> list[dict[str, Any]]:
    """GeoJSON Point features of the sites, best first: (lon, lat, h) as coordinates, every
    ``sites.json`` property, the world position renamed ``position_key``, the rank and, with
    ``height_prop``, ``height_m`` = h."""
    lon, lat, h = (np.asarray(a, float).reshape(-1) for a in (lon, lat, h))
    feats = []
    for k, s in enumerate(sites):
        props = s.to_dict()
        props[position_key] = props.pop("position")
        props["rank"] = k + 1
        if height_prop:
            props["height_m"] = float(h[k])
        coords = [float(lon[k]), float(lat[k]), float(h[k])]
        feats.append({"type": "Feature", "id": k + 1,
                      "geometry": {"type": "Point", "coordinates": coords}, "properties": props})
    return feats


def sites_geojson(sites: Sequence[LandingSite], enu: LocalEnu) -> dict[str, Any]:
    """A GeoJSON FeatureCollection (RFC 7946: WGS84 lon/lat, height as the third
    coordinate) of the sites, best first, each with every ``sites.json`` property."""
    feats: list[dict[str, Any]] = []
    if sites:
        lat, lon, h = enu.to_geodetic(np.array([s.position for s in sites], float))
        feats = _point_features(sites, lon, lat, h, "position_enu", height_prop=True)
    return {"type": "FeatureCollection", "name": "landing_sites", "features": feats,
            "enu_origin": {"lat_deg": enu.lat0, "lon_deg": enu.lon0, "height_m": enu.h0}}


def sites_geojson_in_crs(sites: Sequence[LandingSite], crs_wkt: str) -> dict[str, Any]:
    """As :func:`sites_geojson` for sites whose world x, y are a CRS's easting and northing
    (a GeoTIFF DEM's): WGS84 lon/lat by pyproj, the height as given."""
    pyproj = require("pyproj", "sites.geojson", "geo")
    crs = pyproj.CRS.from_wkt(crs_wkt)
    to_ll = pyproj.Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    P = np.array([s.position for s in sites], float).reshape(-1, 3)
    lon, lat = to_ll.transform(P[:, 0], P[:, 1])
    feats = _point_features(sites, lon, lat, P[:, 2], "position_crs", height_prop=False)
    return {"type": "FeatureCollection", "name": "landing_sites", "features": feats,
            "source_crs": crs.to_string()}


def write_sites_geojson(path: str | Path, sites: Sequence[LandingSite], enu: LocalEnu
                        ) -> dict[str, Any]:
    atomic_write_json(path, sites_geojson(sites, enu))
    return {"file": Path(path).name, "sites": len(sites), "crs": "EPSG:4326 (lon, lat)"}


def dem_cells(dem: Dem, observed_only: bool = True) -> tuple[F64, F64]:
    """Cell centres (N, 3) ENU with μ heights and their σ (N,) — the points of the
    ``cloud.ply`` export (:func:`lorna_geo.map.open3d_io.dem_to_cloud`)."""
    xs, ys = dem.cell_centers()
    X, Y = np.meshgrid(xs, ys)
    h = np.asarray(dem.height, float)
    keep = observed_cells(dem) if observed_only else np.isfinite(h)
    sig = np.asarray(dem.sigma, float)[keep] if dem.sigma is not None else np.zeros(keep.sum())
    return np.stack([X[keep], Y[keep], h[keep]], axis=1), sig


def write_cloud_las(path: str | Path, xyz_enu: F64, enu: LocalEnu,
                    sigma: F64 | None = None, rgb: NDArray[np.uint8] | None = None
                    ) -> dict[str, Any]:
    """Points (N, 3) ENU as LAS 1.4 (point format 7) in the origin's UTM zone with the
    CRS (WKT) in the header; LAZ when ``path`` ends in .laz. ``sigma`` (N,) becomes the
    extra dimension ``sigma``, ``rgb`` (N, 3) the colour."""
    laspy = require("laspy", "the LAS/LAZ cloud", "geo")
    pyproj = require("pyproj", "the LAS/LAZ cloud's CRS", "geo")
    path = Path(path)
    u = enu.enu_to_utm(np.asarray(xyz_enu, float).reshape(-1, 3))
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.floor(u.min(axis=0)) if len(u) else np.zeros(3)
    header.add_crs(pyproj.CRS.from_epsg(enu.utm_epsg()))
    if sigma is not None:
        header.add_extra_dim(laspy.ExtraBytesParams(name="sigma", type=np.float32,
                                                    description="height 1-sigma (m)"))
    las = laspy.LasData(header)
    las.x, las.y, las.z = u[:, 0], u[:, 1], u[:, 2]
    if sigma is not None:
        las.sigma = np.asarray(sigma, np.float32)
    if rgb is not None and len(rgb):
        c = np.asarray(rgb, np.uint16) * 257  # 8-bit → LAS's 16-bit colour
        las.red, las.green, las.blue = c[:, 0], c[:, 1], c[:, 2]
    compress = path.suffix.lower() == ".laz"
    with atomic_path(path) as tmp:
        las.write(str(tmp), do_compress=compress)
    return {"file": path.name, "points": int(len(u)), "crs": f"EPSG:{enu.utm_epsg()}"}


def write_georeferenced(run: str | Path, origin: GeodeticOrigin, layers: Sequence[Dem],
                        sites: Sequence[LandingSite], cloud_layer: int | None = None
                        ) -> dict[str, Any]:
    """Write ``dem.tif`` (:func:`finest_layer`), ``sites.geojson`` and, when
    ``cloud_layer`` is given (the layer ``cloud.ply`` exports), ``cloud.laz``/``.las`` into
    ``run``. Returns the report entry: what was written, or why it was skipped."""
    run = Path(run)
    enu = LocalEnu.of(origin)
    rep: dict[str, Any] = {"origin": origin.to_dict(), "skipped": {}}
    if optional("pyproj", "the georeferenced outputs (dem.tif, sites.geojson, LAS)") is None:
        rep["skipped"]["all"] = "pyproj is not installed (pip install 'lorna-geo[geo]')"
        return rep
    rep["sites_geojson"] = write_sites_geojson(run / SITES_GEOJSON, sites, enu)
    observed = [k for k, d in enumerate(layers) if observed_cells(d).any()]
    k_dem = finest_layer(layers)
    if k_dem is None:
        rep["skipped"][DEM_TIF] = "no layer has an observed cell"
    elif optional("rasterio", DEM_TIF) is None:
        rep["skipped"][DEM_TIF] = "rasterio is not installed (pip install 'lorna-geo[geo]')"
    else:
        rep["dem_tif"] = write_dem_geotiff(run / DEM_TIF, layers[k_dem], enu, layer=k_dem)
    if cloud_layer is not None and observed:
        # the layer cloud.ply holds: ``cloud_layer`` (−1 = finest), or the finest with data
        cloud_layer = cloud_layer % len(layers)
        cloud_layer = cloud_layer if cloud_layer in observed else observed[-1]
        laspy = optional("laspy", "the LAS/LAZ cloud")
        if laspy is None:
            rep["skipped"]["cloud_las"] = "laspy is not installed (pip install 'lorna-geo[geo]')"
        else:
            from lorna_geo.map.open3d_io import sigma_colours

            dem = layers[cloud_layer]
            xyz, sig = dem_cells(dem)
            rgb = np.rint(sigma_colours(sig) * 255).astype(np.uint8)
            lazrs = laspy.LazBackend.Lazrs.is_available()
            name = "cloud.laz" if lazrs else "cloud.las"
            rep["cloud_las"] = {**write_cloud_las(run / name, xyz, enu, sig, rgb),
                                "layer": cloud_layer}
    log.info("georeferenced outputs in %s: %s", run,
             ", ".join(v["file"] for k, v in rep.items() if isinstance(v, dict) and "file" in v))
    return rep


__all__ = ["DEM_TIF", "SITES_GEOJSON", "crop_to_observed", "dem_to_utm", "finest_layer",
           "sites_geojson", "sites_geojson_in_crs", "utm_grid_of", "write_cloud_las", "write_dem_geotiff",
           "write_georeferenced", "write_sites_geojson"]
