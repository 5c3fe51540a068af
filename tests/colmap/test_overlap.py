"""The dense pairs' σ checked where independent pairs overlap (colmap.overlap): the scale
recovers the true cell error of synthetic pairs whose σ is understated, ignores the
offset and tilt between pairs (their poses), never shrinks an honest σ, and refuses
bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lorna_geo.colmap.overlap import pair_sigma_scale, scaled
from lorna_geo.core.pointcloud import PointCloud

CELL = 0.1


def _pair(rng: np.random.Generator, x0: float, cell_err: float, point_err: float,
          sigma: float, offset: float = 0.0, tilt_deg: float = 0.0) -> PointCloud:
    """A flat ground 12 × 8 m from ``x0``, points every 2 cm (25 a 0.1 m cell). Each cell
    shares one error N(0, cell_err) (SGBM's block), each point adds N(0, point_err); the
    cloud claims ``sigma`` per point; the pair is off by ``offset`` and tilted."""
    g = np.arange(0.01, 12.0, 0.02)
    x, y = np.meshgrid(x0 + g, np.arange(0.01, 8.0, 0.02))
    x, y = x.ravel(), y.ravel()
    ci = np.floor(x / CELL).astype(int) * 1000 + np.floor(y / CELL).astype(int)
    u, inv = np.unique(ci, return_inverse=True)
    z = (rng.normal(0.0, cell_err, len(u))[inv] + rng.normal(0.0, point_err, len(x))
         + offset + np.tan(np.radians(tilt_deg)) * (x - x0))
    n = len(x)
    return PointCloud(np.c_[x, y, z], np.full(n, sigma), np.full(n, 0.04))


def _flight(rng: np.random.Generator, sigma: float, **kw: float) -> tuple[list, list]:
    """Five pairs of photos p0+p1, p1+p2, …, each 2 m further on (10 m overlap)."""
    clouds = [_pair(rng, 2.0 * k, 0.05, 0.02, sigma, **kw) for k in range(5)]
    photos = [(f"p{k}", f"p{k + 1}") for k in range(5)]
    return clouds, photos


def test_scale_recovers_the_true_cell_error() -> None:
    rng = np.random.default_rng(3)
    clouds, photos = _flight(rng, sigma=0.03)
    out = pair_sigma_scale(clouds, photos, CELL)
    # a cell's true error: sqrt(0.05² + 0.02²/25); the map's: 0.03/√25 = 0.006 m
    true_scale = np.hypot(0.05, 0.02 / 5.0) / 0.006
    assert out["scale"] == pytest.approx(true_scale, rel=0.08)
    assert out["predicted_m"] == pytest.approx(np.hypot(0.006, 0.006), rel=0.02)
    # only pairs that share no photo, at most 3 places apart: (0,2) (0,3) (1,3) (1,4) (2,4)
    assert out["compared"] == 5


def test_scaled_multiplies_the_cloud_and_depth_sigma_only() -> None:
    @dataclasses.dataclass(frozen=True)
    class Result:  # the DenseResult fields scaled() touches
        cloud: PointCloud
        sigma_z: np.ndarray
        sigma_z_disparity: np.ndarray

    c = PointCloud(np.zeros((3, 3)), np.full(3, 0.02), np.full(3, 0.04))
    r = Result(c, np.full(3, 0.03), np.full(3, 0.02))
    (s,) = scaled([r], 2.5)
    assert np.allclose(s.cloud.sigma, 0.05) and np.allclose(s.sigma_z, 0.075)
    assert np.array_equal(s.sigma_z_disparity, r.sigma_z_disparity)
    assert np.array_equal(s.cloud.xyz, c.xyz)
    assert scaled([r], 1.0)[0] is r


def test_offset_and_tilt_between_pairs_are_not_noise() -> None:
    rng = np.random.default_rng(4)
    base = pair_sigma_scale(*_flight(np.random.default_rng(4), sigma=0.03), CELL)["scale"]
    clouds = [_pair(rng, 2.0 * k, 0.05, 0.02, 0.03, offset=0.3 * (-1) ** k,
                    tilt_deg=0.5 * k) for k in range(5)]
    out = pair_sigma_scale(clouds, [(f"p{k}", f"p{k + 1}") for k in range(5)], CELL)
    assert out["scale"] == pytest.approx(base, rel=0.08)


def test_honest_or_pessimistic_sigma_is_kept() -> None:
    rng = np.random.default_rng(5)
    # claimed 0.5 m a point = 0.1 m a cell, against a true 0.05 m
    out = pair_sigma_scale(*_flight(rng, sigma=0.5), CELL)
    assert out["ratio_median"] < 1.0 and out["scale"] == 1.0


def test_too_little_overlap_leaves_sigma_alone() -> None:
    rng = np.random.default_rng(6)
    clouds = [_pair(rng, 30.0 * k, 0.05, 0.02, 0.03) for k in range(3)]  # no overlap
    out = pair_sigma_scale(clouds, [("a", "b"), ("c", "d"), ("e", "f")], CELL)
    assert out["scale"] == 1.0 and out["compared"] == 0 and "no two pairs" in out["why"]


def test_bad_input() -> None:
    rng = np.random.default_rng(7)
    clouds, photos = _flight(rng, sigma=0.03)
    with pytest.raises(ValueError, match="5 clouds but 4 photo pairs"):
        pair_sigma_scale(clouds, photos[:4], CELL)
    with pytest.raises(ValueError, match="cell_m must be > 0"):
        pair_sigma_scale(clouds, photos, 0.0)
