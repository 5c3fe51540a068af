"""Flight test helpers: leak check (processes, sockets, vehicle threads), scripted
perception, lock-step vehicle + link pairs on free loopback ports."""

from __future__ import annotations

import gc
import threading
from collections.abc import Callable, Iterator

import psutil
import pytest

from lorna_geo.core.landing_site import LandingSite
from lorna_geo.flight.config import VehicleConfig
from lorna_geo.flight.mavlink_link import MavLink
from lorna_geo.flight.perception import DetectionRequest
from lorna_geo.flight.vehicle import SimVehicle


def _inet_sockets() -> set[int]:
    return {c.fd for c in psutil.Process().net_connections(kind="inet")}


@pytest.fixture(autouse=True)
def no_leaks() -> Iterator[None]:
    """Every flight test must leave no child process, socket or vehicle thread behind.
    Children alive before the test are not its own (e.g. the multiprocessing resource
    tracker a Dask LocalCluster of an earlier test starts for the interpreter's lifetime)."""
    me = psutil.Process()
    before = _inet_sockets()
    had = {c.pid for c in me.children(recursive=True)}
    yield
    gc.collect()
    children = [c for c in me.children(recursive=True) if c.pid not in had]
    leaked = _inet_sockets() - before
    threads = [t.name for t in threading.enumerate() if t.name == "SimVehicle"]
    for c in children:  # clean up before failing so one leak does not cascade
        c.kill()
    psutil.wait_procs(children, timeout=5)  # reap them: a zombie would fail the next test
    assert not children, f"test left child processes behind: {children}"
    assert not leaked, f"test left {len(leaked)} socket(s) open"
    assert not threads, f"test left vehicle threads running: {threads}"


def make_site(x: float, y: float, z: float = 0.0, size: float = 3.0, roughness: float = 0.05,
              uncertainty: float = 0.1, altitude: float = 100.0, t: float = 0.0) -> LandingSite:
    return LandingSite((x, y, z), size, roughness, 2.0, uncertainty, 0.0, 0.95, 2, altitude, t)


class ScriptedPerception:
    """Perception that answers each request with ``script(request)`` after ``latency_s``
    of the given clock (the interface the live runner implements, scripted)."""

    def __init__(self, clock: Callable[[], float],
                 script: Callable[[DetectionRequest], list[LandingSite]], latency_s: float = 1.0) -> None:
        self.clock = clock
        self.script = script
        self.latency_s = latency_s
        self.requests: list[DetectionRequest] = []
        self._pending: tuple[float, DetectionRequest] | None = None

    def request_detection(self, request: DetectionRequest) -> None:
        self.requests.append(request)
        self._pending = (self.clock(), request)

    def poll_detection(self) -> list[LandingSite] | None:
        if self._pending is None or self.clock() - self._pending[0] < self.latency_s:
            return None
        req = self._pending[1]
        self._pending = None
        return self.script(req)


@pytest.fixture
def lockstep() -> Iterator[Callable[..., tuple[SimVehicle, MavLink]]]:
    """Factory: ``vehicle, link = lockstep(**vehicle_kwargs)``; both closed afterwards."""
    made: list[tuple[SimVehicle, MavLink]] = []

    def make(cfg: VehicleConfig | None = None, link_kwargs: dict | None = None,
             **vkw: object) -> tuple[SimVehicle, MavLink]:
        v = SimVehicle(cfg, listen="udpin:127.0.0.1:0", **vkw)  # type: ignore[arg-type]
        link = MavLink(v.client_url, clock=v.clock, **(link_kwargs or {}))
        made.append((v, link))
        return v, link

    yield make
    for v, link in made:
        link.close()
        v.close()


def run_lockstep(v: SimVehicle, link: MavLink, seconds: float, until: Callable[[], bool] | None = None,
                 dt: float = 0.05) -> bool:
    """Advance vehicle time by ``seconds`` (polling the link each step); stop early when
    ``until()`` holds. Returns whether it did."""
    for _ in range(int(seconds / dt)):
        v.advance(dt)
        link.poll()
        if until is not None and until():
            return True
    return until is None
