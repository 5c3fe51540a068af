"""Emergency landings over big relief, with the simulated vehicle in lock-step: when the
look below sees only ground steeper than the lander's limit the emergency looks around
(or takes a fall-back seen earlier) before it lands, never blind and never descending
into the slope; a critical battery keeps it short.

The emergency looks are answered from the TRUE terrain under the vehicle, through the
real landing-site detector and the close-range checks' :func:`least_rough_cell`, in the
view the stereo rig would have from the vehicle's true height (square, its short side);
the touchdowns are judged against the true terrain's slope under the lander's footprint.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import ConfigError
from lorna_geo.core.lander import load_lander
from lorna_geo.core.landing_site import LandingSite
from lorna_geo.flight.autonomy import Autonomy, FlightState
from lorna_geo.flight.config import AutonomyConfig
from lorna_geo.flight.emergency import lookaround_point
from lorna_geo.flight.goto import descent_floor_m
from lorna_geo.flight.perception import DetectionRequest
from lorna_geo.flight.site_manager import LandingSiteManager
from lorna_geo.lsd import LsdConfig
from lorna_geo.lsd.detect import detect_sites
from lorna_geo.pipeline.checks import least_rough_cell, touchdown_roughness
from tests.flight.conftest import ScriptedPerception, make_site

LANDER = load_lander("default")  # 10° slope limit, footprint radius 1 m
RES = 0.1
CFG = AutonomyConfig(search_legs=0, hover_s=1.0, takeoff_altitude_m=8.0, verification_altitude_m=2.5,
                     final_approach_altitude_m=1.5, hop_altitude_m=4.5)
# a 16° slope (the challenge DEMs' relief: 13 m down over the 45 m west of the start)
# easing over 1.5 m to a 2° plain from x = 3.5 m on
G1, G2, A, B = math.tan(math.radians(16.0)), math.tan(math.radians(2.0)), 2.0, 3.5


def terrain(x: float, y: float) -> float:
    """Height (m) of the slope-to-plain terrain (independent of y); works on arrays too."""
    x = np.asarray(x, dtype=float)
    u = np.clip(x, A, B) - A
    h = G1 * np.minimum(x, A) + G1 * u + (G2 - G1) * u * u / (2 * (B - A)) + G2 * np.maximum(x - B, 0.0)
    return float(h) if h.ndim == 0 else h  # type: ignore[return-value]


def steep(x: float, y: float) -> float:
    """A 16° slope rising north-east everywhere: nowhere to land within the limit."""
    return G1 * (np.asarray(x, dtype=float) + np.asarray(y, dtype=float)) / math.sqrt(2.0)  # type: ignore[return-value]


def true_slope_deg(x: float, y: float, terrain: Callable[..., float] = terrain) -> float:
    """Slope of the plane fitted to the true terrain under the lander's footprint at (x, y)."""
    r = LANDER.footprint_radius_m
    g = np.arange(-r, r + 1e-9, 0.05)
    dx, dy = (a.ravel() for a in np.meshgrid(g, g))
    inside = dx * dx + dy * dy <= r * r
    dx, dy = dx[inside], dy[inside]
    h = terrain(x + dx, y + dy)
    (gx, gy, _), *_ = np.linalg.lstsq(np.column_stack([dx, dy, np.ones_like(dx)]), h, rcond=None)
    return math.degrees(math.atan(math.hypot(gx, gy)))


def truth_look(v, cfg: AutonomyConfig,
               terrain: Callable[..., float] = terrain) -> Callable[[DetectionRequest], list[LandingSite]]:
    """Emergency looks from the true terrain in the rig's view; the same answer as the
    live perception's: the least rough spot within the slope limit, else the least steep
    place as "no spot" (infinite roughness, p_safe 0), nothing from up high."""

    def look(req: DetectionRequest) -> list[LandingSite]:
        if req.purpose != "emergency":
            return []
        x0, y0, z = (float(c) for c in v.pos)
        agl = z - terrain(x0, y0)
        if agl > 1.25 * cfg.verification_altitude_m:
            return []
        n = int(cfg.emergency_lookaround_spacing_ratio * agl / RES)
        xs = x0 + RES * (np.arange(n) - 0.5 * (n - 1))
        ys = y0 + RES * (np.arange(n) - 0.5 * (n - 1))
        X, Y = np.meshgrid(xs, ys)
        h = terrain(X, Y)
        dem = Dem(h.astype(np.float32), xs[0] - 0.5 * RES, ys[0] - 0.5 * RES, RES,
                  np.full(h.shape, 0.01, np.float32), np.ones(h.shape, bool))
        det = detect_sites(dem, LANDER, LsdConfig(max_filled_fraction=0.0, exact_band_m=0.05))
        ij = least_rough_cell(det, LANDER, 0.3, 0.3, least_steep=True)
        if ij is None:
            return []
        cx, cy = det.safe_map.cell_centers()
        x, y = float(cx[ij[1]]), float(cy[ij[0]])
        slope = float(det.slope_deg[ij])
        steep = slope > LANDER.max_slope_deg
        rough = math.inf if steep else touchdown_roughness(det, x, y, 0.3)
        return [LandingSite((x, y, terrain(x, y)), 0.0 if steep else float(det.distance_m[ij]),
                            rough, slope, 0.01, 0.0, 0.0 if steep else 0.9, 0, agl, req.timestamp)]

    return look


def fly(lockstep, cfg: AutonomyConfig, fallbacks: tuple[LandingSite, ...] = (),
        critical: bool = False,
        terrain: Callable[..., float] = terrain) -> tuple[object, Autonomy, list[float]]:
    """No site, no search: the emergency landing at a spot starts 8 m over the slope at
    (0, 0). Returns the vehicle, the autonomy and its true heights above the ground while
    it flew under position control in the emergency (before LAND)."""
    v, link = lockstep(terrain=terrain)
    lsm = LandingSiteManager()
    for fb in fallbacks:
        lsm.add_fallback(fb)
    auto = Autonomy(link, lsm, ScriptedPerception(v.clock, truth_look(v, cfg, terrain)), v.clock, cfg)
    auto.ctx.rangefinder = lambda: v.pos[2] - v.terrain_height(v.pos[0], v.pos[1])
    guided: list[float] = []

    def step() -> None:
        v.advance(0.05)
        if auto.state is FlightState.EMERGENCY_LAND:
            if critical and v.battery_pct() > 12.0:
                v.consumed_mah = 0.88 * v.params["BATT_CAPACITY"]  # 12 %: critical
            if v.mode == 4 and not v.on_ground:  # GUIDED
                guided.append(float(v.pos[2] - terrain(v.pos[0], v.pos[1])))

    auto.run(step, timeout_s=900)
    assert auto.outcome == "landed (emergency)" and v.on_ground
    return v, auto, guided


def notes(auto: Autonomy, text: str) -> list[str]:
    return [e for _, e in auto.ctx.events if text in e]


def test_the_terrain_is_steep_below_and_flat_one_leg_away() -> None:
    """The scene the flights below rely on: every footprint the look below measures is
    steeper than the limit, the first look-around point lies on the plain, and the
    relief is the challenge DEMs' (13 m over the 45 m west)."""
    assert true_slope_deg(0.0, 0.0) > LANDER.max_slope_deg + 5
    view = CFG.emergency_lookaround_spacing_ratio * CFG.verification_altitude_m
    edge = 0.5 * view - LANDER.footprint_radius_m  # footprint centres the look below measures
    assert true_slope_deg(edge, 0.0) > LANDER.max_slope_deg
    assert true_slope_deg(view, 0.0) < 3.0
    assert terrain(0.0, 0.0) - terrain(-45.0, 0.0) > 12.9


def test_steep_ground_below_is_left_for_flat_ground_a_look_around_leg_away(lockstep) -> None:
    v, auto, guided = fly(lockstep, CFG)
    x, y = float(v.pos[0]), float(v.pos[1])
    assert true_slope_deg(x, y) < LANDER.max_slope_deg  # TRUE slope where it landed
    assert x > B  # on the plain
    assert notes(auto, "no emergency spot found below (all steeper than the limit")
    # one leg, heading towards the least steep ground of the look below (up the slope,
    # where it eases: +x) within the tilt of that look's +x edge
    assert len(notes(auto, "look-around leg")) == 1
    centre = auto.ctx.lookaround_centre
    assert centre is not None and math.cos(centre[2]) > math.cos(math.radians(20.0))
    assert not notes(auto, "landing on the least steep ground")
    # no descent into the slope: under position control never below the descent floor
    assert min(guided) > descent_floor_m(CFG)


def test_without_look_around_it_lands_on_the_least_steep_ground_it_saw(lockstep) -> None:
    """The same flight with no look-around legs: the emergency lands on the least steep
    ground of the look below — still steeper than the limit (so the flight above is the
    look-around's doing) but no steeper than straight below, and not blind."""
    cfg = AutonomyConfig(**{**CFG.__dict__, "emergency_lookaround_legs": 0})
    v, auto, _ = fly(lockstep, cfg)
    x, y = float(v.pos[0]), float(v.pos[1])
    assert LANDER.max_slope_deg < true_slope_deg(x, y) <= true_slope_deg(0.0, 0.0) + 0.01
    assert x > 0.5  # the +x edge of the look below, where the slope starts to ease
    assert notes(auto, "landing on the least steep ground seen")
    assert not notes(auto, "look-around leg") and not notes(auto, "straight below")


def test_steep_everywhere_flies_its_legs_then_lands_on_the_least_steep_ground_seen(lockstep) -> None:
    """A 16° slope everywhere: two look-around legs find no spot either; the emergency
    then lands on the least steep ground of the three looks (no steeper than 16°), and its
    hops over the slope, 1.3 m up or down per leg, never come near the ground."""
    cfg = AutonomyConfig(**{**CFG.__dict__, "emergency_lookaround_legs": 2})
    v, auto, guided = fly(lockstep, cfg, terrain=steep)
    assert len(notes(auto, "look-around leg")) == 2
    assert notes(auto, "look-around: 2 of 2 legs flown, no spot found")
    assert notes(auto, "landing on the least steep ground seen")
    assert true_slope_deg(float(v.pos[0]), float(v.pos[1]), steep) < 16.0 + 0.01
    assert min(guided) > descent_floor_m(cfg)
    # the legs end a view's width from the look below
    d = cfg.emergency_lookaround_spacing_ratio * cfg.verification_altitude_m
    centre = auto.ctx.lookaround_centre
    assert centre is not None and auto.ctx.lookaround_point is not None
    assert math.dist(auto.ctx.lookaround_point[:2], centre[:2]) == pytest.approx(d)


def test_nothing_below_takes_a_fallback_beyond_the_usual_radius(lockstep) -> None:
    """A fall-back seen up close earlier lies 60 m away on the plain: beyond the 40 m of
    a fall-back that must beat a spot below, within the 100 m of one that replaces none.
    The emergency flies there, looks again and lands, with no look-around."""
    fb = make_site(60.0, 0.0, z=terrain(60.0, 0.0), roughness=0.03)
    assert CFG.emergency_fallback_radius_m < 60.0 < CFG.emergency_blind_fallback_radius_m
    v, auto, guided = fly(lockstep, CFG, (fb,))
    assert math.dist(v.pos[:2], fb.position[:2]) < 1.5
    assert true_slope_deg(float(v.pos[0]), float(v.pos[1])) < LANDER.max_slope_deg
    assert notes(auto, "emergency fall-back at (60.0, 0.0)") and not notes(auto, "look-around leg")
    assert min(guided) > descent_floor_m(CFG)


def test_a_critical_battery_keeps_the_emergency_short(lockstep) -> None:
    """The battery turns critical as the emergency starts: no look-around, no far
    fall-back; it lands on the least steep ground of the look below."""
    fb = make_site(60.0, 0.0, z=terrain(60.0, 0.0), roughness=0.03)
    cfg = AutonomyConfig(**{**CFG.__dict__, "battery_critical_at_spot": True})
    v, auto, _ = fly(lockstep, cfg, (fb,), critical=True)
    assert any(e.value == "battery critical" for _, e in auto.events)
    assert notes(auto, "battery critical: no look-around")
    assert not notes(auto, "look-around leg") and not notes(auto, "emergency fall-back at")
    assert math.hypot(v.pos[0], v.pos[1]) < 0.5 * CFG.emergency_lookaround_spacing_ratio * 2.5
    assert notes(auto, "landing on the least steep ground seen")


def test_look_around_points_ring_the_first_look_a_view_apart() -> None:
    """Four points a view's width from the look below, the first towards the heading
    given; the next ring twice as far, between the first ring's points."""
    from lorna_geo.flight.context import FlightContext

    ctx = FlightContext(None, LandingSiteManager(), None, lambda: 0.0, CFG)  # type: ignore[arg-type]
    ctx.lookaround_centre = (10.0, -5.0, math.pi / 2)
    d = CFG.emergency_lookaround_spacing_ratio * CFG.verification_altitude_m
    pts = [lookaround_point(ctx, k) for k in range(6)]
    assert pts[0] == pytest.approx((10.0, -5.0 + d))
    assert pts[1] == pytest.approx((10.0 - d, -5.0))
    assert pts[2] == pytest.approx((10.0, -5.0 - d))
    assert math.dist(pts[4], (10.0, -5.0)) == pytest.approx(2 * d)
    assert math.atan2(pts[4][1] + 5.0, pts[4][0] - 10.0) == pytest.approx(0.75 * math.pi)


@pytest.mark.parametrize("legs", [-1, 2.5, True, 101])
def test_bad_look_around_legs_is_a_config_error_naming_the_key(legs) -> None:
    with pytest.raises(ConfigError, match="flight.autonomy.emergency_lookaround_legs"):
        AutonomyConfig(emergency_lookaround_legs=legs)


@pytest.mark.parametrize(("key", "value"), [("emergency_lookaround_spacing_ratio", 0.0),
                                            ("emergency_blind_fallback_radius_m", -1.0),
                                            ("emergency_blind_fallback_radius_m", math.nan)])
def test_bad_look_around_geometry_is_a_config_error_naming_the_key(key, value) -> None:
    with pytest.raises(ConfigError, match=f"flight.autonomy.{key}"):
        AutonomyConfig(**{key: value})
