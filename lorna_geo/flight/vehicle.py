"""A simulated ArduCopter speaking real MAVLink 2 (the vehicle side of the protocol).

:class:`SimVehicle` listens on a UDP (or TCP) URL and behaves, for the subset a
companion computer uses, as ArduCopter does: HEARTBEAT (quadrotor, ArduPilot, ArduCopter
custom modes), SYS_STATUS with sensor health bits and battery, GPS_RAW_INT,
GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE, HOME_POSITION, GPS_GLOBAL_ORIGIN,
EXTENDED_SYS_STATE, EKF_STATUS_REPORT, AUTOPILOT_VERSION, the parameter protocol for a
handful of parameters, REQUEST_DATA_STREAM, and COMMAND_LONG / COMMAND_INT
(SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, DO_SET_MODE, COMPONENT_ARM_DISARM, NAV_TAKEOFF,
NAV_LAND) answered with COMMAND_ACK as ArduCopter answers, refusals included (no arming
without a position estimate, no takeoff when disarmed or not in GUIDED), and
SET_POSITION_TARGET_LOCAL_NED / SET_POSITION_TARGET_GLOBAL_INT in GUIDED.

Strict (``VehicleConfig.strict``, docs/mavlink.md), as ArduCopter on a new link: only
HEARTBEAT until streams are requested; the EKF uses GPS ``ekf_ready_delay_s`` after the
first packet from a client (a 3-D fix half-way there), and only then is home set (sent once
with GPS_GLOBAL_ORIGIN), LOCAL_POSITION_NED sent (relative to that EKF origin: where the
vehicle stood) and arming allowed; before, arming and GUIDED are refused with ArduCopter's
STATUSTEXTs ("PreArm: GPS 1: Bad fix", "PreArm: AHRS: waiting for home", ...), repeated
every 30 s as ArduCopter does. Not strict: every stream at once, ready at boot, local frame
= world ENU (the old behaviour).

Hostile input (:mod:`lorna_geo.flight.vehicle_input`): nothing a peer sends can raise out
of the receive loop or put NaN into the physics; bad commands get MAV_RESULT_DENIED, bad
setpoints and parameter values are dropped and counted; with ``sysid_enforce`` only our own
system id and the GCS's are heard; with a signing key unsigned packets are dropped.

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
from pathlib import Path
from typing import Any

import numpy as np

from lorna_geo.core.dem import Dem
from lorna_geo.flight.config import VehicleConfig
from lorna_geo.flight.mavlink_link import (
    ARDUCOPTER_MODE_NAMES,
    ARDUCOPTER_MODES,
    MAX_POSITION_M,
    GeoOrigin,
    LandedState,
    enu_to_ned,
    mav2,
    ned_to_enu,
    open_connection,
    parse_signing_key,
    yaw_ned_to_enu,
)
from lorna_geo.flight.vehicle_faults import FAULT_KINDS, Fault, TerrainFn, parse_fault, terrain_function
from lorna_geo.flight.vehicle_input import (
    DATA_STREAMS,
    SUPPORTED_COMMANDS,
    Command,
    check_command,
    check_global_target,
    check_local_target,
    check_param,
    mask_ok,
)
from lorna_geo.flight.vehicle_physics import VehiclePhysics
from lorna_geo.flight.vehicle_telemetry import VehicleTelemetry

__all__ = ["FAULT_KINDS", "Fault", "SimVehicle", "TerrainFn", "parse_fault", "run_vehicle_process",
           "terrain_function"]

log = logging.getLogger(__name__)

_STREAMS = ("HEARTBEAT", "SYS_STATUS", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED",
            "ATTITUDE", "EXTENDED_SYS_STATE", "HOME_POSITION", "EKF_STATUS_REPORT", "SYSTEM_TIME",
            "BATTERY_STATUS", "GPS_GLOBAL_ORIGIN")
_GPS_MODES = ("GUIDED", "LOITER", "RTL", "AUTO", "BRAKE", "CIRCLE", "SMART_RTL")  # requires_GPS()
_PREARM_DISPLAY_S = 30.0  # ArduCopter repeats its pre-arm failures every 30 s
_BAD_FIELDS = (ValueError, TypeError, OverflowError, AttributeError, KeyError, IndexError)
_FORCE_DISARM = 21196
_SIM_MODES = ("GUIDED", "LAND", "LOITER", "BRAKE", "STABILIZE", "RTL")  # the modes modelled


class SimVehicle(VehiclePhysics, VehicleTelemetry):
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
        self.gust = np.zeros(2)  # the wind's horizontal velocity (m/s), see VehicleConfig
        self._gust_rng = np.random.default_rng(self.cfg.gust_seed)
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
        self.strict = self.cfg.strict
        self.client_since: float | None = None  # vehicle time of the first packet from a client
        # the EKF origin in world ENU: where the vehicle stood when the EKF first used GPS
        # (strict) or the world origin (generous: LOCAL_POSITION_NED is then world ENU)
        self.ekf_origin: np.ndarray | None = None if self.strict else np.zeros(3)
        self.ekf_ready_t: float | None = None if self.strict else 0.0  # when it got there
        self._gps_fixed = not self.strict
        self._prearm_shown = -math.inf
        # what the hostile-input checks refused: packets with a bad signature, other bad
        # packets (bad CRC, junk bytes, fields pymavlink or we cannot take), commands
        # DENIED, setpoints and parameter values dropped, packets of other system ids
        # dropped by sysid_enforce
        self.rejected_packets = 0
        self.bad_packets = 0
        self.denied_commands = 0
        self.bad_setpoints = 0
        self.bad_params = 0
        self.foreign_dropped = 0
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
        self._intervals["GPS_GLOBAL_ORIGIN"] = None
        if self.strict:  # ArduCopter streams nothing on a new link but its heartbeat
            self._intervals = {m: (1.0 if m == "HEARTBEAT" else None) for m in _STREAMS}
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
        """A 3-D fix: not lost to a fault and, when strict, half-way to the EKF's delay."""
        return self._gps_fixed and self._fault("gps_loss") is None

    def ekf_ready(self) -> bool:
        """The EKF uses GPS and has its origin (strict: only after the boot delay)."""
        return self.ekf_origin is not None

    def position_ok(self) -> bool:
        return self.estimator_ok() and self.gps_ok() and self.ekf_ready()

    def local_position(self) -> np.ndarray | None:
        """Position in the vehicle's local frame (ENU, relative to the EKF origin)."""
        return None if self.ekf_origin is None else self.pos - self.ekf_origin

    def _boot(self) -> None:
        """Strict: the GPS gets its fix, then the EKF its origin (home is set there), on
        the schedule of ArduCopter SITL counted from the first client packet."""
        if self.client_since is None or self.ekf_origin is not None:
            return
        since = self.t - self.client_since
        delay = self.cfg.ekf_ready_delay_s
        if not self._gps_fixed and since >= 0.5 * delay:
            self._gps_fixed = True
        if since >= delay and self.gps_ok() and self.estimator_ok():
            self.ekf_origin = self.pos.copy()
            self.home = self.pos.copy()
            self.ekf_ready_t = self.t
            self._text(mav2.MAV_SEVERITY_INFO, "EKF3 IMU0 origin set")
            self._text(mav2.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS")
            if self._fault("link_loss") is None:  # ArduPilot announces both (AP_AHRS::set_home)
                self._send("HOME_POSITION")
                self._send("GPS_GLOBAL_ORIGIN")

    def _prearm_failures(self) -> list[str]:
        """ArduCopter's pre-arm texts for the states modelled (AP_Arming, AP_Arming_Copter)."""
        why = []
        if not self._gps_fixed or self._fault("gps_loss") is not None:
            why.append("PreArm: GPS 1: Bad fix")
        elif not self.ekf_ready():
            why.append("PreArm: AHRS: waiting for home")
        if not self.estimator_ok():
            why.append("PreArm: EKF attitude is bad")
        if self.mode_name in _GPS_MODES and not self.position_ok():
            why.append("PreArm: Need Position Estimate")
        if self.battery_pct() < 10.0:
            why.append("PreArm: Battery below minimum arming capacity")
        return why

    def _prearm_display(self) -> None:
        """ArduCopter shows its pre-arm failures every 30 s while disarmed (the first 15 s
        after boot)."""
        if not self.strict or self.armed or self.client_since is None:
            return
        if self._prearm_shown == -math.inf:
            self._prearm_shown = self.client_since - _PREARM_DISPLAY_S / 2
        if self.t - self._prearm_shown >= _PREARM_DISPLAY_S:
            self._prearm_shown = self.t
            for text in self._prearm_failures():
                self._text(mav2.MAV_SEVERITY_CRITICAL, text)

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
            self._boot()
            self._physics(self.dt)
            self.t += self.dt
            self.steps += 1
            self._failsafes()
            self._prearm_display()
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
            except Exception as e:  # noqa: BLE001 - junk that trips pymavlink must not stop us
                self.bad_packets += 1
                log.debug("vehicle: unparseable packet dropped: %r", e)
                continue
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                if "signature" in str(getattr(msg, "reason", "")):
                    self.rejected_packets += 1
                else:
                    self.bad_packets += 1
                continue
            if self._fault("link_loss") is not None:
                continue
            try:
                self._handle(msg)
            except _BAD_FIELDS as e:
                self.bad_packets += 1
                log.debug("vehicle: bad %s dropped: %s", msg.get_type(), e)
        if self._delayed:
            due = [m for t, m in self._delayed if t <= self.t]
            self._delayed = [(t, m) for t, m in self._delayed if t > self.t]
            for m in due:
                self._command(m)

    def _for_us(self, msg: Any) -> bool:
        return getattr(msg, "target_system", 0) in (0, self.sysid) and getattr(
            msg, "target_component", 0) in (0, mav2.MAV_COMP_ID_AUTOPILOT1)

    def _handle(self, msg: Any) -> None:  # noqa: C901 - one branch per message type
        t = msg.get_type()
        src = msg.get_srcSystem()
        if self.cfg.sysid_enforce and src not in (self.sysid, self.cfg.gcs_system_id) \
                and t not in ("RADIO", "RADIO_STATUS"):
            self.foreign_dropped += 1  # ArduPilot's accept_packet with SYSID_ENFORCE
            return
        if self.client_since is None and src != self.sysid:
            self.client_since = self.t  # SITL boots when its first client connects
        if t == "HEARTBEAT":
            # only the GCS's heartbeat (MAV_GCS_SYSID) holds off the GCS failsafe
            if msg.type == mav2.MAV_TYPE_GCS and src == self.cfg.gcs_system_id:
                self.last_gcs_heartbeat = self.t
            return
        if not self._for_us(msg):
            return
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            cmd = Command.from_msg(msg)
            delay = self._fault("delay_commands")
            if delay is not None and delay.applies_to(cmd.command):
                self._delayed.append((self.t + float(delay.value or 1.0), cmd))
            else:
                self._command(cmd)
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            self._position_target_local(msg)
        elif t == "SET_POSITION_TARGET_GLOBAL_INT":
            self._position_target_global(msg)
        elif t == "REQUEST_DATA_STREAM":
            self._data_stream(msg.req_stream_id, msg.req_message_rate, msg.start_stop)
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
            why = check_param(msg.param_id, float(msg.param_value))
            if why is not None:
                self.bad_params += 1
                log.debug("vehicle: PARAM_SET refused: %s", why)
                return
            # SYSID_THISMAV is stored but, as on ArduPilot, takes effect at the next boot
            self.params[msg.param_id] = float(msg.param_value)
            self._param_value(msg.param_id, list(self.params).index(msg.param_id))

    def _data_stream(self, stream_id: int, rate_hz: int, start: int) -> None:
        """REQUEST_DATA_STREAM (the SRn_ parameters' message): a group of streams at a rate."""
        for name in DATA_STREAMS.get(stream_id, ()):
            if start and rate_hz > 0:
                self._intervals[name] = 1.0 / min(float(rate_hz), 50.0)  # ArduPilot's cap
                self._next_due[name] = self.t
            else:
                self._intervals[name] = None

    def _param_value(self, name: str, index: int) -> None:
        self.conn.mav.param_value_send(name.encode(), self.params[name], mav2.MAV_PARAM_TYPE_REAL32,
                                       len(self.params), index)

    def _ack(self, cmd: Command, result: int) -> None:
        if self._fault("link_loss") is None:  # to its sender, as ArduPilot addresses it
            self.conn.mav.command_ack_send(cmd.command, result, 0, 0, cmd.src_system, cmd.src_component)

    def _command(self, cmd: Command) -> None:  # noqa: C901 - one branch per command
        c, p = cmd.command, cmd.params
        self.commands_handled += 1
        rej = self._fault("reject_commands")
        if rej is not None and rej.applies_to(c):
            self._ack(cmd, int(rej.value) if rej.value is not None else mav2.MAV_RESULT_DENIED)
            return
        if c not in SUPPORTED_COMMANDS:
            self._ack(cmd, mav2.MAV_RESULT_UNSUPPORTED)
            return
        why = check_command(cmd)
        if why is not None:
            self.denied_commands += 1
            log.debug("vehicle: command %d denied: %s", c, why)
            self._ack(cmd, mav2.MAV_RESULT_DENIED)
            return
        A, F = mav2.MAV_RESULT_ACCEPTED, mav2.MAV_RESULT_FAILED
        if c == mav2.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid = int(p[0])
            name = mav2.mavlink_map[mid].msgname if mid in mav2.mavlink_map else None
            if name not in self._intervals or name == "HEARTBEAT":  # the heartbeat is always 1 Hz
                self._ack(cmd, F)
                return
            us = p[1]
            if us < 0:
                self._intervals[name] = None
            elif us == 0:
                self._intervals[name] = 1.0 / self.cfg.default_stream_rate_hz
            else:
                self._intervals[name] = max(us * 1e-6, self.dt)
            self._next_due[name] = self.t
            self._ack(cmd, A)
        elif c in (mav2.MAV_CMD_REQUEST_MESSAGE, mav2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            mid = 148 if c == mav2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES else int(p[0])
            name = mav2.mavlink_map[mid].msgname if mid in mav2.mavlink_map else None
            if name == "AUTOPILOT_VERSION" or name in self._intervals:
                self._ack(cmd, A)
                self._send(name)  # nothing goes out for what is not there yet (home)
            else:
                self._ack(cmd, F)
        elif c == mav2.MAV_CMD_DO_SET_MODE:
            mode = int(p[1])
            custom = bool(int(p[0]) & mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
            name = ARDUCOPTER_MODE_NAMES.get(mode)
            if not custom or name not in _SIM_MODES:
                self._ack(cmd, F)
            elif name in _GPS_MODES and not self._mode_position_ok():
                self._ack(cmd, F)  # ArduPilot queues the text as it refuses: it follows the ACK
                self._text(mav2.MAV_SEVERITY_WARNING, f"Mode change to {name} failed: requires position")
            else:
                self._set_mode(mode)
                self._ack(cmd, A)
        elif c == mav2.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                result, why = self._try_arm()
                self._ack(cmd, result)
                for text in why:  # after the ACK, as ArduPilot's queued texts
                    self._text(mav2.MAV_SEVERITY_CRITICAL, text)
            elif self.on_ground or int(p[1]) == _FORCE_DISARM:
                self._disarm("command")
                self._ack(cmd, A)
            else:
                self._ack(cmd, F)  # ArduCopter refuses to disarm in flight unless forced
        elif c == mav2.MAV_CMD_NAV_TAKEOFF:
            if self.mode != ARDUCOPTER_MODES["GUIDED"] or not self.armed or not self.on_ground:
                self._ack(cmd, F)
                if not self.armed:
                    self._text(mav2.MAV_SEVERITY_WARNING, "Takeoff: not armed")
            else:
                self.takeoff_target_z = self.home[2] + max(p[6], 1.0)
                self.target = np.array([self.pos[0], self.pos[1], self.takeoff_target_z])
                self.on_ground = False
                self._ack(cmd, A)
        elif c == mav2.MAV_CMD_NAV_LAND:
            self._set_mode(ARDUCOPTER_MODES["LAND"])
            self._ack(cmd, A)

    def _try_arm(self) -> tuple[int, list[str]]:
        """MAV_RESULT and the texts saying why not (ArduCopter runs every check and
        reports each failure)."""
        if self.armed:
            return mav2.MAV_RESULT_ACCEPTED, []
        why = self._prearm_failures()
        if why:
            return mav2.MAV_RESULT_FAILED, why
        if self.mode == ARDUCOPTER_MODES["LAND"] or self.mode == ARDUCOPTER_MODES["RTL"]:
            return mav2.MAV_RESULT_FAILED, ["Arm: Mode not armable"]
        self.armed = True
        self._ground_since = self.t
        self.failsafe = None
        return mav2.MAV_RESULT_ACCEPTED, []

    def _mode_position_ok(self) -> bool:
        """Position enough for a GPS mode: ArduCopter's ekf_has_absolute_position takes the
        EKF's *predicted* absolute position while disarmed, i.e. once the GPS has its fix
        (SITL 4.7 accepted GUIDED ~25 s before its EKF used GPS)."""
        return self.position_ok() or (not self.armed and self.gps_ok() and self.estimator_ok())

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

    def _guided_flying(self) -> bool:
        """ArduCopter takes targets only flying in GUIDED with the takeoff done."""
        return (self.mode == ARDUCOPTER_MODES["GUIDED"] and self.armed and not self.on_ground
                and self.takeoff_target_z is None and self.ekf_origin is not None)

    def _bad_setpoint(self, kind: str, why: str) -> None:
        self.bad_setpoints += 1
        log.debug("vehicle: %s dropped: %s", kind, why)

    def _position_target_local(self, msg: Any) -> None:
        local = self.local_position()
        why = check_local_target(msg, enu_to_ned(*(local if local is not None else self.pos)))
        if why is not None:
            self._bad_setpoint("SET_POSITION_TARGET_LOCAL_NED", why)  # the target stays as it was
            return
        if not self._guided_flying() or not mask_ok(msg.type_mask):
            return  # ignored (only position targets are modelled)
        assert self.ekf_origin is not None
        e, n, u = ned_to_enu(msg.x, msg.y, msg.z)
        if msg.coordinate_frame == mav2.MAV_FRAME_LOCAL_NED:  # relative to the EKF origin
            self.target = self.ekf_origin + np.array([e, n, u])
        else:
            self.target = self.pos + np.array([e, n, u])
        if not msg.type_mask & 1024:
            self.yaw_target = yaw_ned_to_enu(msg.yaw)

    def _position_target_global(self, msg: Any) -> None:
        why = check_global_target(msg)
        if why is not None:
            self._bad_setpoint("SET_POSITION_TARGET_GLOBAL_INT", why)
            return
        if not self._guided_flying() or not mask_ok(msg.type_mask):
            return
        x, y, _ = self.origin.to_enu(msg.lat_int * 1e-7, msg.lon_int * 1e-7, 0.0)
        if abs(x) > MAX_POSITION_M or abs(y) > MAX_POSITION_M:
            self._bad_setpoint("SET_POSITION_TARGET_GLOBAL_INT", f"{math.hypot(x, y):.0f} m away")
            return
        frame = msg.coordinate_frame
        if frame in (mav2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav2.MAV_FRAME_GLOBAL_RELATIVE_ALT):
            z = self.home[2] + msg.alt
        elif frame in (mav2.MAV_FRAME_GLOBAL_INT, mav2.MAV_FRAME_GLOBAL):
            z = msg.alt - self.origin.alt_amsl_m
        elif frame in (mav2.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, mav2.MAV_FRAME_GLOBAL_TERRAIN_ALT):
            z = self._terrain(x, y) + msg.alt
        else:
            self._bad_setpoint("SET_POSITION_TARGET_GLOBAL_INT", f"frame {frame} not supported")
            return
        self.target = np.array([x, y, z])
        if not msg.type_mask & 1024:
            self.yaw_target = yaw_ned_to_enu(msg.yaw)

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
