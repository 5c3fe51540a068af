"""The live perception's emergency look (LivePerception on rendered rig frames) over
ground steeper than the lander's limit: no spot, and the least steep place as a "no spot"
answer (infinite roughness, p_safe 0) that the emergency tree looks around from and, at
the last, lands on; over ground within the limit, a spot as before."""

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

LANDER = load_lander("default")


@pytest.mark.parametrize("tilt_deg", [16.0, 4.0])
def test_emergency_look_over_a_slope_says_no_spot_and_where_it_is_least_steep(tilt_deg: float) -> None:
    scn = load_scenario("flat", overrides={"terrain": {"tilt_deg": tilt_deg}})
    ter = build_terrain(scn, 0, size_m=24.0)
    ren = make_renderer(scn, ter)
    rng = np.random.default_rng(0)
    cfg = LornaConfig()
    sites = LandingSiteManager()
    p = LivePerception(
        default_camera(), stereo_camera(), lambda cam, T: ren.render(cam, T, rng).image,
        lambda cam, T: tuple(f.image for f in ren.render_stereo(cam, T, rng)),  # type: ignore[misc]
        LANDER, sites, cfg.map, cfg.sfm, cfg.lsd, cfg.runner, np.random.default_rng(1), (0.0, 0.0))
    g = float(ter.dem.sample(np.array([0.0]), np.array([0.0]))[0])
    T = nadir_wTc([0.0, 0.0, g + p.verify_altitude_m], yaw=0.3)
    p.request_detection(DetectionRequest("emergency", tuple(T[:3, 3]), None,  # type: ignore[arg-type]
                                         p.verify_altitude_m, 0.0))
    p.service(0.0, T, T, p.verify_altitude_m)
    got = p.poll_detection()
    assert got is not None and len(got) == 1
    s = got[0]
    look = p.log.emergency_looks[-1]
    if tilt_deg > LANDER.max_slope_deg:
        assert math.isinf(s.roughness_m) and s.p_safe == 0.0 and s.size_m == 0.0 and look["too_steep"]
        # the rig reads the tilt it sees (the truth: 16° everywhere) within 2°
        assert abs(s.slope_deg - tilt_deg) < 2.0 and s.slope_deg > LANDER.max_slope_deg
        assert not sites.fallbacks  # never a fall-back
    else:
        assert math.isfinite(s.roughness_m) and "too_steep" not in look
        assert s.slope_deg <= LANDER.max_slope_deg and abs(s.slope_deg - tilt_deg) < 2.0
    # where it is: within the rig's view of the vehicle
    assert math.hypot(s.position[0], s.position[1]) < 2.0 * p.verify_altitude_m
