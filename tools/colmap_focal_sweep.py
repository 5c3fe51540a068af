"""DEM bias against a reference cloud as a function of the focal length (issue 7).

On a nadir photo set flown at one altitude the focal length f and the depth are exactly
degenerate for the images (x = f·X/Z is unchanged by Z → sZ, f → sf about the camera
plane); with the camera heights held by the barometric priors the ground then moves by
−(s − 1)·depth. This runs our SfM (priors + SIFT + GTSAM BA) on an imported photo set with
the camera's focal length scaled by each factor and prints the sparse-DEM bias against the
reference (e.g. ODM's model.laz): a datum offset would not depend on f.

    .venv/bin/python tools/colmap_focal_sweep.py DATASET REFERENCE.laz [--scales 1 0.9495 0.92]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from lorna_geo.colmap.compare import load_reference_cloud
from lorna_geo.colmap.metrics import dem_difference, grid_dem
from lorna_geo.colmap.ours import run_ours
from lorna_geo.dataset.contract import read_dataset


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("dataset")
    p.add_argument("reference")
    p.add_argument("--scales", type=float, nargs="+", default=[1.0, 20.0 / 36.0 / (3.61 / 6.17),
                                                               0.92])
    p.add_argument("--resolution", type=float, default=0.5)
    a = p.parse_args()
    ds0 = read_dataset(a.dataset, check_images=False)
    ref = load_reference_cloud(ds0, a.reference, np.random.default_rng(0))
    print("| f scale | fx (px at working width) | fx at 4000 px | registered | bias ours − ref (m) "
          "| RMSE debiased (m) | cells |")
    print("|---|---|---|---|---|---|---|")
    for s in a.scales:
        cam = dataclasses.replace(ds0.camera, fx=ds0.camera.fx * s, fy=ds0.camera.fy * s)
        ds = dataclasses.replace(ds0, camera=cam)
        run = run_ours(ds)
        dem = grid_dem(run.points, a.resolution)
        rdem = grid_dem(ref, a.resolution, dem.x0, dem.y0, dem.height.shape)
        _, st = dem_difference(dem, rdem)
        print(f"| {s:.4f} | {cam.fx:.1f} | {cam.fx * 4000 / cam.width:.0f} | {len(run.registered)} | "
              f"{st['bias_median_m']:+.3f} | {st['rmse_debiased_m']:.3f} | {st['cells']} |",
              flush=True)


if __name__ == "__main__":
    main()
