"""What ``lorna-geo detect`` accepts, loaded into map layers (+ truth where there is one).

- a run folder with ``dem_layer{k}.npz`` (k = 0 coarsest), optionally a dataset's
  ``ground_truth/dem.npz`` beside (used as truth);
- a dataset folder (``ground_truth/dem.npz``, no layers): its true DEM is the input;
- a ``.npz``: a DEM (DESIGN §4: height, x0, y0, resolution[, sigma, observed, safe]) or a
  saved :class:`~lorna_geo.map.multires.MultiResMap` state (all its layers);
- a challenge ``.raw`` (square big-endian float32, ``resolution`` default 0.2 m; its
  ``*.invHazard.pgm`` beside it is the truth);
- an ``.npy`` 2-D float DEM (``resolution`` required; rows north, centred on the origin);
- a GeoTIFF (``.tif``/``.tiff``: :func:`lorna_geo.dataset.geotiff.read_geotiff_dem`; world
  x, y = the CRS's easting, northing, or UTM's where it had to be reprojected).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import DatasetError
from lorna_geo.core.lander import Lander
from lorna_geo.lsd import challenge as ch


@dataclass(eq=False)
class DetectInput:
    """layers: k = 0 coarsest; truth: a DEM with ``safe`` (its own lander) or None;
    challenge_truth: the invHazard safe image (image orientation) or None; kind: what it was."""

    layers: list[Dem]
    kind: str
    truth: Dem | None = None
    challenge_truth: NDArray[np.bool_] | None = None
    truth_path: Path | None = None
    crs_wkt: str | None = None  # the world frame's CRS (a GeoTIFF input), else None


def _layers_in(folder: Path) -> list[Path]:
    found = []
    for p in folder.glob("dem_layer*.npz"):
        m = re.fullmatch(r"dem_layer(\d+)\.npz", p.name)
        if m:
            found.append((int(m.group(1)), p))
    found.sort()
    ks = [k for k, _ in found]
    if ks and ks != list(range(len(ks))):
        raise DatasetError(folder, f"dem_layer files must be numbered 0..{len(ks) - 1}, found {ks}")
    return [p for _, p in found]


def _check_resolution(path: Path, dem: Dem, resolution: float | None) -> None:
    if resolution is not None and abs(resolution - dem.resolution) > 1e-9 * max(1.0, resolution):
        raise DatasetError(path, f"the file states {dem.resolution:g} m cells but --resolution "
                           f"is {resolution:g} m", field="resolution")


def load_detect_input(path: str | Path, resolution: float | None = None) -> DetectInput:
    """Load ``path`` (see module doc) into map layers."""
    path = Path(path)
    if path.is_dir():
        layers = [Dem.load_npz(p) for p in _layers_in(path)]
        gt_path = path / "ground_truth" / "dem.npz"
        truth = Dem.load_npz(gt_path) if gt_path.is_file() else None
        if layers:
            for p, d in zip(_layers_in(path), layers, strict=True):
                _check_resolution(p, d, resolution)
            return DetectInput(layers, "map layers", truth, truth_path=gt_path if truth else None)
        if truth is not None:
            _check_resolution(gt_path, truth, resolution)
            return DetectInput([truth], "ground-truth DEM", truth, truth_path=gt_path)
        raise DatasetError(path, "folder has neither dem_layer{k}.npz files nor ground_truth/dem.npz")
    if not path.is_file():
        raise DatasetError(path, "input not found")
    suf = path.suffix.lower()
    if suf == ".npz":
        try:
            keys = set(np.load(path).files)
        except Exception as e:  # noqa: BLE001 - any decoding failure is a bad file
            raise DatasetError(path, f"not a readable .npz ({e})") from e
        if "height" in keys:
            dem = Dem.load_npz(path)
            _check_resolution(path, dem, resolution)
            return DetectInput([dem], "DEM", dem if dem.safe is not None else None,
                               truth_path=path if dem.safe is not None else None)
        if {"mu", "var", "config"} <= keys:
            from lorna_geo.map.multires import MultiResMap

            layers = MultiResMap.load(path).layer_dems()
            return DetectInput(layers, "saved map")
        raise DatasetError(path, "neither a DEM (height, x0, y0, resolution) nor a saved map state")
    if suf == ".raw":
        res = 0.2 if resolution is None else float(resolution)
        if not res > 0:
            raise DatasetError(path, f"resolution must be positive, got {res}")
        dem = ch.load_challenge_dem(path, res)
        tp = ch.find_truth(path)
        truth = None
        if tp is not None:
            truth = ch.read_truth(tp)
            side_m = truth.shape[0] * 0.1
            dem_m = dem.shape[0] * res
            if truth.shape[0] != truth.shape[1] or abs(side_m - dem_m) > 1e-6 * side_m:
                raise DatasetError(path, f"{dem.shape[0]}x{dem.shape[1]} cells at {res:g} m cover "
                                   f"{dem_m:g} m, but the truth {tp.name} ({truth.shape[1]}x"
                                   f"{truth.shape[0]} px at 0.1 m) covers {side_m:g} m: the "
                                   "resolution does not fit the DEM's size", field="resolution")
        return DetectInput([dem], "challenge DEM", None, truth, tp)
    if suf == ".npy":
        if resolution is None:
            raise DatasetError(path, "an .npy DEM needs --resolution (metres per cell)")
        if not resolution > 0:
            raise DatasetError(path, f"resolution must be positive, got {resolution}")
        a = np.load(path)
        if a.ndim != 2 or not np.issubdtype(a.dtype, np.number):
            raise DatasetError(path, f"expected a 2-D numeric array, got {a.dtype} {a.shape}")
        H, W = a.shape
        return DetectInput([Dem(a.astype(np.float32), -W * resolution / 2, -H * resolution / 2,
                                float(resolution))], "npy DEM")
    if suf in (".tif", ".tiff"):
        from lorna_geo.dataset.geotiff import read_geotiff_dem

        g = read_geotiff_dem(path)
        _check_resolution(path, g.dem, resolution)
        kind = f"GeoTIFF DEM ({f'EPSG:{g.epsg}' if g.epsg else 'custom CRS'}"
        kind += f"; {g.reprojected})" if g.reprojected else ")"
        return DetectInput([g.dem], kind, crs_wkt=g.crs_wkt)
    raise DatasetError(path, "unknown input: expected a run/dataset folder, .npz, .raw, .npy "
                       "or a GeoTIFF (.tif)")


def check_fits(inp: DetectInput, lander: Lander, source: Path) -> None:
    """The largest layer must be able to hold the lander's envelope."""
    need = 2 * lander.envelope_radius_m
    best = max(inp.layers, key=lambda d: min(d.shape) * d.resolution)
    side = min(best.shape) * best.resolution
    if side < need:
        raise DatasetError(source, f"the DEM ({best.shape[1]}x{best.shape[0]} cells at "
                           f"{best.resolution:g} m = {side:g} m) is smaller than the lander "
                           f"{lander.name!r} (envelope diameter {need:g} m): the size does not "
                           "fit the resolution", field="resolution")
