"""The emergency landing tree and the behaviours only it uses (DESIGN §8).

Run by the state machine when the landing tree fails (no site left after the searches) or
on a health event: DescendToLook → FindEmergencySpot → (ChooseFallback → look at it again
→ ConfirmFallback, or back to the spot below, or the spot below) → GoTo spot → Land →
ConfirmLanded (or, in place: Land → ConfirmLanded).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import py_trees
from py_trees.common import Status

from lorna_geo.core.landing_site import LandingSite
from lorna_geo.flight.behaviours import (
    ConfirmLanded,
    FlightContext,
    GoTo,
    Vec3,
    _Base,
    _land_cmd,
    _over_touchdown,
)


class FindEmergencySpot(_Base):
    """Ask perception for any spot near the vehicle (purpose "emergency"; with
    ``at_touchdown`` the request names the touchdown, a fall-back perception may re-find on
    its images); the best by the manager's loss (away from discarded sites if any is), else
    straight below. Always SUCCESS (sets ``ctx.touchdown`` and ``ctx.emergency_roughness_m``)."""

    def __init__(self, name: str, ctx: FlightContext, at_touchdown: bool = False) -> None:
        super().__init__(name, ctx)
        self.at_touchdown = at_touchdown
        self.t_req: float | None = None

    def initialise(self) -> None:
        target = self.ctx.touchdown if self.at_touchdown else None
        self.t_req = self.ctx.clock() if self.ctx.request("emergency", target) else None

    def update(self) -> Status:
        p = self.ctx.position() or (0.0, 0.0, 0.0)
        res: list[LandingSite] | None = []
        if self.t_req is not None:
            assert self.ctx.perception is not None
            res = self.ctx.perception.poll_detection()
            if res is None and self.ctx.clock() - self.t_req <= self.ctx.cfg.detection_timeout_s:
                return Status.RUNNING
        found = list(res or [])
        # a spot near a discarded site still beats landing blind: over a failed site the
        # fresh look may find nothing else, and straight below is that site itself
        cands = [s for s in found if not self.ctx.sites.is_discarded_near(*s.position[:2])] or found
        if cands:
            best = self.ctx.sites.rank_sites(cands, (p[0], p[1]))[0]
            self.ctx.touchdown, self.ctx.touchdown_slack_m = best.position, 0.0
            self.ctx.emergency_roughness_m = best.roughness_m
            self.ctx.note(f"emergency spot at ({best.position[0]:.1f}, {best.position[1]:.1f}), "
                          f"roughness {best.roughness_m:.3f} m")
        else:
            self.ctx.touchdown, self.ctx.touchdown_slack_m = (p[0], p[1], p[2]), 0.0
            self.ctx.emergency_roughness_m = math.inf
            self.ctx.note("no emergency spot found: landing straight below")
        return Status.SUCCESS


class ChooseFallback(_Base):
    """SUCCESS when the site manager holds a fall-back (a spot seen up close earlier in the
    flight) within ``cfg.emergency_fallback_radius_m`` that reads at least
    ``cfg.emergency_fallback_gain_m`` less rough than the emergency spot found below; it
    becomes the touchdown (to be looked at again on arrival: its position is in the
    estimate's frame of when it was seen). FAILURE otherwise (stay with the spot below)."""

    def update(self) -> Status:
        c = self.ctx.cfg
        p = self.ctx.position()
        self.ctx.emergency_below, self.ctx.back_below = None, False
        if p is None or c.emergency_fallback_radius_m <= 0 or self.ctx.touchdown is None:
            return Status.FAILURE
        fb = self.ctx.sites.best_fallback((p[0], p[1]), c.emergency_fallback_radius_m)
        if fb is None or not fb.roughness_m <= self.ctx.emergency_roughness_m - c.emergency_fallback_gain_m:
            return Status.FAILURE
        x, y, _ = fb.position
        d = fb.distance_xy(p[0], p[1])
        self.ctx.note(f"emergency fall-back at ({x:.1f}, {y:.1f}), {d:.1f} m away: roughness "
                      f"{fb.roughness_m:.3f} m against {self.ctx.emergency_roughness_m:.3f} m here")
        self.ctx.emergency_below = (self.ctx.touchdown, self.ctx.emergency_roughness_m)
        self.ctx.touchdown, self.ctx.touchdown_slack_m = fb.position, 0.0
        self.ctx.emergency_roughness_m = fb.roughness_m
        return Status.SUCCESS


class ConfirmFallback(_Base):
    """After the second look at a fall-back: SUCCESS unless it read the spot there more
    than ``cfg.emergency_fallback_gain_m`` rougher than the spot found below; then the
    touchdown goes back to the spot below (``ctx.back_below``) and FAILURE. The fall-back
    was chosen on its first read, the best of the flight's many looks and so the one the
    rig most likely under-read; its second read, of that spot alone, is the one to hold
    against the spot below. The same gain both ways (a hysteresis): the two reads differ
    by the rig's noise (≈ 1σ is the gain) and often by the look's height — the spot below
    may be read from a final check's 1.7 m, the fall-back from 2.5 m, where the same
    ground reads rougher. Monte Carlo trial 4 flew back from a fall-back read 0.047 then
    0.080 m (truly 0.044–0.071 m) to a spot below read 0.070 m, truly 0.110 m."""

    def update(self) -> Status:
        below, gain = self.ctx.emergency_below, self.ctx.cfg.emergency_fallback_gain_m
        if below is None or self.ctx.emergency_roughness_m <= below[1] + gain:
            return Status.SUCCESS
        self.ctx.note(f"emergency fall-back read {self.ctx.emergency_roughness_m:.3f} m on the "
                      f"second look, against {below[1]:.3f} m below: back to the spot below")
        self.ctx.touchdown, self.ctx.emergency_roughness_m = below
        self.ctx.back_below = True
        return Status.FAILURE


class Check(_Base):
    """SUCCESS when ``predicate(ctx)`` holds, else FAILURE (a condition in a sequence)."""

    def __init__(self, name: str, ctx: FlightContext, predicate: Callable[[FlightContext], bool]) -> None:
        super().__init__(name, ctx)
        self.predicate = predicate

    def update(self) -> Status:
        return Status.SUCCESS if self.predicate(self.ctx) else Status.FAILURE


class DescendToLook(GoTo):
    """From higher up (a transit), down to the verification altitude above the ground
    below, where the stereo rig sees the ground well; stays where it is when already at
    or below it (or without a rangefinder). The look reads the ground as well as a
    verification does only at that altitude: 0.3 m higher the rig's σ_z crosses the
    clearance statistic's gate and the touchdown roughness reads decimetres high. So the
    height is held to ``cfg.final_height_tolerance_m`` on the rangefinder and checked again
    on arrival, up to 3 times (the estimate the vehicle flies on drifts vertically too)."""

    def __init__(self, name: str, ctx: FlightContext) -> None:
        super().__init__(name, ctx, self._look_height, climb_first=False,
                         tolerance_m=ctx.cfg.final_height_tolerance_m)
        self.fixes = 0

    @staticmethod
    def _look_height(c: FlightContext) -> Vec3 | None:
        p, z = c.position(), c.ground_below()
        if p is None or z is None or not DescendToLook._above(c, p, z):
            return p
        return (p[0], p[1], z + c.cfg.verification_altitude_m)

    @staticmethod
    def _above(c: FlightContext, p: Vec3, z: float) -> bool:
        return p[2] - z > c.cfg.verification_altitude_m + c.cfg.final_height_tolerance_m

    def initialise(self) -> None:
        p, z = self.ctx.position(), self.ctx.ground_below()
        # only a descent is held on the rangefinder: from lower down (a final check's
        # height) the look stays there, where the rig reads the ground better still
        self.fixes = 0 if p is not None and z is not None and self._above(self.ctx, p, z) else 3
        super().initialise()

    def update(self) -> Status:
        st = super().update()
        if st != Status.SUCCESS or self.fixes >= 3:
            return st
        p, z = self.ctx.position(), self.ctx.ground_below()
        if p is None or z is None or abs(p[2] - z - self.ctx.cfg.verification_altitude_m) \
                <= self.ctx.cfg.final_height_tolerance_m:
            return st
        self.fixes += 1
        self._redirect((p[0], p[1], z + self.ctx.cfg.verification_altitude_m))
        return Status.RUNNING


# ---------------------------------------------------------------- the tree

def emergency_tree(ctx: FlightContext, in_place: bool) -> py_trees.behaviour.Behaviour:
    if in_place:
        return py_trees.composites.Sequence("EmergencyLandInPlace", memory=True, children=[
            _land_cmd(ctx, "EmergencyLandCommand"), ConfirmLanded("ConfirmLandedEmergency", ctx)])

    def spot(c: FlightContext) -> Vec3 | None:
        t, p = c.touchdown, c.position()
        return None if t is None or p is None else (t[0], t[1], p[2])

    def judge(what: str) -> list[py_trees.behaviour.Behaviour]:
        """Look at the touchdown (a spot seen earlier) again naming it, so perception may
        re-find it on the image it was seen in and say where it is now; when perception
        re-finds it yet does not see all its footprint (the drift since put it at the
        view's edge) it says where it is, unjudged (NaN roughness), and the vehicle looks
        from over it."""
        return [
            FindEmergencySpot(f"FindEmergencySpotAt{what}", ctx, at_touchdown=True),
            py_trees.composites.Selector(f"JudgedOrOver{what}", memory=True, children=[
                Check(f"{what}Judged", ctx, lambda c: not math.isnan(c.emergency_roughness_m)),
                py_trees.composites.Sequence(f"LookFromOver{what}", memory=True, children=[
                    GoTo(f"OverReFound{what}", ctx, spot, climb_first=False,
                         tolerance_m=ctx.cfg.touchdown_tolerance_m),
                    # the ground there may lie lower: the look is taken from the verification
                    # altitude above it, or perception takes it for no close look at all
                    DescendToLook(f"DescendToLookOver{what}", ctx),
                    FindEmergencySpot(f"FindEmergencySpotOver{what}", ctx, at_touchdown=True),
                ]),
            ]),
        ]

    def look_again(what: str) -> list[py_trees.behaviour.Behaviour]:
        """Fly over the touchdown, down to the look's height, and :func:`judge` it."""
        return [GoTo(f"FlyTo{what}", ctx, _over_touchdown, climb_first=True),
                DescendToLook(f"DescendToLookAt{what}", ctx), *judge(what)]

    fallback = py_trees.composites.Sequence("EmergencyFallback", memory=True, children=[
        ChooseFallback("ChooseFallback", ctx), *look_again("Fallback"),
        ConfirmFallback("ConfirmFallback", ctx),
    ])
    back = py_trees.composites.Sequence("BackToSpotBelow", memory=True, children=[
        Check("LeftSpotBelow", ctx, lambda c: c.back_below), *look_again("SpotBelow"),
    ])
    return py_trees.composites.Sequence("EmergencyLandAtSpot", memory=True, children=[
        DescendToLook("DescendToLook", ctx),
        FindEmergencySpot("FindEmergencySpot", ctx),
        py_trees.composites.Selector("FallbackOrHere", memory=True, children=[
            fallback, back, py_trees.behaviours.Success("SpotBelow")]),
        GoTo("GoToEmergencySpot", ctx, spot, climb_first=False, horizontal=True,
             tolerance_m=ctx.cfg.emergency_touchdown_tolerance_m),
        # the spot is where the last look saw it, in the estimate's frame of then; the
        # estimate keeps drifting (a random walk: dev trial 136 touched down 1.1 m off a
        # spot looked at 20 s before), so one more look from over it, re-found on that
        # look's image, says where it is now, and LAND starts over that point as soon as
        # the vehicle is there: on rough ground 0.5 m is another spot
        *judge("Touchdown"),
        GoTo("OntoEmergencySpot", ctx, spot, climb_first=False, horizontal=True,
             tolerance_m=ctx.cfg.emergency_touchdown_tolerance_m),
        _land_cmd(ctx, "EmergencyLandCommand"),
        ConfirmLanded("ConfirmLandedEmergency", ctx),
    ])
