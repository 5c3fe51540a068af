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
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from lorna_geo.config import LornaConfig
from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import LornaError
from lorna_geo.core.io import atomic_write_json
from lorna_geo.core.lander import load_lander
from lorna_geo.core.poses import make_pose, nadir_wTc, rot_z
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.core.run import prepare_run_dir, write_report
from lorna_geo.flight.autonomy import Autonomy, FlightState
from lorna_geo.flight.mavlink_link import MavLink
from lorna_geo.flight.site_manager import LandingSiteManager
from lorna_geo.flight.vehicle import Fault, SimVehicle
from lorna_geo.pipeline.flight_report import (
    FlightRecord,
    flight_report,
    flight_report_md,
    landing_result,
    write_outputs,
)
from lorna_geo.pipeline.live import (
    KeepUp,
    PerceptionWorker,
    attitude_wTc,
    connect_autopilot,
    fit_mission,
    place_under_home,
    set_flight_speeds,
    wait_ready,
)
from lorna_geo.pipeline.perception import LivePerception
from lorna_geo.sim.ground_truth import hazard_maps
from lorna_geo.sim.render import default_camera, stereo_camera
from lorna_geo.sim.scenarios import RangefinderConfig, build_terrain, load_scenario, make_renderer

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


class _StageClock:
    """Wall seconds of a flight by stage. ``with clock(name):`` adds a block's time to
    ``name``; an inner block's time is its own stage's and not the outer's, so that the
    stages partition the time they cover (the loop's: :meth:`split_loop`)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._inner: list[float] = []

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        self._inner.append(0.0)
        try:
            yield
        finally:
            dt = time.perf_counter() - t0
            inner = self._inner.pop()
            self.seconds[name] = self.seconds.get(name, 0.0) + dt - inner
            if self._inner:
                self._inner[-1] += dt

    def total(self, name: str, since: float) -> None:
        """``name``: the time since ``since`` (perf_counter) that no stage took."""
        self.seconds[name] = time.perf_counter() - since - sum(self.seconds.values())

    def split_loop(self, since: float, perception_s: dict[str, float], threaded: bool) -> None:
        """The control loop's time since ``since``: perception's by its own stages
        (render, sfm, stereo, map, detect, and its bookkeeping as ``perception_other``),
        and what no stage took as ``autonomy`` (behaviour trees, the MAVLink link, the
        flight record). ``threaded``: perception ran in its own thread (against a real
        autopilot), its stages beside the loop's time rather than within it."""
        loop = time.perf_counter() - since
        p = self.seconds.pop("perception", 0.0)  # in the loop's thread
        self.seconds.update(perception_s)
        # threaded: the loop only hands frames over (that is all of p)
        self.seconds["perception_other"] = p if threaded else max(0.0, p - sum(perception_s.values()))
        self.seconds["autonomy"] = max(0.0, loop - self.seconds.get("vehicle", 0.0) - p)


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
    from lorna_geo.pipeline.warmup import restore_malloc_thresholds

    # a flight frees and re-allocates frames, clouds and layers every step: keep freed heap
    restore_malloc_thresholds(always=True)
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    rc = cfg.runner
    out = prepare_run_dir(out_dir, cfg)
    scn = load_scenario(scenario)
    if sun is not None:
        scn = dataclasses.replace(scn, sun_azimuth_deg=float(sun[0]), sun_elevation_deg=float(sun[1]))
    progress(0, 100, "terrain")
    # wall seconds by stage (result["stage_seconds"]): where a flight's time goes
    stages = _StageClock()
    with stages("terrain"):
        terrain = build_terrain(scn, seed, size_m=rc.terrain_size_m)
    lander = load_lander(scn.lander)
    if connect is None and rc.operating_area_margin_m is not None:
        rc = fit_mission(rc, terrain.dem.extent, rc.operating_area_margin_m + lander.envelope_radius_m + 5.0)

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
        link = connect_autopilot(connect, cfg, out)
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
        with stages("scene"):
            renderer = make_renderer(scn, terrain, nthreads=rc.threads)
        render_rng = np.random.default_rng([seed, 1])

        # CPU seconds the simulated cameras took: not perception's work (a lock-step run's
        # keep-up figure leaves it out; a real camera renders nothing)
        render_cpu = [0.0]

        def render_mono(cam: Any, wTc: F64) -> NDArray[np.uint8]:
            c0 = time.process_time()
            img = renderer.render_image(cam, wTc, render_rng)
            render_cpu[0] += time.process_time() - c0
            return img

        def render_stereo(cam: Any, wTc: F64) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
            c0 = time.process_time()
            # the rig's frames of one instant share a pose: cast once, noise per frame
            left, right = renderer.render_stereo_images(cam, wTc, render_rng)
            render_cpu[0] += time.process_time() - c0
            return left, right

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
        if connect is not None:
            # the autopilot's own ground (SITL: flat at home's height) is there too, under
            # the scenario's terrain: the vehicle stands on whichever is higher
            autonomy.ctx.ground_floor_z = float(home[2])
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
            with stages("vehicle"):  # a real autopilot's: the wait for its clock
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
                with stages("perception"):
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
        stages.total("setup", wall0)
        loop0 = time.perf_counter()
        autonomy.run(step, timeout_s=rc.max_flight_s)
        # let the vehicle settle and report disarm/landed state
        for _ in range(5):
            step()
        stages.split_loop(loop0, perception.log.seconds, threaded=worker is not None)
        if worker is not None:
            worker.join()
            keep_up.add_work(worker.job_seconds, worker.frames_skipped, worker.frames_due)
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        took_off = bool(rec.pos) and max(z for _, _, z in rec.pos) - rec.pos[0][2] > 1.0
        result = landing_result(autonomy, vehicle, link, truth, terrain.dem, lander, sites,
                                perception, clock(), wall, took_off, track=rec.pos,
                                ground_floor_z=autonomy.ctx.ground_floor_z)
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
        result["stage_seconds"] = stages.seconds
        if truth is not None:
            write_outputs(out, result, rec, perception, sites, autonomy, truth, terrain,
                           scn.name, seed)
        else:
            atomic_write_json(out / "landing.json", result)
            report = flight_report(result, perception, autonomy, scn.name, seed)
            write_report(out, report, flight_report_md(report))
        progress(100, 100, result["outcome"])
        return result
    finally:
        link.close()
        if vehicle is not None:
            vehicle.close()


def fly_trial(spec: Any, out: Path, quick: bool = False,
              max_flight_s: float | None = None, outputs: str = "full",
              threads: int = 0, connect: str | None = None) -> dict[str, Any]:
    """One Monte Carlo trial (:class:`lorna_geo.pipeline.montecarlo.TrialSpec`);
    ``max_flight_s`` caps its simulated time (the autonomy then times out); ``outputs`` as
    :func:`fly` ("light" when the trial's folder is not kept); ``threads`` as
    ``RunnerConfig.threads`` (the flight is the same for any number, but for the last
    float32 bits of some sites' ``size_m``, from OpenCV's parallel distance transform in
    the detector: seen on default-plan trial 4, 1 against 2 threads); ``connect``: fly the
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


