"""GoTo, the motion behaviour, and the floors that keep its legs clear of the ground
(DESIGN §8).

GoTo flies to a point with SET_POSITION_TARGET_LOCAL_NED setpoints, repeated since they
are not acknowledged, and judges arrival by distance and speed; with a rangefinder it
keeps each leg above :func:`transit_floor_m` (transit legs) or :func:`descent_floor_m`
(any other leg) over the ground below. Frames: world ENU, positions and heights in
metres, speeds in m/s, times in seconds of the autonomy clock (``ctx.clock``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from py_trees.common import Status

from lorna_geo.flight.config import AutonomyConfig
from lorna_geo.flight.context import FlightContext, Vec3, _Base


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
