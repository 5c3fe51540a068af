"""Flight benchmark: COMMAND_LONG → COMMAND_ACK round trip on loopback, and the simulated
vehicle's step rate at speed-up 10.

References measured in the same run:
- round trip: a bare UDP echo (a thread answering each datagram from a select() loop, as
  the vehicle's loop does) of a packet of the same size, no MAVLink at all;
- step rate: the vehicle stepped in lock-step as fast as it goes (the headroom there is
  over the 1000 steps/s that speed-up 10 needs at the 10 ms physics step).
"""

from __future__ import annotations

import logging
import select
import socket
import statistics
import threading
import time

from lorna_geo.flight.clock import ScaledWallClock
from lorna_geo.flight.mavlink_link import MavLink, mav2
from lorna_geo.flight.vehicle import SimVehicle

log = logging.getLogger(__name__)


def _udp_echo_rtt(n: int, size: int) -> list[float]:
    srv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    srv.bind(("127.0.0.1", 0))
    srv.setblocking(False)
    stop = threading.Event()

    def echo() -> None:
        while not stop.is_set():
            r, _, _ = select.select([srv], [], [], 0.05)
            if r:
                data, addr = srv.recvfrom(2048)
                srv.sendto(data, addr)

    th = threading.Thread(target=echo, daemon=True)
    th.start()
    cli = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cli.settimeout(1.0)
    payload = b"x" * size
    out = []
    try:
        for _ in range(n):
            t0 = time.perf_counter()
            cli.sendto(payload, srv.getsockname())
            cli.recvfrom(2048)
            out.append(time.perf_counter() - t0)
    finally:
        stop.set()
        th.join()
        cli.close()
        srv.close()
    return out


def _command_rtt(n: int) -> tuple[list[float], int]:
    with SimVehicle(listen="udpin:127.0.0.1:0", speedup=1.0) as v, \
            MavLink(v.client_url, clock=ScaledWallClock(1.0), command_retries=0) as link:
        v.start()
        if not link.wait_heartbeat(5):
            raise RuntimeError("bench: no heartbeat from the simulated vehicle")
        out, failed = [], 0
        for _ in range(n):
            link.poll()  # drain telemetry so it does not count against the round trip
            t0 = time.perf_counter()
            pc = link.command_long(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, mav2.MAVLINK_MSG_ID_ATTITUDE, 250000)
            dt = time.perf_counter() - t0
            if pc.accepted:
                out.append(dt)
            else:
                failed += 1
        v.stop()
    return out, failed


def _step_rate_speedup(speedup: float, wall_s: float) -> tuple[float, float]:
    """(steps per wall second, simulated seconds per wall second) of the threaded vehicle
    with a ground link attached that polls telemetry and sends heartbeats."""
    with SimVehicle(listen="udpin:127.0.0.1:0", speedup=speedup) as v, \
            MavLink(v.client_url, clock=ScaledWallClock(speedup)) as link:
        link.set_telemetry_rates(10.0)
        v.start()
        link.wait_heartbeat(5)
        s0, t0, w0 = v.steps, v.t, time.perf_counter()
        while time.perf_counter() - w0 < wall_s:
            link.poll()
            link.conn.select(0.005)
        s1, t1, w1 = v.steps, v.t, time.perf_counter()
        v.stop()
    return (s1 - s0) / (w1 - w0), (t1 - t0) / (w1 - w0)


def _step_rate_lockstep(sim_s: float) -> float:
    with SimVehicle(listen="udpin:127.0.0.1:0") as v, MavLink(v.client_url, clock=v.clock) as link:
        link.set_telemetry_rates(10.0)
        w0, s0 = time.perf_counter(), v.steps
        while v.t < sim_s:
            v.advance(0.05)
            link.poll()
        return (v.steps - s0) / (time.perf_counter() - w0)


def run(quick: bool = False) -> dict:
    repeats = 3 if quick else 5
    n = 50 if quick else 200
    wall = 1.0 if quick else 3.0
    rtt_med, echo_med, rates, rtfs, lock = [], [], [], [], []
    failed = 0
    for _ in range(repeats):
        r, f = _command_rtt(n)
        failed += f
        rtt_med.append(statistics.median(r))
        echo_med.append(statistics.median(_udp_echo_rtt(n, 41)))  # COMMAND_LONG is 41 bytes + header
        sr, rtf = _step_rate_speedup(10.0, wall)
        rates.append(sr)
        rtfs.append(rtf)
        lock.append(_step_rate_lockstep(20.0 if quick else 60.0))
    rtt, echo = statistics.median(rtt_med), statistics.median(echo_med)
    rate, lockrate = statistics.median(rates), statistics.median(lock)
    res = {
        "command_rtt_median_ms": rtt * 1e3,
        "udp_echo_rtt_median_ms (reference)": echo * 1e3,
        "command_rtt / udp_echo": rtt / echo,
        "commands_without_ack": failed,
        "speedup10_steps_per_s": rate,
        "speedup10_required_steps_per_s": 10.0 / 0.01,
        "speedup10_achieved_speedup": statistics.median(rtfs),
        "lockstep_max_steps_per_s (reference)": lockrate,
        "lockstep_headroom_over_speedup10": lockrate / 1000.0,
        "repeats": repeats,
        "commands_per_repeat": n,
    }
    log.info("flight bench: %s", res)
    return res
