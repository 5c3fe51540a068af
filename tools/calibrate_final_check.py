"""Calibrate the final check's roughness reads against ground truth.

The rig hovers (true pose, no drift) at each height over points of a Monte Carlo terrain
whose truth roughness spans the default lander's limit; ``LivePerception`` serves its own
"final" request and builds the check's local map. Per point it prints one JSON line:
the truth, the check's read (``read``), the detector's plane-on-upper-quantile read
recomputed exactly (``U``), the clearance over the plane of the cell means
(``A``, :func:`lorna_geo.pipeline.checks.clearance_above_ground`), the cell means alone
(``M``) and the upper quantile's lift of the plane (``lift``); then a summary.

    python tools/calibrate_final_check.py jezero 275231850 --heights 1.35,1.6 --per-bin 6

The figures in docs/flight.md ("The final check's clearance") came from jezero 275231850
and 74845286, rocky 1192200066 and 1732800990 at 1.35, 1.6 and 1.75 m.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from lorna_geo.config import LornaConfig
from lorna_geo.core.lander import load_lander
from lorna_geo.core.poses import nadir_wTc
from lorna_geo.flight.perception import DetectionRequest
from lorna_geo.flight.site_manager import LandingSiteManager
from lorna_geo.pipeline.checks import clearance_above_ground
from lorna_geo.pipeline.perception import LivePerception
from lorna_geo.pipeline.runner import MONTECARLO_MAP_SIZE_M, montecarlo_runner_config
from lorna_geo.sim.ground_truth import hazard_maps
from lorna_geo.sim.render import default_camera, stereo_camera
from lorna_geo.sim.scenarios import build_terrain, load_scenario, make_renderer

BINS = ((0.02, 0.06), (0.06, 0.09), (0.09, 0.11), (0.11, 0.15))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario")
    ap.add_argument("seed", type=int, help="terrain seed (a Monte Carlo trial's seed)")
    ap.add_argument("--heights", default="1.6", help="rig heights above the ground (m)")
    ap.add_argument("--per-bin", type=int, default=6, help="points per truth-roughness bin")
    a = ap.parse_args()
    cfg = LornaConfig()
    rc = dataclasses.replace(montecarlo_runner_config(), threads=1)
    cfg = dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, size_m=MONTECARLO_MAP_SIZE_M))
    scn = load_scenario(a.scenario)
    terrain = build_terrain(scn, a.seed, size_m=rc.terrain_size_m)
    lander = load_lander("default")
    d = terrain.dem
    hz = hazard_maps(d, lander)
    R, S = np.asarray(hz.roughness_m), np.asarray(hz.slope_deg)
    xs, ys = d.cell_centers()
    X, Y = np.meshgrid(xs, ys)
    ok = np.isfinite(R) & (0.8 * lander.max_slope_deg > S) & (np.abs(X) < 28) & (np.abs(Y) < 28)
    rng = np.random.default_rng(a.seed % 1000)
    picks = []
    for lo, hi in BINS:
        ii, jj = np.nonzero(ok & (lo <= R) & (hi > R))
        if len(ii):
            sel = rng.choice(len(ii), size=min(a.per_bin, len(ii)), replace=False)
            picks += [(int(ii[s]), int(jj[s])) for s in sel]
    renderer = make_renderer(scn, terrain, nthreads=1)
    rr = np.random.default_rng(1)
    rows = []
    for h in (float(v) for v in a.heights.split(",")):
        for i, j in picks:
            x, y = float(X[i, j]), float(Y[i, j])
            z = float(d.sample(x, y))
            per = LivePerception(default_camera(), stereo_camera(),
                                 lambda c, T: renderer.render(c, T, rr).image,
                                 lambda c, T: tuple(v.image for v in renderer.render_stereo(c, T, rr)),
                                 lander, LandingSiteManager(cfg.flight.sites), cfg.map, cfg.sfm,
                                 cfg.lsd, rc, np.random.default_rng(2), (x, y))
            wTc = nadir_wTc(np.array([x, y, z + h]), 0.0)
            per.request_detection(DetectionRequest("final", (x, y, z + h), (x, y, z), h, 10.0))
            per.service(10.0, wTc, wTc, h)
            per.poll_detection()
            read = per.log.final_checks[-1]["touchdown_roughness_m"]
            m = per._local if per._local is not None else per.map
            up, mean = m.upper_dem(-1), m.layer_dem(-1)
            uh, mu = np.asarray(up.height, np.float64), np.asarray(mean.height, np.float64)
            cx, cy = up.cell_centers()
            CX, CY = np.meshgrid(cx, cy)
            inn = (CX - x) ** 2 + (CY - y) ** 2 <= lander.envelope_radius_m ** 2
            full = int(inn.sum())
            inn &= np.isfinite(uh) & np.isfinite(mu)
            if read is None or inn.sum() < 0.95 * full:
                continue
            A = np.c_[CX[inn] - x, CY[inn] - y, np.ones(int(inn.sum()))]
            cu = np.linalg.lstsq(A, uh[inn], rcond=None)[0]
            cm = np.linalg.lstsq(A, mu[inn], rcond=None)[0]
            row = dict(scenario=a.scenario, seed=a.seed, h=h, x=x, y=y, truth=float(R[i, j]),
                       read=float(read), U=float(np.max(uh[inn] - A @ cu)),
                       A=clearance_above_ground(mean, up, lander, x, y, 0.0),
                       M=float(np.max(mu[inn] - A @ cm)), lift=float(cu[2] - cm[2]))
            rows.append(row)
            print(json.dumps(row), flush=True)
    if not rows:
        print("no point with a complete footprint")
        return
    t = np.array([r["truth"] for r in rows])
    for k in ("read", "U", "A", "M"):
        e = np.array([r[k] for r in rows]) - t
        print(f"{k}: read - truth min {e.min():+.3f} p5 {np.percentile(e, 5):+.3f} "
              f"median {np.median(e):+.3f} p95 {np.percentile(e, 95):+.3f} (n {len(e)})")


if __name__ == "__main__":
    main()
