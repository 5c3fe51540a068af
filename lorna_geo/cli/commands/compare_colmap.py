"""``lorna-geo compare-colmap DATASET --out DIR``: our pipeline (priors + features + GTSAM BA)
and pycolmap on the same images; Sim(3) alignment, GTSfM-named metrics, report with plots."""

from __future__ import annotations

import argparse

from lorna_geo.cli.progress import TerminalProgress

NAME = "compare-colmap"
HELP = "run pycolmap and our pipeline on a dataset; align by Sim(3); metrics + report.md"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", help="dataset folder (the contract of DESIGN §4)")
    p.add_argument("--out", required=True, help="run folder to write")
    p.add_argument("--config", default=None,
                   help="CompareConfig .yaml/.toml (colmap:, ours:, ...), or a reconstruct "
                        "config whose photos: section is taken")
    p.add_argument("--matching", choices=["auto", "exhaustive", "sequential", "spatial"],
                   default=None, help="COLMAP matching (default auto)")
    p.add_argument("--reference-cloud", default=None,
                   help="LAS/LAZ in UTM (e.g. ODM model.laz) to compare clouds and DEMs against; "
                        "needs a dataset made by import-photos (ENU origin); default: the "
                        "one import-photos recorded")
    p.add_argument("--ours-run", default=None,
                   help="a 'lorna-geo reconstruct' run folder of the same dataset: its DEM, "
                        "debug.png and sites join the report")
    p.add_argument("--dense-sites", action=argparse.BooleanOptionalAction, default=None,
                   help="nadir sets without --ours-run: dense pairs from our refined poses → "
                        "map → landing sites (ours_dense/), drawn on an image mosaic "
                        "(default: on for photo sets made by import-photos)")
    p.add_argument("--no-colmap", action="store_true", help="skip pycolmap (ours only)")
    p.add_argument("--colmap-from", default=None,
                   help="reuse COLMAP's model and time from an earlier compare-colmap run "
                        "folder of the same dataset instead of running pycolmap again")
    p.add_argument("--seed", type=int, default=None)


def run(args: argparse.Namespace) -> int:
    # Heavy imports (pycolmap, gtsam, open3d) only when the command runs; the extra it
    # needs is checked first, before any work (pycolmap aligns even with --no-colmap)
    from lorna_geo.core.extras import require

    require("pycolmap", NAME, "colmap")
    require("matplotlib", NAME, "colmap")
    from lorna_geo.colmap.compare import compare_colmap, headline
    from lorna_geo.colmap.config import CompareConfig
    from lorna_geo.core import config as core_config

    over: dict = {}
    if args.matching:
        over["colmap"] = {"matching": args.matching}
    if args.no_colmap:
        over["run_colmap"] = False
    if args.seed is not None:
        over["seed"] = args.seed
    data = core_config.read_mapping(args.config) if args.config else {}
    # a reconstruct config (LornaConfig) carries these settings as its photos: section
    key = "photos" if "photos" in data else ""
    data = (data.get("photos") or {}) if key else data
    cfg = core_config.from_dict(CompareConfig, core_config.merge(data, over), key)
    comp = compare_colmap(args.dataset, args.out, cfg, reference_cloud=args.reference_cloud,
                          ours_run=args.ours_run, dense_sites=args.dense_sites,
                          progress=TerminalProgress("compare-colmap"),
                          colmap_from=args.colmap_from)
    print(f"{args.out}: report.md, report.json")
    for line in headline(comp.report):
        print(f"  {line}")
    for n in comp.report.get("notes", []):
        print(f"  note: {n}")
    return 0
