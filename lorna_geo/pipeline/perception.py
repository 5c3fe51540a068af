"""Live perception: camera frames → SfM (altitude) or stereo rig (near the ground) → the
rolling map → landing-site detection → the landing-site manager; and the
:class:`lorna_geo.flight.perception.Perception` interface the landing behaviours use.

The runner calls :meth:`LivePerception.on_frame` at the camera rate with the pose the
camera had (``wTc_true``, where the simulator renders) and the pose estimate perception
is given (``wTc_est``, the navigation solution with drift). Requests from the behaviours
are served on the next :meth:`service` call, so a request never blocks the autonomy.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.core.lander import Lander
from lorna_geo.core.landing_site import LandingSite
from lorna_geo.core.pointcloud import PointCloud
from lorna_geo.flight.perception import DetectionRequest
from lorna_geo.flight.site_manager import LandingSiteManager
from lorna_geo.lsd.config import LsdConfig
from lorna_geo.lsd.detect import Detection, detect_sites, site_stats_at
from lorna_geo.map.config import MapConfig
from lorna_geo.map.multires import MultiResMap
from lorna_geo.pipeline.checks import (  # noqa: F401 - re-exported: the checks' reads
    check_altitudes,
    clearance_above_ground,
    clearance_sigma_gate_m,
    close_range_lander,
    least_rough_cell,
    rig_view_m,
    touchdown_roughness,
    view_altitude_m,
)
from lorna_geo.pipeline.config import RunnerConfig
from lorna_geo.pipeline.relnav import ground_shift, ground_shift_matched
from lorna_geo.sfm.config import SfmConfig
from lorna_geo.sfm.pipeline import KeyframeSfM
from lorna_geo.sfm.stereo_rig import StereoRigNode

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]
# a registration reference: its left rig image, the estimated wTc it was taken from, the
# ground height (m) its ground plane is at, and the estimate's true xy offset then (scoring)
Reference = tuple[NDArray[np.uint8], F64, float, F64]
# (camera, wTc) → (image (H, W) uint8, None) for mono; for a stereo camera (left, right)
MonoRender = Callable[[Camera, F64], NDArray[np.uint8]]
#: the range finder's return (range m, 1-σ m) for a true camera pose, or None (no return)
RangeFinder = Callable[[F64], "tuple[float, float] | None"]
StereoRender = Callable[[Camera, F64], tuple[NDArray[np.uint8], NDArray[np.uint8]]]


@dataclass
class PerceptionLog:
    """What perception did over a flight (for reports and plots)."""

    mono_frames: int = 0
    stereo_frames: int = 0
    dropped_frames: int = 0
    idle_frames: int = 0
    sfm_clouds: int = 0
    detections: int = 0
    points_fused: int = 0
    sites_detected: list[dict[str, Any]] = field(default_factory=list)
    requests: list[dict[str, Any]] = field(default_factory=list)
    final_checks: list[dict[str, Any]] = field(default_factory=list)
    verifications: list[dict[str, Any]] = field(default_factory=list)
    emergency_looks: list[dict[str, Any]] = field(default_factory=list)
    fallbacks: list[dict[str, Any]] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=lambda: {
        "render": 0.0, "sfm": 0.0, "stereo": 0.0, "map": 0.0, "detect": 0.0})
    verification_detection: Detection | None = None
    registrations: list[dict[str, Any]] = field(default_factory=list)


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None


#: knobs the closed loop keeps as configured whatever the cruise altitude: the map's finest
#: layer (the map also holds the rig's close-range frames, which need it)
CLOSED_LOOP_PINNED = ("map.finest_resolution_m",)


def cruise_config(camera: Camera, cruise_altitude_m: float, lander: Lander, map_cfg: MapConfig,
                  sfm_cfg: SfmConfig, lsd_cfg: LsdConfig, cruise_length_m: float | None = None
                  ) -> tuple[MapConfig, SfmConfig, LsdConfig, Lander, Any]:
    """The cruise map's, SfM's and detector's settings and the candidate lander for
    ``camera`` at ``cruise_altitude_m`` above the ground: the product's resolution-aware
    choice (:func:`lorna_geo.sfm.resolution.resolve_config`, profile auto), keeping every
    knob the given configs set and :data:`CLOSED_LOOP_PINNED`; with the
    :class:`~lorna_geo.sfm.resolution.Resolution` it derived."""
    from lorna_geo.config import LornaConfig
    from lorna_geo.sfm.resolution import resolve_config

    base = dataclasses.replace(LornaConfig(), map=map_cfg, sfm=sfm_cfg, lsd=lsd_cfg)
    out, cruise_lander, res = resolve_config(camera, cruise_altitude_m, lander, base, "auto",
                                             pinned=CLOSED_LOOP_PINNED,
                                             altitude_source="the mission's cruise altitude",
                                             track_length_m=cruise_length_m)
    # the candidates are verified by the rig, which measures slope and relief at ~1 cm per
    # pixel: the cruise keeps the lander's own slope and roughness margins (the product's
    # are for sites reported without such a check). With its slope margin, 4.5° at 100 m,
    # the flight over jezero seed 0 discarded 14 sites in its final checks and landed after
    # 468 s; without, 0 and 196 s. With its roughness margin, 6.5 cm at a 40 m cruise
    # (8 cm pixels), every cell of the cruise map over rocky and jezero read rougher than
    # the 3.5 cm left of the limit: no candidate, and an emergency landing
    cruise_lander = dataclasses.replace(cruise_lander, slope_margin_deg=lander.slope_margin_deg,
                                        roughness_margin_m=lander.roughness_margin_m)
    log.info("cruise map: %s", "; ".join(res.markdown()))
    return out.map, out.sfm, out.lsd, cruise_lander, res


def cruise_candidates(det: Detection, landing_margin_m: float) -> list[LandingSite]:
    """What a cruise detection hands the site manager to verify: its sites and its
    candidates under ``lsd.min_p_safe`` alike, best first within each, less those whose
    safe area (``size_m``, m) is under ``landing_margin_m``: the footprint centre may land
    that far off the site, and such a site would fail its verification anyway.

    The candidates are what the rig's look from the verification altitude is for: from
    cruise altitude the sub-resolution rock prior alone holds p_safe under the limit over
    rough ground (rocky and jezero from a 40 m cruise), and a cruise that handed over only
    the sites above it mapped none and ended in an emergency landing."""
    return [s for s in [*det.sites, *det.candidates] if s.size_m >= landing_margin_m]


class LivePerception:
    """Implements :class:`lorna_geo.flight.perception.Perception` over real perception."""

    def __init__(self, mono_camera: Camera, stereo_camera: Camera, render_mono: MonoRender,
                 render_stereo: StereoRender, lander: Lander, sites: LandingSiteManager,
                 map_cfg: MapConfig, sfm_cfg: SfmConfig, lsd_cfg: LsdConfig, cfg: RunnerConfig,
                 rng: np.random.Generator, start_xy: tuple[float, float],
                 area: tuple[float, float, float, float] | None = None,
                 range_finder: RangeFinder | None = None) -> None:
        # the cruise map, SfM and candidate detection take the product's resolution-aware
        # choice for the mono camera at the cruise altitude (the one ``reconstruct``
        # makes), keeping what the config sets; the rig keeps its own dense settings
        # (made for 1 cm pixels) and the map its finest layer: the same map takes the
        # rig's close-range frames
        rig_sfm_cfg = sfm_cfg
        map_cfg, sfm_cfg, lsd_cfg, cruise_lander, self.resolution = cruise_config(
            mono_camera, cfg.cruise_altitude_m, lander, map_cfg, sfm_cfg, lsd_cfg,
            cfg.cruise_length_m)
        self.mono_camera = mono_camera
        self.stereo_camera = stereo_camera
        self.render_mono = render_mono
        self.range_finder = range_finder
        self.render_stereo = render_stereo
        self.lander = lander
        # verification trusts only cells the rig measured itself, with the close-range
        # checks' own margins for what the rig misreads: a lander preset's detector margins
        # are for a source DEM coarser than its footpads (jpl2015: the challenge's 0.2 m
        # DEMs, 1.375° and 0.07 m), which the rig at 1 cm per pixel is not; on
        # jpl_challenge_s4 they turned down 38 % of the truly safe ground (slopes 8.6-10°)
        self.verify_lander = close_range_lander(lander, cfg)
        # exact roughness wherever a touchdown margin could decide (by default the detector
        # keeps a conservative bound wherever the bound alone settles safe or unsafe)
        band = max(cfg.touchdown_roughness_margin_m, cfg.final_roughness_margin_m, 0.0) + 0.01
        self.verify_lsd_cfg = dataclasses.replace(lsd_cfg, max_filled_fraction=0.0,
                                                  exact_band_m=max(lsd_cfg.exact_band_m, band))
        self.candidate_lander = dataclasses.replace(
            cruise_lander,
            max_uncertainty_m=max(lander.max_uncertainty_m, cfg.candidate_max_uncertainty_m))
        self.sites = sites
        self.lsd_cfg = lsd_cfg
        self.cfg = cfg
        self.rng = rng
        # the verification's own map (cfg.verify_local_map): only this site's registered rig
        # frames, so that older data — seen under another drift of the estimate, and
        # shifting the terrain by it — neither blurs the check nor gates the fresh frames out
        self._local: MultiResMap | None = None
        # (xmin, xmax, ymin, ymax) the sites must lie in (the operating area), or None
        self.area = area
        self.sfm = KeyframeSfM(mono_camera, sfm_cfg, keep_history=False)
        # the rig works from ~1.5 m to z_max: a disparity band of rig_num_disparities
        # (depths down to f·b / band) covers it at a fraction of SGBM's full-band cost
        rig_dense = dataclasses.replace(rig_sfm_cfg.dense, num_disparities=cfg.rig_num_disparities) \
            if cfg.rig_num_disparities > 0 else rig_sfm_cfg.dense
        self.rig = StereoRigNode(stereo_camera, rig_dense, rig_sfm_cfg.stereo)
        self.z_max = self.rig.max_useful_altitude_m()
        self.verify_altitude_m, self.final_altitude_m = check_altitudes(
            stereo_camera, rig_dense, lander, cfg, self.z_max)
        if cfg.clearance_quantile > 0:
            map_cfg = dataclasses.replace(map_cfg, upper_quantile=cfg.clearance_quantile,
                                          upper_max_sigma_m=clearance_sigma_gate_m(
                                              cfg, self.z_max, self.verify_altitude_m),
                                          upper_subcells=cfg.clearance_subcells,
                                          upper_statistic=cfg.clearance_statistic)
        self.map = MultiResMap(map_cfg, center_xy=start_xy)
        self.log = PerceptionLog()
        self._frames_since_detect = 0
        self._request: DetectionRequest | None = None
        self._result: list[LandingSite] | None = None
        self.last_offset = np.zeros(3)
        self._last_served = -np.inf
        # terrain-relative navigation over a verified site (cfg.register_rig_frames): the
        # first rig image of the verification, its estimated pose and the ground height;
        # ``nav_delta`` is the estimate's drift since then (m, world xy), measured on the
        # images. Rig frames are fused in the reference's frame (the map stays sharp while
        # the estimate drifts) and sites go back to the autonomy in the current frame.
        self._ref: Reference | None = None
        self.nav_delta = np.zeros(2)
        # each registered fall-back with the reference its map position is in: the
        # fall-back (as handed to the site manager, estimate frame of then), that reference
        # and the position in its frame — so an emergency re-look can register to that
        # very image and judge the very spot, whatever the estimate drifted since
        self._fallback_refs: list[tuple[tuple[float, float], Reference, tuple[float, float]]] = []
        # an old reference (a fall-back's) is being re-acquired on matched features, or was
        self._reacquire = False
        self._refound = False
        self._reacquire_at: tuple[float, float] | None = None  # the spot, reference frame
        # the ground height under the current reference, measured (its pose's height minus
        # the height above the ground then): a site's mapped height can be metres off
        self._ref_ground: float | None = None

    # ------------------------------------------------------------------ the interface
    def request_detection(self, request: DetectionRequest) -> None:
        self._request = request
        self._result = None
        self.log.requests.append({"t": request.timestamp, "purpose": request.purpose,
                                  "target": request.target, "altitude_m": request.altitude_m})

    def poll_detection(self) -> list[LandingSite] | None:
        res, self._result = self._result, None
        return res

    # ------------------------------------------------------------------ runner side
    def on_frame(self, t: float, wTc_true: F64, wTc_est: F64, agl_m: float,
                 lateral_speed_mps: float) -> None:
        """One mono camera frame at the camera rate (SfM at altitude)."""
        if self.rng.random() < self.cfg.camera_drop_prob:
            self.log.dropped_frames += 1
            return
        if agl_m <= self.z_max or lateral_speed_mps < self.cfg.min_lateral_speed_mps:
            # SfM needs lateral motion; the stereo rig serves requests near the ground
            self.log.idle_frames += 1
            return
        t0 = time.perf_counter()
        img = self.render_mono(self.mono_camera, wTc_true)
        rg = self.range_finder(wTc_true) if self.range_finder is not None else None
        t1 = time.perf_counter()
        res = self.sfm.add_frame(img, wTc_est, t, rg)
        t2 = time.perf_counter()
        self.log.seconds["render"] += t1 - t0
        self.log.seconds["sfm"] += t2 - t1
        self.log.mono_frames += 1
        if res.cloud is not None and len(res.cloud):
            self.log.sfm_clouds += 1
            self._fuse(res.cloud, t, wTc_est)
            self._frames_since_detect += 1
        if self._frames_since_detect >= self.cfg.detect_every_frames:
            self._frames_since_detect = 0
            det = self._detect((wTc_est[0, 3], wTc_est[1, 3]), wTc_est[2, 3], t,
                               self.candidate_lander)
            # a candidate whose safe area cannot hold the landing margin would fail its
            # verification anyway: do not spend a descent on it
            found = cruise_candidates(det, self.cfg.landing_margin_m)
            if found:
                ids = self.sites.add(found)
                for s, i in zip(found, ids, strict=True):
                    self.log.sites_detected.append({"t": t, "id": i, **s.to_dict()})

    def service(self, t: float, wTc_true: F64, wTc_est: F64, agl_m: float) -> None:
        """Serve a pending request from the behaviours (called every control step)."""
        req = self._request
        if req is None:
            return
        if t - self._last_served < 1.0 / self.cfg.stereo_rate_hz:
            return  # the rig runs at its frame rate; the answer simply comes a little later
        self._last_served = t
        self._request = None
        # where the estimate stood against the truth when this map was seen: a site's true
        # position is its map position minus this offset (for ground-truth scoring only)
        self.last_offset = (wTc_est[:3, 3] - wTc_true[:3, 3]).copy()
        # verification looks at the target's neighbourhood only: the best site there is the
        # target itself when it is still safe (a wide window would rank far sites first)
        window = self.cfg.verify_window_m if req.purpose in ("verify", "descent", "final") else None
        # the rig itself drops depths beyond its z_max (eq. 5.4): no altitude gate here, the
        # map's height at the target may be off by the SfM error at cruise altitude
        register = self.cfg.register_rig_frames and req.purpose in ("verify", "descent", "final") \
            and req.target is not None
        if req.purpose in ("verify", "final") or not register:
            # a new site — or the final look, lower than the verification's reference, where
            # registration to that reference fails (relief parallax): a new reference, in the
            # estimate's frame of now, which is the frame the touchdown is flown in
            self._new_reference((req.target[0], req.target[1])  # type: ignore[index]
                                if register and self.cfg.verify_local_map else None)
        look = req.purpose == "emergency" and agl_m <= 1.25 * self.verify_altitude_m
        # an emergency look at a fall-back (its position as the target) registers to the
        # fall-back's own reference image when it has one
        refind = self._fallback_ref(req.target) if look and req.target is not None else None
        if refind is not None:
            self._new_reference(refind[1])
            self._ref, self._ref_ground, self._reacquire = refind[0], refind[0][2], True
            self._reacquire_at = refind[1]  # the drift is measured where the spot is
            self._take_frames(self.cfg.verify_frames, t, wTc_true, wTc_est, ground_z=refind[0][2],
                              agl_m=agl_m)
            if self._reacquire:  # no frame registered to it
                log.info("%.1f s: the fall-back's reference image was not re-found", t)
                self._reacquire = False
                refind = None
        if look and refind is None:
            # an emergency spot close to the ground is chosen on a map of fresh rig frames
            # only (taken together, in the estimate's frame of now), like a verification
            self._new_reference((wTc_est[0, 3], wTc_est[1, 3]))
        if req.purpose in ("verify", "descent", "final", "emergency") and agl_m <= 3.0 * self.z_max \
                and not (req.purpose == "descent" and self._unregistrable(wTc_est)) and refind is None:
            n = self.cfg.verify_frames if req.purpose in ("verify", "final") or look \
                else self.cfg.stereo_frames
            # an emergency look keeps its first image as a reference too: its spot may be
            # flown back to (ConfirmFallback) and re-found on it
            gz = float(req.target[2]) if register else float(wTc_est[2, 3] - agl_m) if look else None  # type: ignore[index]
            self._take_frames(n, t, wTc_true, wTc_est, ground_z=gz, local=look)
            if (register or look) and self._ref is not None and self._ref_ground is None:
                # the reference was taken now, from this pose
                self._ref_ground = float(self._ref[1][2, 3] - agl_m)
        if register:
            # the target and the sites in the map's (the reference's) frame, and back
            req = dataclasses.replace(req, target=self._to_map(req.target))  # type: ignore[arg-type]
        centre = refind[1] if refind is not None else (req.target[0], req.target[1]) \
            if req.target is not None else (wTc_est[0, 3], wTc_est[1, 3])
        strict = req.purpose in ("verify", "descent", "final")
        # close-range checks (from about the verification altitude down, where the rig
        # resolves the footprint best) decide with the clearance statistic and the margin;
        # from higher up the lander's own limits screen (there the stereo noise alone
        # makes rough patches out of good ground)
        close = agl_m <= 1.25 * self.verify_altitude_m
        final = strict and close  # a close-range check
        lander = (self.verify_lander if final else self.lander) if strict \
            else self.candidate_lander
        if req.purpose == "emergency" and close:
            # close to the ground an emergency spot is the least rough touchdown area the
            # rig sees (with the landing margin around it if any has one): there is no
            # time for a final check, and a spot that merely passes the verification (the
            # finder, 0.01 m margin) is often truly rough (the rig under-reads by 2-3 cm);
            # and it beats a spot picked on the coarser flight map, which nobody looked at
            det = self._detect(centre, wTc_est[2, 3], t, self.verify_lander,
                               self.cfg.verify_window_m, self.verify_lsd_cfg, source=self._local)
            self._local = None
            # at a re-found fall-back: that spot itself (the registration's error aside)
            within = None if refind is None else (*refind[1], self.cfg.refind_radius_m)
            least = self._least_rough_site(det, self.verify_lander, t, wTc_est[2, 3], within)
            if least is not None:
                self._add_fallback(det, least, req.purpose, t, registered=True)
                self.log.emergency_looks.append({
                    "t": t, "altitude_m": agl_m, "spot": list(least.position),
                    **self._scoring(det, least.position[0], least.position[1]),
                    "safe_radius_m": least.size_m, "refound": refind is not None})
                det.sites[:] = [self._from_map(least)]
            elif refind is None and (steep := self._least_rough_site(
                    det, self.verify_lander, t, wTc_est[2, 3], least_steep=True)) is not None:
                # every cell the rig measured is steeper than the lander's limit: no spot.
                # The answer still says where the least steep ground of this look is, as
                # no landing spot — infinite roughness, p_safe 0: never a fall-back, never
                # taken as found — so that the emergency can look around towards it and,
                # with nothing left to try, land on the least tilted ground it saw rather
                # than blind (Monte Carlo trial 22 over jpl_challenge_s4 landed straight
                # below, on a true 15.4° slope)
                det.sites[:] = [dataclasses.replace(self._from_map(steep), roughness_m=math.inf,
                                                    p_safe=0.0)]
                self.log.emergency_looks.append({
                    "t": t, "altitude_m": agl_m, "spot": list(steep.position),
                    **self._scoring(det, steep.position[0], steep.position[1]),
                    "safe_radius_m": 0.0, "refound": False, "too_steep": True,
                    "slope_deg": steep.slope_deg})
            elif refind is not None:
                # re-found, but the drift put the fall-back's footprint out of this view:
                # where it is now (unjudged, NaN roughness), to be looked at from over it
                x, y = refind[1]
                here = self._from_map(LandingSite(
                    position=(x, y, float(refind[0][2])), size_m=0.0, roughness_m=math.nan,
                    slope_deg=math.nan, uncertainty_m=math.nan, obstacle_altitude_m=0.0,
                    p_safe=0.0, layer=int(det.layer), detection_altitude_m=float(agl_m),
                    timestamp=float(t)))
                self._fallback_refs.append(((here.position[0], here.position[1]), refind[0], refind[1]))
                det.sites[:] = [here]
                self.log.emergency_looks.append({
                    "t": t, "altitude_m": agl_m, "spot": list(refind[1]),
                    **self._scoring(det, x, y), "safe_radius_m": 0.0, "refound": True,
                    "out_of_view": True})
            else:
                det = self._detect(centre, wTc_est[2, 3], t, lander, window, None)
        else:
            det = self._detect(centre, wTc_est[2, 3], t, lander, window,
                               self.verify_lsd_cfg if strict else None, source=self._local)
        if strict:
            self._keep_landable(det)
        here = None
        if strict and req.target is not None:
            here = self._site_at_target(det, req.target, lander=lander, t=t,
                                        altitude_z=wTc_est[2, 3])
            if here is not None:
                # the question is whether the target's footprint is still safe; where the
                # detector's mean shift put its maximum this time does not matter
                det.sites.insert(0, here)
        if final:
            self._touchdown_margin(det, lander, self.cfg.final_roughness_margin_m
                                   if req.purpose == "final" else self.cfg.touchdown_roughness_margin_m)
        clearance = None
        if req.purpose == "final":
            # the final check judges the verified target itself: taking another spot of
            # its map instead would take the cell the rig happened to under-read most (a
            # selection bias towards rock the noise hides)
            det.sites[:] = [s for s in det.sites if s is here]
            if final and det.sites and self.cfg.final_clearance_margin_m >= 0:
                clearance = self._clearance(det.sites[0], lander)
                if clearance > lander.max_roughness_m - self.cfg.final_clearance_margin_m:
                    log.info("%.1f s: final check: clearance %.3f m over the ground plane "
                             "(detector read %.3f m)", t, clearance, here.roughness_m)
                    det.sites[:] = []
        if req.purpose == "verify" or final:
            self.log.verification_detection = det
        if req.purpose in ("verify", "final") and req.target is not None:
            tx, ty = req.target[0], req.target[1]
            i, j = det.safe_map.world_to_cell(tx, ty)
            inside = 0 <= i < det.safe_map.shape[0] and 0 <= j < det.safe_map.shape[1]
            entry = {
                "t": t, "altitude_m": agl_m, "target": req.target, **self._scoring(det, tx, ty),
                "target_safe": bool(inside and det.safe_map.safe is not None
                                    and det.safe_map.safe[int(i), int(j)]),
                "target_safe_radius_m": float(det.distance_m[int(i), int(j)]) if inside else 0.0,
                # the target itself (a verification may still pass on a site near it)
                "passed": any(s is here for s in det.sites)}
            if clearance is not None:
                entry["clearance_m"] = clearance
            (self.log.final_checks if req.purpose == "final" else self.log.verifications).append(entry)
        if final:
            # whatever this close look decides, its least rough spot is a fall-back for an
            # emergency landing later in the flight (in the estimate's frame of now)
            fb = self._least_rough_site(det, lander, t, wTc_est[2, 3])
            if fb is not None:
                self._add_fallback(det, fb, req.purpose, t, register)
        if req.purpose == "final":
            # the answer carries what the check judged: the touchdown area's roughness
            det.sites[:] = [dataclasses.replace(s, roughness_m=max(s.roughness_m, touchdown_roughness(
                det, s.position[0], s.position[1], self.cfg.touchdown_radius_m))) for s in det.sites]
        if register and self.nav_delta.any():
            det.sites[:] = [self._from_map(s) for s in det.sites]
        if look:
            self._ref = None  # the next check starts a reference of its own
            self._refound = False
            self.nav_delta = np.zeros(2)
        if req.purpose in ("search", "emergency", "verify") and det.sites:
            # sites the rig found around a verification target are candidates too: should
            # the target fail, the next attempt is a short hop to a site already seen up close
            self.sites.add([s for s in det.sites if not math.isnan(s.roughness_m)])
        self._result = list(det.sites)

    def _add_fallback(self, det: Detection, site: LandingSite, purpose: str, t: float,
                      registered: bool = False) -> None:
        """Hand ``site`` (map frame) to the site manager as an emergency fall-back, in the
        estimate's frame of now, and log it with its ground-truth scoring."""
        self.log.fallbacks.append({"t": t, "purpose": purpose, "spot": list(site.position),
                                   "read_m": site.roughness_m, "safe_radius_m": site.size_m,
                                   **self._scoring(det, site.position[0], site.position[1])})
        handed = self._from_map(site) if registered else site
        self.sites.add_fallback(handed)
        if registered and self._ref is not None and self._ref_ground is not None \
                and math.isfinite(site.roughness_m):
            img, ref_wTc, _, off = self._ref
            self._fallback_refs.append(((handed.position[0], handed.position[1]),
                                        (img, ref_wTc, self._ref_ground, off),
                                        (site.position[0], site.position[1])))

    def _fallback_ref(self, target: tuple[float, float, float]
                      ) -> tuple[Reference, tuple[float, float]] | None:
        """The reference image and the position in its frame of the fall-back handed to
        the site manager at ``target`` (x, y), if it came from a registered look."""
        for xy, ref, p_map in reversed(self._fallback_refs):
            if math.hypot(xy[0] - target[0], xy[1] - target[1]) < 1e-6:
                return ref, p_map
        return None

    def _take_frames(self, n: int, t: float, wTc_true: F64, wTc_est: F64,
                     ground_z: float | None = None, local: bool = False,
                     agl_m: float | None = None) -> None:
        """``n`` rig frames (:meth:`_stereo_frame`); dropped frames (a camera fault) are
        waited for, up to 3n tries: a check decides on its n frames."""
        got = tries = 0
        while got < n and tries < 3 * n:
            tries += 1
            got += self._stereo_frame(t, wTc_true, wTc_est, ground_z=ground_z, local=local,
                                      agl_m=agl_m)

    def _scoring(self, det: Detection, x: float, y: float) -> dict[str, Any]:
        """Where map point (x, y) truly is (the map frame minus the estimate's offset when
        it was seen) and the touchdown roughness ``det`` reads there: ground-truth scoring
        of a check, never used to decide."""
        return {"true_xy": [x + float(self.nav_delta[0]) - float(self.last_offset[0]),
                            y + float(self.nav_delta[1]) - float(self.last_offset[1])],
                "touchdown_roughness_m": _finite_or_none(touchdown_roughness(
                    det, x, y, self.cfg.touchdown_radius_m))}

    def _new_reference(self, local_centre_xy: tuple[float, float] | None) -> None:
        """Forget the registration reference (the next registered frame becomes it) and
        start the check's own local map around ``local_centre_xy`` (None: no local map)."""
        self._ref = None
        self._ref_ground = None
        self._reacquire = self._refound = False
        self.nav_delta = np.zeros(2)
        self._local = None
        if local_centre_xy is not None:
            side = self.cfg.verify_window_m + 2.0 * self.lander.envelope_radius_m
            self._local = MultiResMap(dataclasses.replace(self.map.cfg, size_m=side),
                                      center_xy=local_centre_xy)

    def _unregistrable(self, wTc_est: F64) -> bool:
        """True when a rig frame from here could not be registered to the current reference
        (too far below it, see ``register_min_altitude_ratio``): it could not enter the
        check's local map, so a descent watch from here re-reads that map without it."""
        if self._ref is None or self._local is None:
            return False
        _, ref_wTc, gz, _ = self._ref
        return bool(wTc_est[2, 3] - gz < self.cfg.register_min_altitude_ratio * (ref_wTc[2, 3] - gz))

    def _to_map(self, p: tuple[float, float, float]) -> tuple[float, float, float]:
        return (p[0] - float(self.nav_delta[0]), p[1] - float(self.nav_delta[1]), p[2])

    def _from_map(self, s: LandingSite) -> LandingSite:
        x, y, z = s.position
        return dataclasses.replace(
            s, position=(x + float(self.nav_delta[0]), y + float(self.nav_delta[1]), z))

    # ------------------------------------------------------------------ internals
    def _clearance(self, site: LandingSite, lander: Lander) -> float:
        """The belly clearance ``site`` (map frame) needs on the check's map, against the
        ground plane of the cell means (:func:`clearance_above_ground`), the worst within
        the touchdown radius."""
        m = self._local if self._local is not None else self.map
        return clearance_above_ground(m.layer_dem(-1), m.upper_dem(-1), lander, site.position[0],
                                      site.position[1], self.cfg.touchdown_radius_m)

    def _touchdown_margin(self, det: Detection, lander: Lander, margin_m: float) -> None:
        """Keep the sites whose touchdown area (:func:`touchdown_roughness`) is ``margin_m``
        under the lander's roughness limit: a margin for what the rig under-reads (its
        belly-clearance estimate reads low against ground truth, by 1-2 cm with a spread
        that shrinks as z²); the landing margin around it needs only the lander's limit."""
        if margin_m <= 0:
            return
        lim = lander.max_roughness_m - margin_m
        r = self.cfg.touchdown_radius_m
        det.sites[:] = [s for s in det.sites
                        if touchdown_roughness(det, s.position[0], s.position[1], r) <= lim]

    def _keep_landable(self, det: Detection) -> None:
        """Drop the sites whose safe area is smaller than the landing margin: it must cover
        the touchdown's navigation error (the safe map is of footprint centres, so a centre
        within ``size_m`` of the site stays safe)."""
        det.sites[:] = [s for s in det.sites if s.size_m >= self.cfg.landing_margin_m]

    def _site_at_target(self, det: Detection, target: tuple[float, float, float], lander: Lander,
                        t: float, altitude_z: float) -> LandingSite | None:
        """A site at the target itself when the fresh landing map says its cell is safe."""
        sm = det.safe_map
        if sm.safe is None or det.hazards is None:
            return None
        i, j = sm.world_to_cell(target[0], target[1])
        H, W = sm.shape
        if not (0 <= i < H and 0 <= j < W) or not sm.safe[i, j] \
                or det.distance_m[i, j] < self.cfg.landing_margin_m:
            return None
        return self._site_at_cell(det, int(i), int(j), lander, t, altitude_z)

    def _least_rough_site(self, det: Detection, lander: Lander, t: float, altitude_z: float,
                          within: tuple[float, float, float] | None = None,
                          least_steep: bool = False) -> LandingSite | None:
        """The site at :func:`least_rough_cell` (``within`` and ``least_steep`` as there)
        judged over the emergency touchdown radius, its ``roughness_m`` the roughness read
        there (the worst cell within that radius, where an uncorrected touchdown may end
        up); None if there is none."""
        radius = self.cfg.emergency_touchdown_radius_m
        ij = least_rough_cell(det, lander, radius, self.cfg.landing_margin_m, within, least_steep)
        site = None if ij is None else self._site_at_cell(det, ij[0], ij[1], lander, t, altitude_z)
        if site is None:
            return None
        rough = touchdown_roughness(det, site.position[0], site.position[1], radius)
        return dataclasses.replace(site, roughness_m=max(rough, site.roughness_m))

    def _site_at_cell(self, det: Detection, i: int, j: int, lander: Lander, t: float,
                      altitude_z: float) -> LandingSite | None:
        sm = det.safe_map
        st = site_stats_at(sm, lander, self.lsd_cfg, i, j, det.hazards)
        if st is None:
            return None
        xs, ys = sm.cell_centers()
        return LandingSite(
            position=(float(xs[j]), float(ys[i]), float(st.z)), size_m=float(det.distance_m[i, j]),
            roughness_m=float(st.roughness), slope_deg=float(st.slope_deg),
            uncertainty_m=float(st.uncertainty), obstacle_altitude_m=0.0, p_safe=float(st.p_safe),
            layer=int(det.layer), detection_altitude_m=float(altitude_z - st.z), timestamp=float(t))

    def _stereo_frame(self, t: float, wTc_true: F64, wTc_est: F64,
                      ground_z: float | None = None, local: bool = False,
                      agl_m: float | None = None) -> bool:
        """One rig frame fused into the map; with ``ground_z`` registered to the reference
        image first (terrain-relative navigation, see ``nav_delta``). Into the local map
        too when registered, or with ``local`` (frames of one instant, one frame). With
        ``agl_m`` (the height above the ground measured now) a re-acquisition
        (``_reacquire``) puts the camera that high above ``ground_z``: the estimate's
        vertical drift since an old reference would scale the ground plane. False if the
        frame was lost (``cfg.camera_drop_prob``)."""
        if self.rng.random() < self.cfg.camera_drop_prob:
            self.log.dropped_frames += 1
            return False
        t0 = time.perf_counter()
        left, right = self.render_stereo(self.stereo_camera, wTc_true)
        t1 = time.perf_counter()
        wTc_map = wTc_est
        registered = False
        if ground_z is not None:
            # the estimate's true offset (scoring only: how well the images measure it)
            off = (wTc_est[:2, 3] - wTc_true[:2, 3]).copy()
            if self._ref is None:
                self._ref = (left, wTc_est.copy(), ground_z, off)
                registered = True  # the reference itself
            elif self._reacquire or self._refound:
                # an old reference, metres of drift ago: matched features, once (the
                # frames of one look share its instant and its drift)
                if self._reacquire:
                    ref_img, ref_wTc, gz, off_ref = self._ref
                    wTc_reg = wTc_est.copy()
                    if agl_m is not None:  # the estimate's vertical drift would scale the plane
                        wTc_reg[2, 3] = gz + agl_m
                    shift = ground_shift_matched(self.stereo_camera, ref_img, ref_wTc, left, wTc_reg, gz,
                                                 at_xy=self._reacquire_at)
                    self.log.registrations.append({
                        "t": t, "delta_xy": shift.delta_xy.tolist(), "response": shift.response,
                        "ok": shift.ok, "true_delta_xy": (off - off_ref).tolist(), "matched": True})
                    if shift.ok:
                        self.nav_delta = shift.delta_xy
                        self._reacquire, self._refound = False, True
                registered = self._refound
            else:
                ref_img, ref_wTc, gz, off_ref = self._ref
                shift = ground_shift(self.stereo_camera, ref_img, ref_wTc, left, wTc_est, gz,
                                     min_response=self.cfg.register_min_response)
                # a view much lower than the reference sees relief parallax the ground-plane
                # warp does not model, and the drift between two frames a second apart is
                # centimetres: a larger jump is a false correlation peak
                low = wTc_est[2, 3] - gz < self.cfg.register_min_altitude_ratio * (ref_wTc[2, 3] - gz)
                jump = float(np.hypot(*(shift.delta_xy - self.nav_delta)))
                used = shift.ok and not low and jump <= self.cfg.register_max_step_m
                self.log.registrations.append({
                    "t": t, "delta_xy": shift.delta_xy.tolist(), "response": shift.response,
                    "ok": used, "true_delta_xy": (off - off_ref).tolist()})
                if used:
                    self.nav_delta = shift.delta_xy
                registered = used
            wTc_map = wTc_est.copy()
            wTc_map[:2, 3] -= self.nav_delta
        cloud = self.rig.process(left, right, wTc_map, t)
        t2 = time.perf_counter()
        self.log.seconds["render"] += t1 - t0
        self.log.seconds["stereo"] += t2 - t1
        self.log.stereo_frames += 1
        if len(cloud):
            self._fuse(cloud, t, wTc_est)
            # the verification's own map takes only frames placed in its frame
            if (registered or local) and self._local is not None:
                t0 = time.perf_counter()
                self._local.fuse(cloud, t)
                self.log.seconds["map"] += time.perf_counter() - t0
        return True

    def _fuse(self, cloud: PointCloud, t: float, wTc_est: F64) -> None:
        t0 = time.perf_counter()
        self.map.recenter((wTc_est[0, 3], wTc_est[1, 3]))
        stats = self.map.fuse(cloud, t)
        self.log.points_fused += int(getattr(stats, "accepted", len(cloud)))
        self.log.seconds["map"] += time.perf_counter() - t0

    def _detect(self, centre: tuple[float, float], altitude_z: float, t: float,
                lander: Lander, window_m: float | None = None,
                lsd_cfg: LsdConfig | None = None, source: MultiResMap | None = None) -> Detection:
        """Sites on ``source`` (default: the flight's map) around ``centre``."""
        t0 = time.perf_counter()
        h = 0.5 * (window_m or self.cfg.detect_window_m)
        layers = []
        m = source if source is not None else self.map
        dems = m.layer_dems()
        if lander is self.verify_lander and self.cfg.clearance_quantile > 0:
            # belly clearance on the per-cell height quantile of the close-range rig points
            # where there are such points (the cell mean flattens rock tops)
            dems[-1] = m.upper_dem(-1)
        for d in dems:
            try:
                layers.append(d.crop(centre[0] - h, centre[0] + h, centre[1] - h, centre[1] + h))
            except ValueError:
                layers.append(d)
        det = detect_sites(layers, lander, lsd_cfg or self.lsd_cfg, altitude_m=float(altitude_z),
                           timestamp=t)
        if self.area is not None:
            x0, x1, y0, y1 = self.area
            for found in (det.sites, det.candidates):
                found[:] = [s for s in found
                            if x0 <= s.position[0] <= x1 and y0 <= s.position[1] <= y1]
        self.log.detections += 1
        self.log.seconds["detect"] += time.perf_counter() - t0
        if not det.sites:
            log.debug("%.1f s: no sites (%s)", t, det.reason)
        return det
