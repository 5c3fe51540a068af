"""Exact ground truth: rock footprint, tilted planes, NaN/border rule, brute-force plane fit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lorna_geo.core.dem import Dem
from lorna_geo.core.lander import Lander, load_lander
from lorna_geo.sim.ground_truth import dem_with_safe, disk_offsets, hazard_maps

RES = 0.1


def plane_dem(slope_deg: float, azimuth_deg: float = 30.0, n: int = 80, res: float = RES) -> Dem:
    x = (np.arange(n) + 0.5) * res
    g = math.tan(math.radians(slope_deg))
    a = math.radians(azimuth_deg)
    h = g * (math.cos(a) * x[None, :] + math.sin(a) * x[:, None])
    return Dem(h.astype(np.float64), -n * res / 2, -n * res / 2, res)


@pytest.mark.parametrize("r_rock", [0.3, 0.55])
def test_flat_topped_rock_unsafe_exactly_within_footprint_plus_radius(r_rock):
    lander = load_lander("default")
    R = lander.footprint_radius_m
    n = 100
    h = np.zeros((n, n))
    xc = (np.arange(n) + 0.5) * RES
    X, Y = np.meshgrid(xc, xc)
    cx = cy = 5.03
    d_rock = np.hypot(X - cx, Y - cy)
    h[d_rock <= r_rock] = 0.3  # flat top, vertical sides
    hz = hazard_maps(Dem(h, 0.0, 0.0, RES), lander)
    m = int(R / RES)
    interior = np.zeros((n, n), bool)
    interior[m:n - m, m:n - m] = True
    assert not hz.safe[~interior].any()  # footprint leaves the DEM → unsafe
    near = d_rock < R + r_rock - RES
    far = d_rock > R + r_rock + RES
    assert not hz.safe[interior & near].any()
    assert hz.safe[interior & far].all()
    band = interior & ~near & ~far
    assert band.any()
    assert np.nanmax(hz.roughness_m[interior & near]) <= 0.3


def test_12_degree_plane_all_unsafe_8_degree_all_safe():
    lander = load_lander("default")
    assert lander.max_slope_deg == 10.0
    steep = hazard_maps(plane_dem(12.0), lander)
    gentle = hazard_maps(plane_dem(8.0), lander)
    assert not steep.safe.any()
    m = int(lander.footprint_radius_m / RES)
    inner = (slice(m, -m), slice(m, -m))
    assert gentle.safe[inner].all()
    assert np.allclose(gentle.slope_deg[inner], 8.0, atol=1e-4)
    assert np.allclose(steep.slope_deg[inner], 12.0, atol=1e-4)
    assert np.nanmax(np.abs(gentle.roughness_m)) < 1e-6


@settings(max_examples=25, deadline=None)
@given(slope=st.floats(0.0, 40.0), az=st.floats(0.0, 360.0), radius=st.floats(0.25, 0.8))
def test_any_plane_slope_recovered_and_smooth(slope, az, radius):
    lander = Lander(footprint_radius_m=radius)
    hz = hazard_maps(plane_dem(slope, az, n=24), lander)
    ok = np.isfinite(hz.slope_deg)
    assert ok.any()
    assert np.allclose(hz.slope_deg[ok], slope, atol=1e-3)
    assert np.all(np.abs(hz.roughness_m[ok]) < 1e-6)


def test_plane_fit_matches_brute_force_least_squares():
    rng = np.random.default_rng(0)
    n = 40
    h = rng.normal(0, 0.1, (n, n)).cumsum(axis=0) * 0.2 + rng.normal(0, 0.02, (n, n))
    dem = Dem(h, 0.0, 0.0, RES)
    lander = Lander(footprint_radius_m=0.7)
    hz = hazard_maps(dem, lander)
    di, dj = disk_offsets(0.7, RES)
    for i, j in [(10, 10), (20, 25), (29, 12)]:
        z = h[i + di, j + dj]
        A = np.stack([np.ones_like(z), dj * RES, di * RES], axis=1)
        coef, *_ = np.linalg.lstsq(A, z, rcond=None)
        slope = math.degrees(math.atan(math.hypot(coef[1], coef[2])))
        rough = float(np.max(z - A @ coef))
        assert hz.slope_deg[i, j] == pytest.approx(slope, abs=1e-4)
        assert hz.roughness_m[i, j] == pytest.approx(rough, abs=1e-5)


def test_single_spike_roughness_analytic():
    n = 50
    h = np.zeros((n, n))
    h[25, 25] = 0.5
    lander = Lander(footprint_radius_m=1.0)
    hz = hazard_maps(Dem(h, 0, 0, RES), lander)
    k = len(disk_offsets(1.0, RES)[0])
    # At the spike's own cell the plane is level at 0.5/k: roughness 0.5·(1 − 1/k).
    assert hz.roughness_m[25, 25] == pytest.approx(0.5 * (1 - 1 / k), rel=1e-6)
    assert k == 317  # cell centres within 10 cells (boundary included)


def test_nan_cells_make_their_footprints_unsafe():
    n = 60
    h = np.zeros((n, n))
    h[30, 30] = np.nan
    lander = Lander(footprint_radius_m=1.0)
    hz = hazard_maps(Dem(h, 0, 0, RES), lander)
    ii, jj = np.mgrid[0:n, 0:n]
    d = np.hypot(ii - 30, jj - 30) * RES
    interior = (ii >= 10) & (ii < n - 10) & (jj >= 10) & (jj < n - 10)
    assert not hz.safe[d <= 1.0 + 1e-9].any()
    assert hz.safe[interior & (d > 1.0 + 1e-9)].all()
    assert np.isnan(hz.slope_deg[30, 30])


def test_dem_with_safe_and_tiny_dem():
    dem = plane_dem(3.0, n=30)
    d2, hz = dem_with_safe(dem, load_lander("default"))
    assert d2.safe is not None and np.array_equal(d2.safe, hz.safe)
    tiny = hazard_maps(plane_dem(0.0, n=10), load_lander("default"))
    assert not tiny.safe.any() and np.isnan(tiny.slope_deg).all()


def test_terrain_with_safe_fills_dem_safe():
    from lorna_geo.sim.ground_truth import terrain_with_safe
    from lorna_geo.sim.terrain import TerrainConfig, generate_terrain

    t = generate_terrain(TerrainConfig(size_m=12.0, resolution_m=0.1, rock_abundance_k=0.1),
                         np.random.default_rng(0))
    t2, hz = terrain_with_safe(t, load_lander("default"))
    assert t.dem.safe is None and t2.dem.safe is not None and np.array_equal(t2.dem.safe, hz.safe)
    assert t2.albedo is t.albedo and len(t2.rocks) == len(t.rocks)
