"""A simulated ArduCopter speaking real MAVLink 2 (the vehicle side of the protocol).

:class:`SimVehicle` listens on a UDP (or TCP) URL and behaves, for the subset a
companion computer uses, as ArduCopter does: HEARTBEAT (quadrotor, ArduPilot, ArduCopter
custom modes), SYS_STATUS with sensor health bits and battery, GPS_RAW_INT,
GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE, HOME_POSITION, EXTENDED_SYS_STATE,
EKF_STATUS_REPORT, AUTOPILOT_VERSION, the parameter protocol for a handful of parameters,
and COMMAND_LONG (SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, DO_SET_MODE, COMPONENT_ARM_DISARM,
NAV_TAKEOFF, NAV_LAND) answered with COMMAND_ACK as ArduCopter answers, refusals included
(no arming without a position estimate, no takeoff when disarmed or not in GUIDED), and
SET_POSITION_TARGET_LOCAL_NED / SET_POSITION_TARGET_GLOBAL_INT in GUIDED.

Physics: a point-mass multicopter with horizontal/vertical speed limits and an
acceleration limit (ArduCopter's WPNAV_* parameters), ground contact from a terrain
height function or a :class:`~lorna_geo.core.dem.Dem`, a battery draining with current.

Time: the vehicle owns the simulated clock (:meth:`SimVehicle.clock`, reported as
``time_boot_ms``). Either the caller advances it (:meth:`advance`, lock-step: a whole
flight runs as fast as the CPU allows), or a thread (:meth:`start`) or the
``lorna-geo vehicle`` process runs it at ``speedup`` × real time.

Faults (:class:`Fault`, ``--fault KIND@START[:DURATION][,value=V][,commands=ID/ID]``):
heartbeat_loss, link_loss (nothing in or out), reject_commands, delay_commands (value = s),
estimator_fault (AHRS unhealthy; ArduCopter's EKF failsafe switches to LAND), gps_loss,
battery_drop (value = remaining %). The vehicle's own GCS failsafe (FS_GCS_ENABLE = 5)
lands when it stops hearing the ground station's heartbeat while flying.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import LornaError
from lorna_geo.flight.config import VehicleConfig
from lorna_geo.flight.mavlink_link import (
    ARDUCOPTER_MODE_NAMES,
    ARDUCOPTER_MODES,
    GeoOrigin,
    LandedState,
    enu_to_ned,
    mav2,
    ned_to_enu,
    open_connection,
    parse_signing_key,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)

log = logging.getLogger(__name__)

TerrainFn = Callable[[float, float], float]
G = 9.80665
FAULT_KINDS = ("heartbeat_loss", "link_loss", "reject_commands", "delay_commands",
               "estimator_fault", "gps_loss", "battery_drop")
# sensors ArduCopter reports in SYS_STATUS
_SENSORS = (mav2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mav2.MAV_SYS_STATUS_SENSOR_3D_MAG | mav2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mav2.MAV_SYS_STATUS_SENSOR_GPS | mav2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | mav2.MAV_SYS_STATUS_AHRS | mav2.MAV_SYS_STATUS_SENSOR_BATTERY
            | mav2.MAV_SYS_STATUS_PREARM_CHECK)
_EKF_GOOD = 1 | 2 | 4 | 8 | 16 | 32 | 256 | 512  # attitude, velocities, positions, predicted
_STREAMS = ("HEARTBEAT", "SYS_STATUS", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED",
            "ATTITUDE", "EXTENDED_SYS_STATE", "HOME_POSITION", "EKF_STATUS_REPORT", "SYSTEM_TIME",
            "BATTERY_STATUS")
_FORCE_DISARM = 21196
_SIM_MODES = ("GUIDED", "LAND", "LOITER", "BRAKE", "STABILIZE", "RTL")  # the modes modelled


@dataclass(frozen=True)
class Fault:
    """An injected fault, active in vehicle time [start_s, start_s + duration_s).

    value: delay (s) for delay_commands, remaining battery (%) for battery_drop, the MAV_RESULT
    for reject_commands (default DENIED). commands: MAV_CMD ids affected (empty = all)."""

    kind: str
    start_s: float = 0.0
    duration_s: float = math.inf
    value: float | None = None
    commands: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise LornaError(f"fault kind {self.kind!r}: expected one of {', '.join(FAULT_KINDS)}")

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.start_s + self.duration_s

    def applies_to(self, command: int) -> bool:
        return not self.commands or command in self.commands


def parse_fault(text: str) -> Fault:
    """``KIND[@START][:DURATION][,value=V][,commands=ID/ID...]`` → :class:`Fault`."""
    head, *opts = text.strip().split(",")
    kind, start, duration = head, 0.0, math.inf
    try:
        if "@" in head:
            kind, when = head.split("@", 1)
            if ":" in when:
                s, d = when.split(":", 1)
                start, duration = float(s), float(d)
            else:
                start = float(when)
        kw: dict[str, Any] = {}
        for o in opts:
            k, _, v = o.partition("=")
            if k == "value":
                kw["value"] = float(v)
            elif k == "commands":
                kw["commands"] = tuple(int(c) for c in v.split("/") if c)
            else:
                raise ValueError(f"unknown option {k!r}")
    except ValueError as e:
        raise LornaError(f"--fault {text!r}: {e}; expected "
                         "KIND@START[:DURATION][,value=V][,commands=ID/ID]") from e
    return Fault(kind, start, duration, **kw)


def terrain_function(terrain: TerrainFn | Dem | float | None, fallback: float = 0.0) -> TerrainFn:
    """Height (m, world z) at world (x, y): from a callable, a Dem (bilinear; outside the
    grid or unknown → ``fallback``), a constant, or flat ground at ``fallback``."""
    if terrain is None:
        return lambda x, y: fallback
    if isinstance(terrain, (int, float)):
        z = float(terrain)
        return lambda x, y: z
    if isinstance(terrain, Dem):
        dem = terrain

        def from_dem(x: float, y: float) -> float:
            h = float(dem.sample(float(x), float(y)))  # Dem.sample's scalar fast path
            return h if math.isfinite(h) else fallback

        return from_dem
    return terrain


class SimVehicle:
    """The simulated ArduCopter. Use as a context manager; :meth:`close` frees the socket.

    listen: ``udpin:HOST:PORT`` (port 0 = a free port, see :attr:`port` / :attr:`client_url`),
    ``udpout:HOST:PORT`` or ``tcpin:HOST:PORT``. Positions are world ENU metres.
    """

    def __init__(self, cfg: VehicleConfig | None = None, *, listen: str | None = None,
                 terrain: TerrainFn | Dem | float | None = None, signing_key: str | bytes | None = None,
                 faults: Sequence[Fault] = (), speedup: float = 1.0) -> None:
        self.cfg = cfg or VehicleConfig()
        self.listen = listen or self.cfg.listen
        self.sysid = self.cfg.system_id
        key = parse_signing_key(signing_key)  # before the socket exists: nothing to leak
        self.conn = open_connection(self.listen, self.sysid, mav2.MAV_COMP_ID_AUTOPILOT1)
        if key is not None:
            # ArduPilot with a key set refuses unsigned and badly signed packets alike
            self.conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=None, link_id=0)
        self.signing = key is not None
        self.origin = GeoOrigin(self.cfg.home_lat_deg, self.cfg.home_lon_deg, self.cfg.home_alt_amsl_m)
        x0, y0 = self.cfg.start_xy
        self._terrain = terrain_function(terrain)
        z0 = self._terrain(x0, y0)
        self._terrain = terrain_function(terrain, fallback=z0)
        self.home = np.array([x0, y0, z0], dtype=float)
        self.pos = self.home.copy()
        self.vel = np.zeros(3)
        self.acc = np.zeros(3)
        self.yaw = 0.0  # ENU rad
        self.yaw_target: float | None = None
        self.speedup = float(speedup)
        self.dt = float(self.cfg.physics_dt_s)
        self.t = 0.0
        self.steps = 0
        self.armed = False
        self.mode = ARDUCOPTER_MODES["STABILIZE"]
        self.on_ground = True
        self.takeoff_target_z: float | None = None
        self.target: np.ndarray | None = None
        self.land_xy: np.ndarray | None = None
        self._ground_since = 0.0
        self.consumed_mah = 0.0
        self.current_a = self.cfg.idle_current_a
        self.faults: list[Fault] = list(faults)
        self._battery_drops_done: set[int] = set()
        self._delayed: list[tuple[float, Any]] = []
        self.last_gcs_heartbeat: float | None = None
        self.failsafe: str | None = None
        self.rejected_packets = 0
        self.commands_handled = 0
        self.statustexts: list[str] = []
        self.params: dict[str, float] = {
            "SYSID_THISMAV": float(self.sysid),
            "WPNAV_SPEED": self.cfg.max_speed_xy_mps * 100,
            "WPNAV_SPEED_UP": self.cfg.max_speed_up_mps * 100,
            "WPNAV_SPEED_DN": self.cfg.max_speed_down_mps * 100,
            "WPNAV_ACCEL": self.cfg.max_accel_mps2 * 100,
            "LAND_SPEED": self.cfg.land_speed_mps * 100,
            "LAND_ALT_LOW": self.cfg.land_alt_low_m * 100,
            "FS_GCS_ENABLE": 5.0,
            "FS_GCS_TIMEOUT": self.cfg.gcs_failsafe_timeout_s,
            "FS_EKF_ACTION": 1.0,
            "DISARM_DELAY": self.cfg.disarm_delay_s,
            "BATT_CAPACITY": self.cfg.battery_capacity_mah,
        }
        period = 1.0 / self.cfg.default_stream_rate_hz
        self._intervals: dict[str, float | None] = {m: period for m in _STREAMS}
        self._intervals["HEARTBEAT"] = 1.0
        self._intervals["HOME_POSITION"] = 2.0
        self._intervals["SYSTEM_TIME"] = 1.0
        self._intervals["BATTERY_STATUS"] = 1.0
        self._next_due: dict[str, float] = {m: 0.0 for m in _STREAMS}
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False

    # ---------------------------------------------------------------- plumbing
    @property
    def port(self) -> int:
        """The bound local port (useful with ``udpin:HOST:0``)."""
        sock = getattr(self.conn, "listen", None) or self.conn.port  # tcpin listens on .listen
        return int(sock.getsockname()[1])

    @property
    def client_url(self) -> str:
        """The URL a ground station uses to reach this vehicle."""
        scheme, host, _ = self.listen.split(":")
        if scheme == "udpin":
            return f"udpout:{host}:{self.port}"
        if scheme == "tcpin":
            return f"tcp:{host}:{self.port}"
        return f"udpin:{host}:{self.listen.split(':')[2]}"

    def clock(self) -> float:
        """Simulated time (s since boot): give this to the autonomy in lock-step runs."""
        return self.t

    @property
    def landed_state(self) -> LandedState:
        if self.on_ground:
            return LandedState.ON_GROUND
        if self.mode == ARDUCOPTER_MODES["LAND"]:
            return LandedState.LANDING
        if self.takeoff_target_z is not None:
            return LandedState.TAKEOFF
        return LandedState.IN_AIR

    @property
    def mode_name(self) -> str:
        return ARDUCOPTER_MODE_NAMES.get(self.mode, str(self.mode))

    def terrain_height(self, x: float, y: float) -> float:
        return self._terrain(x, y)

    def battery_pct(self) -> float:
        return max(0.0, 100.0 * (1.0 - self.consumed_mah / self.params["BATT_CAPACITY"]))

    def inject(self, fault: Fault) -> None:
        """Add a fault at run time (its start_s is vehicle time)."""
        with self._lock:
            self.faults.append(fault)

    def _fault(self, kind: str) -> Fault | None:
        for f in self.faults:
            if f.kind == kind and f.active(self.t):
                return f
        return None

    def estimator_ok(self) -> bool:
        return self._fault("estimator_fault") is None

    def gps_ok(self) -> bool:
        return self._fault("gps_loss") is None

    def position_ok(self) -> bool:
        return self.estimator_ok() and self.gps_ok()

    def _text(self, severity: int, text: str) -> None:
        self.statustexts.append(text)
        log.info("vehicle: %s", text)
        if self._fault("link_loss") is None:
            self.conn.mav.statustext_send(severity, text.encode()[:50])

    # ---------------------------------------------------------------- running
    def advance(self, dt: float) -> None:
        """Lock-step: run ``dt`` seconds of simulated time now (physics steps of
        ``cfg.physics_dt_s``), handling messages and sending telemetry as it goes."""
        if self._thread is not None:
            raise RuntimeError("SimVehicle.advance() while its thread runs; use one or the other")
        n = max(1, int(round(dt / self.dt)))
        for _ in range(n):
            self.step()

    def step(self) -> None:
        """One physics step: messages in, physics, failsafes, telemetry out."""
        with self._lock:
            self._receive()
            self._physics(self.dt)
            self.t += self.dt
            self.steps += 1
            self._failsafes()
            self._send_due()

    def start(self) -> SimVehicle:
        """Run in a background thread at ``speedup`` × real time."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self.run, name="SimVehicle", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=5)
            self._thread = None

    def close(self) -> None:
        self.stop()
        if not self._closed:
            self._closed = True
            self.conn.close()

    def __enter__(self) -> SimVehicle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> None:
        """Free-run at ``speedup`` × real time until ``stop`` (or :meth:`stop`) or for
        ``duration_s`` of vehicle time. Sleeps in select() so commands are answered at once."""
        stop = stop or self._stop
        r0, s0 = time.monotonic(), self.t
        t_end = math.inf if duration_s is None else self.t + duration_s
        while not stop.is_set() and self.t < t_end:
            target = s0 + (time.monotonic() - r0) * self.speedup
            n = 0
            while self.t + self.dt <= min(target, t_end) + 1e-9 and n < 2000:
                self.step()
                n += 1
            if n == 2000:  # too slow for this speed-up: drop the backlog rather than spiral
                r0, s0 = time.monotonic(), self.t
            wait = (self.t + self.dt - (s0 + (time.monotonic() - r0) * self.speedup)) / self.speedup
            if wait > 0 and self.conn.select(min(wait, 0.05)):
                with self._lock:
                    self._receive()

    # ---------------------------------------------------------------- receiving
    def _receive(self) -> None:
        while True:
            try:
                msg = self.conn.recv_msg()
            except (ConnectionError, OSError):
                return
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                if "signature" in str(getattr(msg, "reason", "")):
                    self.rejected_packets += 1
                continue
            if self._fault("link_loss") is not None:
                continue
            self._handle(msg)
        if self._delayed:
            due = [m for t, m in self._delayed if t <= self.t]
            self._delayed = [(t, m) for t, m in self._delayed if t > self.t]
            for m in due:
                self._command(m)

    def _for_us(self, msg: Any) -> bool:
        return getattr(msg, "target_system", 0) in (0, self.sysid) and getattr(
            msg, "target_component", 0) in (0, mav2.MAV_COMP_ID_AUTOPILOT1)

    def _handle(self, msg: Any) -> None:
        t = msg.get_type()
        if t == "HEARTBEAT":
            if msg.type == mav2.MAV_TYPE_GCS:
                self.last_gcs_heartbeat = self.t
            return
        if not self._for_us(msg):
            return
        if t == "COMMAND_LONG":
            delay = self._fault("delay_commands")
            if delay is not None and delay.applies_to(msg.command):
                self._delayed.append((self.t + float(delay.value or 1.0), msg))
            else:
                self._command(msg)
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            self._position_target_local(msg)
        elif t == "SET_POSITION_TARGET_GLOBAL_INT":
            self._position_target_global(msg)
        elif t == "PARAM_REQUEST_LIST":
            for i, name in enumerate(self.params):
                self._param_value(name, i)
        elif t == "PARAM_REQUEST_READ":
            names = list(self.params)
            name = msg.param_id if msg.param_index < 0 else (
                names[msg.param_index] if msg.param_index < len(names) else None)
            if name in self.params:
                self._param_value(name, names.index(name))
        elif t == "PARAM_SET" and msg.param_id in self.params:  # ArduPilot ignores unknown names
            self.params[msg.param_id] = float(msg.param_value)
            self._param_value(msg.param_id, list(self.params).index(msg.param_id))

    def _param_value(self, name: str, index: int) -> None:
        self.conn.mav.param_value_send(name.encode(), self.params[name], mav2.MAV_PARAM_TYPE_REAL32,
                                       len(self.params), index)

    def _ack(self, command: int, result: int) -> None:
        if self._fault("link_loss") is None:
            self.conn.mav.command_ack_send(command, result)

    def _command(self, msg: Any) -> None:  # noqa: C901 - one branch per command
        c = msg.command
        self.commands_handled += 1
        rej = self._fault("reject_commands")
        if rej is not None and rej.applies_to(c):
            self._ack(c, int(rej.value) if rej.value is not None else mav2.MAV_RESULT_DENIED)
            return
        A, F = mav2.MAV_RESULT_ACCEPTED, mav2.MAV_RESULT_FAILED
        if c == mav2.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = mav2.mavlink_map[int(msg.param1)].msgname if int(msg.param1) in mav2.mavlink_map else None
            if name not in self._intervals:
                self._ack(c, F)
                return
            us = msg.param2
            if us < 0:
                self._intervals[name] = None
            elif us == 0:
                self._intervals[name] = 1.0 / self.cfg.default_stream_rate_hz
            else:
                self._intervals[name] = us * 1e-6
            self._next_due[name] = self.t
            self._ack(c, A)
        elif c in (mav2.MAV_CMD_REQUEST_MESSAGE, mav2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            mid = 148 if c == mav2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES else int(msg.param1)
            name = mav2.mavlink_map[mid].msgname if mid in mav2.mavlink_map else None
            if name == "AUTOPILOT_VERSION" or name in self._intervals:
                self._ack(c, A)
                self._send(name)
            else:
                self._ack(c, F)
        elif c == mav2.MAV_CMD_DO_SET_MODE:
            mode = int(msg.param2)
            custom = bool(int(msg.param1) & mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
            if not custom or ARDUCOPTER_MODE_NAMES.get(mode) not in _SIM_MODES:
                self._ack(c, F)
            elif mode in (ARDUCOPTER_MODES["GUIDED"], ARDUCOPTER_MODES["LOITER"], ARDUCOPTER_MODES["RTL"]) \
                    and not self.position_ok():
                self._ack(c, F)
                self._text(mav2.MAV_SEVERITY_WARNING, "Flight mode change failed: need position estimate")
            else:
                self._set_mode(mode)
                self._ack(c, A)
        elif c == mav2.MAV_CMD_COMPONENT_ARM_DISARM:
            if msg.param1 >= 0.5:
                self._ack(c, self._try_arm())
            elif self.on_ground or int(msg.param2) == _FORCE_DISARM:
                self._disarm("command")
                self._ack(c, A)
            else:
                self._ack(c, F)  # ArduCopter refuses to disarm in flight unless forced
        elif c == mav2.MAV_CMD_NAV_TAKEOFF:
            if self.mode != ARDUCOPTER_MODES["GUIDED"] or not self.armed or not self.on_ground:
                self._ack(c, F)
                if not self.armed:
                    self._text(mav2.MAV_SEVERITY_WARNING, "Takeoff: not armed")
            else:
                self.takeoff_target_z = self.home[2] + max(float(msg.param7), 1.0)
                self.target = np.array([self.pos[0], self.pos[1], self.takeoff_target_z])
                self.on_ground = False
                self._ack(c, A)
        elif c == mav2.MAV_CMD_NAV_LAND:
            self._set_mode(ARDUCOPTER_MODES["LAND"])
            self._ack(c, A)
        else:
            self._ack(c, mav2.MAV_RESULT_UNSUPPORTED)

    def _try_arm(self) -> int:
        if self.armed:
            return mav2.MAV_RESULT_ACCEPTED
        if not self.position_ok():
            self._text(mav2.MAV_SEVERITY_CRITICAL, "PreArm: Need Position Estimate")
            return mav2.MAV_RESULT_FAILED
        if self.mode == ARDUCOPTER_MODES["LAND"] or self.mode == ARDUCOPTER_MODES["RTL"]:
            self._text(mav2.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable")
            return mav2.MAV_RESULT_FAILED
        if self.battery_pct() < 10.0:
            self._text(mav2.MAV_SEVERITY_CRITICAL, "PreArm: Battery below minimum arming capacity")
            return mav2.MAV_RESULT_FAILED
        self.armed = True
        self._ground_since = self.t
        self.failsafe = None
        return mav2.MAV_RESULT_ACCEPTED

    def _disarm(self, why: str) -> None:
        if self.armed:
            log.debug("vehicle disarmed (%s)", why)
        self.armed = False
        self.takeoff_target_z = None
        self.target = None

    def _set_mode(self, mode: int) -> None:
        self.mode = mode
        name = ARDUCOPTER_MODE_NAMES[mode]
        if name == "LAND":
            self.land_xy = self.pos[:2].copy()
            self.takeoff_target_z = None
        elif name in ("LOITER", "BRAKE", "GUIDED", "STABILIZE"):
            self.target = None if self.on_ground else self.pos.copy()
        elif name == "RTL":
            self.target = np.array([self.home[0], self.home[1], max(self.pos[2], self.home[2] + 15.0)])

    def _position_target_local(self, msg: Any) -> None:
        if self.mode != ARDUCOPTER_MODES["GUIDED"] or not self.armed or self.on_ground \
                or self.takeoff_target_z is not None:
            return  # ArduCopter ignores targets until flying in GUIDED and the takeoff is done
        if msg.type_mask & 7:
            return  # only position targets are modelled
        e, n, u = ned_to_enu(msg.x, msg.y, msg.z)
        if msg.coordinate_frame == mav2.MAV_FRAME_LOCAL_NED:
            self.target = np.array([e, n, u])
        elif msg.coordinate_frame == mav2.MAV_FRAME_LOCAL_OFFSET_NED:
            self.target = self.pos + np.array([e, n, u])
        else:
            return
        if not msg.type_mask & 1024:
            self.yaw_target = yaw_ned_to_enu(msg.yaw)

    def _position_target_global(self, msg: Any) -> None:
        if self.mode != ARDUCOPTER_MODES["GUIDED"] or not self.armed or self.on_ground \
                or self.takeoff_target_z is not None or msg.type_mask & 7:
            return
        x, y, _ = self.origin.to_enu(msg.lat_int * 1e-7, msg.lon_int * 1e-7, 0.0)
        frame = msg.coordinate_frame
        if frame in (mav2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav2.MAV_FRAME_GLOBAL_RELATIVE_ALT):
            z = self.home[2] + msg.alt
        elif frame in (mav2.MAV_FRAME_GLOBAL_INT, mav2.MAV_FRAME_GLOBAL):
            z = msg.alt - self.origin.alt_amsl_m
        elif frame in (mav2.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, mav2.MAV_FRAME_GLOBAL_TERRAIN_ALT):
            z = self._terrain(x, y) + msg.alt
        else:
            return
        self.target = np.array([x, y, z])

    # ---------------------------------------------------------------- physics
    def _physics(self, dt: float) -> None:
        ground = self._terrain(self.pos[0], self.pos[1])
        self._battery(dt)
        if not self.armed or (self.on_ground and self.takeoff_target_z is None):
            self.vel[:] = 0.0
            self.acc[:] = 0.0
            self.pos[2] = ground
            self.on_ground = True
            if self.armed and self.t - self._ground_since > self.params["DISARM_DELAY"]:
                self._disarm("auto-disarm on the ground")
            return
        vmax_xy = self.params["WPNAV_SPEED"] * 0.01
        v_up, v_dn = self.params["WPNAV_SPEED_UP"] * 0.01, self.params["WPNAV_SPEED_DN"] * 0.01
        amax = self.params["WPNAV_ACCEL"] * 0.01
        v_des = np.zeros(3)
        if self.mode == ARDUCOPTER_MODES["LAND"]:
            if self.land_xy is None:
                self.land_xy = self.pos[:2].copy()
            v_des[:2] = self._approach(self.land_xy - self.pos[:2], vmax_xy, amax)
            low = self.pos[2] - ground < self.params["LAND_ALT_LOW"] * 0.01
            v_des[2] = -(self.params["LAND_SPEED"] * 0.01 if low else v_dn)
        elif self.target is not None:
            e = self.target - self.pos
            v_des[:2] = self._approach(e[:2], vmax_xy, amax)
            vz = self._approach(e[2:], v_up if e[2] > 0 else v_dn, amax)
            v_des[2] = vz[0]
            if self.mode == ARDUCOPTER_MODES["RTL"] and np.linalg.norm(e) < 0.3:
                self._set_mode(ARDUCOPTER_MODES["LAND"])
        dv = v_des - self.vel
        lim = amax * dt
        nxy = float(np.hypot(dv[0], dv[1]))
        if nxy > lim:
            dv[:2] *= lim / nxy
        dv[2] = float(np.clip(dv[2], -lim, lim))
        self.acc = dv / dt
        self.vel += dv
        self.pos += self.vel * dt
        if self.yaw_target is not None:
            dyaw = math.remainder(self.yaw_target - self.yaw, 2 * math.pi)
            self.yaw += float(np.clip(dyaw, -math.radians(90) * dt, math.radians(90) * dt))
        if self.takeoff_target_z is not None and self.pos[2] >= self.takeoff_target_z - 0.1:
            self.takeoff_target_z = None  # takeoff complete: GUIDED accepts targets now
            self.target = self.pos.copy()
        ground = self._terrain(self.pos[0], self.pos[1])
        if self.pos[2] <= ground and self.takeoff_target_z is None:
            self.pos[2] = ground
            self.vel[:] = 0.0
            self.on_ground = True
            self._ground_since = self.t
            self.target = None
            if self.mode == ARDUCOPTER_MODES["LAND"]:
                self._disarm("landed")  # ArduCopter disarms on land complete in LAND mode
                self._text(mav2.MAV_SEVERITY_INFO, "Landed")

    @staticmethod
    def _approach(err: np.ndarray, vmax: float, amax: float, kp: float = 1.0) -> np.ndarray:
        """Velocity towards ``err`` limited by vmax, a stopping distance for amax, and a
        proportional band so it settles without overshoot."""
        d = float(np.linalg.norm(err))
        if d < 1e-6:
            return np.zeros_like(err)
        speed = min(vmax, math.sqrt(2 * amax * d) * 0.8, kp * d)
        return err / d * speed

    def _battery(self, dt: float) -> None:
        for i, f in enumerate(self.faults):
            if f.kind == "battery_drop" and f.active(self.t) and i not in self._battery_drops_done:
                self._battery_drops_done.add(i)
                level = 20.0 if f.value is None else float(f.value)
                self.consumed_mah = max(self.consumed_mah,
                                        (1 - level / 100.0) * self.params["BATT_CAPACITY"])
        if not self.armed:
            self.current_a = self.cfg.idle_current_a
        elif self.on_ground:
            self.current_a = 2.0
        else:
            self.current_a = self.cfg.hover_current_a * (1 + 0.05 * float(np.linalg.norm(self.vel)))
        self.consumed_mah += self.current_a * dt / 3.6

    def _failsafes(self) -> None:
        flying = self.armed and not self.on_ground
        if not flying:
            return
        if self.mode != ARDUCOPTER_MODES["LAND"]:
            if not self.estimator_ok() and self.params["FS_EKF_ACTION"] >= 1:
                self.failsafe = "ekf"
                self._set_mode(ARDUCOPTER_MODES["LAND"])
                self._text(mav2.MAV_SEVERITY_CRITICAL, "EKF Failsafe: changed to LAND Mode")
            elif (self.params["FS_GCS_ENABLE"] > 0 and self.last_gcs_heartbeat is not None
                  and self.t - self.last_gcs_heartbeat > self.params["FS_GCS_TIMEOUT"]):
                self.failsafe = "gcs"
                self._set_mode(ARDUCOPTER_MODES["LAND"])
                self._text(mav2.MAV_SEVERITY_CRITICAL, "GCS Failsafe: changed to LAND Mode")

    # ---------------------------------------------------------------- telemetry
    def _send_due(self) -> None:
        if self._fault("link_loss") is not None:
            return
        for name, interval in self._intervals.items():
            if interval is None or self.t < self._next_due[name]:
                continue
            self._next_due[name] = max(self._next_due[name] + interval, self.t)
            if name == "HEARTBEAT" and self._fault("heartbeat_loss") is not None:
                continue
            self._send(name)

    def _send(self, name: str) -> None:  # noqa: C901 - one branch per message
        m = self.conn.mav
        tb = int(self.t * 1000) & 0xFFFFFFFF
        n, e, d = enu_to_ned(*self.pos)
        vn, ve, vd = enu_to_ned(*self.vel)
        lat, lon, alt = self.origin.to_geodetic(*self.pos)
        if name == "HEARTBEAT":
            base = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav2.MAV_MODE_FLAG_STABILIZE_ENABLED
            if self.mode in (ARDUCOPTER_MODES["GUIDED"], ARDUCOPTER_MODES["AUTO"], ARDUCOPTER_MODES["RTL"]):
                base |= mav2.MAV_MODE_FLAG_GUIDED_ENABLED
            if self.armed:
                base |= mav2.MAV_MODE_FLAG_SAFETY_ARMED
            status = (mav2.MAV_STATE_CRITICAL if self.failsafe else
                      mav2.MAV_STATE_ACTIVE if self.armed else mav2.MAV_STATE_STANDBY)
            m.heartbeat_send(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode,
                             status)
        elif name == "SYS_STATUS":
            health = _SENSORS
            if not self.gps_ok():
                health &= ~mav2.MAV_SYS_STATUS_SENSOR_GPS
            if not self.estimator_ok():
                health &= ~mav2.MAV_SYS_STATUS_AHRS
            if self.battery_pct() < 15.0:
                health &= ~mav2.MAV_SYS_STATUS_SENSOR_BATTERY
            if not self.position_ok():
                health &= ~mav2.MAV_SYS_STATUS_PREARM_CHECK
            m.sys_status_send(_SENSORS, _SENSORS, health, 200, int(self._voltage() * 1000),
                              int(self.current_a * 100), int(round(self.battery_pct())), 0, 0, 0, 0, 0, 0)
        elif name == "GPS_RAW_INT":
            fix = 3 if self.gps_ok() else 1
            m.gps_raw_int_send(int(self.t * 1e6), fix, int(round(lat * 1e7)), int(round(lon * 1e7)),
                               int(round(alt * 1000)), 80 if fix == 3 else 9999, 120,
                               int(np.hypot(self.vel[0], self.vel[1]) * 100), 0, 14 if fix == 3 else 3)
        elif name == "GLOBAL_POSITION_INT":
            hdg = int(math.degrees(yaw_enu_to_ned(self.yaw)) % 360 * 100)
            m.global_position_int_send(tb, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                       int(round(alt * 1000)),
                                       int(round((self.pos[2] - self.home[2]) * 1000)),
                                       int(round(vn * 100)), int(round(ve * 100)), int(round(vd * 100)), hdg)
        elif name == "LOCAL_POSITION_NED":
            m.local_position_ned_send(tb, n, e, d, vn, ve, vd)
        elif name == "ATTITUDE":
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            a_fwd = self.acc[0] * c + self.acc[1] * s
            a_left = -self.acc[0] * s + self.acc[1] * c
            m.attitude_send(tb, -math.atan2(a_left, G), math.atan2(a_fwd, G), yaw_enu_to_ned(self.yaw),
                            0, 0, 0)
        elif name == "EXTENDED_SYS_STATE":
            m.extended_sys_state_send(mav2.MAV_VTOL_STATE_UNDEFINED, int(self.landed_state))
        elif name == "HOME_POSITION":
            hn, he, hd = enu_to_ned(*self.home)
            hlat, hlon, halt = self.origin.to_geodetic(*self.home)
            m.home_position_send(int(round(hlat * 1e7)), int(round(hlon * 1e7)), int(round(halt * 1000)),
                                 hn, he, hd, [1, 0, 0, 0], 0, 0, 0, int(self.t * 1e6))
        elif name == "EKF_STATUS_REPORT":
            flags = _EKF_GOOD if self.position_ok() else 1
            m.ekf_status_report_send(flags, 0.05, 0.05 if self.position_ok() else 2.0, 0.05, 0.05, 0.0)
        elif name == "SYSTEM_TIME":
            m.system_time_send(int(time.time() * 1e6), tb)
        elif name == "BATTERY_STATUS":
            cells = [int(self._voltage() / self.cfg.battery_cells * 1000)] * self.cfg.battery_cells
            cells += [65535] * (10 - len(cells))
            m.battery_status_send(0, mav2.MAV_BATTERY_FUNCTION_ALL, mav2.MAV_BATTERY_TYPE_LIPO, 32767,
                                  cells[:10], int(self.current_a * 100), int(self.consumed_mah), -1,
                                  int(round(self.battery_pct())))
        elif name == "AUTOPILOT_VERSION":
            caps = (mav2.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | mav2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | mav2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mav2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
            version = (4 << 24) | (5 << 16) | (7 << 8) | 255  # "4.5.7 official"
            m.autopilot_version_send(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.sysid)

    def _voltage(self) -> float:
        soc = self.battery_pct() / 100.0
        return self.cfg.battery_cells * (3.5 + 0.7 * soc) - 0.01 * self.current_a


def run_vehicle_process(cfg: VehicleConfig, listen: str, speedup: float, terrain: Path | None,
                        signing_key: str | None, faults: Sequence[Fault], duration_s: float | None,
                        stop: threading.Event,
                        on_ready: Callable[[SimVehicle], None] | None = None) -> SimVehicle:
    """Body of ``lorna-geo vehicle``: build the vehicle, announce it, run until ``stop``."""
    dem = Dem.load_npz(terrain) if terrain is not None else None
    veh = SimVehicle(cfg, listen=listen, terrain=dem, signing_key=signing_key, faults=faults, speedup=speedup)
    try:
        if on_ready is not None:
            on_ready(veh)
        veh.run(duration_s=duration_s, stop=stop)
    finally:
        veh.close()
    return veh
