"""py_trees behaviours and the takeoff / mission / landing / emergency trees (DESIGN §8).

Lifecycle as py_trees intends: ``__init__`` takes configuration only, ``setup`` checks the
connections (link, perception), ``initialise`` sends a command or a request, ``update``
polls and returns a status, ``terminate`` cleans up. Behaviours send and poll; the work
(flying, detecting) happens in the vehicle and in perception.

Landing tree::

    Landing (Selector, memory)
    ├── KnownSites: WhileSitesRemain(LandOnSite)
    └── SearchRounds(Search (Sequence): SearchPattern → WhileSitesRemain(LandOnSite))

    LandOnSite (Sequence, memory): SelectBestSite → FlyOver (climb first, or a low hop) →
        MeasureGround → DescendToVerification → HoverAndRedetect → VerifySite (or
        discard) → DescendWatchingHazards (abort + discard on a new hazard; final check,
        once more lower near its limit) → Land → ConfirmLanded

When the landing tree fails (no site left after the searches) the state machine runs the
emergency tree (:mod:`lorna_geo.flight.emergency`, built on the behaviours here).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import py_trees
from py_trees.common import Status

from lorna_geo.core.landing_site import LandingSite
from lorna_geo.flight.config import AutonomyConfig
from lorna_geo.flight.mavlink_link import Clock, LandedState, MavLink, PendingCommand
from lorna_geo.flight.perception import DetectionRequest, Perception, Purpose
from lorna_geo.flight.site_manager import LandingSiteManager, ManagedSite

log = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]


@dataclass
class FlightContext:
    """What the behaviours share (instead of a py_trees blackboard: typed and explicit)."""

    link: MavLink
    sites: LandingSiteManager
    perception: Perception | None
    clock: Clock
    cfg: AutonomyConfig
    target: ManagedSite | None = None
    touchdown: Vec3 | None = None  # where to land: the verified (re-detected) position
    # how far (m) from the touchdown the look that placed it found the ground still safe
    # (the verified site's size_m); 0 when nothing is known beyond the point itself
    touchdown_slack_m: float = 0.0
    redetection: list[LandingSite] | None = None
    no_sites: bool = False
    search_found: bool = False  # the last search pattern found a site
    events: list[tuple[float, str]] = field(default_factory=list)
    landed_sites: list[Vec3] = field(default_factory=list)
    # the roughness (m) perception read at the emergency spot chosen (inf: none, blind)
    emergency_roughness_m: float = math.inf
    # the spot found below (touchdown, roughness read) when an emergency left it for a
    # fall-back, and whether the fall-back's second look sent the vehicle back to it
    emergency_below: tuple[Vec3, float] | None = None
    back_below: bool = False
    # the last emergency look found a spot to land on (not blind, not too steep)
    emergency_found: bool = False
    # the least steep ground the emergency looks saw where every cell was steeper than
    # the lander's limit (position, slope in degrees): the last resort's touchdown
    emergency_last_resort: tuple[Vec3, float] | None = None
    # the look-around legs flown so far, and the point (world ENU) the next one flies to
    lookaround_legs: int = 0
    lookaround_point: Vec3 | None = None
    # where the look-around started (x, y) and the heading (rad) of its first leg
    lookaround_centre: tuple[float, float, float] | None = None
    # downward range to the ground (m) when the vehicle has a rangefinder, else None
    rangefinder: Callable[[], float | None] | None = None
    # the lowest ground the vehicle can reach (world z, m): a SITL's own ground, flat at
    # home's height, under the terrain drawn for it; -inf in a world of one ground
    ground_floor_z: float = -math.inf

    def note(self, text: str) -> None:
        self.events.append((self.clock(), text))
        log.info("%.1f s: %s", self.clock(), text)

    def position(self) -> Vec3 | None:
        return self.link.state.position

    def ground_below(self) -> float | None:
        """Height (m) of the ground under the vehicle in the frame the vehicle flies in (its
        position minus the rangefinder's range); None without a rangefinder or a reading."""
        if self.rangefinder is None:
            return None
        rng, p = self.rangefinder(), self.position()
        if p is None or rng is None or not math.isfinite(rng):
            return None
        return p[2] - rng

    def home_z(self) -> float:
        h = self.link.state.home
        return h.position[2] if h is not None else 0.0

    def request(self, purpose: Purpose, target: Vec3 | None) -> bool:
        """Send a detection request; False when there is no perception."""
        if self.perception is None:
            return False
        p = self.position() or (0.0, 0.0, 0.0)
        ref = target[2] if target is not None else self.home_z()
        self.perception.request_detection(DetectionRequest(purpose, p, target, p[2] - ref, self.clock()))
        return True


class _Base(py_trees.behaviour.Behaviour):
    def __init__(self, name: str, ctx: FlightContext) -> None:
        super().__init__(name)
        self.ctx = ctx

    def setup(self, **kwargs: object) -> None:
        if self.ctx.link is None:
            raise RuntimeError(f"{self.name}: FlightContext has no MAVLink link")


class SendCommand(_Base):
    """Send a COMMAND_LONG in ``initialise``; SUCCESS when acknowledged ACCEPTED.

    ``retries``: a refused command (e.g. ArduCopter's pre-arm checks still settling) is
    sent again after ``retry_delay_s`` of the autonomy clock, up to this many times."""

    def __init__(self, name: str, ctx: FlightContext, send: Callable[[MavLink], PendingCommand],
                 retries: int = 0, retry_delay_s: float = 1.0) -> None:
        super().__init__(name, ctx)
        self.send = send
        self.pending: PendingCommand | None = None
        self.retries = retries
        self.retry_delay_s = retry_delay_s
        self.attempts = 0
        self.resend_at: float | None = None

    def initialise(self) -> None:
        self.attempts = 1
        self.resend_at = None
        self.pending = self.send(self.ctx.link)

    def update(self) -> Status:
        if self.resend_at is not None:
            if self.ctx.clock() < self.resend_at:
                return Status.RUNNING
            self.resend_at = None
            self.attempts += 1
            self.pending = self.send(self.ctx.link)
        pc = self.pending
        if pc is None or not pc.done:
            return Status.RUNNING
        if pc.accepted:
            return Status.SUCCESS
        if self.attempts <= self.retries:
            # ArduPilot says why in STATUSTEXT ("PreArm: ..."): the refusal's reason
            texts = [st.text for st in self.ctx.link.statustexts[-3:]
                     if st.clock_s >= pc.sent_at - 1.0]
            why = f"; autopilot: {' | '.join(texts)}" if texts else ""
            self.ctx.note(f"{self.name} refused ({pc.describe()}{why}): retry {self.attempts} of "
                          f"{self.retries} in {self.retry_delay_s:.1f} s")
            self.resend_at = self.ctx.clock() + self.retry_delay_s
            return Status.RUNNING
        self.ctx.note(f"{self.name} failed: {pc.describe()}")
        return Status.FAILURE

    def terminate(self, new_status: Status) -> None:
        self.pending = None


class WaitUntil(_Base):
    """RUNNING until ``predicate(ctx)``; FAILURE after ``timeout_s`` of the autonomy clock."""

    def __init__(self, name: str, ctx: FlightContext, predicate: Callable[[FlightContext], bool],
                 timeout_s: float) -> None:
        super().__init__(name, ctx)
        self.predicate = predicate
        self.timeout_s = timeout_s
        self.t0 = 0.0

    def initialise(self) -> None:
        self.t0 = self.ctx.clock()

    def update(self) -> Status:
        if self.predicate(self.ctx):
            return Status.SUCCESS
        if self.ctx.clock() - self.t0 > self.timeout_s:
            self.ctx.note(f"{self.name} timed out after {self.timeout_s:.0f} s")
            return Status.FAILURE
        return Status.RUNNING


def transit_floor_m(cfg: AutonomyConfig) -> float:
    """Height above the ground (m) a transit leg (mission, search, flight to a site) may
    not go below: half the hop altitude, the lowest transit the autonomy plans."""
    return 0.5 * cfg.hop_altitude_m


def descent_floor_m(cfg: AutonomyConfig) -> float:
    """Height above the ground (m) no GoTo goes below (only LAND does): half the final
    approach altitude, the lowest point a GoTo is sent to."""
    return 0.5 * cfg.final_approach_altitude_m


class GoTo(_Base):
    """Fly to ``target_fn(ctx)`` (world ENU) with SET_POSITION_TARGET_LOCAL_NED; climbs
    vertically first when the target is higher (no low lateral flight near hazards).
    SUCCESS when within ``tolerance_m`` (of the horizontal position only with
    ``horizontal``) and slower than ``cfg.arrive_speed_mps``.

    With a rangefinder the ground below bounds every leg (relief of ±13 m on the challenge
    DEMs, 40 m on the HiRISE crop: a height planned over one spot is not a height over the
    next): a transit leg (``climb_first``) that comes within :func:`transit_floor_m` of the
    ground climbs to the hop altitude above it as it goes on, and stays at least that
    high; any other leg is held :func:`descent_floor_m` above the ground (no descent into
    a slope).

    ``settle``: the hold before LAND. A vehicle that has hovered within
    ``cfg.arrive_tolerance_m`` of the point for ``cfg.touchdown_settle_s`` without holding
    ``tolerance_m`` is judged by its wander instead (see :meth:`_settled_tolerance`)."""

    def __init__(self, name: str, ctx: FlightContext, target_fn: Callable[[FlightContext], Vec3 | None],
                 climb_first: bool = True, tolerance_m: float | None = None,
                 horizontal: bool = False, settle: bool = False) -> None:
        super().__init__(name, ctx)
        self.target_fn = target_fn
        self.climb_first = climb_first
        self.tolerance_m = tolerance_m
        self.horizontal = horizontal
        self.settle = settle
        self._hold: list[tuple[float, float, float]] = []  # (t, x, y) hovering near the point
        self._hold_since = 0.0
        self._widened = False
        self.wandered = False  # a hold of this behaviour had to widen (see _settled_tolerance)
        self.below_floor = False  # this leg may go below descent_floor_m (a verified site)
        self.legs: list[Vec3] = []
        self.sent_at = 0.0
        self.deadline = 0.0
        self._agl_seen: tuple[float, float] | None = None  # (t, height above the ground)

    def initialise(self) -> None:
        tgt = self.target_fn(self.ctx)
        p = self.ctx.position()
        self.legs = []
        self._agl_seen = None
        self._hold, self._widened = [], False
        self.wandered = self.below_floor = False
        if tgt is None or p is None:
            return
        if self.climb_first and p[2] < tgt[2] - 1.0:
            self.legs.append((p[0], p[1], tgt[2]))
        self.legs.append(tgt)
        dist = math.dist(p, tgt)
        self.deadline = self.ctx.clock() + dist / 2.0 + self.ctx.cfg.goto_timeout_margin_s
        self._send()

    def _send(self) -> None:
        self.ctx.link.goto_local_enu(*self.legs[0])
        self.sent_at = self.ctx.clock()

    def _redirect(self, target: Vec3) -> None:
        """Fly to ``target`` instead (one leg), with the deadline extended for it."""
        self.legs = [target]
        self._hold, self._widened = [], False
        self.deadline = max(self.deadline, self.ctx.clock() + self.ctx.cfg.goto_timeout_margin_s)
        self._send()

    def update(self) -> Status:
        if not self.legs:
            return Status.FAILURE
        s = self.ctx.link.state
        p, v = s.position, s.velocity
        if s.mode not in (None, "GUIDED", "OFFBOARD"):
            self.ctx.note(f"{self.name}: vehicle left GUIDED (now {s.mode})")
            return Status.FAILURE
        tol = self.tolerance_m if self.tolerance_m is not None else self.ctx.cfg.arrive_tolerance_m
        off = None if p is None else math.dist(p[:2], self.legs[0][:2]) if self.horizontal \
            else math.dist(p, self.legs[0])
        if self.settle and p is not None and len(self.legs) == 1:
            wide = self._settled_tolerance(p, tol)
            if wide > tol and abs(p[2] - self.legs[0][2]) <= self.ctx.cfg.arrive_tolerance_m:
                tol, off = wide, math.dist(p[:2], self.legs[0][:2])
        if off is not None and v is not None and off <= tol \
                and math.hypot(*v) <= self.ctx.cfg.arrive_speed_mps:
            self.legs.pop(0)
            if not self.legs:
                return Status.SUCCESS
            self._send()
        if p is not None:
            self._keep_clear(p)
        now = self.ctx.clock()
        if now > self.deadline:
            self.ctx.note(f"{self.name}: not reached in time")
            return Status.FAILURE
        if now - self.sent_at >= self.ctx.cfg.setpoint_resend_s:
            self._send()  # setpoints are not acknowledged: repeat them
        return Status.RUNNING


    def _settled_tolerance(self, p: Vec3, tol: float) -> float:
        """The horizontal tolerance the hold may use now (m): ``tol`` until the vehicle
        has hovered within ``cfg.arrive_tolerance_m`` of the point for
        ``cfg.touchdown_settle_s``; then the touchdown's safe radius
        (``ctx.touchdown_slack_m``) less two σ of the hover's wander over that time, when
        that is more. LAND descends from wherever the vehicle is, and wanders on the way
        down as it did in the hover: the touchdown then stays inside the ground the last
        look judged safe at about 2σ."""
        c = self.ctx.cfg
        now, leg = self.ctx.clock(), self.legs[0]
        if not self._hold:
            if math.dist(p[:2], leg[:2]) > c.arrive_tolerance_m:
                return tol  # still on the way (the hover starts at the first arrival)
            self._hold_since = now
        self._hold.append((now, p[0], p[1]))
        while self._hold and self._hold[0][0] < now - c.touchdown_settle_s:
            self._hold.pop(0)
        if now - self._hold_since < c.touchdown_settle_s or len(self._hold) < 3:
            return tol
        xs = [h[1] for h in self._hold]
        ys = [h[2] for h in self._hold]
        mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
        sigma = math.sqrt(sum((x - mx) ** 2 + (y - my) ** 2 for x, y in zip(xs, ys, strict=True))
                          / (2 * len(xs)))  # per axis
        wide = min(self.ctx.touchdown_slack_m - 2.0 * sigma, self._widen_cap())
        if wide <= tol:
            return tol
        self.wandered = True
        if not self._widened:
            self._widened = True
            self.ctx.note(f"{self.name}: the hover wanders σ {sigma:.3f} m, {tol:.2f} m not held "
                          f"in {c.touchdown_settle_s:.0f} s: LAND within {wide:.2f} m (safe radius "
                          f"{self.ctx.touchdown_slack_m:.2f} m)")
        return wide

    def _widen_cap(self) -> float:
        """How far (m) :meth:`_settled_tolerance` may ever widen the hold."""
        return math.inf

    def _keep_clear(self, p: Vec3) -> None:
        """Keep the leg clear of the ground below (see the class docstring)."""
        g = self.ctx.ground_below()
        if g is None or not self.legs:
            return
        leg = self.legs[0]
        c = self.ctx.cfg
        now, agl = self.ctx.clock(), p[2] - g
        prev, self._agl_seen = self._agl_seen, (now, agl)
        if self.climb_first:
            # the height above the ground a second ahead, at the rate it changes now: the
            # rangefinder looks straight down, and the vehicle needs about a second to
            # reach its full climb rate
            ahead = agl
            if prev is not None and now > prev[0]:
                ahead = min(agl, agl + (agl - prev[1]) / (now - prev[0]) * 1.0)
            z = g + c.hop_altitude_m
            if ahead >= transit_floor_m(c) or leg[2] >= z - 0.5 \
                    or math.hypot(leg[0] - p[0], leg[1] - p[1]) < 1.0:
                return
            self.ctx.note(f"{self.name}: {p[2] - g:.1f} m above the ground: climbing to {z - g:.1f} m")
            # climb while going on (stopping first takes metres at cruise speed, over which a
            # 20° slope rises more than the floor): the vehicle climbs at its full vertical
            # speed at once; the ground rising further brings it here again
            self.legs[0] = (leg[0], leg[1], max(leg[2], z))
            self.deadline = max(self.deadline, self.ctx.clock() + c.goto_timeout_margin_s)
            self._send()
        elif leg[2] < g + descent_floor_m(c) and p[2] <= leg[2] + 0.5 and not self.below_floor:
            # nearing a target that lies below the floor here: hold the floor instead
            self.legs[0] = (leg[0], leg[1], g + descent_floor_m(c))
            self._send()


class SelectBestSite(_Base):
    """Take the lowest-loss site from the manager; FAILURE (and ``ctx.no_sites``) if none."""

    def update(self) -> Status:
        p = self.ctx.position() or (0.0, 0.0, 0.0)
        best = self.ctx.sites.best((p[0], p[1]))
        self.ctx.target = best
        self.ctx.redetection = None
        if best is None:
            self.ctx.no_sites = True
            return Status.FAILURE
        self.ctx.no_sites = False
        self.ctx.touchdown = best.site.position
        self.ctx.touchdown_slack_m = 0.0  # a cruise detection: the slack comes with verification
        x, y, _ = best.site.position
        self.ctx.note(f"selected site {best.id} at ({x:.1f}, {y:.1f})")
        return Status.SUCCESS


class HoverAndRedetect(_Base):
    """Hover ``cfg.hover_s`` (the stereo map converges), request a re-detection, poll it.
    SUCCESS with ``ctx.redetection`` set (empty after ``cfg.detection_timeout_s``)."""

    def __init__(self, name: str, ctx: FlightContext) -> None:
        super().__init__(name, ctx)
        self.t0 = 0.0
        self.t_req: float | None = None

    def initialise(self) -> None:
        self.t0 = self.ctx.clock()
        self.t_req = None

    def update(self) -> Status:
        now = self.ctx.clock()
        if now - self.t0 < self.ctx.cfg.hover_s:
            return Status.RUNNING
        tgt = self.ctx.target.site.position if self.ctx.target else None
        if self.t_req is None:
            if not self.ctx.request("verify", tgt):
                self.ctx.redetection = None  # no perception: nothing to verify against
                return Status.SUCCESS
            self.t_req = now
            return Status.RUNNING
        assert self.ctx.perception is not None
        res = self.ctx.perception.poll_detection()
        if res is not None:
            self.ctx.redetection = list(res)
            return Status.SUCCESS
        if now - self.t_req > self.ctx.cfg.detection_timeout_s:
            self.ctx.note("re-detection timed out")
            self.ctx.redetection = []
            return Status.SUCCESS
        return Status.RUNNING


def _near(sites: Sequence[LandingSite], target: Vec3, tol: float) -> LandingSite | None:
    close = [s for s in sites if s.distance_xy(target[0], target[1]) <= tol]
    return min(close, key=lambda s: s.distance_xy(target[0], target[1])) if close else None


class MeasureGround(_Base):
    """Over the selected site, take the ground height under the vehicle from the
    rangefinder as the touchdown height: a site height mapped from cruise altitude can be
    off by metres, and the descent to the verification altitude is relative to it. Always
    SUCCESS (without a rangefinder the mapped height stays)."""

    def update(self) -> Status:
        t, z = self.ctx.touchdown, self.ctx.ground_below()
        if t is None or z is None:
            return Status.SUCCESS
        if abs(z - t[2]) > 0.5:
            self.ctx.note(f"ground under the site at z = {z:.2f} m (map said {t[2]:.2f} m)")
        self.ctx.touchdown = (t[0], t[1], z)
        return Status.SUCCESS


class VerifySite(_Base):
    """Verified if the re-detection still finds a safe site within ``position_tolerance_m``:
    merge it into the manager (lower detection altitude) and land on its position; else
    discard the site (it never comes back) and FAIL so the next one is tried."""

    def update(self) -> Status:
        m = self.ctx.target
        if m is None:
            return Status.FAILURE
        if self.ctx.redetection is None:  # no perception configured
            self.ctx.note(f"site {m.id} accepted without re-detection (no perception)")
            return Status.SUCCESS
        found = _near(self.ctx.redetection, m.site.position, self.ctx.cfg.position_tolerance_m)
        if found is None:
            self.ctx.sites.discard(m.id)
            self.ctx.note(f"site {m.id} failed verification: discarded")
            return Status.FAILURE
        self.ctx.sites.confirm(m.id, found)
        self.ctx.touchdown = found.position
        self.ctx.touchdown_slack_m = found.size_m
        self.ctx.note(f"site {m.id} verified at {found.detection_altitude_m:.1f} m")
        return Status.SUCCESS


class DescendWatchingHazards(GoTo):
    """Descend onto the touchdown point to ``cfg.final_approach_altitude_m`` while asking
    perception again and again; a result without the site is a new hazard: discard, FAIL."""

    def __init__(self, name: str, ctx: FlightContext) -> None:
        super().__init__(name, ctx, self._target, climb_first=False,
                         tolerance_m=ctx.cfg.touchdown_tolerance_m, settle=True)
        self.watching = False

    @staticmethod
    def _target(ctx: FlightContext) -> Vec3 | None:
        t = ctx.touchdown
        return None if t is None else (t[0], t[1], t[2] + ctx.cfg.final_approach_altitude_m)

    def initialise(self) -> None:
        super().initialise()
        self.watching = self.ctx.request("descent", self.ctx.touchdown)
        self.arrived = False
        self.height_fixes = 0
        self.final_requested_at: float | None = None
        self.drop_m = 0.0  # below the final approach altitude (a second final look)
        self.lowering = False  # the last leg, under the descent floor (see _lower_first)

    def update(self) -> Status:
        if self.watching and self.ctx.touchdown is not None:
            assert self.ctx.perception is not None
            res = self.ctx.perception.poll_detection()
            if res is not None:
                found = _near(res, self.ctx.touchdown, self.ctx.cfg.position_tolerance_m)
                if found is None:
                    if self.ctx.target is not None:
                        self.ctx.sites.discard(self.ctx.target.id)
                    what = "final check" if self.final_requested_at is not None else "descent"
                    self.ctx.note(f"new hazard in the {what}: site discarded, aborting")
                    self.ctx.link.goto_local_enu(*(self.ctx.position() or self.ctx.touchdown))  # stop here
                    return Status.FAILURE
                if self.final_requested_at is not None:
                    if self._look_again(found):
                        return Status.RUNNING
                    self.ctx.note("final check passed")
                    # once, at the closest look (re-detections in the descent only watch)
                    if not self._follow(found):
                        return self._lower_first(Status.SUCCESS)
                    # the site is where perception now sees it (the estimate drifted):
                    # hold over that point, then LAND
                    self.watching, self.arrived = False, False
                    return Status.RUNNING
                self.ctx.request("descent", self.ctx.touchdown)
        if self.arrived:
            return self._final_check()
        st = super().update()
        if st == Status.SUCCESS and (self.lowering or self.final_requested_at is not None):
            return self._lower_first(st)  # over the (followed) site after the final check
        if st == Status.SUCCESS and self.watching and self.ctx.cfg.final_check:
            # the closest look before LAND: one more re-detection from the final approach
            # altitude, where the stereo rig resolves the footprint best
            if self._onto_rangefinder_height():
                return Status.RUNNING
            self.arrived = True
            return self._final_check()
        return self._lower_first(st)

    def _lower_first(self, st: Status) -> Status:
        """Before LAND, a vehicle whose hold had to widen (it wanders) first descends under
        position control to ``cfg.wander_land_height_m`` over the touchdown, held as
        before: LAND's own descent holds position loosely (PX4's AUTO.LAND drifted 0.6 m
        in the 4 s down from 1.6 m on a SIH flight, its OFFBOARD hover ±0.3 m)."""
        c, t = self.ctx.cfg, self.ctx.touchdown
        if st != Status.SUCCESS or self.lowering or not self.wandered or t is None \
                or c.wander_land_height_m <= 0:
            return st
        self.lowering, self.watching, self.below_floor, self.arrived = True, False, True, False
        self.ctx.note(f"{self.name}: the vehicle wanders: down to {c.wander_land_height_m:.1f} m "
                      "over the touchdown before LAND")
        # never into the autopilot's own ground: there the vehicle scrapes along it (PX4
        # SIH: 0.9 m in 15 s at 0.17 m over it, never holding the point)
        self._redirect((t[0], t[1], max(t[2], self.ctx.ground_floor_z) + c.wander_land_height_m))
        return Status.RUNNING

    def _widen_cap(self) -> float:
        # before the final check the rig's view must hold the lander's footprint: the
        # check altitude allows the vehicle final_check_centring_m off the point
        if self.watching and self.ctx.cfg.final_check and self.final_requested_at is None:
            return self.ctx.cfg.final_check_centring_m
        return math.inf

    def _follow(self, found: LandingSite) -> bool:
        """Touchdown onto ``found`` (the re-detected site, in the current frame of the
        navigation estimate); True if that moved it by more than the touchdown tolerance,
        and then the vehicle is sent over the new point (within it, LAND starts here)."""
        t = self.ctx.touchdown
        assert t is not None
        x, y = found.position[0], found.position[1]
        if math.hypot(x - t[0], y - t[1]) <= self.ctx.cfg.touchdown_tolerance_m:
            return False
        self.ctx.touchdown_slack_m = found.size_m
        self._retarget((x, y, t[2]))
        return True

    def _retarget(self, touchdown: Vec3) -> None:
        """Move the touchdown and send the vehicle over it at the final approach height
        (``drop_m`` lower for a second final look)."""
        self.ctx.touchdown = touchdown
        x, y, z = self._target(self.ctx)  # type: ignore[misc]
        self._redirect((x, y, z - self.drop_m))

    def _look_again(self, found: LandingSite) -> bool:
        """A final check passed, reading the touchdown area rougher than
        ``cfg.final_recheck_above_m``: once, move over where it saw the site,
        ``cfg.final_recheck_drop_m`` lower, for one more final check (True). The rig's
        error there is partly new (another height, other pixels), and the site must pass
        both looks."""
        c = self.ctx.cfg
        if self.drop_m > 0 or not found.roughness_m > c.final_recheck_above_m:
            return False
        t = self.ctx.touchdown
        assert t is not None
        self.ctx.note(f"final check read {found.roughness_m:.3f} m: looking again "
                      f"{c.final_recheck_drop_m:.2f} m lower")
        self.drop_m = c.final_recheck_drop_m
        self.final_requested_at = None
        self.arrived = False
        self.height_fixes = 3  # the height is the one just measured, less the drop
        self.ctx.touchdown_slack_m = found.size_m
        self._retarget((found.position[0], found.position[1], t[2]))
        return True

    def _onto_rangefinder_height(self) -> bool:
        """Over the site: take the ground height from the rangefinder (the verified site is
        flat to the roughness limit) and, when the final approach height is off by more
        than ``cfg.final_height_tolerance_m``, send the vehicle to the corrected one (True).
        Checked again on arrival there, up to 3 times: the estimate the vehicle flies on
        keeps drifting (a random walk, decimetres in the seconds the correction takes).
        The rig's depth error grows as z², and lower the view no longer holds the
        footprint, so the check's altitude is worth holding."""
        if self.height_fixes >= 3:
            return False
        t, z = self.ctx.touchdown, self.ctx.ground_below()
        if t is None or z is None or abs(z - t[2]) <= self.ctx.cfg.final_height_tolerance_m:
            return False
        self.height_fixes += 1
        self.ctx.note(f"final approach height set on the rangefinder ({z - t[2]:+.2f} m)")
        self._retarget((t[0], t[1], z))
        return True

    def _final_check(self) -> Status:
        now = self.ctx.clock()
        if self.final_requested_at is None:
            self.ctx.request("final", self.ctx.touchdown)
            self.final_requested_at = now
        elif now - self.final_requested_at > self.ctx.cfg.detection_timeout_s:
            if self.ctx.target is not None:
                self.ctx.sites.discard(self.ctx.target.id)
            self.ctx.note("final check timed out: site discarded")
            return Status.FAILURE
        return Status.RUNNING


class ConfirmLanded(WaitUntil):
    """SUCCESS when EXTENDED_SYS_STATE reports ON_GROUND."""

    def __init__(self, name: str, ctx: FlightContext) -> None:
        super().__init__(name, ctx, lambda c: c.link.state.landed_state == LandedState.ON_GROUND,
                         ctx.cfg.landed_timeout_s)

    def update(self) -> Status:
        st = super().update()
        if st == Status.SUCCESS:
            p = self.ctx.position()
            if p is not None:
                self.ctx.landed_sites.append(p)
            self.ctx.note("landed (EXTENDED_SYS_STATE ON_GROUND)")
        return st


class SearchPattern(_Base):
    """A square spiral around where it starts, at ``cfg.search_altitude_m`` above home,
    asking perception for sites at each corner and adding them to the manager. SUCCESS
    when a site appears or the pattern ends (the next branch tells the two apart)."""

    def __init__(self, name: str, ctx: FlightContext) -> None:
        super().__init__(name, ctx)
        self.wps: list[Vec3] = []
        self.goto: GoTo | None = None
        self.t_req: float | None = None

    def initialise(self) -> None:
        self.ctx.search_found = False
        p = self.ctx.position() or (0.0, 0.0, 0.0)
        # never lower than now, nor than the search altitude above home or the ground
        # below (the terrain under the pattern is unknown; legs keep clear of it, see GoTo)
        g = self.ctx.ground_below()
        z = max(p[2], self.ctx.home_z() + self.ctx.cfg.search_altitude_m,
                -math.inf if g is None else g + self.ctx.cfg.search_altitude_m)
        s = self.ctx.cfg.search_spacing_m
        x, y, k = p[0], p[1], 1
        dirs = [(1, 0), (0, 1), (-1, 0), (0, -1)]
        self.wps = []
        for leg in range(self.ctx.cfg.search_legs):
            dx, dy = dirs[leg % 4]
            x, y = x + dx * s * k, y + dy * s * k
            self.wps.append((x, y, z))
            if leg % 2 == 1:
                k += 1
        self.ctx.note(f"search pattern: {len(self.wps)} legs")
        self._next()

    def _next(self) -> None:
        self.t_req = None
        if self.wps:
            wp = self.wps.pop(0)
            self.goto = GoTo(f"{self.name}/leg", self.ctx, lambda c: wp, climb_first=True)
            self.goto.initialise()
        else:
            self.goto = None

    def update(self) -> Status:
        if self.goto is None:
            return Status.SUCCESS
        if self.t_req is None:
            st = self.goto.update()
            if st == Status.FAILURE:
                return Status.FAILURE
            if st == Status.RUNNING:
                return Status.RUNNING
            if not self.ctx.request("search", None):
                self._next()
                return Status.RUNNING
            self.t_req = self.ctx.clock()
            return Status.RUNNING
        assert self.ctx.perception is not None
        res = self.ctx.perception.poll_detection()
        if res is None and self.ctx.clock() - self.t_req <= self.ctx.cfg.detection_timeout_s:
            return Status.RUNNING
        if res:
            self.ctx.sites.add(res)
        p = self.ctx.position() or (0.0, 0.0, 0.0)
        if self.ctx.sites.best((p[0], p[1])) is not None:
            self.ctx.note("search found a site")
            self.ctx.search_found = True
            return Status.SUCCESS
        self._next()
        return Status.RUNNING


class _RetryWhile(py_trees.decorators.Decorator):
    """Re-run the child after each failure while :meth:`again` holds and fewer than
    ``limit`` runs failed; FAILURE otherwise."""

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, ctx: FlightContext,
                 limit: int) -> None:
        super().__init__(name=name, child=child)
        self.ctx = ctx
        self.limit = limit
        self.failures = 0

    def again(self) -> bool:
        return True

    def initialise(self) -> None:
        self.failures = 0

    def update(self) -> Status:
        st = self.decorated.status
        if st != Status.FAILURE:
            return st
        self.failures += 1
        if not self.again() or self.failures >= self.limit:
            return Status.FAILURE
        self.decorated.stop(Status.INVALID)
        return Status.RUNNING


class WhileSitesRemain(_RetryWhile):
    """Re-run the child after each failure while sites remain (``ctx.no_sites`` false) and
    fewer than ``limit`` attempts were tried; FAILURE otherwise."""

    def again(self) -> bool:
        return not self.ctx.no_sites


class SearchRounds(_RetryWhile):
    """Re-run the child (a search and the attempts on what it found) after a failure while
    the last search pattern found a site and fewer than ``limit`` rounds were flown;
    FAILURE otherwise. A round that found nothing would only fly the same pattern again."""

    def again(self) -> bool:
        if not self.ctx.search_found or self.failures >= self.limit:
            return False
        self.ctx.note(f"search round {self.failures + 1} of {self.limit}")
        return True


# ---------------------------------------------------------------- trees

def _land_cmd(ctx: FlightContext, name: str = "Land") -> SendCommand:
    return SendCommand(name, ctx, lambda link: link.land())


def takeoff_tree(ctx: FlightContext) -> py_trees.behaviour.Behaviour:
    alt = ctx.cfg.takeoff_altitude_m

    def airborne(c: FlightContext) -> bool:
        p = c.position()
        return (c.link.state.landed_state == LandedState.IN_AIR and p is not None
                and p[2] >= c.home_z() + alt - 1.0)

    return py_trees.composites.Sequence("Takeoff", memory=True, children=[
        SendCommand("SetGuided", ctx, lambda link: link.set_mode("GUIDED"),
                    retries=ctx.cfg.arm_retries, retry_delay_s=ctx.cfg.arm_retry_delay_s),
        # the mode the vehicle reports (its next HEARTBEAT), not the ACK: PX4 acknowledges
        # OFFBOARD before its heartbeat says so, and a takeoff sent in between is flown as
        # AUTO.TAKEOFF, which ends in AUTO.LOITER, out of the mode the flight needs
        WaitUntil("InGuided", ctx, lambda c: c.link.state.mode in ("GUIDED", "OFFBOARD"), 10.0),
        SendCommand("Arm", ctx, lambda link: link.arm(),
                    retries=ctx.cfg.arm_retries, retry_delay_s=ctx.cfg.arm_retry_delay_s),
        SendCommand("TakeoffCommand", ctx, lambda link: link.takeoff(alt)),
        WaitUntil("ReachTakeoffAltitude", ctx, airborne, alt / 1.0 + ctx.cfg.goto_timeout_margin_s),
    ])


def mission_tree(ctx: FlightContext, waypoints: Sequence[Vec3]) -> py_trees.behaviour.Behaviour:
    """Fly the mission waypoints (world ENU) in order."""
    children: list[py_trees.behaviour.Behaviour] = [
        GoTo(f"Waypoint{i}", ctx, (lambda c, w=tuple(w): w), climb_first=True)  # type: ignore[misc]
        for i, w in enumerate(waypoints)]
    if not children:
        children = [py_trees.behaviours.Success("NoWaypoints")]
    return py_trees.composites.Sequence("Mission", memory=True, children=children)


def _over_touchdown(c: FlightContext) -> Vec3 | None:
    """Over the touchdown at the transit height above it, or in a hop (``cfg.hop_radius_m``)
    at ``cfg.hop_altitude_m`` above the higher of the ground below and the touchdown;
    never lower than now."""
    t, p = c.touchdown, c.position()
    if t is None or p is None:
        return None
    z = t[2] + c.cfg.transit_altitude_m
    g = c.ground_below()
    if c.cfg.hop_radius_m > 0 and g is not None \
            and math.hypot(t[0] - p[0], t[1] - p[1]) <= c.cfg.hop_radius_m:
        z = min(z, max(g, t[2]) + c.cfg.hop_altitude_m)
    return (t[0], t[1], max(p[2], z))


def _land_on_site(ctx: FlightContext, suffix: str) -> py_trees.behaviour.Behaviour:
    cfg = ctx.cfg

    def verify_alt(c: FlightContext) -> Vec3 | None:
        t = c.touchdown
        return None if t is None else (t[0], t[1], t[2] + cfg.verification_altitude_m)

    return py_trees.composites.Sequence(f"LandOnSite{suffix}", memory=True, children=[
        SelectBestSite(f"SelectBestSite{suffix}", ctx),
        GoTo(f"FlyOver{suffix}", ctx, _over_touchdown, climb_first=True),
        MeasureGround(f"MeasureGround{suffix}", ctx),
        GoTo(f"DescendToVerification{suffix}", ctx, verify_alt, climb_first=False),
        HoverAndRedetect(f"HoverAndRedetect{suffix}", ctx),
        VerifySite(f"VerifySite{suffix}", ctx),
        DescendWatchingHazards(f"DescendAndWatch{suffix}", ctx),
        _land_cmd(ctx, f"Land{suffix}"),
        ConfirmLanded(f"ConfirmLanded{suffix}", ctx),
    ])


def landing_tree(ctx: FlightContext) -> py_trees.behaviour.Behaviour:
    n = ctx.cfg.max_site_attempts
    return py_trees.composites.Selector("Landing", memory=True, children=[
        WhileSitesRemain("KnownSites", _land_on_site(ctx, ""), ctx, n),
        SearchRounds("SearchRounds", py_trees.composites.Sequence("Search", memory=True, children=[
            SearchPattern("SearchPattern", ctx),
            WhileSitesRemain("SearchedSites", _land_on_site(ctx, "AfterSearch"), ctx, n),
        ]), ctx, ctx.cfg.search_rounds),
    ])

