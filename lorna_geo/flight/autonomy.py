"""The autonomy state machine (thesis §4.3, DESIGN §8).

States: Idle → Init → PreChecks → Takeoff → Mission → Land → Landed → Terminate, with
EmergencyLand reachable from every airborne state. Takeoff, Mission, Land and
EmergencyLand run py_trees trees (:mod:`lorna_geo.flight.behaviours`). The healthguard's
events drive the transitions (see docs/flight.md for the fault → safe-behaviour table):

========================  =====================================  ============================
event                     on the ground (Idle/Init/PreChecks)    airborne
========================  =====================================  ============================
LINK_LOST                 PreChecks waits; Terminate at timeout  EmergencyLand in place
ESTIMATOR_FAULT           PreChecks waits; Terminate at timeout  EmergencyLand in place
BATTERY_CRITICAL          PreChecks waits; Terminate at timeout  EmergencyLand in place (at
                                                                 a spot near by with
                                                                 battery_critical_at_spot)
BATTERY_LOW               PreChecks waits; Terminate at timeout  Takeoff/Mission → Land
========================  =====================================  ============================

An event during an emergency landing at a spot switches it to one in place, except
BATTERY_LOW and, with battery_critical_at_spot, BATTERY_CRITICAL (the landing at a spot
is already what that asks for).

Everything is timed by the ``clock`` given (vehicle time in lock-step runs); :meth:`tick`
does one step and never blocks, so a runner interleaves it with the simulation.
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Callable, Sequence

import py_trees
from py_trees.common import Status

from lorna_geo.flight.behaviours import landing_tree, mission_tree, takeoff_tree
from lorna_geo.flight.config import AutonomyConfig
from lorna_geo.flight.context import FlightContext, Vec3
from lorna_geo.flight.emergency import emergency_tree
from lorna_geo.flight.healthguard import HealthEvent, Healthguard
from lorna_geo.flight.mavlink_link import Clock, LandedState, MavLink, PendingCommand
from lorna_geo.flight.perception import Perception
from lorna_geo.flight.site_manager import LandingSiteManager

log = logging.getLogger(__name__)


class FlightState(enum.Enum):
    IDLE = "Idle"
    INIT = "Init"
    PRECHECKS = "PreChecks"
    TAKEOFF = "Takeoff"
    MISSION = "Mission"
    LAND = "Land"
    LANDED = "Landed"
    EMERGENCY_LAND = "EmergencyLand"
    TERMINATE = "Terminate"


_GROUND = (FlightState.IDLE, FlightState.INIT, FlightState.PRECHECKS)
_AIRBORNE = (FlightState.TAKEOFF, FlightState.MISSION, FlightState.LAND)


class Autonomy:
    """The flight state machine over one :class:`MavLink`.

    mission: waypoints in world ENU metres flown after takeoff (may be empty).
    ``outcome`` says how it ended: "landed", "landed (emergency)", or why it terminated.
    """

    def __init__(self, link: MavLink, sites: LandingSiteManager, perception: Perception | None,
                 clock: Clock, cfg: AutonomyConfig | None = None, mission: Sequence[Vec3] = (),
                 telemetry_rate_hz: float = 10.0) -> None:
        self.cfg = cfg or AutonomyConfig()
        self.link = link
        self.clock = clock
        self.ctx = FlightContext(link, sites, perception, clock, self.cfg)
        self.mission = [tuple(float(v) for v in w) for w in mission]
        self.telemetry_rate_hz = telemetry_rate_hz
        self.guard = Healthguard(self.cfg)
        self.state = FlightState.IDLE
        self.history: list[tuple[float, FlightState, str]] = [(clock(), FlightState.IDLE, "created")]
        self.events: list[tuple[float, HealthEvent]] = []
        self.outcome: str | None = None
        self._tree: py_trees.behaviour.Behaviour | None = None
        self._entered = clock()
        self._init_cmds: list[PendingCommand] = []
        self._emergency_in_place = False
        self._emergency_tries = 0
        self._disarm: PendingCommand | None = None
        self._waiting_for: list[str] = []

    # ---- transitions
    @property
    def done(self) -> bool:
        return self.state is FlightState.TERMINATE

    def start(self) -> None:
        if self.state is FlightState.IDLE:
            self._go(FlightState.INIT, "start")

    def _go(self, state: FlightState, reason: str) -> None:
        if self._tree is not None:
            self._tree.stop(Status.INVALID)
            self._tree = None
        log.info("%s → %s (%s)", self.state.value, state.value, reason)
        self.state = state
        self._entered = self.clock()
        self.history.append((self._entered, state, reason))
        self.ctx.note(f"state {state.value}: {reason}")
        if state is FlightState.INIT:
            self._init_cmds = self.link.set_telemetry_rates(self.telemetry_rate_hz)
            self._init_cmds.append(self.link.request_message("HOME_POSITION"))
        elif state is FlightState.TAKEOFF:
            self._tree = takeoff_tree(self.ctx)
        elif state is FlightState.MISSION:
            self._tree = mission_tree(self.ctx, self.mission)
        elif state is FlightState.LAND:
            self._tree = landing_tree(self.ctx)
        elif state is FlightState.EMERGENCY_LAND:
            self._tree = emergency_tree(self.ctx, self._emergency_in_place)
        if self._tree is not None:
            self._tree.setup_with_descendants()

    def _terminate(self, outcome: str) -> None:
        self.outcome = outcome
        self._go(FlightState.TERMINATE, outcome)

    def _emergency(self, in_place: bool, reason: str) -> None:
        self._emergency_in_place = in_place
        self._emergency_tries = 0
        self._go(FlightState.EMERGENCY_LAND, reason)

    # ---- health
    def _on_event(self, ev: HealthEvent) -> None:
        self.events.append((self.clock(), ev))
        self.ctx.note(f"healthguard: {ev.value}")
        st = self.state
        if st in _GROUND:
            return  # PreChecks' conditions cover every event: it waits, never arms meanwhile
        if st in _AIRBORNE:
            if ev is HealthEvent.BATTERY_LOW:
                if st is not FlightState.LAND:
                    self._go(FlightState.LAND, ev.value)
            elif ev is HealthEvent.BATTERY_CRITICAL and self.cfg.battery_critical_at_spot:
                self._emergency(False, ev.value)
            else:
                self._emergency(True, ev.value)
        elif st is FlightState.EMERGENCY_LAND and not self._emergency_in_place \
                and ev is not HealthEvent.BATTERY_LOW \
                and not (ev is HealthEvent.BATTERY_CRITICAL and self.cfg.battery_critical_at_spot):
            # a landing at a spot is already what a critical battery asks for with
            # battery_critical_at_spot: it carries on (in place it would land unlooked)
            self._emergency(True, ev.value)

    # ---- stepping
    def tick(self) -> FlightState:
        """Poll the link, run the healthguard and the current state's node once."""
        self.link.poll()
        if self.state is FlightState.TERMINATE:
            return self.state
        for ev in self.guard.check(self.link):
            self._on_event(ev)
            if self.state is FlightState.TERMINATE:
                return self.state
        handler: dict[FlightState, Callable[[], None]] = {
            FlightState.IDLE: lambda: None,
            FlightState.INIT: self._init,
            FlightState.PRECHECKS: self._prechecks,
            FlightState.TAKEOFF: self._run_tree,
            FlightState.MISSION: self._run_tree,
            FlightState.LAND: self._run_tree,
            FlightState.EMERGENCY_LAND: self._run_tree,
            FlightState.LANDED: self._landed,
        }
        handler[self.state]()
        return self.state

    def run(self, step: Callable[[], None], timeout_s: float = 3600.0) -> FlightState:
        """Start, then ``step()`` (e.g. advance the simulated vehicle) and :meth:`tick`
        until Terminate or ``timeout_s`` of the clock."""
        self.start()
        t0 = self.clock()
        while not self.done:
            step()
            self.tick()
            if self.clock() - t0 > timeout_s:
                self._terminate(f"autonomy timeout after {timeout_s:.0f} s")
        return self.state

    def _elapsed(self) -> float:
        return self.clock() - self._entered

    def _init(self) -> None:
        # telemetry flowing is all Init needs: a position comes only once the autopilot's EKF
        # uses GPS (ArduCopter: ~41 s after boot), which PreChecks waits for
        s = self.link.state
        if s.heartbeat is not None and s.sys_status is not None:
            failed = [pc.describe() for pc in self._init_cmds if pc.done and not pc.accepted]
            if all(pc.done for pc in self._init_cmds) or self._elapsed() > self.cfg.init_timeout_s:
                if failed:
                    self.ctx.note(f"init: some stream requests failed: {failed}")
                self._go(FlightState.PRECHECKS, "vehicle connected")
                return
        if self._elapsed() > self.cfg.init_timeout_s:
            self._terminate("no vehicle telemetry (init timeout)")

    def _precheck_failures(self) -> list[str]:
        s = self.link.state
        why = []
        if not s.position_ok:
            why.append("no position estimate")
        if s.local is None:
            why.append("no local position")
        if s.home is None:
            why.append("no home position")
        if s.battery_pct is not None and s.battery_pct < self.cfg.battery_low_pct:
            why.append(f"battery {s.battery_pct:.0f} %")
        if s.landed_state not in (LandedState.ON_GROUND, LandedState.UNDEFINED):
            why.append(f"not on the ground ({s.landed_state.name})")
        if not self.link.link_alive():
            why.append("no heartbeat")
        return why

    def _prechecks(self) -> None:
        why = self._precheck_failures()
        if not why:
            self._go(FlightState.TAKEOFF, "prechecks passed")
            return
        if why != self._waiting_for:
            # what the wait is for, each time it changes (the autopilot's own reasons come
            # as STATUSTEXT, which the link logs)
            self._waiting_for = why
            self.ctx.note(f"prechecks waiting {self._elapsed():.0f} s: " + ", ".join(why))
        elif self._elapsed() > self.cfg.prechecks_timeout_s:
            if self.link.state.home is None:
                self.link.request_message("HOME_POSITION")
            self._terminate("prechecks failed: " + ", ".join(why))

    def _run_tree(self) -> None:
        assert self._tree is not None
        self._tree.tick_once()
        st = self._tree.status
        if st == Status.RUNNING:
            return
        ok = st == Status.SUCCESS
        airborne = self.link.state.landed_state != LandedState.ON_GROUND
        if self.state is FlightState.TAKEOFF:
            if ok:
                self._go(FlightState.MISSION, "takeoff done")
            elif airborne:
                self._emergency(True, "takeoff failed in the air")
            else:
                self._disarm = self.link.disarm()
                self._terminate("takeoff failed on the ground: disarmed")
        elif self.state is FlightState.MISSION:
            if ok:
                self._go(FlightState.LAND, "mission done")
            else:
                self._emergency(True, "mission leg failed")
        elif self.state is FlightState.LAND:
            if ok:
                self._go(FlightState.LANDED, "landed on a verified site")
            else:
                self._emergency(False, "no landing site left after the search")
        elif self.state is FlightState.EMERGENCY_LAND:
            if ok:
                self.outcome = "landed (emergency)"
                self._go(FlightState.LANDED, "emergency landing done")
            else:
                self._emergency_tries += 1
                if self._emergency_tries >= self.cfg.emergency_retry_limit:
                    self._terminate("emergency landing not confirmed (vehicle failsafe in charge)")
                else:
                    # keep commanding LAND in place: the only safe thing left
                    self._emergency_in_place = True
                    tries = self._emergency_tries
                    self._go(FlightState.EMERGENCY_LAND, f"retry {tries}")
                    self._emergency_tries = tries

    def _landed(self) -> None:
        s = self.link.state
        if s.armed and self._disarm is None:
            self._disarm = self.link.disarm()
        # done when the vehicle reports itself disarmed (its next HEARTBEAT: PX4 sends one a
        # second, after the ACK), not when it acknowledged: ArduCopter has disarmed itself
        # by then, PX4 auto-disarms after COM_DISARM_LAND; 10 s bound a vehicle that won't
        if not s.armed or self._elapsed() > 10.0:
            self._terminate(self.outcome or "landed")
