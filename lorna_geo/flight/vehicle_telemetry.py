"""The simulated vehicle's telemetry: one MAVLink message of its state, by name.

A mixin of :class:`~lorna_geo.flight.vehicle.SimVehicle` (which owns the state it reads:
pos, vel, acc, yaw, home, ekf_origin, mode, armed, battery). Subclasses may override
:meth:`VehicleTelemetry._send` (the runner's drifting-navigation vehicle reports ``pos +
drift`` by swapping ``pos`` around it). Local positions are relative to the EKF origin;
nothing is sent that the vehicle does not have yet (LOCAL_POSITION_NED, HOME_POSITION,
GPS_GLOBAL_ORIGIN before the EKF has its origin), as ArduPilot does.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from lorna_geo.flight.mavlink_link import (
    ARDUCOPTER_MODES,
    enu_to_ned,
    mav2,
    yaw_enu_to_ned,
)

G = 9.80665
# sensors ArduCopter reports in SYS_STATUS
SENSORS = (mav2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mav2.MAV_SYS_STATUS_SENSOR_3D_MAG | mav2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mav2.MAV_SYS_STATUS_SENSOR_GPS | mav2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | mav2.MAV_SYS_STATUS_AHRS | mav2.MAV_SYS_STATUS_SENSOR_BATTERY
           | mav2.MAV_SYS_STATUS_PREARM_CHECK)
EKF_GOOD = 1 | 2 | 4 | 8 | 16 | 32 | 256 | 512  # attitude, velocities, positions, predicted


class VehicleTelemetry:
    """Builds and sends the vehicle's messages (see the module docstring)."""

    conn: Any
    cfg: Any
    origin: Any
    sysid: int
    t: float
    pos: np.ndarray
    vel: np.ndarray
    gust: np.ndarray
    acc: np.ndarray
    yaw: float
    home: np.ndarray
    ekf_origin: np.ndarray | None
    mode: int
    armed: bool
    failsafe: str | None
    current_a: float
    consumed_mah: float
    landed_state: Any

    # provided by SimVehicle
    def gps_ok(self) -> bool:
        raise NotImplementedError

    def estimator_ok(self) -> bool:
        raise NotImplementedError

    def position_ok(self) -> bool:
        raise NotImplementedError

    def battery_pct(self) -> float:
        raise NotImplementedError

    def _send(self, name: str) -> None:  # noqa: C901 - one branch per message
        m = self.conn.mav
        tb = int(self.t * 1000) & 0xFFFFFFFF
        vel = self.vel if self.on_ground else self.vel + np.append(self.gust, 0.0)  # over the ground
        vn, ve, vd = enu_to_ned(*vel)
        lat, lon, alt = self.origin.to_geodetic(*self.pos)
        ready = self.ekf_origin is not None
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
            health = SENSORS
            if not self.gps_ok():
                health &= ~mav2.MAV_SYS_STATUS_SENSOR_GPS
            if not self.estimator_ok() or not ready:  # AHRS unhealthy until the EKF uses GPS
                health &= ~mav2.MAV_SYS_STATUS_AHRS
            if self.battery_pct() < 15.0:
                health &= ~mav2.MAV_SYS_STATUS_SENSOR_BATTERY
            if not self.position_ok():
                health &= ~mav2.MAV_SYS_STATUS_PREARM_CHECK
            m.sys_status_send(SENSORS, SENSORS, health, 200, int(self._voltage() * 1000),
                              int(self.current_a * 100), int(round(self.battery_pct())), 0, 0, 0, 0, 0, 0)
        elif name == "GPS_RAW_INT":
            fix = 3 if self.gps_ok() else 1
            if fix < 3:
                lat = lon = alt = 0.0  # no fix: no position (ArduPilot sends zeros before the first)
            m.gps_raw_int_send(int(self.t * 1e6), fix, int(round(lat * 1e7)), int(round(lon * 1e7)),
                               int(round(alt * 1000)), 80 if fix == 3 else 9999, 120,
                               int(np.hypot(vel[0], vel[1]) * 100), 0, 14 if fix == 3 else 3)
        elif name == "GLOBAL_POSITION_INT":
            if not ready:  # ArduPilot sends its (zero) location all the same
                lat = lon = alt = 0.0
            hdg = int(math.degrees(yaw_enu_to_ned(self.yaw)) % 360 * 100)
            m.global_position_int_send(tb, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                       int(round(alt * 1000)),
                                       int(round((self.pos[2] - self.home[2]) * 1000)),
                                       int(round(vn * 100)), int(round(ve * 100)), int(round(vd * 100)), hdg)
        elif name == "LOCAL_POSITION_NED":
            if self.ekf_origin is None:
                return  # ArduPilot sends none without an EKF origin
            n, e, d = enu_to_ned(*(self.pos - self.ekf_origin))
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
            if self.ekf_origin is None:
                return  # no home yet: a request is ACCEPTED and answered with nothing
            hn, he, hd = enu_to_ned(*(self.home - self.ekf_origin))
            hlat, hlon, halt = self.origin.to_geodetic(*self.home)
            m.home_position_send(int(round(hlat * 1e7)), int(round(hlon * 1e7)), int(round(halt * 1000)),
                                 hn, he, hd, [1, 0, 0, 0], 0, 0, 0, int(self.t * 1e6))
        elif name == "GPS_GLOBAL_ORIGIN":
            if self.ekf_origin is None:
                return
            olat, olon, oalt = self.origin.to_geodetic(*self.ekf_origin)
            m.gps_global_origin_send(int(round(olat * 1e7)), int(round(olon * 1e7)), int(round(oalt * 1000)),
                                     int(self.t * 1e6))
        elif name == "EKF_STATUS_REPORT":
            flags = EKF_GOOD if self.position_ok() else 1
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
