"""Terrain-relative drift measurement on rendered rig images (lorna_geo.pipeline.relnav)."""

import numpy as np
import pytest

from lorna_geo.core.poses import nadir_wTc, rot_z
from lorna_geo.pipeline.relnav import ground_shift, ground_shift_matched
from lorna_geo.sim.render import stereo_camera
from lorna_geo.sim.scenarios import build_terrain, load_scenario, make_renderer


@pytest.fixture(scope="module")
def scene():
    scn = load_scenario("rocky")
    ter = build_terrain(scn, 2, size_m=20.0)
    ren = make_renderer(scn, ter)
    g = float(ter.dem.sample(np.array([1.0]), np.array([2.0]))[0])
    return ren, stereo_camera(), g


@pytest.mark.parametrize(("off", "move", "yaw_drift", "dz"), [
    ((0.15, -0.08), (0.10, 0.0), 0.0, 0.0),
    ((-0.30, 0.20), (0.05, 0.10), 0.01, -0.8),  # descending, with a little yaw drift
    ((0.0, 0.0), (0.30, -0.20), 0.0, -1.0),     # the vehicle moved, the estimate did not drift
    # an emergency re-look at a fall-back: a metre of drift since the check that saw it,
    # and the view centred on the fall-back, 1.8 m off the reference's centre
    ((0.80, -0.60), (1.50, 1.00), 0.01, 0.0),
])
def test_ground_shift_measures_the_drift_since_the_reference(scene, off, move, yaw_drift, dz) -> None:
    ren, cam, g = scene
    rng = np.random.default_rng(0)
    T_ref = nadir_wTc([1.0, 2.0, g + 2.5], yaw=0.4)  # estimate = truth at the reference
    ref = ren.render(cam, T_ref, rng).image
    T_cur = nadir_wTc([1.0 + move[0], 2.0 + move[1], g + 2.5 + dz], yaw=0.5)
    cur = ren.render(cam, T_cur, rng).image
    est = T_cur.copy()
    est[:2, 3] += off
    est[:3, :3] = rot_z(yaw_drift) @ est[:3, :3]
    s = ground_shift(cam, ref, T_ref, cur, est, g)
    assert s.ok
    np.testing.assert_allclose(s.delta_xy, off, atol=0.015)


def test_ground_shift_rejects_unrelated_or_mismatched_images(scene) -> None:
    ren, cam, g = scene
    rng = np.random.default_rng(1)
    T = nadir_wTc([1.0, 2.0, g + 2.5])
    img = ren.render(cam, T, rng).image
    far = ren.render(cam, nadir_wTc([-6.0, -5.0, g + 2.5]), rng).image  # other ground
    assert not ground_shift(cam, img, T, far, T, g, min_response=0.3).ok
    with pytest.raises(ValueError, match="grey images of one shape"):
        ground_shift(cam, img, T, img[:100], T, g)


@pytest.mark.parametrize(("off", "move"), [
    ((0.80, -0.60), (1.50, 1.00)),
    ((2.00, -2.00), (1.00, 1.00)),  # 2.8 m of drift: the views overlap by about half
])
def test_matched_ground_shift_re_acquires_an_old_reference(scene, off, move) -> None:
    """An emergency re-look at a fall-back, metres of drift after the check that saw it,
    from 2.5 m over a reference taken at 1.7 m: SIFT matches on the ground plane measure
    the drift to centimetres, where phase correlation finds no peak beyond ≈ 2 m."""
    ren, cam, g = scene
    rng = np.random.default_rng(2)
    T_ref = nadir_wTc([1.0, 2.0, g + 1.7], yaw=0.4)
    ref = ren.render(cam, T_ref, rng).image
    T_cur = nadir_wTc([1.0 + move[0], 2.0 + move[1], g + 2.5], yaw=0.5)
    cur = ren.render(cam, T_cur, rng).image
    est = T_cur.copy()
    est[:2, 3] += off
    est[:3, :3] = rot_z(0.02) @ est[:3, :3]
    s = ground_shift_matched(cam, ref, T_ref, cur, est, g)
    assert s.ok and s.response > 0.5
    np.testing.assert_allclose(s.delta_xy, off, atol=0.03)
    far = ren.render(cam, nadir_wTc([-6.0, -5.0, g + 2.5]), rng).image  # other ground
    assert not ground_shift_matched(cam, ref, T_ref, far, est, g).ok


def test_matched_ground_shift_fits_the_yaw_drift_too(scene) -> None:
    """Minutes after the reference the estimate's yaw has drifted by degrees as well: the
    fitted rotation + translation gives the displacement at the spot itself (here 3°)."""
    ren, cam, g = scene
    rng = np.random.default_rng(3)
    T_ref = nadir_wTc([1.0, 2.0, g + 1.7], yaw=0.4)
    ref = ren.render(cam, T_ref, rng).image
    T_cur = nadir_wTc([2.0, 3.0, g + 2.5], yaw=0.5)
    cur = ren.render(cam, T_cur, rng).image
    off, dpsi = np.array([-1.55, 1.60]), np.radians(3.0)
    est = T_cur.copy()
    est[:2, 3] += off
    est[:3, :3] = rot_z(dpsi) @ est[:3, :3]
    spot = np.array([1.5, 2.5])
    c, s = np.cos(dpsi), np.sin(dpsi)
    truth = off + (np.array([[c, -s], [s, c]]) - np.eye(2)) @ (spot - T_cur[:2, 3])
    m = ground_shift_matched(cam, ref, T_ref, cur, est, g, at_xy=(1.5, 2.5))
    assert m.ok and m.response > 0.8
    np.testing.assert_allclose(m.delta_xy, truth, atol=0.03)
