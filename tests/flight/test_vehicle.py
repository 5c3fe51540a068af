"""The simulated vehicle as a ground station sees it (real UDP on 127.0.0.1)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import LornaError
from lorna_geo.flight.clock import ScaledWallClock
from lorna_geo.flight.config import VehicleConfig
from lorna_geo.flight.mavlink_link import LandedState, MavLink, mav2
from lorna_geo.flight.vehicle import Fault, SimVehicle, parse_fault
from tests.flight.conftest import run_lockstep


def airborne(v, link, alt: float) -> None:
    run_lockstep(v, link, 0.5)
    pcs = [link.set_mode("GUIDED"), link.arm(), link.takeoff(alt)]
    assert run_lockstep(v, link, 60, until=lambda: link.state.landed_state == LandedState.IN_AIR)
    assert all(pc.accepted for pc in pcs)


def test_it_looks_like_a_healthy_arducopter(lockstep) -> None:
    v, link = lockstep()
    run_lockstep(v, link, 3.0)
    pcs = [link.request_message("AUTOPILOT_VERSION"), link.request_message("HOME_POSITION")]
    run_lockstep(v, link, 0.5)
    s = link.state
    assert all(pc.accepted for pc in pcs)
    assert s.heartbeat.autopilot == mav2.MAV_AUTOPILOT_ARDUPILOTMEGA and s.heartbeat.mode == "STABILIZE"
    assert s.position_ok and s.estimator_healthy and s.gps.fix_type == 3 and s.gps.satellites >= 6
    assert s.landed_state == LandedState.ON_GROUND and s.battery_pct == 100
    assert s.autopilot_version >> 24 == 4  # ArduCopter 4.x
    assert s.home is not None and abs(s.home.lat_deg - v.cfg.home_lat_deg) < 1e-6


def test_parameter_protocol(lockstep) -> None:
    v, link = lockstep()
    link.request_params()
    run_lockstep(v, link, 0.5)
    assert set(v.params) <= set(link.state.params) and len(link.state.params) >= 10
    link.param_set("WPNAV_SPEED", 300)  # cm/s
    link.param_set("NO_SUCH_PARAM", 1)
    run_lockstep(v, link, 0.5)
    assert link.state.params["WPNAV_SPEED"] == 300 and "NO_SUCH_PARAM" not in link.state.params
    v.params["LAND_SPEED"] = 40.0  # changed on the vehicle: a read fetches the new value
    link.param_request("LAND_SPEED")
    run_lockstep(v, link, 0.2)
    assert link.state.params["LAND_SPEED"] == 40.0
    airborne(v, link, 10)
    link.goto_local_enu(60, 0, 10)
    vmax = 0.0
    for _ in range(200):
        run_lockstep(v, link, 0.1)
        vmax = max(vmax, math.hypot(*link.state.velocity[:2]))
    assert 2.9 < vmax <= 3.01


def test_ground_contact_on_a_dem_and_global_targets(lockstep) -> None:
    h = np.zeros((40, 40))
    h[20:, 20:] = 7.5  # a 7.5 m high plateau north-east of the origin
    dem = Dem(h, -20.0, -20.0, 1.0)
    v, link = lockstep(VehicleConfig(start_xy=(-10.0, -10.0)), terrain=dem)
    assert v.home[2] == 0.0
    airborne(v, link, 15)
    lat, lon, _ = v.origin.to_geodetic(10.0, 10.0, 0.0)
    link.goto_global(lat, lon, 15.0)
    assert run_lockstep(v, link, 60, until=lambda: math.dist(link.state.position, (10, 10, 15)) < 0.3)
    link.land()
    assert run_lockstep(v, link, 120, until=lambda: link.state.landed_state == LandedState.ON_GROUND)
    assert abs(link.state.position[2] - 7.5) < 0.05  # stands on the plateau, not at z = 0
    assert link.state.global_position.relative_alt_m == pytest.approx(7.5, abs=0.05)


def test_gcs_failsafe_lands_when_the_ground_station_goes_quiet(lockstep) -> None:
    v, link = lockstep()
    airborne(v, link, 10)
    for _ in range(int(8 / 0.05)):  # the link is not polled: no heartbeats reach the vehicle
        v.advance(0.05)
    assert v.failsafe == "gcs" and v.mode_name == "LAND"
    assert run_lockstep(v, link, 60, until=lambda: v.on_ground and not v.armed)


def test_estimator_fault_triggers_the_ekf_failsafe(lockstep) -> None:
    v, link = lockstep()
    airborne(v, link, 10)
    v.inject(Fault("estimator_fault", v.t + 1.0))
    run_lockstep(v, link, 2.0)
    assert v.failsafe == "ekf" and link.state.mode == "LAND" and not link.state.estimator_healthy


def test_battery_model_and_drop(lockstep) -> None:
    v, link = lockstep(faults=[Fault("battery_drop", 30.0, value=18.0)])
    airborne(v, link, 10)
    run_lockstep(v, link, 10.0)
    before = link.state.battery_pct
    assert before is not None and 90 < before < 100  # hover drains it
    run_lockstep(v, link, 20.0)
    assert link.state.battery_pct <= 18 and link.state.sys_status.voltage_v < 6 * 3.8


def test_threaded_vehicle_at_speedup(lockstep) -> None:
    with SimVehicle(listen="udpin:127.0.0.1:0", speedup=10.0) as v:
        v.start()
        with MavLink(v.client_url, clock=ScaledWallClock(10.0)) as link:
            assert link.wait_heartbeat(5)
            assert link.wait(lambda s: s.time_boot_s > 5.0, 20)
            with pytest.raises(RuntimeError, match="thread"):
                v.advance(0.1)
        v.stop()


def test_fault_specs() -> None:
    f = parse_fault("delay_commands@5:10,value=2.5,commands=400/176")
    assert (f.kind, f.start_s, f.duration_s) == ("delay_commands", 5, 10)
    assert (f.value, f.commands) == (2.5, (400, 176))
    assert f.active(6) and not f.active(16) and f.applies_to(400) and not f.applies_to(22)
    assert parse_fault("heartbeat_loss").active(0)
    with pytest.raises(LornaError, match="fault kind"):
        parse_fault("meteor_strike@3")
    with pytest.raises(LornaError, match="expected KIND"):
        parse_fault("battery_drop@soon")
