"""One-call assembly for runners: simulated vehicle + link + site manager + autonomy,
in lock-step on one thread (the live runner's default), all from a :class:`FlightConfig`.

    with LockstepFlight(cfg.flight, terrain=dem, perception=p, mission=wps) as f:
        while not f.done:
            f.step(0.05)            # advances vehicle time, then ticks the autonomy
            ...                     # render at f.vehicle.pos, f.sites.add(detections), ...

The link runs over a real UDP socket on 127.0.0.1 (a free port). Timing comes from the
vehicle's clock only (:attr:`clock`), so a flight runs as fast as the CPU allows.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from lorna_geo.core.dem import Dem
from lorna_geo.flight.autonomy import Autonomy, FlightState
from lorna_geo.flight.config import FlightConfig
from lorna_geo.flight.context import Vec3
from lorna_geo.flight.mavlink_link import MavLink
from lorna_geo.flight.perception import Perception
from lorna_geo.flight.site_manager import LandingSiteManager
from lorna_geo.flight.vehicle import Fault, SimVehicle, TerrainFn


class LockstepFlight:
    """Vehicle, link, site manager and autonomy; ``close`` (or ``with``) frees the sockets.

    The vehicle is signed with ``cfg.link.signing_key_hex`` when that is set (both ends)."""

    def __init__(self, cfg: FlightConfig | None = None, *, terrain: TerrainFn | Dem | float | None = None,
                 perception: Perception | None = None, mission: Sequence[Vec3] = (),
                 faults: Sequence[Fault] = (), tlog_path: str | Path | None = None) -> None:
        self.cfg = cfg or FlightConfig()
        key = self.cfg.link.signing_key_hex or None
        self.vehicle = SimVehicle(self.cfg.vehicle, listen="udpin:127.0.0.1:0", terrain=terrain,
                                  signing_key=key, faults=faults)
        try:
            self.link = MavLink.from_config(self.cfg.link, clock=self.vehicle.clock,
                                            url=self.vehicle.client_url, tlog_path=tlog_path)
        except Exception:
            self.vehicle.close()
            raise
        self.sites = LandingSiteManager(self.cfg.sites)
        self.autonomy = Autonomy(self.link, self.sites, perception, self.vehicle.clock, self.cfg.autonomy,
                                 mission, self.cfg.link.telemetry_rate_hz)
        self.autonomy.start()

    @property
    def clock(self) -> Callable[[], float]:
        return self.vehicle.clock

    @property
    def perception(self) -> Perception | None:
        return self.autonomy.ctx.perception

    @perception.setter
    def perception(self, p: Perception | None) -> None:
        """Perception may be attached after construction (it often needs :attr:`clock`)."""
        self.autonomy.ctx.perception = p

    @property
    def done(self) -> bool:
        return self.autonomy.done

    @property
    def state(self) -> FlightState:
        return self.autonomy.state

    def step(self, dt: float = 0.05) -> FlightState:
        """Advance vehicle time by ``dt`` s, then tick the autonomy once."""
        self.vehicle.advance(dt)
        return self.autonomy.tick()

    def run(self, timeout_s: float = 3600.0, dt: float = 0.05,
            on_step: Callable[[LockstepFlight], None] | None = None) -> FlightState:
        """Step until Terminate (or ``timeout_s`` of vehicle time); ``on_step`` after each."""
        t_end = self.clock() + timeout_s
        while not self.done:
            self.step(dt)
            if on_step is not None:
                on_step(self)
            if self.clock() > t_end:
                self.autonomy._terminate(f"autonomy timeout after {timeout_s:.0f} s")
        return self.state

    def close(self) -> None:
        self.link.close()
        self.vehicle.close()

    def __enter__(self) -> LockstepFlight:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
