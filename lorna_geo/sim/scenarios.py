"""Named simulation scenarios (``lorna_geo/data/scenarios/NAME.yaml``) and ``simulate``,
which flies one through the renderer and writes a dataset in the contract of DESIGN §4
with ``ground_truth/`` (dem.npz with the true safe mask, true depth, true poses).

The camera poses in ``frames.csv`` are the *priors* (true poses with the drift model of
:func:`~lorna_geo.sim.trajectory.drift_priors`); the true ones are in
``ground_truth/frames.csv``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

from lorna_geo.core import config as cfgmod
from lorna_geo.core.camera import Camera
from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import ConfigError, DatasetError
from lorna_geo.core.io import atomic_write_json, atomic_write_text
from lorna_geo.core.lander import load_lander
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.dataset.contract import Frame, write_dataset
from lorna_geo.sim import trajectory as traj
from lorna_geo.sim.ground_truth import hazard_maps, save_hazards_npz
from lorna_geo.sim.terrain import (
    Terrain,
    TerrainConfig,
    albedo_texture,
    generate_terrain,
    load_challenge_terrain,
    load_hirise_terrain,
)

if TYPE_CHECKING:  # Open3D loads in ~1 s: only the functions that render import it
    from lorna_geo.sim.render import Renderer

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrajectoryConfig:
    """The flight of a scenario. Positions ENU m relative to the terrain centre; altitudes
    are metres above the terrain's median height (= world z, since terrains are centred
    on z ≈ 0). ``heading_deg`` from east counter-clockwise; ``yaw_deg`` likewise for the
    camera (None-like value "follow" is not offered: yaw is fixed per trajectory)."""

    kind: Literal["cruise", "lawnmower", "descent", "hover"] = "cruise"
    n_frames: int = 20
    fps: float = 2.0
    altitude_m: float = 30.0
    end_altitude_m: float = 5.0
    speed_mps: float = 3.0
    heading_deg: float = 0.0
    yaw_deg: float = 0.0
    center_xy: tuple[float, float] = (0.0, 0.0)
    survey_size_m: tuple[float, float] = (60.0, 40.0)
    lane_spacing_m: float = 20.0
    hover_jitter_m: float = 0.0


@dataclass(frozen=True)
class DriftConfig:
    """Pose-prior drift per frame (random walk) and initial error, 1-σ."""

    pos_walk_m: float = 0.02
    yaw_walk_deg: float = 0.05
    initial_pos_m: float = 0.0
    initial_yaw_deg: float = 0.0


@dataclass(frozen=True)
class RangefinderConfig:
    """A laser range finder boresighted with the (left) camera, as LORNA's xVIO uses one
    (thesis §2): each frame's range from the camera centre along its optical axis to the
    terrain, the true depth at the principal point plus Gaussian noise of 1-σ
    ``sigma_m + sigma_rel·range``; no return beyond ``max_range_m``. Written to
    ``rangefinder.csv`` when ``enabled``. The defaults are a long-range unit for 100 m
    cruise (2 cm + 0.1 %, 130 m)."""

    enabled: bool = False
    sigma_m: float = 0.02
    sigma_rel: float = 0.001
    max_range_m: float = 130.0

    def __post_init__(self) -> None:
        if not (self.sigma_m > 0 and self.sigma_rel >= 0 and self.max_range_m > 0):
            raise ValueError("rangefinder: need sigma_m > 0, sigma_rel >= 0, max_range_m > 0, "
                             f"got {self.sigma_m}, {self.sigma_rel}, {self.max_range_m}")

    def reading(self, range_true_m: float, z: float) -> tuple[float, float] | None:
        """The return (range m, 1-σ m) for a true range and a standard-normal draw ``z``;
        None without a hit or beyond max_range_m."""
        if not (math.isfinite(range_true_m) and 0 < range_true_m <= self.max_range_m):
            return None
        sg = self.sigma_m + self.sigma_rel * range_true_m
        return range_true_m + z * sg, sg


def rangefinder_returns(renderer: Renderer, true_wTc: Mapping[str, NDArray[np.float64]],
                        rf: RangefinderConfig, seed: int) -> dict[str, tuple[float, float] | None]:
    """The range finder's return per image (name → (range m, 1-σ m), None: no return) at
    the true camera poses, in their order (:meth:`Renderer.boresight_range`). Its noise has
    its own random stream of ``seed``, so a dataset's images and priors are the same with
    or without it."""
    rng = np.random.default_rng([seed, 0x4C5246])
    out: dict[str, tuple[float, float] | None] = {}
    for name, T in true_wTc.items():
        # drawn for every frame: a frame without a return does not shift the others
        out[name] = rf.reading(renderer.boresight_range(T), float(rng.normal()))
    return out


@dataclass(frozen=True)
class ScenarioConfig:
    """A simulation scenario: where the terrain comes from, the light, the camera, the
    flight and the lander whose ground truth is written.

    source: "procedural" (``terrain``), "challenge" (a JPL 2015 ``.raw`` DEM, its ``.pgm``
        descent image as albedo) or "hirise" (the HiRISE crop, resampled); for the real
        DEMs only ``terrain.resolution_m`` is used (resampling).
    dem_path: for challenge/hirise, relative to the shared data folder
        (``$LORNA_SHARED_DATA`` or ``<repo>/../shared/data``) or absolute.
    surface_texture: relative contrast of a procedural 1/f surface texture (seeded by the
        terrain seed) multiplied into a challenge DEM's albedo; 0 = the descent image
        alone. The challenge's descent images are renders of a uniform-albedo surface:
        between its rocks S0C0R10's has a median high-pass of 0.3 DN (S4C4R10's 2.9 DN),
        which no camera matches — the cruise SfM's map of jpl_challenge had 5 % of its
        cells 35 m or more off and no candidate site. Mars' ground has texture (the
        procedural scenarios' is 0.24).
    focal_px, image_width, image_height: the camera's focal length (px) and image size,
        0 = the scenario camera's own (``camera``: the project's default 640 × 480,
        f = 500 px, or the thesis stereo rig); the principal point stays at the centre.
        A wider view sees more ground: a procedural ``terrain.size_m`` must cover it.
    distortion: the camera's radial-tangential lens (k1, k2, p1, p2; OpenCV's model, the
        one camera.yaml carries); all 0 = an ideal pinhole. The renderer casts each pixel's
        ray through it, so the images are those of the lens.
    """

    name: str = "custom"
    description: str = ""
    source: Literal["procedural", "challenge", "hirise"] = "procedural"
    dem_path: str = ""
    surface_texture: float = 0.0
    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    sun_azimuth_deg: float = 135.0
    sun_elevation_deg: float = 35.0
    shadows: bool = True
    ambient: float = 0.2
    noise_sigma_dn: float = 1.5
    camera: Literal["default", "stereo"] = "default"
    stereo: bool = False
    focal_px: float = 0.0
    image_width: int = 0
    image_height: int = 0
    distortion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    drift: DriftConfig = field(default_factory=DriftConfig)
    rangefinder: RangefinderConfig = field(default_factory=RangefinderConfig)
    lander: str = "default"
    image_ext: Literal["png", "jpg"] = "png"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.focal_px) and self.focal_px >= 0):
            raise ConfigError("scenario.focal_px", f"must be a focal length in px > 0 (0 = the "
                              f"camera's own), got {self.focal_px}")
        for key in ("image_width", "image_height"):
            v = getattr(self, key)
            if v < 0 or 0 < v < 16:
                raise ConfigError(f"scenario.{key}", f"must be at least 16 px (0 = the camera's "
                                  f"own), got {v}")
        d = tuple(self.distortion)
        if len(d) != 4 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in d):
            raise ConfigError("scenario.distortion", "must be four finite numbers (k1, k2, p1, "
                              f"p2), got {self.distortion!r}")
        object.__setattr__(self, "distortion", tuple(float(v) for v in d))


def scenario_dir() -> Path:
    return Path(str(resources.files("lorna_geo") / "data" / "scenarios"))


def scenario_names() -> list[str]:
    return sorted(p.stem for p in scenario_dir().glob("*.yaml"))


def shared_data_dir() -> Path:
    """``$LORNA_SHARED_DATA`` or ``<repo>/../shared/data``."""
    env = os.environ.get("LORNA_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "shared" / "data"


def load_scenario(name_or_path: str | Path, overrides: dict | None = None) -> ScenarioConfig:
    """A preset by name or a YAML/TOML file, strictly parsed; ``overrides`` merged in
    (nested mapping, e.g. ``{"trajectory": {"n_frames": 5}}``)."""
    p = Path(name_or_path)
    if p.suffix.lower() in (".yaml", ".yml", ".toml") and p.is_file():
        path = p
    else:
        path = scenario_dir() / f"{name_or_path}.yaml"
        if not path.is_file():
            raise ConfigError("scenario", f"unknown scenario {str(name_or_path)!r}; presets: "
                              f"{', '.join(scenario_names())} (or a .yaml/.toml file)")
    data = cfgmod.read_mapping(path)
    data.setdefault("name", path.stem)
    if overrides:
        data = cfgmod.merge(data, overrides)
    return cfgmod.from_dict(ScenarioConfig, data)


_CACHE: dict[tuple, Terrain] = {}
_CACHE_MAX = 4


def clear_terrain_cache() -> None:
    """Forget the terrains :func:`build_terrain` keeps (a benchmark's repeat then builds
    its terrain as a Monte Carlo trial, whose seed is new, does)."""
    _CACHE.clear()


def _resolve_data(path: str) -> Path:
    p = Path(path)
    return p if p.is_absolute() else shared_data_dir() / p


def build_terrain(scenario: ScenarioConfig | str, seed: int = 0, size_m: float | None = None,
                  resolution_m: float | None = None, use_cache: bool = True) -> Terrain:
    """The terrain of a scenario for ``seed`` (deterministic). ``size_m`` / ``resolution_m``
    override the preset (procedural: both; real DEMs: resolution only) so tests can use
    small terrains. Cached in memory per (scenario, seed, size, resolution); the cached
    object is shared, do not modify it."""
    scn = load_scenario(scenario) if isinstance(scenario, str) else scenario
    key = (scn.source, scn.dem_path, scn.terrain, scn.surface_texture, seed, size_m, resolution_m)
    if use_cache and key in _CACHE:
        return _CACHE[key]
    if scn.source == "procedural":
        tc = scn.terrain
        if size_m is not None:
            tc = dataclasses.replace(tc, size_m=float(size_m))
        if resolution_m is not None:
            tc = dataclasses.replace(tc, resolution_m=float(resolution_m))
        terrain = generate_terrain(tc, np.random.default_rng(seed))
    elif scn.source == "challenge":
        if not scn.dem_path:
            raise ConfigError("dem_path", "a challenge scenario needs dem_path (the .raw DEM)")
        terrain = load_challenge_terrain(_resolve_data(scn.dem_path),
                                         resolution_m or scn.terrain.resolution_m)
        if scn.surface_texture < 0:
            raise ConfigError("surface_texture", f"must be >= 0, got {scn.surface_texture}")
        if scn.surface_texture > 0:
            terrain = _textured(terrain, scn.surface_texture, seed)
    else:
        if not scn.dem_path:
            raise ConfigError("dem_path", "a hirise scenario needs dem_path (the .npy DTM)")
        terrain = load_hirise_terrain(_resolve_data(scn.dem_path),
                                      resolution_m or scn.terrain.resolution_m, seed=seed)
    if use_cache:
        if len(_CACHE) >= _CACHE_MAX:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = terrain
    return terrain


def _textured(terrain: Terrain, contrast: float, seed: int) -> Terrain:
    """``terrain`` with its albedo multiplied by procedural surface texture of relative
    contrast ``contrast`` (mean 1): the heights, and so the ground truth, are unchanged.

    The texture is drawn at the procedural background's mean albedo and divided by it:
    ``albedo_texture`` clips to albedo [0.02, 0.98], so drawn at mean 1 it lost its whole
    bright half (relative std 0.13 instead of 0.22, cell-scale high-pass 0.03 instead of
    0.08) and jpl_challenge's 40 m images had a median high-pass of 2.1 DN against the
    procedural scenarios' 6.0-8.3 DN."""
    mean = TerrainConfig().albedo_mean
    tex = albedo_texture(terrain.albedo.shape, np.random.default_rng([seed, 0x54455854]),
                         mean=mean, contrast=contrast * mean) / np.float32(mean)
    alb = np.clip(terrain.albedo * tex, 0.0, 1.0).astype(np.float32)
    return dataclasses.replace(terrain, albedo=alb,
                               meta={**terrain.meta, "surface_texture": float(contrast)})


def scenario_camera(scn: ScenarioConfig) -> Camera:
    from lorna_geo.sim.render import default_camera, stereo_camera

    base = stereo_camera() if scn.camera == "stereo" or scn.stereo else default_camera()
    lens = any(scn.distortion)
    if not (scn.focal_px or scn.image_width or scn.image_height or lens):
        return base
    w, h = scn.image_width or base.width, scn.image_height or base.height
    f = scn.focal_px or base.focal_px
    if not (scn.focal_px or scn.image_width or scn.image_height):
        return dataclasses.replace(base, dist=scn.distortion)
    return Camera(w, h, f, f, 0.5 * (w - 1), 0.5 * (h - 1),
                  dist=scn.distortion if lens else base.dist, stereo=base.stereo)


def make_renderer(scn: ScenarioConfig, terrain: Terrain, nthreads: int = 0) -> Renderer:
    """The scenario's renderer; ``nthreads`` ray-casting threads (0 = all cores)."""
    from lorna_geo.sim.render import Renderer

    return Renderer(terrain, scn.sun_azimuth_deg, scn.sun_elevation_deg, shadows=scn.shadows,
                    ambient=scn.ambient, noise_sigma_dn=scn.noise_sigma_dn, nthreads=nthreads)


def scenario_trajectory(scn: ScenarioConfig, ground_z: float = 0.0,
                        rng: np.random.Generator | None = None) -> traj.Trajectory:
    """The true trajectory of a scenario; altitudes relative to ``ground_z``."""
    t = scn.trajectory
    yaw = math.radians(t.yaw_deg)
    cx, cy = t.center_xy
    z = ground_z + t.altitude_m
    if t.kind == "cruise":
        length = (t.n_frames - 1) * t.speed_mps / t.fps
        h = math.radians(t.heading_deg)
        start = (cx - 0.5 * length * math.cos(h), cy - 0.5 * length * math.sin(h))
        return traj.cruise(start, t.heading_deg, z, t.speed_mps, t.n_frames, t.fps, yaw=yaw)
    if t.kind == "lawnmower":
        w, hgt = t.survey_size_m
        return traj.lawnmower((cx, cy), w, hgt, t.lane_spacing_m, z, t.speed_mps, t.fps,
                              n_frames=t.n_frames, yaw=yaw)
    if t.kind == "descent":
        return traj.descent((cx, cy), z, ground_z + t.end_altitude_m, t.n_frames, t.fps, yaw=yaw)
    return traj.hover((cx, cy, z), t.n_frames, t.fps, yaw=yaw, jitter_m=t.hover_jitter_m, rng=rng)


def simulate(name_or_cfg: str | ScenarioConfig, out_dir: str | Path, seed: int = 0,
             progress: ProgressFn = null_progress, n_frames: int | None = None,
             altitude_m: float | None = None, write_depth: bool = True) -> Path:
    """Fly a scenario and write a dataset (DESIGN §4) to ``out_dir``: camera.yaml,
    images/ (+ images_right/ for stereo), frames.csv (pose priors with drift),
    ground_truth/{dem.npz (true heights + safe mask for the scenario's lander),
    depth/*.npy, frames.csv (true poses), hazards.npz (true slope_deg, roughness_m, safe),
    rocks.csv (x, y, diameter_m, height_m of every placed rock)}, rangefinder.csv when
    the scenario's range finder is enabled, plus ``scenario.json`` (resolved scenario,
    seed, terrain meta, hazard statistics). Returns ``out_dir``."""
    scn = load_scenario(name_or_cfg) if isinstance(name_or_cfg, str) else name_or_cfg
    over: dict = {}
    if n_frames is not None:
        over["n_frames"] = int(n_frames)
    if altitude_m is not None:
        over["altitude_m"] = float(altitude_m)
    if over:
        scn = dataclasses.replace(scn, trajectory=dataclasses.replace(scn.trajectory, **over))
    out = Path(out_dir)
    rng = np.random.default_rng(seed)
    progress(0, 1, "terrain")
    terrain = build_terrain(scn, seed)
    lander = load_lander(scn.lander)
    progress(0, 1, "ground truth")
    hz = hazard_maps(terrain.dem, lander)
    d = terrain.dem
    true_dem = Dem(d.height, d.x0, d.y0, d.resolution, safe=hz.safe)
    progress(0, 1, "scene")
    renderer = make_renderer(scn, terrain)
    camera = scenario_camera(scn)
    h = np.asarray(d.height)
    ground_z = float(np.nanmedian(h))
    true_traj = scenario_trajectory(scn, ground_z, rng)
    priors = traj.drift_priors([T for _, T in true_traj], rng, scn.drift.pos_walk_m,
                               scn.drift.yaw_walk_deg, scn.drift.initial_pos_m,
                               scn.drift.initial_yaw_deg)
    images: dict[str, np.ndarray] = {}
    images_r: dict[str, np.ndarray] | None = {} if camera.stereo is not None else None
    depth: dict[str, np.ndarray] = {}
    frames: list[Frame] = []
    true_frames: list[Frame] = []
    n = len(true_traj)
    for k, ((ts, T), P) in enumerate(zip(true_traj, priors, strict=True)):
        name = f"{k:06d}.{scn.image_ext}"
        if images_r is not None:
            left, right = renderer.render_stereo(camera, T, rng)
            images_r[name] = right.image
        else:
            left = renderer.render(camera, T, rng)
        images[name] = left.image
        depth[name] = left.depth
        frames.append(Frame(name, ts, P))
        true_frames.append(Frame(name, ts, T))
        progress(k + 1, n, name)
    if not frames:
        raise DatasetError(out, "the scenario's trajectory has no frames")
    ranges = (rangefinder_returns(renderer, {f.image: f.wTc for f in true_frames},
                                  scn.rangefinder, seed) if scn.rangefinder.enabled else None)
    write_dataset(out, camera, frames, images, images_right=images_r,
                  true_frames=true_frames, true_depth=depth if write_depth else None,
                  true_dem=true_dem, ranges=ranges)
    save_hazards_npz(out / "ground_truth" / "hazards.npz", d, hz, lander)
    rows = ["x,y,diameter_m,height_m"] + [f"{r.x:.4f},{r.y:.4f},{r.diameter:.4f},{r.height:.4f}"
                                          for r in terrain.rocks]
    atomic_write_text(out / "ground_truth" / "rocks.csv", "\n".join(rows) + "\n")
    finite = np.isfinite(hz.slope_deg)
    atomic_write_json(out / "scenario.json", {
        "scenario": cfgmod.to_dict(scn), "seed": seed, "terrain": terrain.meta,
        "n_rocks": len(terrain.rocks), "n_craters": len(terrain.craters),
        "lander": dataclasses.asdict(lander),
        "safe_fraction": float(hz.safe.mean()),
        "median_slope_deg": float(np.median(hz.slope_deg[finite])) if finite.any() else None,
        "sun_vector_enu": renderer.sun.tolist(), "gain": renderer.gain,
    })
    log.info("simulated %s: %d frames into %s", scn.name, n, out)
    return out
