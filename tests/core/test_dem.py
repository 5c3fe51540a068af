import numpy as np
import pytest

from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import DatasetError


def test_cell_convention_and_sampling():
    h = np.add.outer(np.arange(4.0), 10 * np.arange(5.0))  # h[i, j] = i + 10 j
    dem = Dem(h, x0=100.0, y0=200.0, resolution=0.5)
    xs, ys = dem.cell_centers()
    assert xs[0] == 100.25 and ys[0] == 200.25
    i, j = dem.world_to_cell(100.25 + 0.5 * 2, 200.25 + 0.5 * 1)
    assert (int(i), int(j)) == (1, 2)
    # bilinear on a plane is exact: height = (y - y0 - .25)/.5 + 10 (x - x0 - .25)/.5
    assert dem.sample(100.5, 200.5) == pytest.approx(0.5 + 5.0)
    assert np.isnan(dem.sample(0.0, 0.0))
    assert dem.extent == (100.0, 102.5, 200.0, 202.0)


def test_npz_round_trip_and_errors(tmp_path):
    h = np.random.default_rng(0).normal(size=(6, 7)).astype(np.float32)
    dem = Dem(h, 1, 2, 0.1, sigma=np.ones_like(h), observed=h > 0, safe=h > 0.5)
    dem.save_npz(tmp_path / "dem.npz")
    back = Dem.load_npz(tmp_path / "dem.npz")
    np.testing.assert_array_equal(back.height, h)
    np.testing.assert_array_equal(back.safe, h > 0.5)
    assert (back.x0, back.y0, back.resolution) == (1.0, 2.0, 0.1)
    np.savez(tmp_path / "bad.npz", height=h)
    with pytest.raises(DatasetError, match=r"bad.npz \[x0\]"):
        Dem.load_npz(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="sigma has shape"):
        Dem(h, 0, 0, 0.1, sigma=np.ones((2, 2)))


def test_crop_keeps_the_grid():
    h = np.add.outer(np.arange(10.0), 100 * np.arange(12.0))
    dem = Dem(h, 0.0, 0.0, 1.0, safe=h > 300)
    c = dem.crop(2.0, 5.0, 3.0, 4.9)
    assert c.shape == (2, 3) and (c.x0, c.y0) == (2.0, 3.0)
    np.testing.assert_array_equal(c.height, h[3:5, 2:5])
    np.testing.assert_array_equal(c.safe, h[3:5, 2:5] > 300)
    with pytest.raises(ValueError, match="outside"):
        dem.crop(50, 60, 0, 1)


def test_sample_scalar_equals_vector_and_holds_edges():
    rng = np.random.default_rng(1)
    dem = Dem(rng.normal(size=(7, 9)).astype(np.float32), -1.0, 2.0, 0.5)
    xs, ys = rng.uniform(-1.2, 3.7, 300), rng.uniform(1.8, 5.7, 300)
    v = dem.sample(xs, ys)
    for x, y, want in zip(xs, ys, v, strict=True):
        got = float(dem.sample(float(x), float(y)))
        assert (np.isnan(got) and np.isnan(want)) or abs(got - want) < 1e-12
    # outer half cell holds the edge cell's value; beyond the extent is unknown
    assert float(dem.sample(-0.9, 2.1)) == pytest.approx(float(dem.height[0, 0]))
    assert np.isnan(dem.sample(-1.01, 3.0))
