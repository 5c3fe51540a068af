"""``lorna-geo demo [--out DIR]``: the main job — a 100 m cruise over ``jezero``, sites
collected in flight, verification at the stereo altitude, landing."""

from __future__ import annotations

import argparse
import dataclasses

from lorna_geo.cli.commands.fly import add_common

NAME = "demo"
HELP = "the simulated landing end to end over the jezero scenario (the README's main job)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/demo", help="run folder (default runs/demo)")
    add_common(p)


def run(args: argparse.Namespace) -> int:
    from lorna_geo.cli.progress import TerminalProgress
    from lorna_geo.config import load_config
    from lorna_geo.flight.vehicle import parse_fault
    from lorna_geo.pipeline.flight_report import summary_text, write_summary
    from lorna_geo.pipeline.runner import fly

    cfg = dataclasses.replace(load_config(args.config), seed=args.seed)
    faults = [parse_fault(f) for f in args.fault]
    result = fly("jezero", args.out, cfg, seed=args.seed, faults=faults,
                 sun=tuple(args.sun) if args.sun else None, progress=TerminalProgress("demo"))
    write_summary(args.out, result)
    print("lorna-geo demo: 100 m cruise over jezero, stereo verification, landing")
    print(summary_text(result))
    print(f"run folder: {args.out} (trajectory.png, altitude.png, verification_debug.png, "
          "landing.json, report.md)")
    return 0 if result["landed"] and result["safe_in_ground_truth"] else 1
