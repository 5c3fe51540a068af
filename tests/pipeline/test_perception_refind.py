"""An emergency look at a fall-back re-finds it on the images of the check that saw it
(LivePerception on rendered rig frames of a rocky scene, the estimate drifting between)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lorna_geo.config import LornaConfig
from lorna_geo.core.lander import load_lander
from lorna_geo.core.poses import nadir_wTc
from lorna_geo.flight.perception import DetectionRequest
from lorna_geo.flight.site_manager import LandingSiteManager
from lorna_geo.pipeline.perception import LivePerception
from lorna_geo.sim.render import default_camera, stereo_camera
from lorna_geo.sim.scenarios import build_terrain, load_scenario, make_renderer


def _perception(seed: int) -> tuple[LivePerception, LandingSiteManager, object]:
    scn = load_scenario("rocky")
    ter = build_terrain(scn, seed, size_m=30.0)
    ren = make_renderer(scn, ter)
    rng = np.random.default_rng(seed)
    cfg = LornaConfig()
    sites = LandingSiteManager()
    p = LivePerception(
        default_camera(), stereo_camera(), lambda cam, T: ren.render(cam, T, rng).image,
        lambda cam, T: tuple(f.image for f in ren.render_stereo(cam, T, rng)),  # type: ignore[misc]
        load_lander(scn.lander), sites, cfg.map, cfg.sfm, cfg.lsd, cfg.runner,
        np.random.default_rng(seed + 1), (0.0, 0.0))
    return p, sites, ter


def _serve(p: LivePerception, t: float, purpose: str, true_xy: tuple[float, float],
           offset: tuple[float, float], ground_z: float, target: tuple[float, float, float] | None,
           dz: float = 0.0):
    """One request served with the vehicle truly over ``true_xy`` at the verification
    altitude, its estimate ``offset`` (m, world xy) and ``dz`` (m, up) off the truth."""
    T = nadir_wTc([true_xy[0], true_xy[1], ground_z + p.verify_altitude_m], yaw=0.3)
    E = T.copy()
    E[:2, 3] += offset
    E[2, 3] += dz
    p.request_detection(DetectionRequest(purpose, tuple(E[:3, 3]), target,  # type: ignore[arg-type]
                                         p.verify_altitude_m, t))
    p.service(t, T, E, p.verify_altitude_m)
    return p.poll_detection()


@pytest.mark.parametrize(("seed", "o2"), [(3, (1.1, 0.4)), (4, (2.0, 1.6))])
def test_emergency_look_at_a_fallback_re_finds_the_spot_after_a_drift(seed: int, o2) -> None:
    """The estimate's offset is o1 at the check and o2 at the re-look: 1.0 m and 2.5 m of
    drift in between (the second beyond what phase correlation re-finds)."""
    p, sites, ter = _perception(seed)
    g = float(ter.dem.sample(np.array([0.0]), np.array([0.0]))[0])
    o1 = (0.3, -0.2)
    # the site's mapped height is 1.5 m off (mapped from cruise altitude)
    _serve(p, 0.0, "verify", (0.0, 0.0), o1, g, (o1[0], o1[1], g + 1.5))
    fb = sites.fallbacks[-1]
    fb_true = (fb.position[0] - o1[0], fb.position[1] - o1[1])
    # the vehicle flies to the fall-back in the estimate's frame of now: the drift off it
    over = (fb.position[0] - o2[0], fb.position[1] - o2[1])
    # and the estimate has drifted 0.4 m up since: the rangefinder puts the camera right
    res = _serve(p, 20.0, "emergency", over, o2, g, fb.position, dz=0.4)
    if res and math.isnan(res[0].roughness_m):
        # re-found, its footprint out of view: perception says where it is; from over it
        # (the vehicle flies there in the estimate's frame) the next look judges it
        assert p.log.emergency_looks[-1]["out_of_view"]
        over = (res[0].position[0] - o2[0], res[0].position[1] - o2[1])
        res = _serve(p, 30.0, "emergency", over, o2, g, res[0].position, dz=0.4)
    look = p.log.emergency_looks[-1]
    assert res and look["refound"]
    spot_true = (res[0].position[0] - o2[0], res[0].position[1] - o2[1])
    assert math.dist(spot_true, fb_true) <= p.cfg.refind_radius_m + 0.05
    assert math.dist(look["true_xy"], spot_true) < 0.05  # the log scores the same point
    reg = p.log.registrations[-1]
    assert reg["matched"] and math.dist(reg["delta_xy"], reg["true_delta_xy"]) < 0.05
    assert math.isfinite(res[0].roughness_m)  # read again (its first read was the least
    # rough of a whole view, so the second one is often rougher: ConfirmFallback decides)
    # a target that is no registered fall-back: an ordinary look at the whole view
    below = _serve(p, 50.0, "emergency", over, o2, g, (fb.position[0] + 3.0, fb.position[1], g))
    assert not p.log.emergency_looks[-1]["refound"]
    # its spot keeps that look's image: flown back to after 0.6 m more drift, it is re-found
    below_true = (below[0].position[0] - o2[0], below[0].position[1] - o2[1])
    o3 = (o2[0] - 0.5, o2[1] + 0.3)
    back = _serve(p, 70.0, "emergency", (below[0].position[0] - o3[0], below[0].position[1] - o3[1]),
                  o3, g, below[0].position)
    assert p.log.emergency_looks[-1]["refound"]
    assert math.dist((back[0].position[0] - o3[0], back[0].position[1] - o3[1]), below_true) \
        <= p.cfg.refind_radius_m + 0.05
