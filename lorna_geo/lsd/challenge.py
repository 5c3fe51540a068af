"""The 2015 JPL/UIUC landing-hazard challenge: its DEM and truth formats, and our safe map
on its 0.1 m truth grid.

- ``*_dem.raw``: 500×500 big-endian float32 heights (m), 0.2 m cells, row-major, image
  orientation (row 0 = north). Loaded as a :class:`Dem` on the DESIGN §4 convention (row 0
  = south), centred on the origin.
- ``*.invHazard.pgm``: 1000×1000 8-bit P5 (ImageJ writes a 48-byte header), 0.1 m pixels,
  255 = safe, 0 = hazard; DEM cell (I, J) covers truth pixels (2I…2I+1, 2J…2J+1). The
  21-pixel border is always hazard.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import DatasetError
from lorna_geo.core.io import atomic_write_bytes
from lorna_geo.core.lander import Lander
from lorna_geo.lsd.hazards import Hazards, refine_exact

CHALLENGE_DEM_SIDE = 500
CHALLENGE_TRUTH_SIDE = 1000


def load_challenge_dem(path: str | Path, resolution_m: float = 0.2) -> Dem:
    """A challenge ``.raw`` DEM (or any square big-endian float32 raw whose side fits):
    the side is √(bytes / 4); a non-square size is a :class:`DatasetError`."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "challenge DEM .raw not found")
    nbytes = path.stat().st_size
    side = int(round((nbytes / 4) ** 0.5))
    if nbytes % 4 or side * side * 4 != nbytes:
        raise DatasetError(path, f"expected a square big-endian float32 grid, got {nbytes} bytes")
    h = np.fromfile(path, dtype=">f4").reshape(side, side).astype(np.float32)[::-1].copy()
    half = side * resolution_m / 2.0
    return Dem(h, -half, -half, resolution_m)


def read_pgm(path: str | Path) -> NDArray[np.uint8]:
    """An 8-bit P5 PGM (comments allowed, e.g. ImageJ's 48-byte header), image rows."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "PGM file not found")
    data = path.read_bytes()
    m = re.match(rb"P5\s+(?:#[^\n]*\n\s*)*(\d+)\s+(?:#[^\n]*\n\s*)*(\d+)\s+(?:#[^\n]*\n\s*)*(\d+)\s", data)
    if not m:
        raise DatasetError(path, "not a binary (P5) PGM")
    w, h, maxval = (int(g) for g in m.groups())
    if maxval > 255:
        raise DatasetError(path, f"only 8-bit PGM is supported, maxval {maxval}")
    body = data[m.end():m.end() + w * h]
    if len(body) != w * h:
        raise DatasetError(path, f"PGM body has {len(body)} bytes, expected {w * h}")
    return np.frombuffer(body, np.uint8).reshape(h, w).copy()


def write_pgm(path: str | Path, img: NDArray[np.uint8]) -> None:
    """An 8-bit P5 PGM (image rows), atomically."""
    img = np.ascontiguousarray(img, dtype=np.uint8)
    header = f"P5\n{img.shape[1]} {img.shape[0]}\n255\n".encode()
    atomic_write_bytes(path, header + img.tobytes())


def read_truth(path: str | Path) -> NDArray[np.bool_]:
    """``invHazard.pgm`` → safe (H, W) bool in image orientation (row 0 = north)."""
    return read_pgm(path) == 255


def find_truth(raw_path: str | Path) -> Path | None:
    """The ``*.invHazard.pgm`` beside a challenge DEM, if any."""
    raw_path = Path(raw_path)
    hits = sorted(raw_path.parent.glob("*.invHazard.pgm"))
    return hits[0] if len(hits) == 1 else None


def challenge_safe_image(hz: Hazards, factor: int = 2, border_px: int = 21, dem: Dem | None = None,
                         lander: Lander | None = None) -> NDArray[np.bool_]:
    """Safe map on the challenge's truth grid (``factor`` × the DEM's resolution), image
    orientation (row 0 = north): slope and roughness are interpolated bilinearly to the
    finer pixel centres (cell-centre aligned) and thresholded with the lander limits; an
    unknown/incomplete cell, an uncertain one, and the ``border_px`` border are hazard.

    Bilinear interpolation of four values that are all on one side of the limit stays on
    that side, so exact roughness is needed only where the coarse roughness decision
    changes between neighbouring cells: with ``dem`` and ``lander`` those cells are made
    exact first (:func:`refine_exact`) and the result equals interpolating exact maps.
    Without them, the bounds elsewhere make the decision only more conservative.
    """
    H, W = hz.safe.shape
    if dem is not None and lander is not None:
        ok_r = np.where(hz.complete, hz.roughness_m <= hz.max_roughness_m, False).astype(np.uint8)
        k = np.ones((3, 3), np.uint8)
        edge = cv2.dilate(ok_r, k) != cv2.erode(ok_r, k)
        refine_exact(hz, dem, lander, edge)
    size = (W * factor, H * factor)
    big = np.float32(1e6)
    slope = np.where(hz.complete, hz.slope_deg, big).astype(np.float32)
    rough = np.where(hz.complete, hz.roughness_m, big).astype(np.float32)
    s = cv2.resize(slope, size, interpolation=cv2.INTER_LINEAR)
    r = cv2.resize(rough, size, interpolation=cv2.INTER_LINEAR)
    ok = cv2.resize((hz.complete & (hz.uncertainty_m <= np.inf)).astype(np.uint8), size,
                    interpolation=cv2.INTER_NEAREST) > 0
    safe = ok & (s <= hz.max_slope_deg) & (r <= hz.max_roughness_m)
    safe = safe[::-1].copy()
    if border_px > 0:
        safe[:border_px] = safe[-border_px:] = False
        safe[:, :border_px] = safe[:, -border_px:] = False
    return safe
