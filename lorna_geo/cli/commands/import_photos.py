"""``lorna-geo import-photos SRC --out DATASET``: geotagged drone photos (EXIF GPS + DJI XMP)
→ a dataset in the contract with ENU pose priors and their sigmas (priors_sigma.csv)."""

from __future__ import annotations

import argparse
import dataclasses

from lorna_geo.cli.progress import TerminalProgress
from lorna_geo.dataset.photos import ImportConfig

NAME = "import-photos"
HELP = "import geotagged drone photos (EXIF/DJI XMP) as a dataset with ENU pose priors"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("src", help="folder of photos (JPEG/PNG/TIFF)")
    p.add_argument("--out", required=True, help="dataset folder to write")
    p.add_argument("--width", type=int, default=0,
                   help="width in px of the images written (default 0: as the camera took "
                        "them; reconstruct's dense step picks the width it needs)")
    p.add_argument("--sfm-width", type=int, default=ImportConfig.sfm_width,
                   help=f"width in px the SfM works at (default {ImportConfig.sfm_width}; "
                        "0 = the images' width)")
    p.add_argument("--camera", default=None,
                   help="camera.yaml overriding the EXIF intrinsics (any size of the same aspect)")
    p.add_argument("--origin", choices=["first", "centroid"], default="first",
                   help="ENU origin: the first image or the centroid of the GPS fixes")
    p.add_argument("--sigma-gps", type=float, default=None,
                   help=f"horizontal GPS 1-sigma, m (default {ImportConfig.sigma_gps_horizontal_m} "
                        f"with DJI flight data, {ImportConfig.sigma_geotag_horizontal_m} for "
                        "other geotags)")
    p.add_argument("--reference-cloud", default=None,
                   help="LAS/LAZ in UTM (e.g. ODM model.laz): reconstruct and compare-colmap "
                        "compare their DEM against it (the path is recorded, not copied)")
    p.add_argument("--colmap-reference", action="store_true",
                   help="reconstruct also runs pycolmap and reports our cameras against "
                        "COLMAP's after Sim(3)")
    p.add_argument("--no-yaw-check", action="store_true",
                   help="keep the EXIF/XMP yaws even where the image geometry contradicts them")
    p.add_argument("--sigma-yaw", type=float, default=ImportConfig.sigma_yaw_deg,
                   help="gimbal yaw 1-sigma, deg")


def run(args: argparse.Namespace) -> int:
    from lorna_geo.core.extras import require

    require("PIL", NAME, "photos")  # EXIF/XMP and JPEG/TIFF reading
    if args.reference_cloud:
        require("laspy", f"{NAME} --reference-cloud", "photos")
    if args.colmap_reference:
        require("pycolmap", f"{NAME} --colmap-reference", "colmap")
    from lorna_geo.colmap.photo_import import import_photos  # the images' checks: OpenCV, GTSAM

    cfg = dataclasses.replace(ImportConfig(), width=args.width or None,
                              sfm_width=args.sfm_width or None, origin=args.origin,
                              sigma_yaw_deg=args.sigma_yaw, check_yaw=not args.no_yaw_check)
    if args.sigma_gps is not None:
        cfg = dataclasses.replace(cfg, sigma_gps_horizontal_m=args.sigma_gps,
                                  sigma_geotag_horizontal_m=args.sigma_gps)
    rep = import_photos(args.src, args.out, cfg, camera_yaml=args.camera,
                        progress=TerminalProgress("importing photos"),
                        reference_cloud=args.reference_cloud,
                        colmap_reference=args.colmap_reference)
    c = rep.camera
    print(f"{args.out}: {len(rep.imported)} photos imported, {len(rep.skipped)} skipped; "
          f"camera {c['width']}x{c['height']} fx {float(c['fx']):.1f} px ({rep.camera_source})"
          + (f"; SfM at {rep.sfm_width_px} px" if rep.sfm_width_px else ""))
    print(f"  ENU origin lat {rep.origin['lat']:.7f} lon {rep.origin['lon']:.7f} "
          f"h {rep.origin['h']:.2f} m")
    for name, deg in (rep.yaw_check.get("corrected_deg") or {}).items():
        print(f"  {name}: EXIF/XMP yaw contradicted by the image geometry; prior turned {deg:+.1f} deg")
    for name, why in rep.skipped.items():
        print(f"  skipped {name}: {why}")
    return 0
