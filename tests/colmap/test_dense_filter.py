"""A photo pair's points far below the sparse points' ground are dropped (false matches
SGBM's smoothness carries along low-texture rows); ground, shallow dips and everything
above it (trees, buildings) stay."""

from __future__ import annotations

import numpy as np

from lorna_geo.colmap.nadir import BELOW_GROUND_MIN_M, SPARSE_GROUND_CELL_M, drop_below_sparse_ground
from lorna_geo.core.pointcloud import PointCloud
from lorna_geo.sfm.dense import DenseResult
from lorna_geo.sfm.sweep import BaseSurface


def _result(xyz: np.ndarray, depth: np.ndarray) -> DenseResult:
    n = len(xyz)
    return DenseResult(cloud=PointCloud(xyz, np.full(n, 0.05), depth / 1000.0), ref=0,
                       points_cam=np.column_stack([xyz[:, :2], depth]), depth=depth,
                       sigma_z=np.full(n, 0.05), sigma_z_disparity=np.full(n, 0.05),
                       baseline_m=20.0, focal_px=1000.0, disparity=np.zeros((2, 2), np.float32),
                       n_candidates=n, seconds=0.0)


def test_points_far_below_the_sparse_ground_go_and_the_rest_stay(rng: np.random.Generator) -> None:
    # a field tilted 2° at z ≈ -70, seen from 66 m; sparse points on it with 0.3 m noise
    def ground(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return -70.0 + np.tan(np.radians(2.0)) * x

    sx, sy = rng.uniform(-100, 100, 3000), rng.uniform(-100, 100, 3000)
    surface = BaseSurface.from_points(np.column_stack([sx, sy, ground(sx, sy)
                                                       + rng.normal(0, 0.3, 3000)]),
                                      SPARSE_GROUND_CELL_M)
    x, y = rng.uniform(-90, 90, 20000), rng.uniform(-90, 90, 20000)
    kind = rng.choice(4, 20000, p=[0.85, 0.05, 0.05, 0.05])
    # 0 ground, 1 a stripe 25 m too deep, 2 trees 12 m up, 3 a dip 2 m deep
    z = ground(x, y) + np.select([kind == 1, kind == 2, kind == 3], [-25.0, 12.0, -2.0], 0.0)
    depth = 66.0 - (z - ground(x, y))
    out, n = drop_below_sparse_ground(_result(np.column_stack([x, y, z]), depth), surface)
    assert n == int((kind == 1).sum())
    kept = np.isin(np.column_stack([x, y, z]).view([("", float)] * 3).ravel(),
                   out.cloud.xyz.view([("", float)] * 3).ravel())
    np.testing.assert_array_equal(kept, kind != 1)
    assert len(out.depth) == len(out.cloud) == len(out.sigma_z) == len(out.points_cam)
    assert BELOW_GROUND_MIN_M <= 0.1 * 66.0  # the dip is within both bounds
    # nothing to drop: the same object back
    same = _result(np.column_stack([x, y, ground(x, y)]), np.full(20000, 66.0))
    back, n0 = drop_below_sparse_ground(same, surface)
    assert n0 == 0 and back is same
