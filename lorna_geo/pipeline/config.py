"""Configuration of the live pipeline runner (composed into LornaConfig as ``runner``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class RunnerConfig:
    """The closed loop of ``lorna-geo fly``: mission, camera, perception cadence, pose noise.

    Lengths m, times s of the simulated (vehicle) clock, angles deg.

    cruise_altitude_m: mission altitude above the take-off point (the thesis' 100 m).
    start_xy / cruise_heading_deg / cruise_length_m: take-off point and the straight
        survey leg flown at cruise altitude (world ENU).
    camera_rate_hz: mono frames per second while cruising (SfM at altitude).
    min_lateral_speed_mps: below this horizontal speed the mono camera is idle, since SfM
        needs lateral motion (hover and vertical descents give it none).
    detect_every_frames: landing-site detection on the map after this many fused frames.
    detect_window_m: detection runs on a square window of this side around the vehicle (or
        the verified target) rather than the whole map.
    landing_margin_m: a site is verified only if its safe area extends this far around it
        (the landing map marks safe footprint *centres*), covering navigation drift and
        the touchdown error.
    touchdown_roughness_margin_m: a close-range check keeps only sites whose own roughness
        is this far under the lander's limit (the cells around them need only the limit).
    final_roughness_margin_m: the same for the final check (hovering at the final approach
        altitude, the closest look before LAND, on a map of its own frames).
    final_clearance_margin_m: the final check also needs the belly clearance measured
        against the ground plane of the cell means (:func:`lorna_geo.pipeline.checks.
        clearance_above_ground`) this far under the lander's limit; a narrow rock tip reads
        at full height there, where the detector's plane (fitted to the upper quantile, and
        lifted by it) hides 3-4.5 cm of it. Its error against truth is one-sided (−0.006 m
        at worst over 48 calibration points), so a small margin holds. Negative: off.
    final_recheck_band_m: a final check that passes with the touchdown area read within
        this of its limit (lander limit − final_roughness_margin_m) looks once more, from
        0.15 m lower (AutonomyConfig.final_recheck_*), and must pass again (0 = never).
        On rocky dev trials the final checks that passed ground truly rougher than the
        limit read 0.054–0.060 m (limit 0.06), under-reading rock tops by 4–5 cm; the
        truly safe passes read 0.043–0.060 m.
    touchdown_radius_m: those margins hold on every landing-map cell within this of the
        touchdown point (about the touchdown error of a LAND from the final check), not on
        that one cell only.
    emergency_touchdown_radius_m: an emergency spot (and a fall-back) is judged by its
        worst cell within this radius: an emergency touchdown is not corrected on the rig's
        images, and the estimate's drift from the look to the ground moved dev-trial
        touchdowns 0.02–0.44 m (median 0.12 m) off their spots.
    refind_radius_m: an emergency look at a fall-back that registers to the fall-back's own
        reference image (the check that saw it) takes the least rough spot within this of
        the fall-back's position in that image's frame: the spot itself, give or take the
        registration's error, not the least rough spot of the whole view (which, picked
        among many cells, is the one the rig under-reads most).
    verify_roughness_margin_m / verify_slope_margin_deg: the close-range checks' detector
        margins (``pipeline.perception.close_range_lander``): a lander preset's margins
        for a coarse source DEM (jpl2015: 0.07 m, 1.375° for the challenge's 0.2 m DEMs)
        are replaced by these, since the rig resolves what such a DEM flattens (the
        clearance statistic's own upward noise bias already covers what the rig misses).
        The slope the rig reads over the envelope was within 1° of the truth's on
        jpl_challenge_s4 (9 spots, 2.6-3.2 m), hence 1°. The default lander has no
        margins: unchanged.
    verify_window_m: side of the square around the target searched when verifying.
    candidate_max_uncertainty_m: the lander's uncertainty limit for *candidate* sites
        detected at altitude (SfM depth is coarse there); every candidate must then pass
        the strict limit of the lander preset at the verification altitude.
    stereo_frames: stereo rig frames fused per descent/emergency request.
    verify_frames: stereo rig frames fused for a verification (hovering over the site).
    stereo_rate_hz: detection requests (verification, descent watch) are served at most
        this often; each takes ``stereo_frames`` rig frames.
    verification_margin: the verification altitude is this × the rig's z_max (eq. 5.4).
        The rig's depth error grows as z² (eq. 5.3): at 0.45·z_max ≈ 2.5 m its per-point
        error is ~2.3× smaller than at 0.9·z_max (measured 0.038 m vs 0.085 m), the ground
        pixel is 1 cm, and the rig's footprint (6.2 × 4.7 m) still holds the lander's
        envelope plus the landing margin.
    final_check_margin: the final approach altitude (where LAND takes over) is this ×
        z_max; requests from up to 1.25 × the verification altitude are close-range checks
        (strict lander, clearance statistic). Below the verification altitude (by > 0.5 m)
        the autonomy hovers there for a final check before LAND. At 0.3·z_max ≈ 1.7 m the
        rig's belly-clearance error against ground truth has less spread than at the
        verification altitude (rocky, 4 frames per spot, p99 of truth − estimate: 0.040 /
        0.048 m on seeds 1-2 / 101-104 against 0.056 / 0.057 m at 0.45·z_max), and with a
        0.04 m margin 0-0.4 % of the cells it accepts are truly unsafe (7-21 % at 0.45·z_max);
        on jezero it still accepts 77 % of the truly safe cells. The view (4.2 × 3.1 m) still
        holds the lander's disk and the landing margin around the touchdown point; lower,
        it would not.
    verify_centring_m / final_centring_m: how far from the rig's view centre a check's
        target may lie (the arrival tolerance over a cruise site, 0.5 m, and the drift of
        its mapped position; the final check is held over the verified point to 5 cm): the
        check altitudes are raised until the view holds the lander's envelope, the landing
        margin and this all round (``pipeline.perception.check_altitudes``). For the
        default lander (Ø 2 m) that needs 2.2 / 1.5 m, below 0.45 / 0.3·z_max: its checks
        stay where they were calibrated; the jpl2015 lander (Ø 3.9 m) verifies from
        3.2 m and makes its final check from 2.6 m instead of 2.5 / 1.65 m.
    clearance_quantile / clearance_max_sigma_m: belly clearance is judged on the map's
        per-cell height quantile (MapConfig.upper_quantile) of the rig points with σ at
        most this (i.e. seen from about the final approach altitude), not on the cell mean
        that flattens rock tops; 0 turns it off. clearance_subcells: the quantile is taken
        per sub-cell (n × n per map cell, 5 cm for n = 2) and the cell keeps the highest, so
        a rock top in one corner of a cell is not diluted by the rest of the cell. Off (1)
        by default: together with a 0.01 m margin and a 0.8 m landing margin it made
        verification so strict that more flights ended in emergency landings (Monte Carlo
        trials 0-19: 12/20 safe against 17/20 with these defaults).
    clearance_statistic: "quantile" (above) or "centre" (MapConfig.upper_statistic: the
        mean of the points near each cell centre; measured no better against ground truth).
    rig_num_disparities: SGBM disparity band of the stereo rig (0 = the sfm dense config's);
        64 px reaches down to f·b/64 = 0.4 m for the thesis rig.
    max_site_attempts: sites tried before the search pattern, and again after it
        (close-range verification rejects most candidates mapped from cruise altitude over
        rocky ground). With hops an attempt that fails costs ≈ 12.5 s (median; 17.5 s with
        the climb to the transit height), so 2 × 18 attempts take about the ≈ 550 s of
        flight the battery holds before it turns critical. 2 × 12 matched the battery at
        17.5 s per attempt (the session-6 Monte Carlo's rocky emergency landings came after
        21–24 discards at 513–633 s of flight); with hops it would end the search ≈ 130 s
        of charge early.
    search_rounds: searches flown one after another when the sites run out while the last
        search found some (AutonomyConfig.search_rounds): on rocky dev trials the list ran
        out with the battery at half (an emergency landing at 340–410 s of flight).
    transit_altitude_m: height above a site for the flight to it (between sites a short
        hop: the scenarios hold no relief this high between nearby sites).
    hop_radius_m / hop_altitude_m: the next site within hop_radius_m is flown to
        hop_altitude_m above the higher of the ground below and the site, instead of at the
        transit height (AutonomyConfig.hop_*): on rocky ground a failed verification is
        followed by a short hop to a site seen up close, and the climb to 10 m and back
        was most of the 17.5 s (median) an attempt cost on the session-6 dev trials. 4.5 m
        clears the scenarios' rocks and the relief within 15 m; it is below the rig's z_max,
        so the mono camera (SfM) idles in a hop.
    operating_area_margin_m: sites must lie this far inside the mission's operating area
        (the scenario terrain; None = no limit). A mission area is a geofence: beyond it
        there is no map of the ground (a simulated world ends there).
    register_rig_frames: terrain-relative navigation over a site (``pipeline.relnav``): the
        rig frames of a verification and the descent after it are registered to the first
        one's image, fused in its frame, and the touchdown point follows the drift of the
        navigation estimate (which would otherwise move it by ~0.1-0.3 m between the
        verification and LAND). register_min_response: phase-correlation peak below which a
        registration is not used, nor one from below register_min_altitude_ratio × the
        reference's height, nor one that moves the correction by more than
        register_max_step_m since the last one. verify_local_map: with registration, a verification and
        its descent decide on a map of their own rig frames only (older data was mapped
        under another drift of the estimate: shifted terrain that also gates fresh points out).
    control_dt_s: lock-step period (vehicle advanced, then the autonomy ticks); against a
        real autopilot, the period of its clock between two ticks.
    camera_mount: against a real autopilot, how the mono camera and the rig are mounted:
        "gimbal" (roll and pitch stabilised, heading the vehicle's: the views the perception
        is validated on, and what the built-in vehicle's camera does) or "body" (fixed to
        the airframe: ArduCopter SITL cruises at ~12° nose-down and turns at up to ~20°;
        the cruise SfM de-rotates its tracks by the priors' rotation and drops outlying
        tracks from the BA, so the depths hold across those turns — body-mounted SITL
        flights land on verified sites, see the README's SITL section).
    max_flight_s: the autonomy times out after this much simulated time.
    pose_walk_m / pose_walk_yaw_deg / pose_walk_time_s: random walk of the pose estimate
        (position m and yaw deg 1-σ reached after pose_walk_time_s) the perception sees.
    camera_drop_prob: share of camera frames lost (fault injection).
    mono_rangefinder: the mono camera's frames carry the laser range finder's return
        (boresighted: the true range along the optical axis with the noise of
        lorna_geo.sim.scenarios.RangefinderConfig), which the keyframe SfM's bundle
        adjustment takes as the metric scale the drifting estimate leaves uncertain. Off
        by default: the 100-trial Monte Carlo with it (commit 83892b5, plan seed 2026) had
        as many discarded sites as without (562 against 568) and 98/100 safe landings
        against 100/100 — both misses emergency landings on rocky after ~30 discards — so
        the cruise map's scale is not what limits the closed loop.
    terrain_size_m: override of the scenario's terrain size (None = the preset's).
    image_scale: rendered image size × this (1 = the cameras' native 640×480).
    threads: CPU threads a flight may use for ray casting and OpenCV (0 = all cores).
        Monte Carlo trials run one per worker process and get cores ÷ workers: on the
        2-core machine a render on all cores cost 18 % more CPU than on one (172 against
        146 ms, thread hand-offs), which parallel trials pay without gaining the speed.
    """

    cruise_altitude_m: float = 100.0
    start_xy: tuple[float, float] = (-40.0, 0.0)
    cruise_heading_deg: float = 0.0
    cruise_length_m: float = 80.0
    camera_rate_hz: float = 0.5
    min_lateral_speed_mps: float = 0.5
    detect_every_frames: int = 2
    detect_window_m: float = 60.0
    candidate_max_uncertainty_m: float = 0.6
    verify_window_m: float = 10.0
    landing_margin_m: float = 0.3
    verify_roughness_margin_m: float = 0.0
    verify_slope_margin_deg: float = 1.0
    stereo_frames: int = 2
    verify_frames: int = 4
    stereo_rate_hz: float = 1.0
    verification_margin: float = 0.45
    final_check_margin: float = 0.3
    verify_centring_m: float = 0.75
    final_centring_m: float = 0.15
    clearance_quantile: float = 0.9
    clearance_max_sigma_m: float = 0.07
    clearance_subcells: int = 1
    clearance_statistic: Literal["quantile", "centre"] = "quantile"
    operating_area_margin_m: float | None = 2.0
    register_rig_frames: bool = True
    verify_local_map: bool = True
    touchdown_roughness_margin_m: float = 0.01
    final_roughness_margin_m: float = 0.04
    final_clearance_margin_m: float = 0.01
    final_recheck_band_m: float = 0.01
    touchdown_radius_m: float = 0.1
    emergency_touchdown_radius_m: float = 0.3
    refind_radius_m: float = 0.2
    register_min_response: float = 0.15
    register_min_altitude_ratio: float = 0.9
    register_max_step_m: float = 0.05
    transit_altitude_m: float = 10.0
    hop_radius_m: float = 15.0
    hop_altitude_m: float = 4.5
    rig_num_disparities: int = 64
    max_site_attempts: int = 18
    search_rounds: int = 3
    control_dt_s: float = 0.1
    camera_mount: Literal["gimbal", "body"] = "gimbal"
    max_flight_s: float = 900.0
    pose_walk_m: float = 0.5
    pose_walk_yaw_deg: float = 1.0
    pose_walk_time_s: float = 60.0
    camera_drop_prob: float = 0.0
    mono_rangefinder: bool = False
    terrain_size_m: float | None = None
    image_scale: float = 1.0
    threads: int = 0

    def __post_init__(self) -> None:
        if not self.cruise_altitude_m > 0:
            raise ValueError(f"cruise_altitude_m must be > 0, got {self.cruise_altitude_m}")
        if not self.camera_rate_hz > 0:
            raise ValueError(f"camera_rate_hz must be > 0, got {self.camera_rate_hz}")
        if not 0 < self.control_dt_s <= 1:
            raise ValueError(f"control_dt_s must be in (0, 1], got {self.control_dt_s}")
        if self.camera_mount not in ("gimbal", "body"):
            raise ValueError(f"camera_mount must be 'gimbal' or 'body', got {self.camera_mount!r}")
        if not 0 <= self.camera_drop_prob < 1:
            raise ValueError(f"camera_drop_prob must be in [0, 1), got {self.camera_drop_prob}")
        if not self.stereo_rate_hz > 0:
            raise ValueError(f"stereo_rate_hz must be > 0, got {self.stereo_rate_hz}")
        if self.detect_every_frames < 1 or self.stereo_frames < 1:
            raise ValueError("detect_every_frames and stereo_frames must be >= 1")
        if self.threads < 0:
            raise ValueError(f"threads must be >= 0 (0 = all cores), got {self.threads}")
        if not 0 < self.image_scale <= 1:
            raise ValueError(f"image_scale must be in (0, 1], got {self.image_scale}")
