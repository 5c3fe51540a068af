"""Simulator benchmark (issue 3): terrain generation, scene build, shadow bake, ground
truth, and frames rendered per second at 640×480 over a 150 m × 150 m terrain at 0.1 m
with shadows — on one thread and on all cores; the reference in the same run is the bare
Open3D ``cast_rays`` of the same frame (the floor any renderer on this scene pays)."""

from __future__ import annotations

import logging
import statistics
import time

import numpy as np

from lorna_geo.core.lander import load_lander
from lorna_geo.core.poses import nadir_wTc
from lorna_geo.sim.ground_truth import hazard_maps
from lorna_geo.sim.render import Renderer, default_camera
from lorna_geo.sim.scenarios import load_scenario
from lorna_geo.sim.terrain import generate_terrain

log = logging.getLogger(__name__)


def _median_time(fn, repeats: int) -> float:  # noqa: ANN001
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def run(quick: bool = False) -> dict:
    scn = load_scenario("jezero")
    size = 60.0 if quick else 150.0
    tc = scn.terrain.__class__(**{**scn.terrain.__dict__, "size_m": size})
    reps = 2 if quick else 3
    out: dict[str, object] = {"terrain_size_m": size, "resolution_m": tc.resolution_m}
    times = []
    terrain = None
    for s in range(reps):
        t0 = time.perf_counter()
        terrain = generate_terrain(tc, np.random.default_rng(s))
        times.append(time.perf_counter() - t0)
    assert terrain is not None
    out["terrain_generation_s"] = statistics.median(times)
    out["n_rocks"] = len(terrain.rocks)
    out["n_craters"] = len(terrain.craters)
    t0 = time.perf_counter()
    hazard_maps(terrain.dem, load_lander("default"))
    out["ground_truth_s"] = time.perf_counter() - t0
    cam = default_camera()
    alt = 30.0 if quick else 60.0
    poses = [nadir_wTc([x, y, alt], yaw) for x, y, yaw in
             [(-10, 0, 0.0), (0, 5, 0.4), (8, -6, 1.0), (3, 3, 2.0), (-5, -5, 3.0)]]
    n_frames = 3 if quick else 5
    rng = np.random.default_rng(0)
    for nthreads, tag in ((1, "1thread"), (0, "allcores")):
        for shading in ("baked", "per_pixel"):
            t0 = time.perf_counter()
            R = Renderer(terrain, scn.sun_azimuth_deg, scn.sun_elevation_deg, shading=shading,
                         nthreads=nthreads)
            t_init = time.perf_counter() - t0
            # Embree builds the BVH lazily on the first query: count it as scene build.
            t0 = time.perf_counter()
            R.cast(cam, poses[0])
            t_first = time.perf_counter() - t0
            if shading == "baked":
                out[f"scene_build_s_{tag}"] = t_init + t_first  # includes the shadow bake
                t0 = time.perf_counter()
                R._cell_lit()
                out[f"shadow_bake_s_{tag}"] = time.perf_counter() - t0
                out[f"cast_only_fps_{tag}"] = 1.0 / statistics.median(
                    [_median_time(lambda p=p, R=R: R.cast(cam, p), 1) for p in poses[:n_frames]])
            per = [_median_time(lambda p=p, R=R: R.render(cam, p, rng), 1) for p in poses[:n_frames]]
            out[f"render_fps_{shading}_{tag}"] = 1.0 / statistics.median(per)
    out["n_triangles"] = R.n_triangles
    out["frame"] = f"{cam.width}x{cam.height} at {alt} m, shadows on"
    return out
