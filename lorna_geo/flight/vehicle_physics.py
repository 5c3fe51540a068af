"""The simulated vehicle's physics: a point-mass multicopter flying GUIDED targets, LAND and
RTL with ArduCopter's speed and acceleration limits (WPNAV_*, LAND_SPEED, LAND_ALT_LOW),
ground contact, the battery, and the EKF and GCS failsafes.

A mixin of :class:`~lorna_geo.flight.vehicle.SimVehicle`, whose state it steps (pos, vel,
acc, yaw, target, mode, armed, on_ground, params, battery). Nothing here can produce a
non-finite state from finite parameters: targets are checked where they come in
(:mod:`lorna_geo.flight.vehicle_input`) and :meth:`VehiclePhysics._approach` refuses an
infinite error (inf/inf is NaN).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from lorna_geo.flight.mavlink_link import ARDUCOPTER_MODES, mav2


class VehiclePhysics:
    """Physics steps of the simulated vehicle (see the module docstring)."""

    cfg: Any
    params: dict[str, float]
    faults: list[Any]
    t: float
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    gust: np.ndarray
    _gust_rng: np.random.Generator
    yaw: float
    yaw_target: float | None
    home: np.ndarray
    target: np.ndarray | None
    land_xy: np.ndarray | None
    takeoff_target_z: float | None
    mode: int
    armed: bool
    on_ground: bool
    failsafe: str | None
    last_gcs_heartbeat: float | None
    consumed_mah: float
    current_a: float
    _ground_since: float
    _battery_drops_done: set[int]
    _terrain: Any

    # provided by SimVehicle
    def _set_mode(self, mode: int) -> None:
        raise NotImplementedError

    def _disarm(self, why: str) -> None:
        raise NotImplementedError

    def _text(self, severity: int, text: str) -> None:
        raise NotImplementedError

    def estimator_ok(self) -> bool:
        raise NotImplementedError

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
        self._wind(dt)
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

    def _wind(self, dt: float) -> None:
        """Carry the airborne vehicle with the gust (a first-order Gauss-Markov velocity:
        the position loop sees it only as the position error it leaves)."""
        sigma, tau = self.cfg.gust_sigma_mps, self.cfg.gust_tau_s
        if sigma <= 0:
            return
        a = math.exp(-dt / tau)
        self.gust = a * self.gust + sigma * math.sqrt(1 - a * a) * self._gust_rng.standard_normal(2)
        self.pos[:2] += self.gust * dt

    @staticmethod
    def _approach(err: np.ndarray, vmax: float, amax: float, kp: float = 1.0) -> np.ndarray:
        """Velocity towards ``err`` limited by vmax, a stopping distance for amax, and a
        proportional band so it settles without overshoot."""
        d = float(np.linalg.norm(err))
        if d < 1e-6 or not math.isfinite(d):  # inf/NaN: no direction to go (inf/inf = NaN)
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
