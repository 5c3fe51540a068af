"""The σ of a photo set's dense pairs, checked where independent pairs overlap.

Eq. 5.3 with a fixed disparity error (``sfm.dense.sigma_disparity_px``) is a model; on real
photos texture, JPEG and SGBM's smoothing set the true error, and the map treats the
points of a cell as independent measurements although SGBM's block makes neighbouring
disparities share their error. Two pairs that share no photo measure the same ground
with independent errors, so where they overlap their per-cell heights differ by
N(0, σ_a² + σ_b²) if the σ the map would give each cell (the points' rms σ over √n) is
right. The median over such pairs of (robust spread of the differences) / (that σ) is the
factor every pair's σ is scaled by; never below 1, so a set whose pairs agree better than
the model keeps the model.

Measured (0.1 m cells, a robust plane removed from each difference): brighton_beach
0.041 m apart against a predicted 0.015 m; odm_data_caliterra 0.163 against 0.026.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)
F64 = NDArray[np.float64]

# two pairs are compared where they share at least this many cells
OVERLAP_MIN_CELLS = 2000
# and only with pairs this few places apart in the flight (neighbours overlap most)
OVERLAP_MAX_GAP = 3
# points per cloud gridded for the check (a stride above this; the cell means stay means)
OVERLAP_MAX_POINTS = 2_000_000
_OFF = 1 << 30  # cell indices shifted positive before packing into one int64


def _grid(xyz: F64, sigma: F64, cell_m: float) -> tuple[NDArray[np.int64], F64, F64]:
    """Packed cell keys (sorted), mean height and the σ of the mean as the map forms it
    from independent points: sqrt(Σσ²)/n = rms σ / √n."""
    if len(xyz) > OVERLAP_MAX_POINTS:
        step = int(np.ceil(len(xyz) / OVERLAP_MAX_POINTS))
        xyz, sigma = xyz[::step], sigma[::step]
    ij = np.floor(xyz[:, :2] / cell_m).astype(np.int64) + _OFF
    key = (ij[:, 0] << 32) | ij[:, 1]
    u, inv, n = np.unique(key, return_inverse=True, return_counts=True)
    z = np.bincount(inv, xyz[:, 2]) / n
    s = np.sqrt(np.bincount(inv, sigma ** 2)) / n
    return u, z, s


def _plane_residual(x: F64, y: F64, d: F64, rounds: int = 3) -> F64:
    """``d`` less the plane in (x, y) fitted to it, refitted on the points within 3 robust
    σ: the offset and tilt two pairs differ by (their poses) is not cell noise."""
    A = np.c_[x - x.mean(), y - y.mean(), np.ones_like(x)]
    keep = np.ones(len(d), bool)
    r = d - np.median(d)
    for _ in range(rounds):
        coef, *_ = np.linalg.lstsq(A[keep], d[keep], rcond=None)
        r = d - A @ coef
        keep = np.abs(r) <= 3.0 * 1.4826 * np.median(np.abs(r)) + 1e-12
    return r


def pair_sigma_scale(clouds: list[Any], photos: list[tuple[str, str]], cell_m: float
                     ) -> dict[str, Any]:
    """The factor (≥ 1) that makes the dense pairs' σ match their disagreement.

    clouds: the pairs' :class:`~lorna_geo.core.pointcloud.PointCloud` (world frame),
    photos: each pair's two photo names, cell_m: the map's finest cell (m). Pairs that
    share a photo are not compared (their errors are not independent). Returns ``scale``
    (1.0 when no two pairs could be compared) and the figures behind it:
    ``compared`` (pairs of pairs), ``ratio_median``, ``disagreement_m`` and
    ``predicted_m`` (medians of the robust spread and of the σ it is set against)."""
    if len(clouds) != len(photos):
        raise ValueError(f"pair_sigma_scale: {len(clouds)} clouds but {len(photos)} photo pairs")
    if not cell_m > 0:
        raise ValueError(f"pair_sigma_scale: cell_m must be > 0, got {cell_m!r}")
    grids = [_grid(c.xyz, c.sigma, cell_m) if len(c.xyz) else None for c in clouds]
    rows = []
    for i in range(len(clouds)):
        for j in range(i + 1, min(i + 1 + OVERLAP_MAX_GAP, len(clouds))):
            a, b = grids[i], grids[j]
            if a is None or b is None or set(photos[i]) & set(photos[j]):
                continue
            common, ia, ib = np.intersect1d(a[0], b[0], assume_unique=True,
                                            return_indices=True)
            if len(common) < OVERLAP_MIN_CELLS:
                continue
            x = ((common >> 32) - _OFF) * cell_m
            y = ((common & 0xFFFFFFFF) - _OFF) * cell_m
            r = _plane_residual(x.astype(float), y.astype(float), a[1][ia] - b[1][ib])
            spread = 1.4826 * float(np.median(np.abs(r - np.median(r))))
            predicted = float(np.median(np.hypot(a[2][ia], b[2][ib])))
            if predicted > 0:
                rows.append((spread / predicted, spread, predicted))
    out: dict[str, Any] = {"compared": len(rows), "cell_m": float(cell_m)}
    if not rows:
        out["scale"] = 1.0
        out["why"] = "no two pairs that share no photo overlap"
        return out
    R = np.array(rows)
    ratio = float(np.median(R[:, 0]))
    out.update({"ratio_median": ratio, "disagreement_m": float(np.median(R[:, 1])),
                "predicted_m": float(np.median(R[:, 2])), "scale": max(1.0, ratio)})
    return out


def scaled(results: list[Any], scale: float) -> list[Any]:
    """``results`` (:class:`~lorna_geo.sfm.dense.DenseResult`) with their clouds' σ and
    ``sigma_z`` times ``scale`` (``sigma_z_disparity`` stays eq. 5.3, reported beside)."""
    if scale == 1.0:
        return results
    return [dataclasses.replace(r, cloud=dataclasses.replace(r.cloud, sigma=r.cloud.sigma * scale),
                                sigma_z=r.sigma_z * scale) for r in results]


__all__ = ["pair_sigma_scale", "scaled"]
