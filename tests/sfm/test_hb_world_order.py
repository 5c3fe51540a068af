"""The map's world-order read-out by block copies (a hot path of the auto profile's big
layers) must give what the straightforward rotated-index formulation gives, bit for bit."""

from __future__ import annotations

import numpy as np

from lorna_geo.map.config import MapConfig
from lorna_geo.map.multires import MultiResMap


def _index_world_order(a: np.ndarray, o_r: int, o_c: int) -> np.ndarray:
    n = a.shape[0]
    return a[(o_r + np.arange(n)) % n][:, (o_c + np.arange(n)) % n]


def test_world_order_equals_the_rotated_index_formulation() -> None:
    rng = np.random.default_rng(3)
    m = MultiResMap(MapConfig(), center_xy=(0.0, 0.0))
    for _ in range(60):
        k = int(rng.integers(0, m.n_layers))
        n = m.sizes[k]
        # any window origin, also past a whole turn and negative (the map scrolls)
        m._set_origin(rng.integers(-5 * n, 5 * n, 2) << (m.n_layers - 1 - k))
        o_r, o_c = m.layer_origin(k)
        for a in (rng.random((n, n)), rng.random((n, n)) > 0.5,
                  rng.integers(0, 9, (n, n)).astype(np.int32)):
            got = m._world_order(a, k)
            want = _index_world_order(a, o_r, o_c)
            assert got.dtype == a.dtype and got.flags.c_contiguous
            assert np.array_equal(got, want)


def test_a_shifted_windows_layers_read_the_same_cells() -> None:
    """Two windows a whole number of coarsest cells apart hold their cells at different
    places of the circular buffer; read out in world order, the cells both windows cover
    have the same heights, σ and observed flags."""
    rng = np.random.default_rng(8)
    cfg = MapConfig(size_m=16.0)
    a = MultiResMap(cfg, center_xy=(0.0, 0.0))
    step = a.resolutions[0]
    b = MultiResMap(cfg, center_xy=(3 * step, -2 * step))
    pts = np.column_stack([rng.uniform(-4, 4, 6000), rng.uniform(-4, 4, 6000),
                           rng.normal(0, 0.05, 6000)])
    for m in (a, b):
        m.fuse_arrays(pts, 0.02, 0.01, 0.0)
    for k in range(a.n_layers):
        da, db = a.layer_dem(k), b.layer_dem(k)
        r = da.resolution
        di, dj = round((db.y0 - da.y0) / r), round((db.x0 - da.x0) / r)
        assert (di, dj) != (0, 0) and np.isclose(db.x0 - da.x0, dj * r)
        n = da.shape[0]
        ia, ib = slice(max(di, 0), n + min(di, 0)), slice(max(-di, 0), n - max(di, 0))
        ja, jb = slice(max(dj, 0), n + min(dj, 0)), slice(max(-dj, 0), n - max(dj, 0))
        for f in ("height", "sigma", "observed"):
            x, y = getattr(da, f)[ia, ja], getattr(db, f)[ib, jb]
            assert np.array_equal(x, y, equal_nan=True), (k, f)
        assert da.observed[ia, ja].any()
