"""Multi-view height field and site check, on views rendered by the simulator's ray caster
of a flat textured plain with one rock of known size."""

from __future__ import annotations

import numpy as np
import pytest

from lorna_geo.core.dem import Dem
from lorna_geo.core.lander import Lander
from lorna_geo.core.landing_site import LandingSite
from lorna_geo.core.poses import nadir_wTc
from lorna_geo.lsd.hazards import exact_roughness_at
from lorna_geo.sfm.config import MultiViewConfig
from lorna_geo.sfm.multiview import MultiViewSiteCheck, height_field
from lorna_geo.sim.render import Renderer, default_camera
from lorna_geo.sim.terrain import Terrain, spectral_noise

ROCK_XY = (0.0, 0.0)
ROCK_D, ROCK_H = 0.24, 0.10  # at 15 m: 8 px wide; 0.10 m is the lander's roughness limit
ALT = 15.0


@pytest.fixture(scope="module")
def scene() -> dict:
    rng = np.random.default_rng(7)
    res, n = 0.04, 600  # 24 m square
    x0 = y0 = -n * res / 2
    h = np.zeros((n, n), np.float32)
    c = (np.arange(n) + 0.5) * res + x0
    X, Y = np.meshgrid(c, c)
    r = np.hypot(X - ROCK_XY[0], Y - ROCK_XY[1]) / (ROCK_D / 2)
    h[r < 1] = (ROCK_H * np.sqrt(1 - r[r < 1] ** 2)).astype(np.float32)
    a = spectral_noise((n, n), 1.2, rng)
    albedo = (0.25 + 0.1 * (a - a.mean()) / a.std()).clip(0.05, 0.6).astype(np.float32)
    ren = Renderer(Terrain(Dem(h, x0, y0, res), albedo))
    cam = default_camera()
    wTcs = [nadir_wTc([x, -1.0, ALT]) for x in np.arange(-6.0, 6.01, 1.5)]
    imgs = [ren.render(cam, T, rng).image for T in wTcs]
    return {"imgs": imgs, "wTcs": wTcs, "cam": cam}


def _patch(c: tuple[float, float], half: float = 1.3, cell: float = 0.015
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    k = int(half / cell)
    x = c[0] + np.arange(-k, k + 1) * cell
    y = c[1] + np.arange(-k, k + 1) * cell
    return x, y, np.zeros((len(y), len(x)))


def _site(x: float, y: float) -> LandingSite:
    return LandingSite(position=(x, y, 0.0), size_m=1.0, roughness_m=0.0, slope_deg=0.0,
                       uncertainty_m=0.01, obstacle_altitude_m=0.0, p_safe=1.0, layer=0,
                       detection_altitude_m=ALT, timestamp=0.0)


def _flat_dem() -> Dem:
    n = 240
    return Dem(np.zeros((n, n), np.float32), -12.0, -12.0, 0.1,
               np.full((n, n), 0.01, np.float32), np.ones((n, n), bool))


def test_height_field_reads_the_rock_and_flat_ground(scene: dict) -> None:
    x, y, base = _patch(ROCK_XY)
    hf = height_field(scene["imgs"], scene["wTcs"], scene["cam"], x, y, base)
    assert hf.n_views == 9
    X, Y = np.meshgrid(x, y)
    r = np.hypot(X - ROCK_XY[0], Y - ROCK_XY[1])
    far = r > 0.5
    assert np.sqrt(np.mean(hf.z[far] ** 2)) < 0.01  # flat ground: under 1 cm RMS
    relief = hf.z[r < ROCK_D / 2].max() - np.median(hf.z[far])
    assert 0.6 * ROCK_H < relief < 1.3 * ROCK_H


def test_alignment_absorbs_pose_shifts(scene: dict) -> None:
    # 2 cm of horizontal error per view is 0.7 px at 15 m: without registration the views
    # disagree on flat ground; with it the field is as good as with the true poses
    rng = np.random.default_rng(3)
    bad = [T.copy() for T in scene["wTcs"]]
    for T in bad:
        T[:2, 3] += rng.normal(0, 0.02, 2)
    x, y, base = _patch((3.0, 1.0))
    rms = {}
    for it in (0, 2):
        hf = height_field(scene["imgs"], bad, scene["cam"], x, y, base,
                          MultiViewConfig(align_iterations=it))
        z = hf.z - np.median(hf.z)
        rms[it] = float(np.sqrt(np.mean(z ** 2)))
    assert rms[2] < 0.01
    assert rms[0] > 2 * rms[2]


def test_site_check_rejects_the_rock_and_keeps_flat_ground(scene: dict) -> None:
    lander = Lander()
    chk = MultiViewSiteCheck(scene["imgs"], scene["wTcs"], scene["cam"], lander,
                             MultiViewConfig(retention=0.5))
    dem = _flat_dem()
    near, far = _site(0.55, 0.25), _site(4.05, 1.05)
    assert not chk(near, dem)
    assert chk(far, dem)
    (_, c_near), (_, c_far) = chk.checks
    assert c_near.roughness_m is not None and c_near.roughness_m > 0.05
    assert "multi-view roughness" in c_near.reason
    assert c_far.roughness_m is not None and c_far.roughness_m < 0.03


def test_site_seen_by_too_few_views_is_dropped_or_kept_with_a_reason(scene: dict) -> None:
    chk = MultiViewSiteCheck(scene["imgs"][:2], scene["wTcs"][:2], scene["cam"], Lander())
    assert not chk(_site(0.55, 0.25), _flat_dem())
    assert chk.checks[0][1].roughness_m is None
    assert chk.checks[0][1].reason == "2 views see the site (< 5): dropped unchecked"
    keep = MultiViewSiteCheck(scene["imgs"][:2], scene["wTcs"][:2], scene["cam"], Lander(),
                              MultiViewConfig(keep_undecided=True))
    assert keep(_site(0.55, 0.25), _flat_dem())
    assert keep.checks[0][1].reason.endswith("kept as mapped")


def test_envelope_roughness_of_a_tilted_plane_with_a_spike() -> None:
    # the check reads roughness with the detector's exact_roughness_at on a local Dem
    x = np.arange(-1.0, 1.01, 0.1)
    X, Y = np.meshgrid(x, x)
    z = 0.05 * X - 0.02 * Y
    dem = Dem(z.astype(np.float64), -1.05, -1.05, 0.1)
    rough, slope, _ = exact_roughness_at(dem, Lander(), 10, 10)
    assert abs(rough) < 1e-9
    assert slope == pytest.approx(np.degrees(np.arctan(np.hypot(0.05, 0.02))), abs=1e-6)
    z[10, 12] += 0.2
    rough, _, _ = exact_roughness_at(Dem(z, -1.05, -1.05, 0.1), Lander(), 10, 10)
    assert 0.18 < rough < 0.2


def test_bad_input_is_named(scene: dict) -> None:
    x, y, base = _patch(ROCK_XY, half=0.3)
    with pytest.raises(ValueError, match="base must be"):
        height_field(scene["imgs"], scene["wTcs"], scene["cam"], x, y, base[:-1])
    with pytest.raises(ValueError, match="finite"):
        height_field(scene["imgs"], scene["wTcs"], scene["cam"], x, y, np.full_like(base, np.nan))
    with pytest.raises(ValueError, match="images but"):
        height_field(scene["imgs"][:3], scene["wTcs"], scene["cam"], x, y, base)
    for bad in ({"window_cells": 4}, {"min_offset_m": 0.1}, {"retention": 0.0},
                {"min_views": 1}, {"median_cells": 4}, {"align_iterations": -1}):
        with pytest.raises(ValueError, match="multiview"):
            MultiViewConfig(**bad)
