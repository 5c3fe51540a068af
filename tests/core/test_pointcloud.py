import numpy as np
import pytest

from lorna_geo.core.pointcloud import PointCloud


def test_shapes_are_validated():
    with pytest.raises(ValueError, match=r"xyz must have shape \(N, 3\)"):
        PointCloud(np.zeros((4, 2)), np.ones(4), np.ones(4))
    with pytest.raises(ValueError, match="sigma must have shape"):
        PointCloud(np.zeros((4, 3)), np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="footprint must have shape"):
        PointCloud(np.zeros((4, 3)), np.ones(4), np.ones(5))
    with pytest.raises(ValueError, match="colour"):
        PointCloud(np.zeros((4, 3)), np.ones(4), np.ones(4), colour=np.zeros((3, 3)))


def test_non_finite_points_are_rejected_or_dropped():
    xyz = np.zeros((5, 3))
    xyz[1, 2] = np.nan
    sigma = np.array([0.1, 0.1, -1.0, np.inf, 0.1])
    with pytest.raises(ValueError, match="3 of 5 invalid"):
        PointCloud(xyz, sigma, np.ones(5))
    cloud, dropped = PointCloud.from_arrays(xyz, sigma, np.ones(5))
    assert dropped == 3 and len(cloud) == 2


def test_select_and_concatenate():
    a = PointCloud(np.arange(12.0).reshape(4, 3), np.full(4, 0.1), np.full(4, 0.05))
    b = a.select([0, 2])
    c = PointCloud.concatenate([a, b])
    assert len(c) == 6
    np.testing.assert_array_equal(c.xyz[4:], a.xyz[[0, 2]])
