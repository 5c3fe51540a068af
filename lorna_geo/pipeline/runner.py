"""The closed loop (DESIGN §1.3, §2): the simulated camera renders at the vehicle's pose,
perception (SfM at altitude, the stereo rig near the ground) feeds the map and detection,
the landing-site manager and the autonomy fly the vehicle over MAVLink.

Two ways to run:

* **lock-step** (default): the simulated vehicle runs in this process on a loopback UDP
  socket; each control step advances it by ``control_dt_s`` of simulated time, then the
  autonomy ticks. Nothing waits on the wall clock, so a flight runs as fast as the CPU
  allows and is reproducible for a seed.
* **connect** (``connect="tcp:127.0.0.1:5760"`` …): fly whatever autopilot is there, in
  real time on the autopilot's clock (its ``time_boot_ms``); the scenario's terrain is
  placed under the autopilot's home and rendered at the reported pose.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from lorna_geo.config import LornaConfig
from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import LornaError
from lorna_geo.core.io import atomic_write_json, atomic_write_text
from lorna_geo.core.lander import load_lander
from lorna_geo.core.landing_site import save_sites
from lorna_geo.core.poses import R_NADIR, make_pose, nadir_wTc, rot_z
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.core.run import prepare_run_dir, write_report
from lorna_geo.flight.autonomy import Autonomy, FlightState
from lorna_geo.flight.mavlink_link import Clock, MavLink
from lorna_geo.flight.perception import DetectionRequest
from lorna_geo.flight.site_manager import LandingSiteManager
from lorna_geo.flight.vehicle import Fault, SimVehicle
from lorna_geo.pipeline.perception import LivePerception
from lorna_geo.sim.ground_truth import hazard_maps
from lorna_geo.sim.render import default_camera, stereo_camera
from lorna_geo.sim.scenarios import RangefinderConfig, build_terrain, load_scenario, make_renderer
from lorna_geo.sim.terrain import Terrain

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]


class PoseDrift:
    """Random walk of a navigation solution: position (m) and yaw (rad) drift whose 1-σ
    reaches ``walk_m`` / ``walk_yaw_deg`` after ``walk_time_s`` (σ ∝ √t)."""

    def __init__(self, rng: np.random.Generator, walk_m: float, walk_yaw_deg: float,
                 walk_time_s: float) -> None:
        self.rng = rng
        self.q_pos = walk_m / math.sqrt(walk_time_s)
        self.q_yaw = math.radians(walk_yaw_deg) / math.sqrt(walk_time_s)
        self.t = 0.0
        self.dpos = np.zeros(3)
        self.dyaw = 0.0

    def advance(self, t: float) -> None:
        dt = t - self.t
        if dt <= 0:
            return
        self.t = t
        self.dpos += self.rng.normal(0.0, self.q_pos * math.sqrt(dt), 3)
        self.dyaw += float(self.rng.normal(0.0, self.q_yaw * math.sqrt(dt)))

    def apply(self, wTc: F64) -> F64:
        """The estimate of a true pose: yawed about world z and shifted by the drift."""
        R = rot_z(self.dyaw) @ wTc[:3, :3]
        return make_pose(R, wTc[:3, 3] + self.dpos)


class DriftingNavVehicle(SimVehicle):
    """The simulated vehicle with a drifting navigation solution: its telemetry reports
    ``pos + drift`` and position targets are flown in that estimated frame, as an autopilot
    flying on a drifting VIO/EKF estimate does. Perception is given the same estimate, so
    the map, the sites and the autonomy share one frame; ground truth uses ``pos``."""

    def __init__(self, *args: Any, drift: PoseDrift, **kwargs: Any) -> None:
        self.drift = drift
        super().__init__(*args, **kwargs)

    def _send(self, name: str) -> None:
        true = self.pos
        self.pos = true + self.drift.dpos
        try:
            super()._send(name)
        finally:
            self.pos = true

    def _position_target_local(self, msg: Any) -> None:
        before = self.target
        super()._position_target_local(msg)
        if self.target is not None and self.target is not before:
            self.target = self.target - self.drift.dpos

    def _position_target_global(self, msg: Any) -> None:
        before = self.target
        super()._position_target_global(msg)
        if self.target is not None and self.target is not before:
            self.target = self.target - self.drift.dpos


class KeepUp:
    """Whether perception keeps up with the flight's clock.

    Against a real autopilot perception runs on its own thread and the autopilot flies on
    while it works: each job's wall time (rendering the frame, SfM, fusion, detection, a
    rig answer) counts ``speed-up ×`` in the autopilot's seconds (the speed-up measured over
    the flight: autopilot seconds per wall second), against the camera's frame period. In a
    lock-step run nothing waits; the figure is the CPU time perception itself spent in each
    step (the simulated camera's rendering left out) against real time: whether a flight
    computer with one core of this machine keeps up. Perception keeps up when the 99th
    percentile of the steps that did work is within one frame period and at most 2 % of
    the frames that came due were skipped because it was still busy."""

    MAX_SKIPPED_SHARE = 0.02

    def __init__(self, frame_period_s: float, realtime: bool) -> None:
        self.frame_period_s = float(frame_period_s)
        self.realtime = bool(realtime)
        self._t: list[float] = []
        self._wall: list[float] = []
        self._work: list[float] = []
        self.frames_skipped = 0
        self.frames_due = 0

    def add(self, t: float, work_wall_s: float | None = None) -> None:
        """A control step at ``t`` (flight clock) and the perception work it did (wall s;
        None when the work runs elsewhere and comes in through :meth:`add_work`)."""
        self._t.append(float(t))
        self._wall.append(time.monotonic())
        if work_wall_s is not None:
            self._work.append(float(work_wall_s))

    def add_work(self, jobs_wall_s: list[float], frames_skipped: int, frames_due: int = 0) -> None:
        """Work done on a perception thread: each job's wall time, and the frames that
        came due (``frames_due``) and were skipped while it was busy."""
        self._work.extend(float(w) for w in jobs_wall_s)
        self.frames_skipped = int(frames_skipped)
        self.frames_due = int(frames_due)

    def summary(self) -> dict[str, Any]:
        n = len(self._t)
        speedup = 1.0
        if self.realtime and n >= 2 and self._wall[-1] > self._wall[0]:
            speedup = (self._t[-1] - self._t[0]) / (self._wall[-1] - self._wall[0])
        work = np.asarray(self._work) * (speedup if self.realtime else 1.0)
        busy = work[work > 1e-3]
        p50 = float(np.percentile(busy, 50)) if len(busy) else 0.0
        p99 = float(np.percentile(busy, 99)) if len(busy) else 0.0
        late = int(np.count_nonzero(busy > self.frame_period_s))
        return {
            "clock": "autopilot" if self.realtime else "lock-step (real time = speed-up 1)",
            "speedup": float(speedup),
            "frame_period_s": self.frame_period_s,
            "steps_with_work": int(len(busy)),
            "work_p50_s": p50, "work_p99_s": p99,
            "work_max_s": float(busy.max()) if len(busy) else 0.0,
            "steps_over_frame_period": late,
            "frames_skipped_busy": self.frames_skipped,
            "frames_due": self.frames_due,
            # a frame skipped now and then (a detection's burst) is not falling behind
            "keeps_up": bool(p99 <= self.frame_period_s
                             and self.frames_skipped <= self.MAX_SKIPPED_SHARE * max(self.frames_due, 1)),
        }

    @staticmethod
    def verdict(k: dict[str, Any]) -> str:
        """One line on a :meth:`summary`."""
        clock = f"at speed-up {k['speedup']:.1f}" if k["clock"] == "autopilot" else "in real time"
        if k["keeps_up"]:
            return (f"perception keeps up {clock}: p99 work {k['work_p99_s']:.2f} s of the "
                    f"flight's clock against a {k['frame_period_s']:.2f} s frame period")
        return (f"perception CANNOT keep up {clock}: p99 work {k['work_p99_s']:.2f} s (max "
                f"{k['work_max_s']:.2f} s) of the flight's clock against a "
                f"{k['frame_period_s']:.2f} s frame period; {k['steps_over_frame_period']} "
                f"jobs took longer than a frame period, {k.get('frames_skipped_busy', 0)} frames "
                "were skipped while perception was busy")


class PerceptionWorker:
    """Perception on its own thread, for flights against a real autopilot.

    A real autopilot flies on while perception works: the control loop must keep ticking
    (heartbeats, setpoints, the healthguard) through a frame's SfM and detection, as a
    flight computer's processes do. Each job (a camera frame taken at the pose of its
    moment, then a pending rig request) runs on one worker thread; a frame that comes due
    while the worker is still busy is skipped and counted: that is perception not keeping
    up, measured rather than hidden. The behaviours' requests and results pass through here
    under a lock; the map and the SfM are touched by the worker thread only.
    """

    def __init__(self, inner: LivePerception) -> None:
        self.inner = inner
        self._lock = threading.Lock()
        self._request: DetectionRequest | None = None
        self._seq = 0  # requests made; a result answers the one it was computed for
        self._result: tuple[int, list[Any]] | None = None
        self._job: threading.Thread | None = None
        self._error: BaseException | None = None
        self.frames_skipped = 0
        self.frames_due = 0
        self.job_seconds: list[float] = []

    # -- the Perception protocol, for the behaviours (control thread)
    def request_detection(self, request: DetectionRequest) -> None:
        with self._lock:
            self._request = request
            self._seq += 1
            self._result = None

    def poll_detection(self) -> list[Any] | None:
        self._raise()
        with self._lock:
            if self._result is None or self._result[0] != self._seq:
                return None
            res, self._result = self._result[1], None
            return res

    # -- the control loop's side
    @property
    def busy(self) -> bool:
        return self._job is not None and self._job.is_alive()

    def submit(self, t: float, wTc: F64, est: F64, agl: float, speed: float,
               frame: bool) -> bool:
        """Start a job (the frame if ``frame``, then any pending request) unless the worker
        is busy; a skipped frame is counted. Returns whether a job started."""
        self._raise()
        self.frames_due += int(frame)
        if self.busy:
            if frame:
                self.frames_skipped += 1
            return False
        with self._lock:
            req, seq = self._request, self._seq
        if not frame and req is None:
            return False
        self._job = threading.Thread(target=self._run, name="perception", daemon=True,
                                     args=(t, wTc.copy(), est.copy(), agl, speed, frame, req, seq))
        self._job.start()
        return True

    def _run(self, t: float, wTc: F64, est: F64, agl: float, speed: float, frame: bool,
             req: DetectionRequest | None, seq: int) -> None:
        w0 = time.perf_counter()
        try:
            if frame:
                self.inner.on_frame(t, wTc, est, agl, speed)
            if req is not None:
                if self.inner._request is not req:
                    self.inner.request_detection(req)
                self.inner.service(t, wTc, est, agl)
                res = self.inner.poll_detection()
                with self._lock:
                    if res is not None and seq == self._seq:
                        self._result = (seq, res)
                        self._request = None
        except BaseException as e:  # noqa: BLE001 - re-raised on the control thread
            self._error = e
        finally:
            self.job_seconds.append(time.perf_counter() - w0)

    def join(self, timeout_s: float = 60.0) -> None:
        if self._job is not None:
            self._job.join(timeout_s)
        self._raise()

    def _raise(self) -> None:
        if self._error is not None:
            e, self._error = self._error, None
            raise e


@dataclass
class FlightRecord:
    """Time series of a flight: t (s), true position, state name; and events."""

    t: list[float] = field(default_factory=list)
    pos: list[tuple[float, float, float]] = field(default_factory=list)
    state: list[str] = field(default_factory=list)


def faults_for(kind: str | None, rng: np.random.Generator,
               ready_s: float = 0.0) -> tuple[list[Fault], float]:
    """Vehicle faults and a camera frame-drop probability for a Monte Carlo fault name.

    The faults are transient or degraded-but-flyable conditions that a landing system must
    come through safely; their defined behaviours are in the README's fault table. Their
    times count from ``ready_s`` (vehicle time): when the vehicle's EKF is ready and the
    flight can start (the strict vehicle's ``ekf_ready_delay_s``)."""
    if kind is None or kind == "none":
        return [], 0.0
    t0 = ready_s + float(rng.uniform(20.0, 90.0))
    if kind == "heartbeat_loss":
        return [Fault("heartbeat_loss", t0, float(rng.uniform(1.0, 2.5)))], 0.0
    if kind == "command_reject":
        # ArduCopter refusing to arm for a while (e.g. a pre-arm check settling)
        return [Fault("reject_commands", ready_s, float(rng.uniform(1.0, 3.0)), commands=(400,))], 0.0
    if kind == "command_delay":
        return [Fault("delay_commands", 0.0, math.inf, value=float(rng.uniform(0.2, 0.8)))], 0.0
    if kind == "battery_drop":
        return [Fault("battery_drop", t0, value=float(rng.uniform(20.0, 29.0)))], 0.0
    if kind == "camera_drop":
        return [], float(rng.uniform(0.2, 0.4))
    if kind == "estimator_fault":
        return [Fault("estimator_fault", t0, math.inf)], 0.0
    raise LornaError(f"unknown fault {kind!r}")


def place_under_home(terrain: Terrain, home_xyz: tuple[float, float, float],
                     anchor_xy: tuple[float, float] | None = None) -> Terrain:
    """The terrain shifted so that its point ``anchor_xy`` (default: its centre) lies under
    ``home`` and its height there equals the home height (for flying a real autopilot over
    a simulated scenario: the anchor is the mission's start, so the flight crosses the same
    ground as in a lock-step run)."""
    d = terrain.dem
    xmin, xmax, ymin, ymax = d.extent
    cx, cy = (0.5 * (xmin + xmax), 0.5 * (ymin + ymax)) if anchor_xy is None else anchor_xy
    h0 = float(d.sample(cx, cy))
    dx, dy, dz = home_xyz[0] - cx, home_xyz[1] - cy, home_xyz[2] - h0
    dem = Dem(np.asarray(d.height) + np.float32(dz), d.x0 + dx, d.y0 + dy, d.resolution,
              d.sigma, d.observed, d.safe)
    # the placed rocks and craters move with the DEM (resolvable-hazard scoring reads them)
    rocks = [dataclasses.replace(r, x=r.x + dx, y=r.y + dy) for r in terrain.rocks]
    craters = [dataclasses.replace(c, x=c.x + dx, y=c.y + dy) for c in terrain.craters]
    return dataclasses.replace(terrain, dem=dem, rocks=rocks, craters=craters)


def fly(
    scenario: str,
    out_dir: str | Path,
    cfg: LornaConfig | None = None,
    seed: int = 0,
    connect: str | None = None,
    faults: list[Fault] | None = None,
    sun: tuple[float, float] | None = None,
    progress: ProgressFn = null_progress,
    outputs: str = "full",
) -> dict[str, Any]:
    """Fly ``scenario`` end to end and write the run folder; returns ``landing.json``.

    cfg: the run's configuration (defaults if None); ``cfg.runner`` shapes the mission.
    faults: vehicle faults to inject (lock-step mode only).
    sun: (azimuth, elevation) in degrees overriding the scenario's.
    outputs: "full" (the run folder of the issue) or "light" (``landing.json`` and the
        report only, the ground truth evaluated at the touchdown alone: Monte Carlo trials
        whose folders are not kept; the landing result is the same).
    """
    if outputs not in ("full", "light"):
        raise LornaError(f"outputs must be 'full' or 'light', got {outputs!r}")
    cfg = cfg or LornaConfig()
    with _opencv_threads(cfg.runner.threads):
        return _fly(scenario, out_dir, cfg, seed, connect, faults, sun, progress, outputs)


@contextlib.contextmanager
def _opencv_threads(n: int) -> Iterator[None]:
    """OpenCV's thread count (process-wide) set to ``n`` for a block (0 = leave it)."""
    if n <= 0:
        yield
        return
    prev = cv2.getNumThreads()
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        cv2.setNumThreads(prev)


def _fly(scenario: str, out_dir: str | Path, cfg: LornaConfig, seed: int, connect: str | None,
         faults: list[Fault] | None, sun: tuple[float, float] | None, progress: ProgressFn,
         outputs: str) -> dict[str, Any]:
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    rc = cfg.runner
    out = prepare_run_dir(out_dir, cfg)
    scn = load_scenario(scenario)
    if sun is not None:
        scn = dataclasses.replace(scn, sun_azimuth_deg=float(sun[0]), sun_elevation_deg=float(sun[1]))
    progress(0, 100, "terrain")
    terrain = build_terrain(scn, seed, size_m=rc.terrain_size_m)
    lander = load_lander(scn.lander)
    if connect is None and rc.operating_area_margin_m is not None:
        rc = _fit_mission(rc, terrain.dem.extent, rc.operating_area_margin_m + lander.envelope_radius_m + 5.0)

    mono = default_camera()
    stereo = stereo_camera()
    if rc.image_scale != 1.0:
        mono, stereo = mono.scaled(rc.image_scale), stereo.scaled(rc.image_scale)

    drift = PoseDrift(np.random.default_rng([seed, 3]), rc.pose_walk_m, rc.pose_walk_yaw_deg,
                      rc.pose_walk_time_s)
    vehicle: SimVehicle | None = None
    if connect is None:
        vcfg = dataclasses.replace(cfg.flight.vehicle, start_xy=tuple(rc.start_xy))
        vehicle = DriftingNavVehicle(vcfg, listen="udpin:127.0.0.1:0", terrain=terrain.dem,
                                     faults=faults or [], drift=drift)
        url, clock = vehicle.client_url, vehicle.clock
        # the vehicle's local frame starts at its EKF origin (where it stood); the link
        # shifts it into the world ENU the scenario and the map are in
        link = MavLink.from_config(cfg.flight.link, clock=clock, url=url,
                                   tlog_path=out / "flight.tlog", world=vehicle.origin)
    else:
        if faults:
            raise LornaError("--fault needs the built-in vehicle; a real autopilot gets no "
                             "injected faults from us")
        # the numba kernels compiled (or loaded) before the autopilot's clock runs: a first
        # detection that compiles stalls perception for seconds of a real flight
        from lorna_geo.pipeline.warmup import warm_up

        progress(2, 100, f"warming up ({warm_up():.1f} s CPU)")
        link = _connect(connect, cfg, out)
        clock = link.clock
    try:
        ready_s: float | None = None
        if connect is not None:
            t_wait = clock()
            home = wait_ready(link, cfg.flight.link.ready_timeout_s, progress)
            ready_s = clock() - t_wait
            set_flight_speeds(link, cfg.flight.vehicle)
            # hold the cruise heading: ArduCopter would turn to face every new target, and
            # the keyframe SfM's depths go wrong across frames whose camera turned between
            # them (the bundle adjustment's relative rotation; see the README's SITL section)
            link.hold_yaw = math.radians(rc.cruise_heading_deg)
            terrain = place_under_home(terrain, home, tuple(rc.start_xy))
        progress(5, 100, "ground truth")
        truth: Dem | None = None
        if outputs == "full":
            hz = hazard_maps(terrain.dem, lander)
            truth = Dem(terrain.dem.height, terrain.dem.x0, terrain.dem.y0,
                        terrain.dem.resolution, safe=hz.safe)
            truth.save_npz(out / "ground_truth" / "dem.npz")
        progress(10, 100, "scene")
        renderer = make_renderer(scn, terrain, nthreads=rc.threads)
        render_rng = np.random.default_rng([seed, 1])

        # CPU seconds the simulated cameras took: not perception's work (a lock-step run's
        # keep-up figure leaves it out; a real camera renders nothing)
        render_cpu = [0.0]

        def render_mono(cam: Any, wTc: F64) -> NDArray[np.uint8]:
            c0 = time.process_time()
            img = renderer.render(cam, wTc, render_rng).image
            render_cpu[0] += time.process_time() - c0
            return img

        def render_stereo(cam: Any, wTc: F64) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
            c0 = time.process_time()
            left, right = renderer.render_stereo(cam, wTc, render_rng)
            render_cpu[0] += time.process_time() - c0
            return left.image, right.image

        range_finder = None
        if rc.mono_rangefinder:
            lrf, lrf_rng = RangefinderConfig(enabled=True), np.random.default_rng([seed, 5])

            def range_finder(wTc: F64) -> tuple[float, float] | None:
                return lrf.reading(renderer.boresight_range(wTc), float(lrf_rng.normal()))

        start = tuple(rc.start_xy) if vehicle is not None else tuple(link.state.position[:2])  # type: ignore[index]
        sites = LandingSiteManager(dataclasses.replace(cfg.flight.sites,
                                                       cruise_altitude_m=rc.cruise_altitude_m))
        area = None
        if rc.operating_area_margin_m is not None:
            xmin, xmax, ymin, ymax = terrain.dem.extent
            m_area = rc.operating_area_margin_m + lander.envelope_radius_m
            area = (xmin + m_area, xmax - m_area, ymin + m_area, ymax - m_area)
        perception = LivePerception(mono, stereo, render_mono, render_stereo, lander, sites,
                                    cfg.map, cfg.sfm, cfg.lsd, rc, np.random.default_rng([seed, 2]),
                                    (float(start[0]), float(start[1])), area=area,
                                    range_finder=range_finder)
        ground_z = float(terrain.dem.sample(start[0], start[1]))
        if not math.isfinite(ground_z):
            raise LornaError(f"start point {start} is outside the scenario's terrain")
        h = math.radians(rc.cruise_heading_deg)
        end = (start[0] + rc.cruise_length_m * math.cos(h), start[1] + rc.cruise_length_m * math.sin(h))
        mission = [(float(end[0]), float(end[1]), ground_z + rc.cruise_altitude_m)]
        acfg = dataclasses.replace(
            cfg.flight.autonomy,
            takeoff_altitude_m=min(cfg.flight.autonomy.takeoff_altitude_m, rc.cruise_altitude_m),
            verification_altitude_m=perception.verify_altitude_m,
            final_approach_altitude_m=min(cfg.flight.autonomy.final_approach_altitude_m,
                                          perception.final_altitude_m),
            transit_altitude_m=min(cfg.flight.autonomy.transit_altitude_m, rc.transit_altitude_m),
            hop_radius_m=rc.hop_radius_m,
            hop_altitude_m=rc.hop_altitude_m,
            final_check=perception.final_altitude_m < perception.verify_altitude_m - 0.5,
            final_check_centring_m=rc.final_centring_m,
            final_recheck_above_m=(lander.max_roughness_m - rc.final_roughness_margin_m
                                   - rc.final_recheck_band_m) if rc.final_recheck_band_m > 0 else math.inf,
            battery_critical_at_spot=True,
            max_site_attempts=max(cfg.flight.autonomy.max_site_attempts, rc.max_site_attempts),
            search_rounds=max(cfg.flight.autonomy.search_rounds, rc.search_rounds),
        )
        # against a real autopilot perception runs beside the control loop (it flies on)
        worker = PerceptionWorker(perception) if vehicle is None else None
        autonomy = Autonomy(link, sites, worker or perception, clock, acfg, mission,
                            telemetry_rate_hz=cfg.flight.link.telemetry_rate_hz)
        # a downward rangefinder (lidar, 2 cm noise): height above the scenario's terrain at
        # the vehicle's true position (a real autopilot's: the position it reports)
        rf_rng = np.random.default_rng([seed, 4])

        def rangefinder() -> float | None:
            if vehicle is not None:
                p = vehicle.pos
            else:
                p = link.state.position
                if p is None:
                    return None
            g = float(terrain.dem.sample(p[0], p[1]))
            return float(p[2] - g + rf_rng.normal(0.0, 0.02)) if math.isfinite(g) else None

        autonomy.ctx.rangefinder = rangefinder
        rec = FlightRecord()
        frame_period = 1.0 / rc.camera_rate_hz
        next_frame = [0.0]
        t_air: list[float | None] = [None]  # when the autonomy left the ground states
        last_progress = [0.0]

        def true_pose() -> tuple[F64, float]:
            if vehicle is not None:
                p, yaw = vehicle.pos.copy(), float(vehicle.yaw)
                speed = float(np.hypot(vehicle.vel[0], vehicle.vel[1]))
                return nadir_wTc(p, yaw), speed
            # a real autopilot: the camera at the pose it reports. runner.camera_mount
            # "gimbal" (default): roll and pitch stabilised, the heading the autopilot's;
            # "body": fixed to the airframe, its roll and pitch included
            s = link.state
            p = s.position if s.position is not None else (0.0, 0.0, 0.0)
            a = s.attitude
            v = s.velocity or (0.0, 0.0, 0.0)
            if a is None:
                wTc = nadir_wTc(p, 0.0)
            elif rc.camera_mount == "body":
                wTc = attitude_wTc(p, a.roll, a.pitch, a.yaw)
            else:
                wTc = nadir_wTc(p, a.yaw)
            return wTc, float(np.hypot(v[0], v[1]))

        def advance() -> None:
            if vehicle is not None:
                vehicle.advance(rc.control_dt_s)
                return
            # one control period of the autopilot's clock, whatever its speed-up; bounded
            # in wall time so that a stalled autopilot still lets the healthguard run
            # (10 ms naps: a loop waking more often takes the GIL from the perception
            # thread at every wake-up and slowed its frames ~3x)
            t_next, w0 = clock() + rc.control_dt_s, time.monotonic()
            while True:
                link.poll()
                if clock() >= t_next or time.monotonic() - w0 > 2 * rc.control_dt_s + 0.5:
                    return
                time.sleep(0.01)

        def step() -> None:
            advance()
            t = clock()
            if autonomy.state in (FlightState.IDLE, FlightState.INIT, FlightState.PRECHECKS):
                # on the ground waiting for the autopilot's EKF (ArduCopter: ~41 s): nothing to
                # see, and the navigation estimate only starts drifting once it flies
                rec.t.append(t)
                rec.pos.append(tuple(float(v) for v in true_pose()[0][:3, 3]))  # type: ignore[misc]
                rec.state.append(autonomy.state.value)
                return
            if t_air[0] is None:
                t_air[0] = t
                next_frame[0] = t
            if vehicle is not None:
                drift.advance(t - t_air[0])
            wTc, speed = true_pose()
            # the navigation solution: drifting in lock-step runs, the autopilot's own otherwise
            est = drift.apply(wTc) if vehicle is not None else wTc
            agl = float(wTc[2, 3] - terrain.dem.sample(wTc[0, 3], wTc[1, 3]))
            if not math.isfinite(agl):
                agl = float(wTc[2, 3] - ground_z)
            due = t >= next_frame[0]
            if due:
                next_frame[0] = max(next_frame[0] + frame_period, t)
            if worker is not None:
                worker.submit(t, wTc, est, agl, speed, frame=due)
                keep_up.add(t)
            else:
                # CPU time of this process, the simulated camera's left out: what the flight
                # computer would spend, whatever else shares this machine's cores
                c0, r0 = time.process_time(), render_cpu[0]
                if due:
                    perception.on_frame(t, wTc, est, agl, speed)
                perception.service(t, wTc, est, agl)
                keep_up.add(t, max(0.0, time.process_time() - c0 - (render_cpu[0] - r0)))
            rec.t.append(t)
            rec.pos.append((float(wTc[0, 3]), float(wTc[1, 3]), float(wTc[2, 3])))
            rec.state.append(autonomy.state.value)
            if t - last_progress[0] >= 5.0:
                last_progress[0] = t
                progress(10 + min(89, int(89 * t / rc.max_flight_s)), 100,
                         f"t={t:5.0f}s {autonomy.state.value} alt={agl:5.1f}m sites={len(sites)}")

        keep_up = KeepUp(frame_period, realtime=vehicle is None)
        progress(12, 100, "flying")
        autonomy.run(step, timeout_s=rc.max_flight_s)
        # let the vehicle settle and report disarm/landed state
        for _ in range(5):
            step()
        if worker is not None:
            worker.join()
            keep_up.add_work(worker.job_seconds, worker.frames_skipped, worker.frames_due)
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        took_off = bool(rec.pos) and max(z for _, _, z in rec.pos) - rec.pos[0][2] > 1.0
        result = _landing_result(autonomy, vehicle, link, truth, terrain.dem, lander, sites,
                                 perception, clock(), wall, took_off)
        result["perception_keeps_up"] = keep_up.summary()
        # seconds of the autopilot's clock from our connection to its EKF using GPS
        result["autopilot_ready_s"] = ready_s
        verdict = KeepUp.verdict(result["perception_keeps_up"])
        (log.info if result["perception_keeps_up"]["keeps_up"] else log.warning)("%s", verdict)
        if vehicle is None:
            progress(99, 100, verdict)
        # CPU seconds of this process (all its threads): what a flight costs on a machine
        # shared with other work, where the wall time also holds the waits for a core
        result["cpu_seconds"] = float(cpu)
        if truth is not None:
            _write_outputs(out, result, rec, perception, sites, autonomy, truth, terrain,
                           scn.name, seed)
        else:
            atomic_write_json(out / "landing.json", result)
            report = _report(result, perception, autonomy, scn.name, seed)
            write_report(out, report, _report_md(report))
        progress(100, 100, result["outcome"])
        return result
    finally:
        link.close()
        if vehicle is not None:
            vehicle.close()


class AutopilotClock:
    """The autopilot's own time (s since its boot): the ``time_boot_ms`` of its latest
    telemetry. SITL runs at a speed-up on that clock, so every timeout of the autonomy
    counts the autopilot's seconds, as ArduPilot's own do.

    Telemetry that stops (a dead autopilot, a cut link) must not stop time, or the link-loss
    timeouts would never fire: after ``stall_s`` of wall time without a newer stamp the clock
    runs on with the wall clock. It never goes backwards."""

    def __init__(self, stall_s: float = 1.0, wall: Clock = time.monotonic) -> None:
        self.link: MavLink | None = None
        self.stall_s = float(stall_s)
        self._wall = wall
        self._boot = -math.inf  # the latest time_boot seen
        self._boot_wall = wall()  # wall time it was first seen
        self._value = 0.0
        self._wall0 = self._boot_wall

    def __call__(self) -> float:
        w = self._wall()
        link = self.link
        tb = link.state.time_boot_s if link is not None else 0.0
        if tb > self._boot:
            self._boot, self._boot_wall = tb, w
        if self._boot == -math.inf or self._boot <= 0.0:
            v = w - self._wall0  # nothing timed yet: wall seconds since the connection
        else:
            v = self._boot + max(0.0, w - self._boot_wall - self.stall_s)
        self._value = max(self._value, v)
        return self._value


def _fit_mission(rc: Any, extent: tuple[float, float, float, float], margin_m: float) -> Any:
    """The runner config with its mission leg moved (and shortened if it must be) to lie
    inside the terrain's extent less ``margin_m``, its heading kept: a preset smaller than
    the default mission (hirise: 71 m wide) still flies. Unchanged when it fits."""
    xmin, xmax, ymin, ymax = extent
    h = math.radians(rc.cruise_heading_deg)
    c, s = math.cos(h), math.sin(h)
    span = abs(c) * (xmax - xmin - 2 * margin_m) + abs(s) * (ymax - ymin - 2 * margin_m)
    length = min(rc.cruise_length_m, max(span, 0.0))
    sx = float(np.clip(rc.start_xy[0], xmin + margin_m - length * min(c, 0.0),
                       xmax - margin_m - length * max(c, 0.0)))
    sy = float(np.clip(rc.start_xy[1], ymin + margin_m - length * min(s, 0.0),
                       ymax - margin_m - length * max(s, 0.0)))
    if (sx, sy, length) == (float(rc.start_xy[0]), float(rc.start_xy[1]), float(rc.cruise_length_m)):
        return rc
    log.info("mission moved into the terrain: start (%.1f, %.1f), leg %.1f m", sx, sy, length)
    return dataclasses.replace(rc, start_xy=(sx, sy), cruise_length_m=length)


def _connect(url: str, cfg: LornaConfig, out: Path) -> MavLink:
    """A link whose clock is the autopilot's own (:class:`AutopilotClock`), with every
    stream the autonomy reads requested (a real ArduPilot streams nothing until asked)."""
    clock = AutopilotClock()
    link = MavLink.from_config(cfg.flight.link, clock=clock, url=url,
                               tlog_path=out / "flight.tlog")
    clock.link = link
    # an autopilot started together with the flight may take a while to boot (PX4 SITL on a
    # loaded machine: tens of seconds): the first heartbeat shares the ready budget
    budget, waited = cfg.flight.link.ready_timeout_s, 0.0
    while not link.wait_heartbeat(timeout_s=min(10.0, budget - waited)):
        waited += 10.0
        if waited >= budget:
            link.close()
            raise LornaError(f"no MAVLink heartbeat from {url} in {budget:.0f} s "
                             "(flight.link.ready_timeout_s; is the autopilot running?)")
        log.info("waiting for a heartbeat from %s (%.0f s of %.0f s)", url, waited, budget)
    link.set_telemetry_rates(cfg.flight.link.telemetry_rate_hz)
    return link


def wait_ready(link: MavLink, timeout_s: float, progress: ProgressFn = null_progress
               ) -> tuple[float, float, float]:
    """Wait (:meth:`MavLink.wait_ready`, on the autopilot's clock) until its EKF uses GPS and
    home is set, showing what is still missing; returns home (ENU m, in the local frame
    LOCAL_POSITION_NED is relative to: the EKF origin). Raises LornaError naming what was
    still missing and the autopilot's last STATUSTEXT."""
    def show(st: Any) -> None:
        progress(int(5 * min(1.0, st.waited_s / timeout_s)), 100,
                 f"waiting for the autopilot ({st.waited_s:4.0f}/{timeout_s:.0f} s): "
                 + ", ".join(m.value for m in st.missing))

    st = link.wait_ready(timeout_s, progress=show)
    if not st.ready or link.state.home is None:
        raise LornaError(f"the autopilot was {st.describe()} (flight.link.ready_timeout_s = "
                         f"{timeout_s:.0f} s of its clock)")
    home = link.state.home.position
    log.info("autopilot ready after %.1f s of its clock: home %s", st.waited_s, home)
    return tuple(float(v) for v in home)  # type: ignore[return-value]


def set_flight_speeds(link: MavLink, vcfg: Any, timeout_s: float = 5.0) -> dict[str, float]:
    """Give the autopilot the speeds perception was laid out for (``flight.vehicle``: the
    mono camera's frame spacing at cruise, the rig's frames on the way down), as ArduCopter
    parameters (cm/s), as a ground station sets them; returns what the autopilot echoed.
    ArduCopter's defaults (WPNAV_SPEED 10 m/s) would space the cruise frames twice as far
    apart. PX4 takes the same speeds as its multicopter position controller's limits (m/s;
    MPC_XY_VEL_MAX bounds offboard position setpoints, default 12 m/s). A parameter the
    autopilot does not confirm within ``timeout_s`` (wall) is logged."""
    if link.is_px4:
        want = {"MPC_XY_VEL_MAX": vcfg.max_speed_xy_mps, "MPC_XY_CRUISE": vcfg.max_speed_xy_mps,
                "MPC_Z_VEL_MAX_UP": vcfg.max_speed_up_mps, "MPC_Z_VEL_MAX_DN": vcfg.max_speed_down_mps,
                "MPC_LAND_SPEED": vcfg.land_speed_mps}
    else:
        want = {"WPNAV_SPEED": vcfg.max_speed_xy_mps * 100, "WPNAV_SPEED_UP": vcfg.max_speed_up_mps * 100,
                "WPNAV_SPEED_DN": vcfg.max_speed_down_mps * 100, "LAND_SPEED": vcfg.land_speed_mps * 100}
    for name, value in want.items():
        link.param_set(name, value)
    t0 = time.monotonic()
    got: dict[str, float] = {}
    while time.monotonic() - t0 < timeout_s and len(got) < len(want):
        link.poll()
        got = {k: v for k, v in link.state.params.items()
               if k in want and abs(v - want[k]) <= 0.01 * max(1.0, abs(want[k]))}
        time.sleep(0.02)
    missing = sorted(set(want) - set(got))
    if missing:
        log.warning("the autopilot did not confirm %s (it keeps its own speeds)", ", ".join(missing))
    return got


def attitude_wTc(position: tuple[float, float, float], roll: float, pitch: float,
                 yaw: float) -> F64:
    """Pose of the body-fixed downward camera (image x along the body's nose) for a body
    at ``position`` (ENU m) with FLU attitude roll, pitch, yaw (rad, as
    :class:`lorna_geo.flight.mavlink_link.Attitude` gives them): wRb = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    return make_pose(rot_z(yaw) @ Ry @ Rx @ R_NADIR, position)


def truth_safe_at(dem: Dem, lander: Any, x: float, y: float) -> bool:
    """Whether the terrain cell holding (x, y) is safe for ``lander`` in ground truth: the
    exact ``hazard_maps`` evaluation on a crop around the point (every cell of the
    footprint disk is in the crop, so the cell's result equals the whole map's)."""
    i, j = dem.world_to_cell(x, y)
    H, W = dem.shape
    if not (0 <= int(i) < H and 0 <= int(j) < W):
        return False
    h = lander.footprint_radius_m + 3 * dem.resolution
    try:
        crop = dem.crop(x - h, x + h, y - h, y + h)
    except ValueError:
        return False
    hz = hazard_maps(crop, lander)
    ci, cj = crop.world_to_cell(x, y)
    return bool(hz.safe[int(ci), int(cj)])


def _landing_result(autonomy: Autonomy, vehicle: SimVehicle | None, link: MavLink,
                    truth: Dem | None, terrain_dem: Dem, lander: Any, sites: LandingSiteManager,
                    perception: LivePerception, t_end: float, wall: float,
                    took_off: bool = True) -> dict[str, Any]:
    if vehicle is not None:
        pos = tuple(float(v) for v in vehicle.pos)
        on_ground = bool(vehicle.on_ground)
    else:
        p = link.state.position or (math.nan,) * 3
        pos = tuple(float(v) for v in p)
        on_ground = link.state.landed_state is not None and link.state.landed_state.name == "ON_GROUND"
    outcome = autonomy.outcome or autonomy.state.value
    if not took_off:
        outcome = f"never took off: {outcome}"
    # landed_sites is filled only by ConfirmLanded, i.e. after a flight: no separate take-off check
    landed = on_ground and autonomy.state is FlightState.TERMINATE and outcome.startswith("landed") \
        and bool(autonomy.ctx.landed_sites)
    if truth is not None:
        i, j = truth.world_to_cell(pos[0], pos[1])
        H, W = truth.shape
        inside = 0 <= int(i) < H and 0 <= int(j) < W
        safe = bool(inside and truth.safe is not None and truth.safe[int(i), int(j)])
    else:
        safe = truth_safe_at(terrain_dem, lander, pos[0], pos[1]) if landed else False
    target = autonomy.ctx.touchdown
    # the verified site lies, in truth, at its map position minus the navigation offset of
    # the moment it was seen; the miss is measured against that
    off = perception.last_offset
    miss = math.hypot(pos[0] - (target[0] - off[0]), pos[1] - (target[1] - off[1])) \
        if target is not None else math.nan
    return {
        "landed": bool(landed),
        "position": list(pos),
        # a vehicle that never landed has no touchdown to judge
        "safe_in_ground_truth": bool(safe) if landed else None,
        "took_off": bool(took_off),
        # what the vehicle reports at the end (HEARTBEAT), not what it was told
        "disarmed": not link.state.armed,
        "landed_state": link.state.landed_state.name,
        "flight_seconds": float(t_end),
        "wall_seconds": float(wall),
        "sites_discarded": len(sites.discarded),
        "outcome": outcome,
        "miss_distance_m": miss,
        "target": list(target) if target is not None else None,
        "navigation_error_m": float(np.hypot(*perception.last_offset[:2])),
        "sites_known": len(sites),
        "lander": lander.name,
    }


def _write_outputs(out: Path, result: dict[str, Any], rec: FlightRecord, perception: LivePerception,
                   sites: LandingSiteManager, autonomy: Autonomy, truth: Dem, terrain: Terrain,
                   scenario: str, seed: int) -> None:
    from lorna_geo.lsd.output import write_detection
    from lorna_geo.pipeline import plots

    atomic_write_json(out / "landing.json", result)
    m = perception.map
    m.write_layers(out)
    m.save(out / "map_state.npz")
    try:
        import open3d as o3d

        from lorna_geo.core.io import atomic_path

        cloud = m.export_cloud(-1)
        if cloud.is_empty():
            log.info("cloud.ply not written: the map observed no cell")
        else:
            with atomic_path(out / "cloud.ply") as tmp:
                o3d.t.io.write_point_cloud(str(tmp), cloud)
    except Exception as e:  # noqa: BLE001 - the cloud is a convenience export
        log.warning("cloud.ply not written: %s", e)
    ranked = [ms.site for _, ms in sites.ranked((result["position"][0], result["position"][1]))]
    save_sites(out / "sites.json", ranked)
    atomic_write_json(out / "sites_timeline.json", {
        "frame": "enu", "detected": perception.log.sites_detected,
        "discarded": [s.to_dict() for s in sites.discarded],
        "requests": perception.log.requests, "verifications": perception.log.verifications,
        "final_checks": perception.log.final_checks})
    if perception.log.verification_detection is not None:
        write_detection(out / "verification", perception.log.verification_detection)
    plots.trajectory_plot(out / "trajectory.png", truth, rec, perception.log.sites_detected,
                          sites.discarded, result)
    plots.altitude_plot(out / "altitude.png", rec, truth, autonomy.history)
    if (out / "verification" / "debug.png").is_file():
        (out / "verification_debug.png").write_bytes((out / "verification" / "debug.png").read_bytes())
    report = _report(result, perception, autonomy, scenario, seed)
    write_report(out, report, _report_md(report))


def _report(result: dict[str, Any], perception: LivePerception, autonomy: Autonomy,
            scenario: str, seed: int) -> dict[str, Any]:
    lg = perception.log
    return {
        "scenario": scenario, "seed": seed, "landing": result,
        "perception": {"mono_frames": lg.mono_frames, "stereo_frames": lg.stereo_frames,
                       "dropped_frames": lg.dropped_frames, "idle_frames": lg.idle_frames,
                       "sfm_clouds": lg.sfm_clouds, "detections": lg.detections,
                       "points_fused": lg.points_fused, "stereo_z_max_m": perception.z_max,
                       "sfm_keyframes": perception.sfm.stats.n_keyframes,
                       "sfm_laser_keyframes": perception.sfm.stats.n_laser_keyframes,
                       "seconds": lg.seconds},
        "states": [{"t": t, "state": s.value, "reason": r} for t, s, r in autonomy.history],
        "events": [{"t": t, "text": x} for t, x in autonomy.ctx.events],
        "verifications": lg.verifications,
        "final_checks": lg.final_checks,
        "emergency_looks": lg.emergency_looks,
        "fallbacks": lg.fallbacks,
        "registrations": lg.registrations,
    }


def _report_md(r: dict[str, Any]) -> str:
    L = r["landing"]
    p = r["perception"]
    lines = [
        f"# Flight over `{r['scenario']}` (seed {r['seed']})", "",
        f"- outcome: **{L['outcome']}**; landed: {L['landed']}; safe in ground truth: "
        f"**{L['safe_in_ground_truth']}**",
        f"- touchdown: ({L['position'][0]:.2f}, {L['position'][1]:.2f}, {L['position'][2]:.2f}) m; "
        f"miss distance to the verified site: {L['miss_distance_m']:.2f} m",
        f"- flight time {L['flight_seconds']:.1f} s simulated in {L['wall_seconds']:.1f} s wall "
        f"({L['flight_seconds'] / max(L['wall_seconds'], 1e-9):.1f}× real time)",
        f"- sites known at the end: {L['sites_known']}; discarded: {L['sites_discarded']}",
        f"- perception: {p['mono_frames']} mono frames ({p['sfm_clouds']} SfM clouds), "
        f"{p['stereo_frames']} stereo frames (z_max {p['stereo_z_max_m']:.2f} m), "
        f"{p['detections']} detections, {p['points_fused']} points fused",
        "- seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in p["seconds"].items()),
        f"- {KeepUp.verdict(L['perception_keeps_up'])}" if "perception_keeps_up" in L else "", "",
        "## States", "",
    ]
    lines += [f"- {s['t']:.1f} s: {s['state']} ({s['reason']})" for s in r["states"]]
    lines += ["", "Plots: `trajectory.png`, `altitude.png`, `verification_debug.png`."]
    return "\n".join(lines) + "\n"


def fly_trial(spec: Any, out: Path, quick: bool = False,
              max_flight_s: float | None = None, outputs: str = "full",
              threads: int = 0, connect: str | None = None) -> dict[str, Any]:
    """One Monte Carlo trial (:class:`lorna_geo.pipeline.montecarlo.TrialSpec`);
    ``max_flight_s`` caps its simulated time (the autonomy then times out); ``outputs`` as
    :func:`fly` ("light" when the trial's folder is not kept); ``threads`` as
    ``RunnerConfig.threads`` (the flight is the same for any number); ``connect``: fly the
    autopilot at this URL instead of the built-in vehicle (only faults our side injects —
    camera frame drops — apply then)."""
    rng = np.random.default_rng([spec.seed, 7])
    vcfg = LornaConfig().flight.vehicle
    vfaults, drop = faults_for(spec.fault, rng, vcfg.ekf_ready_delay_s if vcfg.strict else 0.0)
    if connect is not None and vfaults:
        raise LornaError(f"fault {spec.fault!r} is injected by the built-in vehicle; a trial "
                         f"on a real autopilot takes only {SITL_FAULTS}")
    cfg = LornaConfig()
    base = quick_runner_config() if quick else montecarlo_runner_config()
    sx, sy = base.start_xy
    rc = dataclasses.replace(
        base, start_xy=(sx + spec.start_offset_m[0], sy + spec.start_offset_m[1]),
        pose_walk_m=base.pose_walk_m * spec.pose_noise_scale,
        pose_walk_yaw_deg=base.pose_walk_yaw_deg * spec.pose_noise_scale,
        camera_drop_prob=drop, threads=int(threads),
        max_flight_s=float(max_flight_s) if max_flight_s is not None else base.max_flight_s)
    # the rolling map need only hold the detection window around the vehicle
    cfg = dataclasses.replace(cfg, seed=spec.seed, runner=rc,
                              map=dataclasses.replace(cfg.map, size_m=MONTECARLO_MAP_SIZE_M))
    return fly(spec.scenario, out, cfg, seed=spec.seed, faults=vfaults, connect=connect,
               sun=(spec.sun_azimuth_deg, spec.sun_elevation_deg), outputs=outputs)


# the faults a trial on a real autopilot can take: those perception injects on our side
SITL_FAULTS: tuple[str | None, ...] = (None, None, None, "camera_drop")


# side of the rolling map in Monte Carlo trials (m): the 50 m detection window plus the
# vehicle's offset to the map centre (the map re-centres in whole coarsest cells)
MONTECARLO_MAP_SIZE_M = 64.0


def quick_runner_config() -> Any:
    """A small, fast mission for tests and smoke runs (not representative of the demo)."""
    from lorna_geo.pipeline.config import RunnerConfig

    return RunnerConfig(cruise_altitude_m=30.0, start_xy=(-12.0, 0.0), cruise_length_m=24.0,
                        camera_rate_hz=0.5, terrain_size_m=60.0, detect_window_m=40.0,
                        max_flight_s=400.0)


def montecarlo_runner_config() -> Any:
    """The Monte Carlo mission: the demo's cameras and perception at full image size, over
    a 90 m terrain with a 40 m survey leg at 40 m, so that a trial takes about a minute.
    Its time cap lies beyond the battery's endurance (5000 mAh at 25 A: critical at 15 %
    after ≈ 610 s of hover, empty at 720 s), so that a long search ends the way a real one
    does — the battery failsafe's emergency landing — and never by the harness's timeout."""
    from lorna_geo.pipeline.config import RunnerConfig

    return RunnerConfig(cruise_altitude_m=40.0, start_xy=(-20.0, 0.0), cruise_length_m=40.0,
                        camera_rate_hz=0.5, terrain_size_m=90.0, detect_window_m=50.0,
                        max_flight_s=900.0)


def write_summary(out: str | Path, result: dict[str, Any]) -> None:
    """A short human summary (the demo's terminal text) as ``summary.txt``."""
    atomic_write_text(Path(out) / "summary.txt", summary_text(result) + "\n")


def summary_text(result: dict[str, Any]) -> str:
    x, y, z = result["position"]
    return (f"outcome: {result['outcome']}\n"
            f"landed at ({x:.2f}, {y:.2f}, {z:.2f}) m ENU; safe in ground truth: "
            f"{_yes_no(result['safe_in_ground_truth'])}\n"
            f"sites discarded: {result['sites_discarded']}; miss distance "
            f"{result['miss_distance_m']:.2f} m\n"
            f"flight time {result['flight_seconds']:.1f} s (simulated), wall time "
            f"{result['wall_seconds']:.1f} s")


def _yes_no(v: bool | None) -> str:
    return "n/a (no touchdown)" if v is None else ("YES" if v else "NO")
