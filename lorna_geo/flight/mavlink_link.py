"""Ground side of MAVLink 2: the one module (with the simulated vehicle) that uses pymavlink.

:class:`MavLink` connects by URL (``udpin:``, ``udpout:``, ``tcp:``), sends our HEARTBEAT
and watches the vehicle's, requests message intervals (MAV_CMD_SET_MESSAGE_INTERVAL),
sends COMMAND_LONG and tracks COMMAND_ACK with timeouts and retries, signs with MAVLink 2
signing when a key is given, writes a telemetry log (.tlog, readable by ``mavlogdump.py``)
and turns telemetry into typed SI-unit ENU dataclasses (:class:`VehicleState`).

Frames: MAVLink's local frame is NED; ours is ENU (DESIGN §3). The conversion happens here
only (:func:`ned_to_enu`, :func:`enu_to_ned`, yaw), the vehicle side of the protocol uses the
same functions. Body rates and attitude: roll as is, pitch negated, yaw_enu = π/2 − yaw_ned.

Time: every timeout, retry and heartbeat period is measured on the ``clock`` the link is
given (a callable returning seconds). In a lock-step simulation that is the simulated
vehicle's clock, so nothing depends on wall-clock time; only the blocking helpers
(:meth:`MavLink.wait`, :meth:`MavLink.complete`) also bound their wait in wall time so a
dead peer cannot hang a script.

Autopilots: ArduCopter semantics first (GUIDED = custom mode 4, LAND = 9, NAV_TAKEOFF
altitude relative to home). PX4 where it differs: modes are main/sub modes (OFFBOARD = 6,
AUTO.LAND = 4/6, AUTO.TAKEOFF = 4/2), NAV_TAKEOFF altitude is AMSL, and OFFBOARD needs a
stream of setpoints, which :meth:`MavLink.poll` keeps sending.
"""

from __future__ import annotations

import enum
import logging
import math
import os
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink picks its wire protocol

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mav2  # noqa: E402

from lorna_geo.core.errors import LornaError  # noqa: E402

mavutil.set_dialect("ardupilotmega")

log = logging.getLogger(__name__)

Clock = Callable[[], float]

EARTH_RADIUS_M = 6378137.0
ARDUCOPTER_MODES: dict[str, int] = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
    "CIRCLE": 7, "LAND": 9, "BRAKE": 17, "SMART_RTL": 21,
}
ARDUCOPTER_MODE_NAMES = {v: k for k, v in ARDUCOPTER_MODES.items()}
# PX4 custom_mode = main_mode << 16 | sub_mode << 24
PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "AUTO.TAKEOFF": (4, 2),
    "AUTO.LOITER": (4, 3), "AUTO.RTL": (4, 5), "AUTO.LAND": (4, 6), "OFFBOARD": (6, 0),
}
# position only, ignore velocity, acceleration, yaw rate; yaw used unless YAW_IGNORE is added
POSITION_TYPE_MASK = 8 | 16 | 32 | 64 | 128 | 256 | 2048
YAW_IGNORE = 1024
SENSOR_GPS = mav2.MAV_SYS_STATUS_SENSOR_GPS
SENSOR_AHRS = mav2.MAV_SYS_STATUS_AHRS
SENSOR_BATTERY = mav2.MAV_SYS_STATUS_SENSOR_BATTERY


class LinkError(LornaError):
    """The link cannot be opened (bad URL, port in use) or the vehicle does not answer."""


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE of EXTENDED_SYS_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class CommandStatus(enum.Enum):
    PENDING = "pending"
    ACCEPTED = "accepted"
    REJECTED = "rejected"
    TIMEOUT = "timeout"


# ---------------------------------------------------------------- frames (the one boundary)

def ned_to_enu(x_n: float, y_e: float, z_d: float) -> tuple[float, float, float]:
    """NED (north, east, down) → ENU (east, north, up); the same map for velocities."""
    return (float(y_e), float(x_n), -float(z_d))


def enu_to_ned(x_e: float, y_n: float, z_u: float) -> tuple[float, float, float]:
    """ENU (east, north, up) → NED (north, east, down); the same map for velocities."""
    return (float(y_n), float(x_e), -float(z_u))


def yaw_ned_to_enu(yaw_ned: float) -> float:
    """Heading (rad, clockwise from north) → ENU yaw (rad, counter-clockwise from east)."""
    return math.remainder(math.pi / 2 - yaw_ned, 2 * math.pi)


def yaw_enu_to_ned(yaw_enu: float) -> float:
    return math.remainder(math.pi / 2 - yaw_enu, 2 * math.pi)


@dataclass(frozen=True)
class GeoOrigin:
    """Geodetic position of the ENU world origin (deg, deg, m AMSL); flat-earth tangent
    plane, accurate to centimetres over the few kilometres a flight covers."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float = 0.0

    def to_geodetic(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """ENU metres → (lat deg, lon deg, alt m AMSL)."""
        lat = self.lat_deg + math.degrees(y / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(x / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return lat, lon, self.alt_amsl_m + z

    def to_enu(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m AMSL) → ENU metres."""
        y = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
        x = math.radians(lon_deg - self.lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))
        return x, y, alt_amsl_m - self.alt_amsl_m


def parse_signing_key(key: str | bytes | None) -> bytes | None:
    """A 32-byte MAVLink 2 signing key from 64 hex digits (or bytes); None/"" = no signing."""
    if key is None or key == "" or key == b"":
        return None
    if isinstance(key, bytes):
        raw = key
    else:
        try:
            raw = bytes.fromhex(key.strip())
        except ValueError as e:
            raise LornaError(f"signing key: expected 64 hex digits, got {key!r}") from e
    if len(raw) != 32:
        raise LornaError(f"signing key: expected 32 bytes (64 hex digits), got {len(raw)} bytes")
    return raw


def open_connection(url: str, source_system: int, source_component: int) -> Any:
    """A pymavlink connection for ``udpin:``/``udpout:``/``tcp:``/``tcpin:`` URLs.

    ``udpin:HOST:0`` binds a free port (read it from ``.port.getsockname()``)."""
    scheme = url.split(":", 1)[0]
    if scheme not in ("udpin", "udpout", "udp", "tcp", "tcpin") or url.count(":") != 2:
        raise LinkError(f"MAVLink URL {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT or tcp:HOST:PORT")
    try:
        return mavutil.mavlink_connection(url, source_system=source_system,
                                          source_component=source_component, autoreconnect=False)
    except OSError as e:
        raise LinkError(f"cannot open MAVLink URL {url!r}: {e}") from e


class TlogWriter:
    """A .tlog as ground stations write it and ``mavlogdump.py`` reads it: per message an
    8-byte big-endian UNIX timestamp (µs) then the raw MAVLink packet. Logs what we send
    (hooked into pymavlink's send callback) and what :meth:`write` is given (received)."""

    def __init__(self, conn: Any, path: str | Path) -> None:
        self.file = open(path, "wb")  # noqa: SIM115 - closed by close()
        conn.mav.set_send_callback(lambda msg, *a, **k: self.write(msg))

    def write(self, msg: Any) -> None:
        if not self.file.closed:
            usec = int(time.time() * 1.0e6) & ~3
            self.file.write(struct.pack(">Q", usec) + msg.get_msgbuf())

    def close(self) -> None:
        self.file.close()


# ---------------------------------------------------------------- telemetry dataclasses

@dataclass(frozen=True)
class Heartbeat:
    clock_s: float  # our clock when received
    vehicle_type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int
    mode: str
    armed: bool


@dataclass(frozen=True)
class LocalPosition:
    """LOCAL_POSITION_NED in ENU: position (m) and velocity (m/s)."""

    time_boot_s: float
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]


@dataclass(frozen=True)
class GlobalPosition:
    time_boot_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    relative_alt_m: float
    velocity: tuple[float, float, float]  # ENU m/s


@dataclass(frozen=True)
class Attitude:
    """Roll (rad), pitch (rad, nose up positive in FLU), yaw (rad, CCW from east)."""

    time_boot_s: float
    roll: float
    pitch: float
    yaw: float


@dataclass(frozen=True)
class SysStatus:
    sensors_present: int
    sensors_enabled: int
    sensors_health: int
    voltage_v: float
    current_a: float | None
    battery_remaining_pct: float | None

    def healthy(self, bit: int) -> bool:
        """A sensor that is present and enabled is healthy; one that is absent counts as healthy."""
        if not (self.sensors_present & bit and self.sensors_enabled & bit):
            return True
        return bool(self.sensors_health & bit)


@dataclass(frozen=True)
class GpsRaw:
    fix_type: int
    satellites: int
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    eph_m: float | None


@dataclass(frozen=True)
class HomePosition:
    position: tuple[float, float, float]  # ENU m in the vehicle's local frame
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


@dataclass(frozen=True)
class StatusText:
    clock_s: float
    severity: int
    text: str


@dataclass(frozen=True)
class VehicleState:
    """Snapshot of the latest telemetry, each part None until first received.

    time_boot_s: vehicle time of the latest timed message; heartbeat.clock_s: our clock."""

    time_boot_s: float = 0.0
    heartbeat: Heartbeat | None = None
    local: LocalPosition | None = None
    global_position: GlobalPosition | None = None
    attitude: Attitude | None = None
    sys_status: SysStatus | None = None
    gps: GpsRaw | None = None
    home: HomePosition | None = None
    landed_state: LandedState = LandedState.UNDEFINED
    autopilot_version: int | None = None
    params: dict[str, float] = field(default_factory=dict)

    @property
    def position(self) -> tuple[float, float, float] | None:
        return self.local.position if self.local else None

    @property
    def velocity(self) -> tuple[float, float, float] | None:
        return self.local.velocity if self.local else None

    @property
    def armed(self) -> bool:
        return bool(self.heartbeat and self.heartbeat.armed)

    @property
    def mode(self) -> str | None:
        return self.heartbeat.mode if self.heartbeat else None

    @property
    def battery_pct(self) -> float | None:
        return self.sys_status.battery_remaining_pct if self.sys_status else None

    @property
    def estimator_healthy(self) -> bool:
        return self.sys_status is None or self.sys_status.healthy(SENSOR_AHRS)

    @property
    def position_ok(self) -> bool:
        """3-D GPS fix, healthy GPS and estimator: what ArduCopter needs to arm in GUIDED."""
        return (self.gps is not None and self.gps.fix_type >= 3 and self.sys_status is not None
                and self.sys_status.healthy(SENSOR_GPS) and self.estimator_healthy)


# ---------------------------------------------------------------- commands

@dataclass
class PendingCommand:
    """A COMMAND_LONG in flight. ``poll`` of the link moves it to a final status."""

    command: int
    params: tuple[float, ...]
    timeout_s: float
    retries: int
    sent_at: float
    attempts: int = 1
    status: CommandStatus = CommandStatus.PENDING
    result: int | None = None  # MAV_RESULT of the ACK, when one came
    acked_at: float | None = None

    @property
    def done(self) -> bool:
        return self.status is not CommandStatus.PENDING

    @property
    def accepted(self) -> bool:
        return self.status is CommandStatus.ACCEPTED

    def describe(self) -> str:
        cmds, results = mav2.enums["MAV_CMD"], mav2.enums["MAV_RESULT"]
        name = cmds[self.command].name if self.command in cmds else str(self.command)
        res = results[self.result].name if self.result in results else "no ACK"
        return f"{name}: {self.status.value} ({res}, {self.attempts} attempt(s))"


@dataclass
class _Setpoint:
    position_enu: tuple[float, float, float]
    yaw_enu: float | None
    sent_at: float


class MavLink:
    """Client (ground/companion) side of a MAVLink 2 link to one vehicle.

    Non-blocking core: :meth:`poll` reads every waiting message, updates :attr:`state`,
    resolves and retries commands, sends the heartbeat when due. Command methods return a
    :class:`PendingCommand` at once; behaviours poll it. :meth:`complete` blocks for scripts.
    """

    def __init__(self, url: str, *, clock: Clock = time.monotonic, source_system: int = 255,
                 source_component: int = 190, target_system: int = 1, target_component: int = 1,
                 signing_key: str | bytes | None = None, heartbeat_period_s: float = 1.0,
                 link_timeout_s: float = 3.0, command_timeout_s: float = 1.0, command_retries: int = 3,
                 tlog_path: str | Path | None = None, autopilot: str = "auto",
                 signing_link_id: int = 1) -> None:
        self.url = url
        self._clock = clock
        self.target_system = target_system
        self.target_component = target_component
        self.heartbeat_period_s = heartbeat_period_s
        self.link_timeout_s = link_timeout_s
        self.command_timeout_s = command_timeout_s
        self.command_retries = command_retries
        self._autopilot_pref = autopilot
        self._key = parse_signing_key(signing_key)
        self.conn = open_connection(url, source_system, source_component)
        if self._key is not None:
            # Unsigned messages from the vehicle are refused too: a signed link both ways.
            self.conn.setup_signing(self._key, sign_outgoing=True, link_id=signing_link_id)
        self.tlog = TlogWriter(self.conn, tlog_path) if tlog_path is not None else None
        self.state = VehicleState()
        self.statustexts: list[StatusText] = []
        self._pending: dict[int, list[PendingCommand]] = {}
        self._stale_acks: dict[int, int] = {}  # ACKs still due for resent copies of done commands
        self._last_hb_sent: float | None = None
        self._setpoint: _Setpoint | None = None
        self.messages_received = 0
        self._closed = False
        self._send_heartbeat()

    @classmethod
    def from_config(cls, cfg: Any, *, clock: Clock = time.monotonic, url: str | None = None,
                    tlog_path: str | Path | None = None) -> MavLink:
        """From a :class:`~lorna_geo.flight.config.LinkConfig` (``url`` overrides ``cfg.url``)."""
        return cls(url or cfg.url, clock=clock, source_system=cfg.source_system,
                   source_component=cfg.source_component, target_system=cfg.target_system,
                   target_component=cfg.target_component, signing_key=cfg.signing_key_hex or None,
                   heartbeat_period_s=cfg.heartbeat_period_s, link_timeout_s=cfg.link_timeout_s,
                   command_timeout_s=cfg.command_timeout_s, command_retries=cfg.command_retries,
                   tlog_path=tlog_path, autopilot=cfg.autopilot)

    # ---- lifecycle
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.tlog is not None:
            self.tlog.close()
        self.conn.close()

    def __enter__(self) -> MavLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def use_vehicle_clock(self) -> MavLink:
        """Time everything by the vehicle's own ``time_boot_ms`` (for scripts against a
        free-running simulated vehicle whose speed-up may lag under load). Not for link-loss
        detection: that clock stops when the vehicle falls silent."""
        self.clock = lambda: self.state.time_boot_s
        return self

    @property
    def clock(self) -> Clock:
        return self._clock

    @clock.setter
    def clock(self, clock: Clock) -> None:
        """Swap the clock; timers restart on the new one (its epoch may differ)."""
        self._clock = clock
        self._last_hb_sent = None
        now = clock()
        for pcs in self._pending.values():
            for pc in pcs:
                pc.sent_at = now

    @property
    def mav(self) -> Any:
        return self.conn.mav

    # ---- autopilot flavour
    @property
    def is_px4(self) -> bool:
        if self._autopilot_pref != "auto":
            return self._autopilot_pref == "px4"
        hb = self.state.heartbeat
        return hb is not None and hb.autopilot == mav2.MAV_AUTOPILOT_PX4

    def _mode_name(self, autopilot: int, custom_mode: int) -> str:
        if autopilot == mav2.MAV_AUTOPILOT_PX4:
            main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
            for name, (m, s) in PX4_MODES.items():
                if m == main and (s == sub or s == 0 and main != 4):
                    return name
            return f"PX4({main},{sub})"
        return ARDUCOPTER_MODE_NAMES.get(custom_mode, f"MODE{custom_mode}")

    # ---- receiving
    def poll(self, max_messages: int = 10000) -> int:
        """Handle every waiting message, retry commands that timed out, send heartbeat and
        (PX4 OFFBOARD) setpoints when due. Returns the number of messages handled."""
        n = 0
        while n < max_messages:
            try:
                msg = self.conn.recv_msg()
            except (ConnectionError, OSError):
                break
            if msg is None:
                break
            n += 1
            self._handle(msg)
        now = self.clock()
        self._service_commands(now)
        if self._last_hb_sent is None or now - self._last_hb_sent >= self.heartbeat_period_s:
            self._send_heartbeat()
        if self._setpoint is not None and self.is_px4 and now - self._setpoint.sent_at >= 0.1:
            self._send_setpoint(self._setpoint.position_enu, self._setpoint.yaw_enu)
        return n

    def _handle(self, msg: Any) -> None:  # noqa: C901 - one branch per message type
        t = msg.get_type()
        if t == "BAD_DATA":
            return
        if self.tlog is not None:
            self.tlog.write(msg)
        if msg.get_srcSystem() != self.target_system:
            return
        self.messages_received += 1
        s = self.state
        tb = getattr(msg, "time_boot_ms", None)
        if tb is not None:
            s = replace(s, time_boot_s=tb * 1e-3)
        if t == "HEARTBEAT":
            if msg.get_srcComponent() != self.target_component or msg.type == mav2.MAV_TYPE_GCS:
                return
            s = replace(s, heartbeat=Heartbeat(
                self.clock(), msg.type, msg.autopilot, msg.base_mode, msg.custom_mode,
                msg.system_status, self._mode_name(msg.autopilot, msg.custom_mode),
                bool(msg.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED)))
        elif t == "LOCAL_POSITION_NED":
            s = replace(s, local=LocalPosition(msg.time_boot_ms * 1e-3, ned_to_enu(msg.x, msg.y, msg.z),
                                               ned_to_enu(msg.vx, msg.vy, msg.vz)))
        elif t == "GLOBAL_POSITION_INT":
            s = replace(s, global_position=GlobalPosition(
                msg.time_boot_ms * 1e-3, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                msg.relative_alt * 1e-3, ned_to_enu(msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01)))
        elif t == "ATTITUDE":
            s = replace(s, attitude=Attitude(msg.time_boot_ms * 1e-3, msg.roll, -msg.pitch,
                                             yaw_ned_to_enu(msg.yaw)))
        elif t == "SYS_STATUS":
            s = replace(s, sys_status=SysStatus(
                msg.onboard_control_sensors_present, msg.onboard_control_sensors_enabled,
                msg.onboard_control_sensors_health, msg.voltage_battery * 1e-3,
                None if msg.current_battery < 0 else msg.current_battery * 0.01,
                None if msg.battery_remaining < 0 else float(msg.battery_remaining)))
        elif t == "GPS_RAW_INT":
            s = replace(s, gps=GpsRaw(msg.fix_type, msg.satellites_visible, msg.lat * 1e-7, msg.lon * 1e-7,
                                      msg.alt * 1e-3, None if msg.eph == 65535 else msg.eph * 0.01))
        elif t == "HOME_POSITION":
            s = replace(s, home=HomePosition(ned_to_enu(msg.x, msg.y, msg.z), msg.latitude * 1e-7,
                                             msg.longitude * 1e-7, msg.altitude * 1e-3))
        elif t == "EXTENDED_SYS_STATE":
            try:
                ls = LandedState(msg.landed_state)
            except ValueError:
                ls = LandedState.UNDEFINED
            s = replace(s, landed_state=ls)
        elif t == "AUTOPILOT_VERSION":
            s = replace(s, autopilot_version=msg.flight_sw_version)
        elif t == "PARAM_VALUE":
            params = dict(s.params)
            params[msg.param_id] = float(msg.param_value)
            s = replace(s, params=params)
        elif t == "STATUSTEXT":
            self.statustexts.append(StatusText(self.clock(), msg.severity, msg.text))
            log.info("vehicle: %s", msg.text)
        elif t == "COMMAND_ACK":
            self._on_ack(msg)
        self.state = s

    def _on_ack(self, msg: Any) -> None:
        # COMMAND_ACK names only the command. An autopilot answers every copy it got, so
        # after a command resolved on attempt k, up to k-1 late ACKs of it may follow:
        # they must not resolve a newer command with the same id.
        if self._stale_acks.get(msg.command, 0) > 0:
            self._stale_acks[msg.command] -= 1
            return
        pc = next((p for p in self._pending.get(msg.command, []) if not p.done), None)
        if pc is None:
            return
        if msg.result == mav2.MAV_RESULT_IN_PROGRESS:
            pc.sent_at = self.clock()  # still alive: restart the timeout
            return
        if msg.result == mav2.MAV_RESULT_TEMPORARILY_REJECTED and pc.attempts <= pc.retries:
            return  # try again when the timeout passes
        pc.result = msg.result
        pc.acked_at = self.clock()
        if pc.attempts > 1:
            self._stale_acks[pc.command] = self._stale_acks.get(pc.command, 0) + pc.attempts - 1
        ok = msg.result == mav2.MAV_RESULT_ACCEPTED
        pc.status = CommandStatus.ACCEPTED if ok else CommandStatus.REJECTED
        log.debug("ack %s", pc.describe())

    def _service_commands(self, now: float) -> None:
        for cmd, pcs in list(self._pending.items()):
            self._pending[cmd] = pcs = [p for p in pcs if not p.done]
            for pc in pcs:
                self._service_one(pc, now)

    def _service_one(self, pc: PendingCommand, now: float) -> None:
        if now - pc.sent_at < pc.timeout_s:
            return
        if pc.attempts > pc.retries:
            pc.status = CommandStatus.TIMEOUT
            log.warning("command %s", pc.describe())
            return
        pc.attempts += 1
        pc.sent_at = now
        self._send_command_long(pc.command, pc.params, confirmation=pc.attempts - 1)

    # ---- sending
    def _send_heartbeat(self) -> None:
        self.mav.heartbeat_send(mav2.MAV_TYPE_GCS, mav2.MAV_AUTOPILOT_INVALID, 0, 0, mav2.MAV_STATE_ACTIVE)
        self._last_hb_sent = self.clock()

    def _send_command_long(self, command: int, params: tuple[float, ...], confirmation: int = 0) -> None:
        self.mav.command_long_send(self.target_system, self.target_component, command, confirmation,
                                   *params)

    def send_command(self, command: int, *params: float, timeout_s: float | None = None,
                     retries: int | None = None) -> PendingCommand:
        """Send COMMAND_LONG (up to 7 params, the rest 0); resent on timeout up to
        ``retries`` times. A newer command with the same id supersedes an older one."""
        p = tuple(float(v) for v in params) + (0.0,) * (7 - len(params))
        if len(p) != 7:
            raise ValueError(f"COMMAND_LONG has 7 params, got {len(params)}")
        pc = PendingCommand(command, p, self.command_timeout_s if timeout_s is None else timeout_s,
                            self.command_retries if retries is None else retries, self.clock())
        self._pending.setdefault(command, []).append(pc)
        self._send_command_long(command, p)
        return pc

    def set_message_interval(self, message: str | int, rate_hz: float) -> PendingCommand:
        """MAV_CMD_SET_MESSAGE_INTERVAL; rate 0 disables the stream, -1 keeps the default."""
        msg_id = message if isinstance(message, int) else getattr(mav2, f"MAVLINK_MSG_ID_{message}")
        interval_us = -1.0 if rate_hz == 0 else (0.0 if rate_hz < 0 else 1e6 / rate_hz)
        return self.send_command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)

    def request_message(self, message: str | int) -> PendingCommand:
        msg_id = message if isinstance(message, int) else getattr(mav2, f"MAVLINK_MSG_ID_{message}")
        return self.send_command(mav2.MAV_CMD_REQUEST_MESSAGE, msg_id)

    def set_mode(self, name: str) -> PendingCommand:
        """MAV_CMD_DO_SET_MODE with the autopilot's custom mode for ``name`` (ArduCopter
        names; on PX4 GUIDED means OFFBOARD and LAND means AUTO.LAND)."""
        name = name.upper()
        if self.is_px4:
            name = {"GUIDED": "OFFBOARD", "LAND": "AUTO.LAND", "LOITER": "AUTO.LOITER"}.get(name, name)
            if name not in PX4_MODES:
                raise ValueError(f"unknown PX4 mode {name!r}; known: {sorted(PX4_MODES)}")
            main, sub = PX4_MODES[name]
            if name == "OFFBOARD" and self.state.position is not None and self._setpoint is None:
                # PX4 refuses OFFBOARD without a setpoint stream: hold where we are
                self._setpoint = _Setpoint(self.state.position, None, self.clock())
            return self.send_command(mav2.MAV_CMD_DO_SET_MODE, mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                     main, sub)
        if name not in ARDUCOPTER_MODES:
            raise ValueError(f"unknown ArduCopter mode {name!r}; known: {sorted(ARDUCOPTER_MODES)}")
        return self.send_command(mav2.MAV_CMD_DO_SET_MODE, mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                 ARDUCOPTER_MODES[name])

    def arm(self) -> PendingCommand:
        return self.send_command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def disarm(self, force: bool = False) -> PendingCommand:
        return self.send_command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196 if force else 0)

    def takeoff(self, altitude_m: float) -> PendingCommand:
        """MAV_CMD_NAV_TAKEOFF to ``altitude_m`` above home (ArduCopter: param7 relative;
        PX4: param7 AMSL, computed from HOME_POSITION)."""
        if self.is_px4:
            home = self.state.home
            if home is None:
                raise LinkError("PX4 takeoff needs HOME_POSITION (AMSL altitude); none received")
            return self.send_command(mav2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                                     home.alt_amsl_m + altitude_m)
        return self.send_command(mav2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude_m)

    def land(self) -> PendingCommand:
        """MAV_CMD_NAV_LAND at the current position (ArduCopter switches to LAND mode)."""
        self._setpoint = None
        return self.send_command(mav2.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, 0, 0, 0)

    def goto_local_enu(self, x: float, y: float, z: float, yaw: float | None = None) -> None:
        """SET_POSITION_TARGET_LOCAL_NED to ENU (x, y, z) m (yaw rad CCW from east, or keep).
        No ACK exists for it (ArduCopter honours it in GUIDED, PX4 in OFFBOARD)."""
        self._setpoint = _Setpoint((float(x), float(y), float(z)), yaw, self.clock())
        self._send_setpoint(self._setpoint.position_enu, yaw)

    def _send_setpoint(self, pos: tuple[float, float, float], yaw: float | None) -> None:
        n, e, d = enu_to_ned(*pos)
        mask = POSITION_TYPE_MASK | (YAW_IGNORE if yaw is None else 0)
        self.mav.set_position_target_local_ned_send(
            int(self.state.time_boot_s * 1000) & 0xFFFFFFFF, self.target_system, self.target_component,
            mav2.MAV_FRAME_LOCAL_NED, mask, n, e, d, 0, 0, 0, 0, 0, 0,
            0.0 if yaw is None else yaw_enu_to_ned(yaw), 0)
        if self._setpoint is not None:
            self._setpoint.sent_at = self.clock()

    def goto_global(self, lat_deg: float, lon_deg: float, alt_rel_m: float) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT, altitude relative to home."""
        self._setpoint = None
        self.mav.set_position_target_global_int_send(
            int(self.state.time_boot_s * 1000) & 0xFFFFFFFF, self.target_system, self.target_component,
            mav2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, POSITION_TYPE_MASK | YAW_IGNORE,
            int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)), alt_rel_m, 0, 0, 0, 0, 0, 0, 0, 0)

    def request_params(self) -> None:
        self.mav.param_request_list_send(self.target_system, self.target_component)

    def param_set(self, name: str, value: float) -> None:
        self.mav.param_set_send(self.target_system, self.target_component, name.encode(), float(value),
                                mav2.MAV_PARAM_TYPE_REAL32)

    def param_request(self, name: str) -> None:
        self.mav.param_request_read_send(self.target_system, self.target_component, name.encode(), -1)

    def set_telemetry_rates(self, rate_hz: float) -> list[PendingCommand]:
        """Request the position/attitude/status streams the autonomy uses at ``rate_hz``."""
        return [self.set_message_interval(m, rate_hz) for m in
                ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE", "EXTENDED_SYS_STATE", "SYS_STATUS")]

    # ---- health
    def heartbeat_age_s(self) -> float | None:
        """Seconds (of our clock) since the vehicle's last HEARTBEAT; None before the first."""
        hb = self.state.heartbeat
        return None if hb is None else self.clock() - hb.clock_s

    def link_alive(self) -> bool:
        age = self.heartbeat_age_s()
        return age is not None and age <= self.link_timeout_s

    # ---- blocking helpers (scripts, CLI, tests with a free-running vehicle)
    def wait(self, predicate: Callable[[VehicleState], bool], timeout_s: float,
             wall_timeout_s: float | None = None) -> bool:
        """Poll until ``predicate(state)``; False after ``timeout_s`` of the link clock or
        ``wall_timeout_s`` (default 4·timeout_s + 5) of wall time, whichever first."""
        t0 = self.clock()
        w_end = time.monotonic() + (4 * timeout_s + 5 if wall_timeout_s is None else wall_timeout_s)
        while True:
            self.poll()
            if predicate(self.state):
                return True
            if self.clock() - t0 > timeout_s or time.monotonic() > w_end:
                return False
            self.conn.select(0.01)

    def wait_heartbeat(self, timeout_s: float = 5.0) -> bool:
        return self.wait(lambda s: s.heartbeat is not None, timeout_s)

    def complete(self, pc: PendingCommand, wall_timeout_s: float = 30.0) -> PendingCommand:
        """Block until ``pc`` is done (accepted, rejected or timed out after its retries)."""
        w_end = time.monotonic() + wall_timeout_s
        while not pc.done and time.monotonic() < w_end:
            self.poll()
            if not pc.done:
                self.conn.select(0.005)
        if not pc.done:
            pc.status = CommandStatus.TIMEOUT
        return pc

    def command_long(self, command: int, *params: float, timeout_s: float | None = None,
                     retries: int | None = None) -> PendingCommand:
        """Blocking COMMAND_LONG → COMMAND_ACK (with retries)."""
        return self.complete(self.send_command(command, *params, timeout_s=timeout_s, retries=retries))
