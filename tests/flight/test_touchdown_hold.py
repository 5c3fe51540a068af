"""The hold before LAND in wind (a hover that wanders as PX4's SIH quadrotor does, ±0.3 m):
judged by the vehicle's own wander against the verified site's safe radius, over real UDP
with the simulated vehicle in lock-step and scripted detections."""

from __future__ import annotations

import math

from lorna_geo.flight.autonomy import Autonomy
from lorna_geo.flight.config import AutonomyConfig, VehicleConfig
from lorna_geo.flight.perception import DetectionRequest
from lorna_geo.flight.site_manager import LandingSiteManager
from tests.flight.conftest import ScriptedPerception, make_site

CFG = AutonomyConfig(search_legs=2, search_spacing_m=8.0, hover_s=1.0, max_site_attempts=1)
A = (20.0, 5.0)
SEEN = (A[0] + 0.2, A[1] - 0.1)  # where verification re-detects the site


def _fly(lockstep, gust_mps: float, slack_m: float):
    """One site at A; every look finds it at SEEN with a safe radius ``slack_m``. Returns
    the vehicle, the autonomy and where LAND started (the vehicle's land_xy)."""
    v, link = lockstep(VehicleConfig(gust_sigma_mps=gust_mps, gust_tau_s=5.0, gust_seed=3))
    lsm = LandingSiteManager()
    lsm.add([make_site(*A, size=slack_m)])

    def script(req: DetectionRequest) -> list:
        if req.purpose == "emergency":
            return []
        return [make_site(*SEEN, size=slack_m, altitude=req.altitude_m)]

    auto = Autonomy(link, lsm, ScriptedPerception(v.clock, script), v.clock, CFG)
    auto.run(lambda: v.advance(0.05), timeout_s=900)
    return v, auto


def _sigma(note: str) -> float:
    return float(note.split("σ ")[1].split(" m")[0])


def _widened(auto: Autonomy) -> list[str]:
    return [e for _, e in auto.ctx.events if "the hover wanders" in e]


def test_calm_air_holds_the_touchdown_tolerance(lockstep) -> None:
    v, auto = _fly(lockstep, 0.0, 1.5)
    assert auto.outcome == "landed" and not _widened(auto)
    assert math.dist(v.pos[:2], SEEN) <= CFG.touchdown_tolerance_m + 0.02


def test_wind_lands_inside_the_safe_radius_by_the_measured_wander(lockstep) -> None:
    """σ 0.3 m/s gusts: the hover wanders ≈ 0.25 m per axis and seldom holds 5 cm slowly;
    after the settle time LAND starts within the 1.5 m safe radius less 2σ of the wander,
    and the touchdown stays inside the safe radius."""
    v, auto = _fly(lockstep, 0.3, 1.5)
    assert auto.outcome == "landed", auto.ctx.events[-5:]
    notes = _widened(auto)
    # once over the final approach point, once more at wander_land_height_m, where LAND starts
    assert len(notes) == 2
    assert any("down to 0.4 m over the touchdown" in e for _, e in auto.ctx.events)
    sigma = _sigma(notes[-1])
    assert 0.05 < sigma < 0.4  # the gusts' wander: 0.24 m/axis over 60 s, less over 8 s
    assert v.land_xy is not None
    assert math.dist(v.land_xy, SEEN) <= 1.5 - 2 * sigma + 0.002  # LAND began within the bound
    assert math.dist(v.pos[:2], SEEN) < 1.5  # and touched down on ground judged safe


def test_wind_never_widens_past_a_tight_safe_radius(lockstep) -> None:
    """A safe radius of 0.2 m leaves little after 2σ of the wander: LAND starts (if at
    all) within the 5 cm tolerance or within 0.2 m less 2σ, whichever is more, never
    farther."""
    v, auto = _fly(lockstep, 0.3, 0.2)
    notes = _widened(auto)
    bound = max(CFG.touchdown_tolerance_m, *(0.2 - 2 * _sigma(n) for n in notes))
    assert bound < 0.2
    if auto.outcome == "landed":
        assert v.land_xy is not None and math.dist(v.land_xy, SEEN) <= bound + 0.002  # σ is noted to 1 mm


def test_wind_holds_the_final_check_within_its_centring(lockstep) -> None:
    """With the final check on, the hold before it widens no farther than
    final_check_centring_m (its view holds the footprint only that far off the point)."""
    cfg = AutonomyConfig(search_legs=2, search_spacing_m=8.0, hover_s=1.0, max_site_attempts=1,
                         final_check=True, final_check_centring_m=0.15)
    v, link = lockstep(VehicleConfig(gust_sigma_mps=0.3, gust_tau_s=5.0, gust_seed=3))
    lsm = LandingSiteManager()
    lsm.add([make_site(*A, size=1.5)])
    finals: list[DetectionRequest] = []

    def script(req: DetectionRequest) -> list:
        if req.purpose == "final":
            finals.append(req)
        return [] if req.purpose == "emergency" else [make_site(*SEEN, size=1.5, altitude=req.altitude_m)]

    auto = Autonomy(link, lsm, ScriptedPerception(v.clock, script), v.clock, cfg)
    auto.run(lambda: v.advance(0.05), timeout_s=900)
    assert auto.outcome == "landed", auto.ctx.events[-5:]
    assert finals and all(math.dist(r.vehicle_position[:2], SEEN) <= 0.15 + 1e-6 for r in finals)
