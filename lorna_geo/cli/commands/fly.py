"""``lorna-geo fly --scenario NAME [--connect URL] [--out DIR]``: the closed loop."""

from __future__ import annotations

import argparse
import dataclasses

NAME = "fly"
HELP = "fly a scenario closed-loop: camera → SfM/stereo → map → sites → autonomy → MAVLink"


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="terrain and noise seed")
    p.add_argument("--config", help="YAML/TOML config file (strict; see lorna_geo.config)")
    p.add_argument("--fault", action="append", default=[],
                   help="inject a vehicle fault KIND@START[:DURATION][,value=V] (repeatable)")
    p.add_argument("--sun", nargs=2, type=float, metavar=("AZ", "EL"),
                   help="sun azimuth and elevation (deg), overriding the scenario's")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", required=True, help="scenario preset name or YAML file")
    p.add_argument("--connect", help="fly the autopilot at this MAVLink URL (e.g. tcp:127.0.0.1:5760) "
                   "in real time instead of the built-in lock-step vehicle")
    p.add_argument("--out", default=None, help="run folder (default runs/fly-SCENARIO)")
    add_common(p)


def run(args: argparse.Namespace) -> int:
    from lorna_geo.cli.progress import TerminalProgress
    from lorna_geo.config import load_config
    from lorna_geo.flight.vehicle import parse_fault
    from lorna_geo.pipeline.flight_report import summary_text, write_summary
    from lorna_geo.pipeline.runner import fly

    cfg = load_config(args.config)
    cfg = dataclasses.replace(cfg, seed=args.seed)
    out = args.out or f"runs/fly-{args.scenario}"
    faults = [parse_fault(f) for f in args.fault]
    result = fly(args.scenario, out, cfg, seed=args.seed, connect=args.connect, faults=faults,
                 sun=tuple(args.sun) if args.sun else None, progress=TerminalProgress("flight"))
    write_summary(out, result)
    print(summary_text(result))
    print(f"run folder: {out}")
    return 0 if result["landed"] else 1
