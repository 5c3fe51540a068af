"""A DEM from a GeoTIFF (a drone survey's DSM, a HiRISE or LOLA DTM, our own ``dem.tif``),
read with rasterio onto the DEM convention of DESIGN §4.

- Heights are band 1, or the band described ``height``; a band described ``sigma`` (our
  ``dem.tif`` writes one) becomes the DEM's σ and ``sigma_abs`` its absolute σ. Nodata
  cells and NaN are unobserved. Heights are taken as metres (the vertical unit a CRS
  rarely states).
- A north-up grid of square pixels in a projected CRS with metre units is read as it is:
  world x = easting, y = northing, rows flipped so that row i grows northward.
- Anything else (a geographic CRS in degrees, non-square or rotated pixels, feet) is
  reprojected by ``rasterio.warp`` onto the UTM zone of the raster's centre at square
  cells (the geometric mean of the pixel's sides in metres): bilinear for the heights,
  nearest for the σ bands.

The CRS of the result (``GeoDem.crs_wkt``) is the world frame of everything detected on it:
``lorna-geo detect`` turns its sites into WGS84 GeoJSON with pyproj.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import DatasetError
from lorna_geo.core.extras import require

log = logging.getLogger(__name__)
F32 = NDArray[np.float32]

#: the most cells a GeoTIFF DEM may hold: detection's peak is ~190 bytes a cell (measured:
#: 0.73 GB more for a 2000² DEM), 4096² ≈ 3.2 GB; a larger DSM is resampled (gdalwarp -tr)
#: or cropped first
MAX_CELLS = 4096 * 4096


@dataclass(frozen=True)
class GeoDem:
    """dem: the heights on the DEM convention (world x, y = the CRS's easting, northing);
    crs_wkt: the CRS (WKT); epsg: its EPSG code or None; reprojected: why the raster was
    warped (None: read as stored)."""

    dem: Dem
    crs_wkt: str
    epsg: int | None
    reprojected: str | None = None


def _band(descriptions: tuple[str | None, ...], name: str) -> int | None:
    for k, d in enumerate(descriptions, start=1):
        if (d or "").strip().lower() == name:
            return k
    return None


def _metre_units(crs: Any) -> bool:
    try:
        _, factor = crs.linear_units_factor
    except Exception:  # noqa: BLE001 - a geographic CRS has no linear unit
        return False
    return abs(float(factor) - 1.0) < 1e-9


def _utm_of(crs: Any, bounds: Any) -> Any:
    """The UTM CRS (rasterio) of the raster's centre."""
    pyproj = require("pyproj", "a GeoTIFF's UTM zone", "geo")
    from pyproj.aoi import AreaOfInterest
    from pyproj.database import query_utm_crs_info
    from rasterio.crs import CRS

    to_ll = pyproj.Transformer.from_crs(pyproj.CRS.from_wkt(crs.to_wkt()), "EPSG:4326",
                                        always_xy=True)
    lon, lat = to_ll.transform(0.5 * (bounds.left + bounds.right), 0.5 * (bounds.bottom + bounds.top))
    info = query_utm_crs_info(datum_name="WGS 84",
                              area_of_interest=AreaOfInterest(lon, lat, lon, lat))
    if not info:
        raise ValueError(f"no UTM zone for lon {lon:.4f} lat {lat:.4f}")
    return CRS.from_epsg(int(info[0].code))


def read_geotiff_dem(path: str | Path) -> GeoDem:
    """Read ``path`` (module docstring). Raises DatasetError naming what is wrong."""
    rasterio = require("rasterio", "a GeoTIFF DEM", "geo")
    from rasterio.warp import Resampling, calculate_default_transform, reproject

    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "GeoTIFF not found")
    try:
        src = rasterio.open(path)
    except Exception as e:  # noqa: BLE001 - any decoding failure is a bad file
        raise DatasetError(path, f"not a readable GeoTIFF ({e})") from e
    with src:
        if src.crs is None:
            raise DatasetError(path, "the GeoTIFF has no CRS: its cell size and position are "
                               "unknown (assign one, e.g. gdal_edit.py -a_srs EPSG:32633)",
                               field="crs")
        if src.width * src.height > MAX_CELLS:
            raise DatasetError(path, f"the GeoTIFF is {src.width} x {src.height} = "
                               f"{src.width * src.height / 1e6:.0f} M cells, more than the "
                               f"{MAX_CELLS / 1e6:.0f} M a detection holds: resample it to cells "
                               "of a few centimetres (gdalwarp -tr 0.1 0.1 -r average) or crop it",
                               field="size")
        names = tuple(src.descriptions)
        kh = _band(names, "height") or 1
        ks, ka = _band(names, "sigma"), _band(names, "sigma_abs")

        def read(k: int) -> NDArray[np.float64]:
            a = src.read(k, masked=True).astype(np.float64)
            scale, offset = src.scales[k - 1], src.offsets[k - 1]
            return np.ma.filled(a * scale + offset, np.nan)

        bands = {"height": read(kh)} | ({"sigma": read(ks)} if ks else {}) | \
            ({"sigma_abs": read(ka)} if ka else {})
        t = src.transform
        square = abs(abs(t.a) - abs(t.e)) <= 1e-9 * abs(t.a) and t.b == 0 and t.d == 0
        north_up = t.a > 0 and t.e < 0
        crs = src.crs
        why = None
        if not _metre_units(crs):
            why = f"{crs.to_string()} is not in metres"
        elif not (square and north_up):
            why = f"its pixels are not north-up squares (transform {tuple(t)[:6]})"
        if why is not None:
            dst_crs = _utm_of(crs, src.bounds)
            # square cells of the pixel's area in metres at the centre
            tr0, _, _ = calculate_default_transform(crs, dst_crs, src.width, src.height,
                                                    *src.bounds)
            res = math.sqrt(abs(tr0.a * tr0.e))
            tr, w, h = calculate_default_transform(crs, dst_crs, src.width, src.height,
                                                   *src.bounds, resolution=res)
            out = {}
            for name, a in bands.items():
                dst = np.full((h, w), np.nan)
                reproject(a, dst, src_transform=t, src_crs=crs, dst_transform=tr, dst_crs=dst_crs,
                          src_nodata=np.nan, dst_nodata=np.nan,
                          resampling=Resampling.bilinear if name == "height" else Resampling.nearest)
                out[name] = dst
            bands, t, crs = out, tr, dst_crs
            why = f"{why}: reprojected to {dst_crs.to_string()} at {res:.4g} m"
            log.info("%s: %s", path, why)
    res = float(t.a)
    h = bands["height"][::-1]  # raster rows run south; DEM rows run north
    ny = h.shape[0]
    y0 = float(t.f + ny * t.e)
    ok = np.isfinite(h)
    if not ok.any():
        raise DatasetError(path, "the GeoTIFF holds no height (every cell is nodata)")
    dem = Dem(h.astype(np.float32), float(t.c), y0, res,
              sigma=bands["sigma"][::-1].astype(np.float32) if "sigma" in bands else None,
              observed=ok,
              sigma_abs=bands["sigma_abs"][::-1].astype(np.float32) if "sigma_abs" in bands else None)
    return GeoDem(dem, crs.to_wkt(), crs.to_epsg(), why)


__all__ = ["MAX_CELLS", "GeoDem", "read_geotiff_dem"]
