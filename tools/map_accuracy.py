#!/usr/bin/env python
"""Full-size accuracy of the map on the simulator (issue 4): true depth of the 20 rendered
frames of the ``jezero`` scenario at 30 m (full 150 m terrain, 640×480 default camera),
Gaussian depth noise σ = 0.05 m, fused into the default map; finest-layer DEM error over
observed cells vs the true DEM, for a few terrain seeds.

    .venv/bin/python tools/map_accuracy.py [--seeds 0 1 2] [--noise 0.05]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from lorna_geo.map import MapConfig, MultiResMap
from lorna_geo.map.fuse import dem_error, depth_to_cloud
from lorna_geo.sim.scenarios import (
    build_terrain,
    load_scenario,
    make_renderer,
    scenario_camera,
    scenario_trajectory,
)


def run_seed(seed: int, noise: float) -> dict:
    scn = load_scenario("jezero")
    terrain = build_terrain(scn, seed=seed)
    renderer = make_renderer(scn, terrain)
    cam = scenario_camera(scn)
    traj = scenario_trajectory(scn, float(np.nanmedian(terrain.dem.height)))
    rng = np.random.default_rng(1000 + seed)
    maps = {"mean": MultiResMap(MapConfig()),
            "mixture": MultiResMap(dataclasses.replace(MapConfig(), sigma_export="mixture"))}
    t_fuse = 0.0
    n_pts = 0
    for ts, T in traj:
        depth, _, _ = renderer.cast(cam, T)
        noisy = depth + rng.normal(0.0, noise, depth.shape)
        cloud = depth_to_cloud(cam, noisy, T, sigma=noise)
        for name, m in maps.items():
            t0 = time.perf_counter()
            m.recenter(T[:2, 3])
            st = m.fuse(cloud, timestamp=ts)
            if name == "mean":
                t_fuse += time.perf_counter() - t0
                n_pts += st.accepted
    out = {"seed": seed, "frames": len(traj), "points": n_pts, "fuse_s": t_fuse}
    for name, m in maps.items():
        e = dem_error(m.layer_dem(-1), terrain.dem)
        out[name] = e
    out["layers_mean_export"] = [dem_error(maps["mean"].layer_dem(k), terrain.dem)
                                 for k in range(maps["mean"].n_layers)]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    ap.add_argument("--noise", type=float, default=0.05)
    args = ap.parse_args()
    for seed in args.seeds:
        r = run_seed(seed, args.noise)
        e, x = r["mean"], r["mixture"]
        print(f"seed {seed}: {r['frames']} frames, {r['points']} points, fuse {r['fuse_s']:.2f} s; "
              f"finest layer: {e['n_cells']} observed cells, RMSE {e['rmse_m']:.4f} m, "
              f"p95 |err| {e['p95_abs_m']:.4f} m, bias {e['mean_m']:+.4f} m; within 2σ "
              f"{100 * e['share_within_2sigma']:.1f} % (1σ {100 * e['share_within_1sigma']:.1f} %) "
              f"[sigma_export=mixture: 2σ {100 * x['share_within_2sigma']:.1f} %]")
        for k, le in enumerate(r["layers_mean_export"]):
            print(f"    layer {k}: cells {le['n_cells']}, RMSE {le['rmse_m']:.4f} m, "
                  f"within 2σ {100 * le['share_within_2sigma']:.1f} %")


if __name__ == "__main__":
    main()
