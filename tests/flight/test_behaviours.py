"""Landing tree paths, over real UDP with the simulated vehicle in lock-step and scripted
detections (the perception interface)."""

from __future__ import annotations

import math

import py_trees
import pytest

from lorna_geo.flight.autonomy import Autonomy, FlightState
from lorna_geo.flight.behaviours import landing_tree
from lorna_geo.flight.config import AutonomyConfig
from lorna_geo.flight.context import FlightContext
from lorna_geo.flight.goto import descent_floor_m, transit_floor_m
from lorna_geo.flight.perception import DetectionRequest
from lorna_geo.flight.site_manager import LandingSiteManager
from tests.flight.conftest import ScriptedPerception, make_site

CFG = AutonomyConfig(search_legs=4, search_spacing_m=8.0, hover_s=1.0)
A, B = (30.0, 10.0), (-20.0, 5.0)


def fly(lockstep, sites, script, cfg=CFG):
    v, link = lockstep()
    lsm = LandingSiteManager()
    lsm.add(sites)
    perception = ScriptedPerception(v.clock, script)
    auto = Autonomy(link, lsm, perception, v.clock, cfg)
    auto.run(lambda: v.advance(0.05), timeout_s=900)
    return v, auto, lsm, perception


def confirm_near(req: DetectionRequest) -> list:
    t = req.target
    return [] if t is None else [make_site(t[0] + 0.2, t[1] - 0.1, altitude=req.altitude_m)]


def states(auto: Autonomy) -> list[FlightState]:
    return [s for _, s, _ in auto.history]


def fly_to_fallback(lockstep, script, fallback_xy, cfg):
    """The only site (A) fails and the search finds nothing; a fall-back (0.03 m) was seen
    at ``fallback_xy``. ``script(v)`` gives the scripted perception's answers."""
    v, link = lockstep()
    lsm = LandingSiteManager()
    lsm.add([make_site(*A)])
    lsm.add_fallback(make_site(*fallback_xy, roughness=0.03))
    perception = ScriptedPerception(v.clock, script(v))
    auto = Autonomy(link, lsm, perception, v.clock, cfg)
    auto.run(lambda: v.advance(0.05), timeout_s=900)
    assert auto.outcome == "landed (emergency)"
    return v, auto, perception


def test_best_site_is_verified_and_landed_on(lockstep) -> None:
    v, auto, lsm, perception = fly(lockstep, [make_site(*A, size=4.0), make_site(*B, size=2.0)], confirm_near)
    assert auto.outcome == "landed" and FlightState.EMERGENCY_LAND not in states(auto)
    assert math.hypot(v.pos[0] - (A[0] + 0.2), v.pos[1] - (A[1] - 0.1)) < 0.5  # on the re-detected spot
    assert v.on_ground and not v.armed
    verify = [r for r in perception.requests if r.purpose == "verify"]
    assert len(verify) == 1 and abs(verify[0].altitude_m - CFG.verification_altitude_m) < 0.6
    best = lsm.best(A)
    assert best is not None and best.verified and best.site.detection_altitude_m < 11


def test_failed_verification_discards_and_uses_the_next_site(lockstep) -> None:
    def reject_a(req: DetectionRequest) -> list:
        t = req.target
        if t is not None and math.hypot(t[0] - A[0], t[1] - A[1]) < 1:
            return [make_site(A[0] + 6, A[1])]  # something safe, but not where A was
        return confirm_near(req)

    v, auto, lsm, _ = fly(lockstep, [make_site(*A, size=4.0), make_site(*B, size=2.0)], reject_a)
    assert auto.outcome == "landed"
    assert math.hypot(v.pos[0] - B[0], v.pos[1] - B[1]) < 0.6
    assert any("failed verification" in e for _, e in auto.ctx.events)
    assert lsm.add(make_site(*A))[0] == -1  # discarded sites never come back


def test_no_sites_left_runs_the_search_then_an_emergency_landing(lockstep) -> None:
    spot: dict = {}

    def nothing_safe(req: DetectionRequest) -> list:
        if req.purpose == "emergency" and req.target is not None:
            return [make_site(*req.target[:2], roughness=0.3)]  # the look from over the spot
        if req.purpose == "emergency":
            p = req.vehicle_position
            spot["xy"] = (p[0] + 3.0, p[1] + 2.0)
            return [make_site(p[0] + 3.0, p[1] + 2.0, roughness=0.3)]
        return []

    v, auto, lsm, perception = fly(lockstep, [make_site(*A)], nothing_safe)
    assert [r.purpose for r in perception.requests] == ["verify"] + ["search"] * 4 + ["emergency"] * 2
    touchdown_look = perception.requests[-1]
    assert touchdown_look.target is not None and math.dist(touchdown_look.target[:2], spot["xy"]) < 1e-6
    assert FlightState.EMERGENCY_LAND in states(auto) and auto.outcome == "landed (emergency)"
    assert math.hypot(v.pos[0] - spot["xy"][0], v.pos[1] - spot["xy"][1]) < 0.6
    assert v.on_ground and len(lsm) == 0


def test_new_hazard_during_descent_aborts_and_moves_on(lockstep) -> None:
    def hazard_on_a(req: DetectionRequest) -> list:
        t = req.target
        if req.purpose == "descent" and t is not None and math.hypot(t[0] - A[0], t[1] - A[1]) < 1:
            return []  # a rock appeared
        return confirm_near(req)

    v, auto, _, _ = fly(lockstep, [make_site(*A, size=4.0), make_site(*B, size=2.0)], hazard_on_a)
    assert any("new hazard" in e for _, e in auto.ctx.events)
    assert auto.outcome == "landed" and math.hypot(v.pos[0] - B[0], v.pos[1] - B[1]) < 0.6


def test_landing_tree_is_a_py_trees_tree(lockstep) -> None:
    v, link = lockstep()
    ctx = FlightContext(link, LandingSiteManager(), None, v.clock, CFG)
    tree = landing_tree(ctx)
    tree.setup_with_descendants()
    names = [b.name for b in tree.iterate()]
    for n in ("SelectBestSite", "FlyOver", "DescendToVerification", "HoverAndRedetect", "VerifySite",
              "DescendAndWatch", "Land", "ConfirmLanded", "SearchPattern"):
        assert n in names
    assert isinstance(tree, py_trees.composites.Selector)


def test_final_check_moves_the_touchdown_to_where_it_sees_the_site(lockstep) -> None:
    """With the final check on, the site the closest look finds (here 0.3 m east of where it
    was verified: the estimate drifted) becomes the touchdown, held to the touchdown
    tolerance before LAND; a re-detection 1.5 m away or more would be a new hazard."""
    seen = (A[0] + 0.3, A[1])

    def drifted(req: DetectionRequest) -> list:
        if req.purpose == "final":
            return [make_site(*seen, altitude=req.altitude_m)]
        return [make_site(*A, altitude=req.altitude_m)]

    cfg = AutonomyConfig(search_legs=4, search_spacing_m=8.0, hover_s=1.0, final_check=True)
    v, auto, _, perception = fly(lockstep, [make_site(*A, size=4.0)], drifted, cfg)
    assert auto.outcome == "landed"
    assert any("final check passed" in e for _, e in auto.ctx.events)
    assert math.hypot(v.pos[0] - seen[0], v.pos[1] - seen[1]) < 2 * cfg.touchdown_tolerance_m
    assert [r.purpose for r in perception.requests].count("verify") == 1
    assert [r.purpose for r in perception.requests].count("final") == 1


def test_final_check_altitude_is_held_on_the_rangefinder(lockstep) -> None:
    """The verified site's mapped height is 0.5 m off (the estimate's vertical drift): over
    the site the final approach height is corrected on the rangefinder, so the final check
    looks from its altitude above the true ground, not 0.5 m higher."""
    cfg = AutonomyConfig(search_legs=4, search_spacing_m=8.0, hover_s=1.0, final_check=True)
    v, link = lockstep()
    at_final: list[float] = []

    def high_site(req: DetectionRequest) -> list:
        if req.purpose == "final":
            at_final.append(v.pos[2] - v.terrain_height(v.pos[0], v.pos[1]))
        return [make_site(*A, z=0.5, altitude=req.altitude_m)]

    lsm = LandingSiteManager()
    lsm.add([make_site(*A, z=0.5, size=4.0)])
    auto = Autonomy(link, lsm, ScriptedPerception(v.clock, high_site), v.clock, cfg)
    auto.ctx.rangefinder = lambda: v.pos[2] - v.terrain_height(v.pos[0], v.pos[1])
    auto.run(lambda: v.advance(0.05), timeout_s=900)
    assert auto.outcome == "landed"
    assert len(at_final) == 1 and abs(at_final[0] - cfg.final_approach_altitude_m) < 0.15
    assert any("rangefinder" in e for _, e in auto.ctx.events)


def test_emergency_over_a_discarded_site_takes_the_spot_it_sees(lockstep) -> None:
    """The only site fails verification and the search finds nothing: the emergency look,
    hovering over the discarded site, sees one spot 1 m off it (inside the discard radius).
    That spot beats landing blind straight below, which is the discarded site itself."""
    spot = (A[0] + 1.0, A[1])

    def fail_then_spot(req: DetectionRequest) -> list:
        return [make_site(*spot, roughness=0.08)] if req.purpose == "emergency" else []

    cfg = AutonomyConfig(search_legs=0, hover_s=1.0)
    v, auto, _, perception = fly(lockstep, [make_site(*A)], fail_then_spot, cfg)
    assert [r.purpose for r in perception.requests] == ["verify", "emergency", "emergency"]
    assert auto.outcome == "landed (emergency)"
    assert math.hypot(v.pos[0] - spot[0], v.pos[1] - spot[1]) < cfg.emergency_touchdown_tolerance_m + 0.05


def test_emergency_touchdown_is_where_the_last_look_re_finds_the_spot(lockstep) -> None:
    """The emergency look picks a spot; over it, one more look naming it re-finds it
    0.6 m away (the navigation estimate drifted since the first look): LAND starts over
    where that last look sees it, not over the first look's position."""
    first, moved = (A[0] + 1.0, A[1]), (A[0] + 1.4, A[1] + 0.45)

    def script(req: DetectionRequest) -> list:
        if req.purpose != "emergency":
            return []
        return [make_site(*(first if req.target is None else moved), roughness=0.05)]

    cfg = AutonomyConfig(search_legs=0, hover_s=1.0)
    v, auto, _, perception = fly(lockstep, [make_site(*A)], script, cfg)
    looks = [r for r in perception.requests if r.purpose == "emergency"]
    assert auto.outcome == "landed (emergency)" and len(looks) == 2
    assert looks[0].target is None and math.dist(looks[1].target[:2], first) < 1e-6
    # the second look is taken from over the first spot, at the first look's height
    assert math.dist(looks[1].vehicle_position[:2], first) < cfg.emergency_touchdown_tolerance_m + 0.05
    assert abs(looks[1].vehicle_position[2] - looks[0].vehicle_position[2]) < 0.3
    assert math.hypot(v.pos[0] - moved[0], v.pos[1] - moved[1]) < cfg.emergency_touchdown_tolerance_m + 0.05


def test_emergency_flies_to_a_less_rough_fallback_seen_earlier(lockstep) -> None:
    """The only site fails and the search finds nothing; the spot below reads 0.09 m. A
    fall-back seen up close earlier (0.03 m, 25 m away) is flown to and looked at again;
    the vehicle lands on the spot that second look finds. A fall-back beyond the radius
    is left alone: the vehicle lands on the spot below."""
    here, there = (A[0] + 1.0, A[1]), (A[0] - 20.0, A[1] + 15.0)
    spot_there = (there[0] + 0.3, there[1] - 0.2)

    def script(v):
        def answer(req: DetectionRequest) -> list:
            if req.purpose != "emergency":
                return []
            at_there = math.hypot(v.pos[0] - there[0], v.pos[1] - there[1]) < 3.0
            return [make_site(*spot_there, roughness=0.035)] if at_there else \
                [make_site(*here, roughness=0.09)]
        return answer

    for radius, expect in ((40.0, spot_there), (20.0, here)):
        cfg = AutonomyConfig(search_legs=0, hover_s=1.0, emergency_fallback_radius_m=radius)
        v, auto, perception = fly_to_fallback(lockstep, script, there, cfg)
        n_looks = sum(r.purpose == "emergency" for r in perception.requests)
        assert n_looks == (2 if expect is spot_there else 1) + 1  # + the look from over the touchdown
        assert math.dist(v.pos[:2], expect) < cfg.emergency_touchdown_tolerance_m + 0.05


def test_fallback_store_ranks_by_roughness_within_reach() -> None:
    lsm = LandingSiteManager()
    assert lsm.best_fallback((0.0, 0.0), 50.0) is None
    lsm.add_fallback(make_site(10.0, 0.0, roughness=0.05))
    lsm.add_fallback(make_site(30.0, 0.0, roughness=0.02))
    lsm.add_fallback(make_site(5.0, 0.0, roughness=math.inf))  # unread: never a fall-back
    lsm.add([make_site(30.0, 0.0)])
    lsm.discard(0)  # a discarded site keeps its fall-back: it is the least bad spot seen
    assert lsm.best_fallback((0.0, 0.0), 50.0).position[0] == 30.0
    assert lsm.best_fallback((0.0, 0.0), 20.0).position[0] == 10.0
    assert lsm.best_fallback((0.0, 0.0), 4.0) is None
    assert len(lsm.fallbacks) == 2


def test_emergency_look_is_taken_at_the_verification_altitude(lockstep) -> None:
    """From the search altitude the emergency descends to look at the ground from the
    verification altitude, held to the final height tolerance: the rig's reading of the
    touchdown roughness holds only there (0.3 m higher it reads decimetres high). The
    height is checked again on arrival: here the range read up high is 0.3 m short (as
    when the estimate the vehicle flies on drifts vertically during the descent)."""
    # (no look-around legs: this is about the look's altitude)
    cfg = AutonomyConfig(search_legs=1, search_spacing_m=5.0, hover_s=1.0, verification_altitude_m=4.0,
                         emergency_lookaround_legs=0)
    v, link = lockstep()
    lsm = LandingSiteManager()
    perception = ScriptedPerception(v.clock, lambda req: [])
    auto = Autonomy(link, lsm, perception, v.clock, cfg)
    auto.ctx.rangefinder = lambda: v.pos[2] - v.terrain_height(v.pos[0], v.pos[1]) \
        - (0.3 if v.pos[2] > cfg.verification_altitude_m + 2.0 else 0.0)
    auto.run(lambda: v.advance(0.05), timeout_s=900)
    looks = [r for r in perception.requests if r.purpose == "emergency"]
    assert auto.outcome == "landed (emergency)" and len(looks) == 2  # the spot, then over it
    assert abs(looks[0].altitude_m - cfg.verification_altitude_m) <= cfg.final_height_tolerance_m + 0.02


def test_next_site_close_by_is_reached_in_a_low_hop(lockstep) -> None:
    """A fails verification; the next site, C, lies 6 m away. Within the hop radius the
    vehicle flies there at the hop altitude above the ground (rangefinder) instead of
    climbing to the transit height and back, and is at C's verification sooner; with the
    hop off (radius 0) it climbs to the transit height."""
    C = (A[0] + 6.0, A[1])

    def reject_a(req: DetectionRequest) -> list:
        t = req.target
        if t is not None and math.hypot(t[0] - A[0], t[1] - A[1]) < 1:
            return []
        return confirm_near(req)

    seen = {}
    for radius in (15.0, 0.0):
        cfg = AutonomyConfig(search_legs=0, hover_s=1.0, hop_radius_m=radius, hop_altitude_m=5.0,
                             verification_altitude_m=2.5, final_approach_altitude_m=1.5)
        v, link = lockstep()
        lsm = LandingSiteManager()
        lsm.add([make_site(*A, size=4.0), make_site(*C, size=3.0), make_site(*B, size=2.0)])
        perception = ScriptedPerception(v.clock, reject_a)
        auto = Autonomy(link, lsm, perception, v.clock, cfg)
        auto.ctx.rangefinder = lambda v=v: v.pos[2] - v.terrain_height(v.pos[0], v.pos[1])
        track: list[tuple[float, float]] = []

        def step(v=v, track=track) -> None:
            v.advance(0.05)
            track.append((v.clock(), float(v.pos[2] - v.terrain_height(v.pos[0], v.pos[1]))))

        auto.run(step, timeout_s=900)
        assert auto.outcome == "landed" and math.hypot(v.pos[0] - C[0], v.pos[1] - C[1]) < 0.6
        t_fail = next(t for t, e in auto.ctx.events if "failed verification" in e)
        t_next = next(r.timestamp for r in perception.requests if r.purpose == "verify"
                      and math.hypot(r.target[0] - C[0], r.target[1] - C[1]) < 1)
        seen[radius] = (max(z for t, z in track if t_fail <= t <= t_next), t_next - t_fail)
    (z_hop, dt_hop), (z_off, dt_off) = seen[15.0], seen[0.0]
    assert z_hop <= 5.0 + 0.3 and z_off >= AutonomyConfig().transit_altitude_m - 0.5
    assert dt_hop < 0.7 * dt_off


@pytest.mark.parametrize("second_read", [0.12, 0.10])
def test_fallback_that_reads_rougher_on_its_second_look_sends_the_vehicle_back(lockstep, second_read) -> None:
    """The fall-back (0.03 m when seen) reads 0.12 m on its second look, more than the
    0.02 m gain rougher than the 0.09 m spot found below: the vehicle flies back, looks at
    the spot below again and lands there; the requests of the second and third looks name
    the fall-back and the spot below (perception may re-find them). Read 0.10 m, within
    the gain of the spot below, the fall-back stays the touchdown (a hysteresis: the reads
    differ by the rig's noise and by the looks' heights)."""
    here, there = (A[0] + 1.0, A[1]), (A[0] - 20.0, A[1] + 15.0)
    spot_there = (there[0] + 0.3, there[1])

    def script(v):
        def answer(req: DetectionRequest) -> list:
            if req.purpose != "emergency":
                return []
            at_there = math.hypot(v.pos[0] - there[0], v.pos[1] - there[1]) < 3.0
            return [make_site(*spot_there, roughness=second_read)] if at_there else \
                [make_site(*here, roughness=0.09)]
        return answer

    cfg = AutonomyConfig(search_legs=0, hover_s=1.0)
    assert cfg.emergency_fallback_gain_m == pytest.approx(0.02)
    v, auto, perception = fly_to_fallback(lockstep, script, there, cfg)
    looks = [r for r in perception.requests if r.purpose == "emergency"]
    assert looks[0].target is None
    assert looks[1].target is not None and math.hypot(looks[1].target[0] - there[0],
                                                      looks[1].target[1] - there[1]) < 1e-6
    back = second_read > 0.09 + cfg.emergency_fallback_gain_m
    assert any("back to the spot below" in e for _, e in auto.ctx.events) == back
    if back:
        assert len(looks) == 4  # + the look from over the touchdown
        assert looks[2].target is not None and math.hypot(looks[2].target[0] - here[0],
                                                          looks[2].target[1] - here[1]) < 1e-6
    else:
        assert len(looks) == 3
    landed_at = here if back else spot_there
    assert math.dist(v.pos[:2], landed_at) < cfg.emergency_touchdown_tolerance_m + 0.05


def test_another_search_round_when_the_sites_a_search_found_run_out(lockstep) -> None:
    """A fails; the search finds S1, which fails too. With two search rounds a second
    pattern, from where the vehicle then is, finds S2, which verifies: landed there. With
    one round the sites have run out: an emergency landing."""
    for rounds in (2, 1):
        found: list[tuple[float, float]] = []

        def script(req: DetectionRequest, found=found) -> list:
            if req.purpose == "search":
                p = req.vehicle_position
                found.append((p[0] + 3.0, p[1]))
                return [make_site(*found[-1], altitude=req.altitude_m)]
            t = req.target
            if req.purpose in ("verify", "descent") and t is not None and len(found) >= 2 \
                    and math.hypot(t[0] - found[1][0], t[1] - found[1][1]) < 1:
                return confirm_near(req)
            return [] if req.purpose != "emergency" else [make_site(*req.vehicle_position[:2])]

        cfg = AutonomyConfig(search_legs=4, search_spacing_m=8.0, hover_s=1.0, search_rounds=rounds)
        v, auto, _, perception = fly(lockstep, [make_site(*A)], script, cfg)
        searches = [r for r in perception.requests if r.purpose == "search"]
        if rounds == 2:
            assert auto.outcome == "landed" and len(searches) == 2
            assert math.hypot(v.pos[0] - found[1][0], v.pos[1] - found[1][1]) < 0.6
            assert any("search round 2 of 2" in e for _, e in auto.ctx.events)
        else:
            assert auto.outcome == "landed (emergency)" and len(searches) == 1


def test_fallback_re_found_out_of_view_is_looked_at_from_over_it(lockstep) -> None:
    """The second look at the fall-back re-finds it 1.5 m from where the vehicle thought
    it was, too near the view's edge to judge (NaN roughness): the vehicle moves over it,
    looks a third time (naming the new position) and lands there."""
    here, there = (A[0] + 1.0, A[1]), (A[0] - 20.0, A[1] + 15.0)
    moved = (there[0] + 1.2, there[1] - 0.9)

    def script(v):
        def answer(req: DetectionRequest) -> list:
            if req.purpose != "emergency":
                return []
            t = req.target
            if t is not None and math.hypot(t[0] - moved[0], t[1] - moved[1]) < 1e-6:
                return [make_site(*moved, roughness=0.03)]
            if t is not None:
                return [make_site(*moved, roughness=math.nan)]
            return [make_site(*here, roughness=0.09)]
        return answer

    cfg = AutonomyConfig(search_legs=0, hover_s=1.0)
    v, auto, perception = fly_to_fallback(lockstep, script, there, cfg)
    looks = [r for r in perception.requests if r.purpose == "emergency"]
    assert len(looks) == 4  # the last one from over the touchdown
    assert math.hypot(looks[2].vehicle_position[0] - moved[0], looks[2].vehicle_position[1] - moved[1]) < 0.1
    assert looks[3].target is not None and math.dist(looks[3].target[:2], moved) < 1e-6
    assert math.hypot(v.pos[0] - moved[0], v.pos[1] - moved[1]) < cfg.emergency_touchdown_tolerance_m + 0.05


def test_final_check_near_its_limit_looks_again_lower_and_must_pass_twice(lockstep) -> None:
    """A's final check passes but reads 0.055 m, above final_recheck_above_m: the vehicle
    looks once more from 0.15 m lower, where A fails; A is discarded. B's final check
    reads 0.03 m: one look, landed on B."""
    cfg = AutonomyConfig(search_legs=0, hover_s=1.0, final_check=True, verification_altitude_m=2.5,
                         final_approach_altitude_m=1.7, final_recheck_above_m=0.05)
    v, link = lockstep()
    finals: list[tuple[tuple[float, float], float]] = []

    def script(req: DetectionRequest) -> list:
        t = req.target
        if t is None:
            return []
        at_a = math.hypot(t[0] - A[0], t[1] - A[1]) < 1.0
        if req.purpose == "final":
            finals.append(((t[0], t[1]), v.pos[2] - v.terrain_height(v.pos[0], v.pos[1])))
            n_a = sum(math.hypot(x - A[0], y - A[1]) < 1.0 for (x, y), _ in finals)
            if at_a:
                return [make_site(*A, roughness=0.055)] if n_a == 1 else []
            return [make_site(t[0], t[1], roughness=0.03)]
        return [make_site(t[0], t[1], altitude=req.altitude_m)]

    lsm = LandingSiteManager()
    lsm.add([make_site(*A, size=4.0), make_site(*B, size=2.0)])
    auto = Autonomy(link, lsm, ScriptedPerception(v.clock, script), v.clock, cfg)
    auto.ctx.rangefinder = lambda: v.pos[2] - v.terrain_height(v.pos[0], v.pos[1])
    auto.run(lambda: v.advance(0.05), timeout_s=900)
    assert auto.outcome == "landed" and math.hypot(v.pos[0] - B[0], v.pos[1] - B[1]) < 0.3
    assert len(finals) == 3
    (_, h1), (_, h2), (_, h3) = finals
    assert abs(h1 - 1.7) < 0.12 and abs(h2 - (1.7 - cfg.final_recheck_drop_m)) < 0.06 and abs(h3 - 1.7) < 0.12
    assert any("looking again" in e for _, e in auto.ctx.events)


def _ramp(x: float, y: float) -> float:
    """Relief of the challenge DEMs (±13 m), rising east: 26 m over about 40 m, 27° at the
    steepest."""
    return 13.0 * math.tanh(x / 25.0)


def _track_agl(v, auto, track) -> None:
    v.advance(0.05)
    if auto.state in (FlightState.MISSION, FlightState.LAND):
        track.append(float(v.pos[2] - v.terrain_height(v.pos[0], v.pos[1])))


def test_search_over_rising_ground_keeps_clear_of_it(lockstep) -> None:
    """The search pattern flies at 8 m above home; its first leg, 25 m east, ends 9.9 m
    higher, inside the slope. Its legs start no lower than 8 m above the ground below and
    climb whenever the rangefinder reads less than the transit floor; the emergency that
    follows descends onto the slope to the look's height and lands at the spot it saw."""
    cfg = AutonomyConfig(search_legs=2, search_spacing_m=25.0, search_altitude_m=8.0, hover_s=1.0,
                         hop_altitude_m=5.0, verification_altitude_m=2.5, final_approach_altitude_m=1.5,
                         takeoff_altitude_m=8.0)
    assert _ramp(25.0, 0.0) > _ramp(0.0, 0.0) + cfg.search_altitude_m  # the pattern's height is in the slope
    v, link = lockstep(terrain=_ramp)
    spot: dict = {}

    def nothing_safe(req: DetectionRequest) -> list:
        if req.purpose == "emergency" and req.target is None:
            p = req.vehicle_position
            spot["xy"] = (p[0] + 1.0, p[1])
            spot["agl"] = p[2] - _ramp(p[0], p[1])
        if req.purpose == "emergency":
            return [make_site(*spot["xy"], z=_ramp(*spot["xy"]), roughness=0.05)]
        return []

    auto = Autonomy(link, LandingSiteManager(), ScriptedPerception(v.clock, nothing_safe), v.clock, cfg)
    auto.ctx.rangefinder = lambda: v.pos[2] - v.terrain_height(v.pos[0], v.pos[1])
    track: list[float] = []
    auto.run(lambda: _track_agl(v, auto, track), timeout_s=900)
    assert auto.outcome == "landed (emergency)"
    assert any("climbing" in e for _, e in auto.ctx.events)
    # never lower than half the floor above the ground while searching (no hit, no graze)
    assert min(track) > 0.5 * transit_floor_m(cfg)
    assert abs(spot["agl"] - cfg.verification_altitude_m) <= cfg.final_height_tolerance_m + 0.05
    assert math.dist(v.pos[:2], spot["xy"]) < 0.3 and v.on_ground


def test_hop_over_a_ridge_climbs_and_the_descent_keeps_its_floor(lockstep) -> None:
    """A fails; the next site C lies 14 m east beyond a 5.5 m ridge (24° flanks). The hop,
    planned 5 m above the ground below and the site, would fly into its crest: it climbs
    over the ridge and is verified at C from the verification altitude above C's ground."""
    C = (A[0] + 14.0, A[1])

    def ridge(x: float, y: float) -> float:
        return 5.5 * math.exp(-(((x - A[0] - 7.0) / 5.0) ** 2))

    v, link = lockstep(terrain=ridge)
    at_c: list[float] = []  # true height above the ground of the verification at C

    def reject_a(req: DetectionRequest) -> list:
        t = req.target
        if t is not None and math.hypot(t[0] - A[0], t[1] - A[1]) < 1:
            return []
        if req.purpose == "verify":
            at_c.append(float(v.pos[2] - ridge(v.pos[0], v.pos[1])))
        return confirm_near(req)

    cfg = AutonomyConfig(search_legs=0, hover_s=1.0, hop_radius_m=15.0, hop_altitude_m=5.0,
                         verification_altitude_m=2.5, final_approach_altitude_m=1.5)
    lsm = LandingSiteManager()
    lsm.add([make_site(*A, size=4.0), make_site(*C, size=3.0)])
    perception = ScriptedPerception(v.clock, reject_a)
    auto = Autonomy(link, lsm, perception, v.clock, cfg)
    auto.ctx.rangefinder = lambda: v.pos[2] - v.terrain_height(v.pos[0], v.pos[1])
    track: list[tuple[float, float]] = []

    def step() -> None:
        v.advance(0.05)
        track.append((v.clock(), float(v.pos[2] - ridge(v.pos[0], v.pos[1]))))

    auto.run(step, timeout_s=900)
    assert auto.outcome == "landed" and math.hypot(v.pos[0] - C[0] - 0.2, v.pos[1] - C[1] + 0.1) < 0.6
    assert any("climbing" in e for _, e in auto.ctx.events)
    # the hop: from the failed verification at A to the one at C
    t_fail = next(t for t, e in auto.ctx.events if "failed verification" in e)
    t_c = next(r.timestamp for r in perception.requests if r.purpose == "verify" and r.timestamp > t_fail)
    assert min(z for t, z in track if t_fail <= t <= t_c) > 0.5 * transit_floor_m(cfg)
    assert len(at_c) == 1 and abs(at_c[0] - cfg.verification_altitude_m) < 0.3


def test_touchdown_moved_up_a_slope_is_approached_no_lower_than_the_floor(lockstep) -> None:
    """The final check sees the site 1.4 m east, up a 35° slope where the ground is 1 m
    higher: flying over there at the final approach height planned over the old point
    would put the vehicle 0.5 m above the slope; it is held at the descent floor."""
    cfg = AutonomyConfig(search_legs=0, hover_s=1.0, final_check=True, verification_altitude_m=2.5,
                         final_approach_altitude_m=1.5)

    def slope(x: float, y: float) -> float:
        return 0.7 * max(0.0, x - A[0])

    v, link = lockstep(terrain=slope)
    moved = (A[0] + 1.4, A[1])

    def script(req: DetectionRequest) -> list:
        if req.purpose == "final":
            return [make_site(*moved, z=0.0, altitude=req.altitude_m)]
        return [make_site(*A, altitude=req.altitude_m)]

    lsm = LandingSiteManager()
    lsm.add([make_site(*A, size=4.0)])
    auto = Autonomy(link, lsm, ScriptedPerception(v.clock, script), v.clock, cfg)
    auto.ctx.rangefinder = lambda: v.pos[2] - v.terrain_height(v.pos[0], v.pos[1])
    guided: list[float] = []  # height above the ground while GoTo flies (before LAND)

    def step() -> None:
        v.advance(0.05)
        if v.armed and v.mode == 4 and v.pos[2] > v.terrain_height(v.pos[0], v.pos[1]) + 0.01:
            guided.append(float(v.pos[2] - slope(v.pos[0], v.pos[1])))

    auto.run(step, timeout_s=900)
    assert auto.outcome == "landed" and math.dist(v.pos[:2], moved) < 0.3
    assert min(guided[len(guided) // 2:]) >= descent_floor_m(cfg) - 0.1
