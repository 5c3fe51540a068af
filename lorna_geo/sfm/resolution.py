"""Resolution-aware settings (DESIGN §5): from the camera's focal length and image size and
the altitude above ground, the product chooses the detection layer, the roughness margin
for relief the map under-reads, whether the multi-view site check runs, the dense settings
and what p_safe's sub-resolution prior counts as resolved. ``reconstruct`` applies it by
default (profile ``auto``); the closed loop's cruise map can call :func:`resolve_config`
with its camera and altitude the same way. Profile ``fast`` keeps the plain defaults.

Why each choice (measured figures in docs/resolution.md):

- detection layer: the finest layer whose cell is not finer than the ground pixel
  (``lsd.altitude_cell_ratio = 1/f``), on a map whose finest layer is the power-of-two
  multiple of 0.1 m nearest above 0.8 × the ground pixel (a finer layer stays empty by the
  level-of-detail rule).
- roughness margin: a rock a few pixels wide keeps only ``ROCK_RETENTION_P10`` of its
  height in the map (10th percentile over calibration rocks), so the detector must stop at
  limit × retention: margin = limit × (1 − retention). It applies while the ground pixel
  is ≤ the roughness limit (rocks at the limit span ≥ 2 px); above, such rocks are below
  resolution and p_safe's prior accounts for them instead.
- slope margin: without the ×2 pairs (from 45 m) the footprint plane's slope errs by
  ``SLOPE_RMS_DEG_PER_M`` × ground pixel (RMS; correlated dense errors), far more than the
  map's per-cell σ says: the detector stops ``SLOPE_MARGIN_SIGMAS`` of those under the limit.
- multi-view check: where the margin applies (mono flights), every candidate must pass
  the photo-consistency check on the keyframes (:mod:`lorna_geo.sfm.multiview`).
- dense: wide pairs (baseline/depth 0.4), the SGBM band from a half-size pass; where the
  margin applies SGBM on ×2 images with a 1 × 1 block and keyframes spaced for
  ``PAIRS_PER_POINT`` pairs over each ground point (every 0.05–0.1 × depth: most of the
  profile's time, docs/resolution.md §4), above it keyframes every 0.05 × depth (cheap ×1
  pairs; each cell of a short flight needs them). The fused σ stays
  eq. 5.3's (``sfm.dense.sigma_model`` "disparity"): the pair's pose term is common to the
  whole pair (median 1.2 m on a 12-frame jezero flight at 30 m without range finder,
  against 0.06 m for eq. 5.3) and moves the footprint's plane, not the roughness above
  it; in the map's ``sigma`` it made every cell "too uncertain" (docs/resolution.md). The
  map keeps it apart instead, as ``Dem.sigma_abs`` (docs/uncertainty.md).
- photo surveys (``photos=True``: real camera photos, ``reconstruct``'s photo-set path):
  SGBM's 3 × 3 block (:data:`PHOTO_DENSE`) on the photos read at
  :func:`photo_dense_width` (the limit rock 5 px wide where they hold it), rocks resolved
  from 5 px (:data:`PHOTO_RESOLVED_PX`). The 1 × 1 block on ×2 images is calibrated on
  rendered ground; on real photos (JPEG, grass and leaves that change with the view) it
  matches noise: on brighton_beach at 6.9 cm ground pixel it left 0 of the 233 k cells that
  OpenDroneMap's model.laz reads safe (docs/photos.md). The photo path has no keyframes
  and no multi-view check,
  so neither is set. The map window covers the survey (its camera spread plus one image
  footprint) at the finest layer the ground pixel allows, coarsened by powers of two to at
  most :data:`MAX_MAP_CELLS` cells a side (~200 bytes a cell: 4096² ≈ 3.4 GB).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from lorna_geo.core.camera import Camera
from lorna_geo.core.lander import Lander

log = logging.getLogger(__name__)

Profile = Literal["auto", "fast"]
PROFILES: tuple[str, ...] = ("auto", "fast")

#: Share of a small rock's height the dense step keeps with the ``auto`` dense settings
#: (10th percentile, rocks 0.1–0.3 m tall, 3–5 px wide; jezero 30 m calibration seeds 7 and 8:
#: 0.38 and 0.33): ``tools/bench_sfm.py --retention``.
ROCK_RETENTION_P10 = 0.35
#: Rocks this many ground pixels wide are resolved (p_safe's prior counts the narrower
#: ones): without / with the multi-view check. Maximum likelihood of the true outcomes of
#: 398 sites and candidates on the calibration flights (seed 101; jezero, rocky, cratered,
#: hirise at 20-100 m, f = 500 and 400 px): 2.75 px with the check (log-likelihood -48.9
#: against -54.6 at 3 and -81.0 at 4); without it the likelihood is flat from 1.5 to 2 px
#: (the two-cell floor decides) and falls slowly after (-157.1 at 2, -162.9 at 3, -168.9 at
#: 4): 3 px, the conservative side of the flat top.
#: ``tools/calibrate_psafe.py fit DIR`` (docs/resolution.md).
RESOLVED_PX = 3.0
RESOLVED_PX_MULTIVIEW = 2.75
#: RMS error (deg) of the footprint plane's slope per metre of ground pixel, mono flights
#: without the ×2 dense pairs (from 45 m with f = 400 px): the dense depth's errors are
#: correlated over a few pixels, so the plane over a footprint of a few such patches tilts
#: far more than the map's per-cell σ (independent cells) says. Measured on the tuning
#: flights (seeds 11, 12; jezero, rocky, hirise at 45 and 60 m, f = 400 px, 73 sites and
#: candidates: 8.97; RMS 0.96° at 45 m, 1.50° at 60 m): ``tools/calibrate_psafe.py slope DIR``.
SLOPE_RMS_DEG_PER_M = 9.0
#: the slope margin: this many of those RMS errors (one-sided, ~98 % under normal errors)
SLOPE_MARGIN_SIGMAS = 2.0
#: with the ×2 pairs, keyframes are spaced so that each ground point is covered by about
#: this many pairs (between 0.05 and 0.1 × depth). 8 (0.1 × depth on a 30-frame flight at
#: 30 m, f = 400 px) cut the time per frame from 3.85× fast's to 2.34× but, held out
#: (jezero seeds 201–212), 4 of 119 sites were unsafe against 0 of the first 70 with 16:
#: the pairs' number over a point is what the map's roughness reading rests on
PAIRS_PER_POINT = 16.0
#: most cells a side of a photo survey's map (its finest layer)
MAX_MAP_CELLS = 4096
#: the dense settings of a real photo survey: SGBM's 3 × 3 block with the low penalties of
#: DenseConfig (P1 = 0.5·block², P2 = 2·block²) on the images at their imported size, and
#: the rocks it resolves. Rendered jezero at 30 m (ground pixel 6 cm, seed 7, 247-262
#: rocks 0.1-0.3 m tall, true poses: ``tools/bench_sfm.py --retention`` with diameter
#: bins), share of a rock's height kept, median / 10th percentile by width in pixels:
#:
#: ======================  ===========  ===========  ===========  ===========
#: dense                   4-5 px       5-6 px       6-8 px       8-10 px
#: ======================  ===========  ===========  ===========  ===========
#: 1 × 1 on ×2 images      0.77 / 0.41  0.80 / 0.58  0.85 / 0.63  0.91 / 0.72
#: 3 × 3, 0.5/2, ×1        0.49 / 0.08  0.64 / 0.36  0.59 / 0.42  0.77 / 0.56
#: 5 × 5, 2/8, ×1          0.34 / 0.00  0.50 / 0.22  0.41 / 0.23  0.59 / 0.39
#: 5 × 5, 8/32, ×1         0.19 / -.07  0.26 / 0.10  0.31 / 0.11  0.51 / 0.25
#: ======================  ===========  ===========  ===========  ===========
#:
#: The 3 × 3 block keeps ``ROCK_RETENTION_P10`` (0.35) of rocks from 5 px wide
#: (:data:`PHOTO_RESOLVED_PX`): narrower ones are p_safe's prior. The 1 × 1 block on ×2
#: images keeps more on rendered ground but matches the noise of real photos; 5 × 5
#: blocks were smoother on brighton_beach's lawn but lose small rocks.
PHOTO_DENSE: dict[str, float] = {"sfm.dense.block_size": 3, "sfm.dense.p1_per_area": 0.5,
                                 "sfm.dense.p2_per_area": 2.0}
#: rocks this many ground pixels wide are resolved by the photo path's dense settings
PHOTO_RESOLVED_PX = 5.0
#: the photo path's dense step reads the photos no wider than this (px): SGBM's time and
#: memory grow with the pixels of a pair
PHOTO_MAX_DENSE_PX = 4000


def photo_dense_width(camera: Camera, altitude_agl_m: float, limit_rock_width_m: float,
                      resolved_px: float = PHOTO_RESOLVED_PX, min_width_px: int = 1000) -> int:
    """The width (px) the photo path's dense step reads ``camera``'s photos at: where the
    lander's limit rock (``limit_rock_width_m`` wide) spans ``resolved_px`` ground pixels
    from ``altitude_agl_m``, rounded up to 100 px; never under ``min_width_px`` (the SfM's
    width: fewer pixels would save little and resolve less) nor over the photos' own
    width or :data:`PHOTO_MAX_DENSE_PX`. Narrower rocks then stay p_safe's prior."""
    w = float(camera.width)
    if limit_rock_width_m > 0 and resolved_px > 0 and altitude_agl_m > 0:
        need_gsd = limit_rock_width_m / resolved_px
        w = math.ceil(camera.width * ground_pixel_m(camera, altitude_agl_m) / need_gsd
                      / 100.0) * 100.0
    w = max(w, float(min_width_px))
    return int(min(w, camera.width, PHOTO_MAX_DENSE_PX))


@dataclass(frozen=True)
class Resolution:
    """What :func:`resolve_config` derived and chose (for report.md)."""

    profile: str
    altitude_agl_m: float
    altitude_source: str
    focal_px: float
    image_px: tuple[int, int]
    ground_pixel_m: float
    footprint_m: tuple[float, float]
    map_finest_m: float
    detection_cell_min_m: float
    roughness_margin_m: float
    slope_margin_deg: float
    multiview: bool
    dense: str
    resolved_width_m: float
    resolved_height_m: float
    rock_abundance_k: float
    kept: tuple[str, ...] = field(default_factory=tuple)
    map_size_m: float = 0.0
    limit_rock_width_m: float = 0.0  # the narrowest rock as tall as the roughness limit
    resolved_px: float = 0.0  # rocks this many ground pixels wide are resolved

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def markdown(self) -> list[str]:
        """report.md lines: the ground pixel, the smallest hazard resolved, the rest."""
        w, h = self.footprint_m
        out = [f"- profile {self.profile}: altitude above ground {self.altitude_agl_m:.1f} m "
               f"({self.altitude_source}), f = {self.focal_px:g} px, "
               f"{self.image_px[0]}×{self.image_px[1]} px: ground pixel "
               f"{100 * self.ground_pixel_m:.1f} cm, image footprint {w:.0f} × {h:.0f} m",
               f"- smallest hazard resolved: {100 * self.resolved_height_m:.0f} cm tall and "
               f"{100 * self.resolved_width_m:.0f} cm wide; map finest layer "
               f"{self.map_finest_m:g} m over a {self.map_size_m:.0f} m window, detection on "
               f"cells ≥ {self.detection_cell_min_m:.3f} m",
               f"- below that: roughness margin {100 * self.roughness_margin_m:.1f} cm, slope "
               f"margin {self.slope_margin_deg:.1f}° (the map's slope error at this pixel), "
               f"multi-view check {'on' if self.multiview else 'off'}, dense {self.dense}; "
               f"p_safe carries the rock prior (Golombek k = {self.rock_abundance_k:g}) for "
               "narrower rocks"]
        if self.kept:
            out.append(f"- kept from the config: {', '.join(self.kept)}")
        return out

    def width_for_limit_rock(self) -> int | None:
        """The image width (px, rounded up to 100) at which the lander's limit rock spans
        the ``resolved_px`` the dense step needs; None when it already does."""
        if not (self.limit_rock_width_m > 0 and self.resolved_px > 0):
            return None
        need_gsd = self.limit_rock_width_m / self.resolved_px
        if self.ground_pixel_m <= need_gsd:
            return None
        return int(math.ceil(self.image_px[0] * self.ground_pixel_m / need_gsd / 100.0) * 100)


def ground_pixel_m(camera: Camera, altitude_agl_m: float) -> float:
    return float(altitude_agl_m / camera.focal_px)


def roughness_margin_m(max_roughness_m: float, gsd_m: float,
                       retention: float = ROCK_RETENTION_P10) -> float:
    """Detector roughness margin for a camera with ground pixel ``gsd_m``: a rock at the
    limit read at ``retention`` of its height reads retention × limit, so the detector
    stops there (margin = limit × (1 − retention)) while such a rock spans ≥ 1 px of
    height (ground pixel ≤ the limit); 0 from higher up (the rock prior covers it)."""
    if gsd_m > max_roughness_m:
        return 0.0
    return float(max_roughness_m * (1.0 - retention))


def map_finest_m(gsd_m: float) -> float:
    """Finest map cell: 0.1 m × 2^n, the smallest not under 0.8 ground pixels."""
    n = max(0, math.ceil(math.log2(max(0.8 * gsd_m, 1e-9) / 0.1) - 1e-9))
    return 0.1 * 2 ** n


def _get(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def _set(obj: Any, dotted: str, value: Any) -> Any:
    head, _, rest = dotted.partition(".")
    if not rest:
        return dataclasses.replace(obj, **{head: value})
    return dataclasses.replace(obj, **{head: _set(getattr(obj, head), rest, value)})


def flatten_keys(mapping: Mapping[str, Any], prefix: str = "") -> set[str]:
    """Dotted keys of a nested mapping (a config file's): the knobs the user set."""
    out: set[str] = set()
    for k, v in mapping.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out |= flatten_keys(v, key + ".")
        else:
            out.add(key)
    return out


def resolve_config(camera: Camera, altitude_agl_m: float, lander: Lander, cfg: Any,
                   profile: str = "auto", pinned: Collection[str] = (),
                   altitude_source: str = "given", stereo: bool | None = None,
                   track_length_m: float | None = None, photos: bool = False,
                   survey_span_m: float | None = None,
                   photo_min_width_px: int = 1000) -> tuple[Any, Lander, Resolution]:
    """(LornaConfig, Lander, Resolution) for a flight with ``camera`` at ``altitude_agl_m``
    above the ground. ``profile`` "fast" returns ``cfg`` and ``lander`` unchanged (today's
    defaults). "auto" sets the knobs of the module docstring, except those the config
    holds: a knob whose value differs from the default, or whose dotted key is in
    ``pinned`` (e.g. :func:`flatten_keys` of the config file), is kept as given; so is a
    lander with a roughness margin of its own. ``track_length_m``: the flight's ground track
    (m; None = unknown, taken as short), for the keyframe spacing (:data:`PAIRS_PER_POINT`).
    ``photos``: a real photo survey (the photo-set path): :data:`PHOTO_DENSE`, no keyframe
    or multi-view knobs, and with ``survey_span_m`` (the cameras' larger east/north spread,
    m) a map window over the whole survey; its dense step then reads the photos at
    :func:`photo_dense_width` (``sfm.dense.downscale``, at least ``photo_min_width_px``),
    and every figure (ground pixel, margin, resolved rock) is of that width."""
    from lorna_geo.config import LornaConfig
    from lorna_geo.lsd.psafe import resolved_width_m

    if profile not in PROFILES:
        from lorna_geo.core.errors import ConfigError

        raise ConfigError("profile", f"unknown profile {profile!r}; expected one of {', '.join(PROFILES)}")
    if not (math.isfinite(altitude_agl_m) and altitude_agl_m > 0):
        log.warning("altitude above ground %.3g m is not usable: resolution-aware settings "
                    "from 1 m", altitude_agl_m)
        altitude_agl_m = 1.0
    stereo = camera.stereo is not None if stereo is None else stereo
    default = LornaConfig()
    kept: list[str] = []
    out = cfg
    photo_scale = None
    if photos and not stereo and profile == "auto":
        key = "sfm.dense.downscale"
        if key in pinned or _get(cfg, key) != _get(default, key):
            photo_scale = float(_get(cfg, key))
        else:
            w = photo_dense_width(camera, altitude_agl_m,
                                  lander.max_roughness_m / cfg.lsd.rock_height_ratio,
                                  PHOTO_RESOLVED_PX, photo_min_width_px)
            photo_scale = w / camera.width
    elif photos and not stereo and camera.width > photo_min_width_px:
        photo_scale = photo_min_width_px / camera.width  # profile fast: at the SfM's width
    if photo_scale is not None and photo_scale != 1.0:
        # the figures below are of the photos as the dense step reads them
        camera = camera.scaled(photo_scale)
    gsd = ground_pixel_m(camera, altitude_agl_m)

    def put(key: str, value: Any) -> None:
        nonlocal out
        if key in pinned or _get(cfg, key) != _get(default, key):
            if _get(cfg, key) != value:
                kept.append(f"{key}={_get(cfg, key)!r}")
            return
        out = _set(out, key, value)

    lim = lander.max_roughness_m
    margin = 0.0
    smargin = 0.0
    multiview = False
    dense = "defaults"
    if profile == "auto":
        put("lsd.altitude_cell_ratio", float(1.0 / camera.focal_px))
        put("map.finest_resolution_m", map_finest_m(gsd))
        margin = roughness_margin_m(lim, gsd)
        if not stereo:
            # search SGBM's band only round the ground a half-size pass finds (±16 px, ~1.5 m
            # of relief at 30 m): a third less time per pair, the same depths. Not narrower:
            # the pass's 0.05-99.95 percentiles leave out a boulder under ~0.05 % of the
            # image (~1 m wide at 30 m), and ±8 px would keep only ~0.75 m of it above them
            put("sfm.dense.band_prepass_margin_px", 16.0)
        if photos and not stereo:
            for key, value in PHOTO_DENSE.items():
                put(key, type(_get(default, key))(value))
            put("sfm.dense.downscale", float(photo_scale or 1.0))
            put("sfm.multiview.enabled", False)
            if survey_span_m is not None and math.isfinite(survey_span_m):
                size = float(survey_span_m) + max(camera.width, camera.height) * gsd
                fine = map_finest_m(gsd)
                while size / fine > MAX_MAP_CELLS:
                    fine *= 2.0
                put("map.size_m", max(size, _get(default, "map.size_m")))
                put("map.finest_resolution_m", fine)
            dense = ("photo pairs, SGBM 3×3 with penalties 0.5/2 per pixel² on the photos "
                     f"read at {camera.width} px, band from a half-size pass")
        elif not stereo:
            put("sfm.keyframes.pair_target_ratio", 0.4)
            dense = "pairs at 0.4 × depth, SGBM band from a half-size pass"
            if margin > 0:
                up = 2.0
                put("sfm.dense.block_size", 1)
                put("sfm.dense.p1_per_area", 1.0)
                put("sfm.dense.p2_per_area", 4.0)
                put("sfm.dense.downscale", up)
                put("sfm.dense.sigma_d_px", default.sfm.dense.sigma_d_px * up)
                put("sfm.multiview.enabled", True)
                # a sweep step of 0.1 px of parallax in the widest view: half the views'
                # samples of 0.05, the parabola through the least cost refines the height
                put("sfm.multiview.step_px", 0.1)
                dense += ", SGBM 1×1 on ×2 images"
                # a point is seen over min(track, footprint) of flight, less one pair's
                # baseline, by (that) / spacing pairs
                span = min(camera.width, camera.height) * gsd
                if track_length_m is None or not math.isfinite(track_length_m):
                    span = 0.0  # an unknown track: the dense spacing
                else:
                    span = min(span, track_length_m)
                ratio = (span - 0.4 * altitude_agl_m) / (PAIRS_PER_POINT * altitude_agl_m)
                ratio = float(min(max(ratio, 0.05), 0.1))
                put("sfm.keyframes.keyframe_ratio", ratio)
                put("sfm.keyframes.buffer_size", 12 if ratio < 0.075 else 6)
                dense += f", keyframes every {ratio:.3f} × depth"
            else:
                # from higher up the pairs are cheap (×1 images) and each cell of a short
                # flight is seen by few: keyframes every 0.05 × depth, twice the pairs (at
                # 60 m a 12-frame flight left every cell "more uncertain than 0.1 m" with
                # the default 0.1); where the ×2 pairs run, PAIRS_PER_POINT spaces them
                put("sfm.keyframes.keyframe_ratio", 0.05)
                put("sfm.keyframes.buffer_size", 12)
                dense += ", keyframes every 0.05 × depth"
        # (the photo path runs no multi-view check: its photos are not keyframes)
        multiview = bool(_get(out, "sfm.multiview.enabled")) and not stereo and not photos
        put("lsd.resolved_px", PHOTO_RESOLVED_PX if photos and not stereo
            else RESOLVED_PX_MULTIVIEW if multiview else RESOLVED_PX)
        put("lsd.rock_retention", ROCK_RETENTION_P10)
        if lander.roughness_margin_m > 0:
            kept.append(f"lander.roughness_margin_m={lander.roughness_margin_m:g}")
            margin = lander.roughness_margin_m
        else:
            lander = dataclasses.replace(lander, roughness_margin_m=margin)
        if not stereo and not multiview:
            smargin = min(SLOPE_MARGIN_SIGMAS * SLOPE_RMS_DEG_PER_M * gsd, 0.5 * lander.max_slope_deg)
        if lander.slope_margin_deg > 0:
            kept.append(f"lander.slope_margin_deg={lander.slope_margin_deg:g}")
            smargin = lander.slope_margin_deg
        else:
            lander = dataclasses.replace(lander, slope_margin_deg=smargin)
    else:
        margin = lander.roughness_margin_m
        smargin = lander.slope_margin_deg
        multiview = bool(cfg.sfm.multiview.enabled) and not stereo and not photos
    lsd = out.lsd
    # what the prior counts as resolved (lorna_geo.lsd.psafe): the narrowest rock whose
    # relief the detector catches on the layer it will read (the finest not under the
    # ground pixel), with its margin-reduced limit
    finest = float(out.map.finest_resolution_m)
    cell_min = max(altitude_agl_m * out.lsd.altitude_cell_ratio, 1e-9)
    cell = finest * 2 ** max(0, math.ceil(math.log2(cell_min / finest) - 1e-9))
    res_w = resolved_width_m(lsd, gsd, cell, lim - margin)
    res_h = max(lim, lsd.rock_height_ratio * res_w)
    r = Resolution(profile=profile, altitude_agl_m=float(altitude_agl_m),
                   altitude_source=altitude_source, focal_px=float(camera.focal_px),
                   image_px=(int(camera.width), int(camera.height)), ground_pixel_m=gsd,
                   footprint_m=(camera.width * gsd, camera.height * gsd),
                   map_finest_m=float(out.map.finest_resolution_m),
                   detection_cell_min_m=float(altitude_agl_m * out.lsd.altitude_cell_ratio),
                   roughness_margin_m=float(margin), slope_margin_deg=float(smargin),
                   multiview=multiview, dense=dense,
                   resolved_width_m=float(res_w), resolved_height_m=float(res_h),
                   rock_abundance_k=float(lsd.rock_abundance_k), kept=tuple(kept),
                   map_size_m=float(out.map.size_m),
                   limit_rock_width_m=float(lim / lsd.rock_height_ratio),
                   resolved_px=float(lsd.resolved_px))
    return out, lander, r
