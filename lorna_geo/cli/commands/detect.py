"""``lorna-geo detect INPUT --out DIR``: landing sites on a map, a DEM or a challenge DEM."""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path

from lorna_geo.config import load_config
from lorna_geo.core.lander import lander_presets, load_lander
from lorna_geo.core.run import prepare_run_dir, write_report

NAME = "detect"
HELP = ("detect landing sites on a map/run folder, a DEM (.npz/.npy/GeoTIFF) or a "
        "challenge .raw DEM")

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="run folder (dem_layer*.npz), dataset folder, DEM/map .npz, "
                   "GeoTIFF DEM (.tif: sites.geojson in WGS84 beside sites.json), challenge "
                   ".raw, or .npy DEM")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--lander", default=None,
                   help=f"lander preset ({', '.join(lander_presets())}) or a .yaml file; "
                   "default: jpl2015 for a challenge .raw, else default")
    p.add_argument("--resolution", type=float, default=None,
                   help="metres per cell (required for .npy; 0.2 for a challenge .raw)")
    p.add_argument("--config", default=None, help="lorna config YAML/TOML (lsd section used)")
    p.add_argument("--altitude", type=float, default=None, help="vehicle altitude z (m) at detection")


def run(args: argparse.Namespace) -> int:
    from lorna_geo.lsd import challenge as ch
    from lorna_geo.lsd.detect import detect_sites
    from lorna_geo.lsd.hazards import compute_hazards
    from lorna_geo.lsd.inputs import check_fits, load_detect_input
    from lorna_geo.lsd.output import write_detection
    from lorna_geo.lsd.scoring import challenge_scores, safe_area_recall, site_precision

    src = Path(args.input)
    inp = load_detect_input(src, args.resolution)
    lander = load_lander(args.lander or ("jpl2015" if inp.kind == "challenge DEM" else "default"))
    check_fits(inp, lander, src)
    config = load_config(args.config)
    cfg = config.lsd
    out = prepare_run_dir(args.out, config)
    det = detect_sites(inp.layers, lander, cfg, altitude_m=args.altitude)
    dem = inp.layers[det.layer] if det.layer >= 0 else inp.layers[-1]
    write_detection(out, det, dem)
    if inp.crs_wkt is not None:  # a GeoTIFF: the sites on a map too
        from lorna_geo.core.io import atomic_write_json
        from lorna_geo.pipeline.georef import SITES_GEOJSON, sites_geojson_in_crs

        atomic_write_json(out / SITES_GEOJSON, sites_geojson_in_crs(det.sites, inp.crs_wkt))
    report: dict = {
        "input": str(src), "kind": inp.kind, "lander": dataclasses.asdict(lander),
        "crs": inp.crs_wkt,
        "layer": det.layer, "n_sites": len(det.sites), "reason": det.reason,
        "n_candidates": len(det.candidates), "min_p_safe": cfg.min_p_safe,
        "safe_fraction": float(det.safe_map.safe.mean()) if det.safe_map.safe is not None else 0.0,
        "rejected_ransac": det.rejected_ransac, "timings_s": det.timings_s,
        "sites": [s.to_dict() for s in det.sites],
    }
    if inp.truth is not None and inp.truth.safe is not None:
        tr = inp.truth
        report["scores"] = {
            "truth": str(inp.truth_path),
            "site_precision": site_precision(det.sites, tr),
            "safe_area_recall": safe_area_recall(det.safe_map, tr),
            "note": "truth safe mask as stored (computed for the dataset's own lander)",
        }
    if inp.kind == "challenge DEM":
        hz = det.hazards if det.hazards is not None else compute_hazards(inp.layers[0], lander, cfg)
        img = ch.challenge_safe_image(hz, factor=max(1, round(inp.layers[0].resolution / 0.1)),
                                      border_px=cfg.challenge_border_px, dem=inp.layers[0], lander=lander)
        ch.write_pgm(out / "safe_map.pgm", (img * 255).astype("uint8"))
        if inp.challenge_truth is not None and inp.challenge_truth.shape == img.shape:
            report["challenge_scores"] = {"truth": str(inp.truth_path),
                                          **challenge_scores(img, inp.challenge_truth)}
    md = [f"# detect: {src.name}", "", f"- input: {inp.kind}, layer {det.layer}",
          f"- lander: {lander.name}",
          f"- sites: {len(det.sites)}" + (f" ({det.reason})" if det.reason else ""),
          f"- candidates under p_safe {cfg.min_p_safe:g} (candidates.json, to verify): "
          f"{len(det.candidates)}"]
    for key in ("scores", "challenge_scores"):
        if key in report:
            md.append(f"- {key}: " + ", ".join(f"{k} {v:.4f}" for k, v in report[key].items()
                                               if isinstance(v, float)))
    write_report(out, report, "\n".join(md) + "\n")
    print(f"{src}: {len(det.sites)} sites on layer {det.layer}" + (f" — {det.reason}" if det.reason else ""))
    for s in det.sites[:5]:
        print(f"  ({s.position[0]:.2f}, {s.position[1]:.2f}, {s.position[2]:.2f}) size {s.size_m:.2f} m "
              f"slope {s.slope_deg:.1f} deg rough {s.roughness_m:.3f} m p_safe {s.p_safe:.3f}")
    for key in ("scores", "challenge_scores"):
        if key in report:
            print(f"  {key}: " + ", ".join(f"{k} {v:.4f}" for k, v in report[key].items()
                                          if isinstance(v, float)))
    print(f"  wrote {out}")
    return 0
