"""``lorna-geo simulate --scenario NAME --out DIR``: fly a simulated scenario and write a
dataset in the contract (DESIGN §4) with ``ground_truth/``."""

from __future__ import annotations

import argparse
import dataclasses
import time

from lorna_geo.cli.progress import TerminalProgress
from lorna_geo.config import load_config
from lorna_geo.core.errors import LornaError
from lorna_geo.core.run import prepare_run_dir
from lorna_geo.sim.scenarios import load_scenario, scenario_names, simulate

NAME = "simulate"
HELP = "render a simulated flight over a Mars terrain into a dataset with ground truth"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default=None,
                   help=f"preset ({', '.join(scenario_names())}) or a scenario .yaml "
                        "(default: sim.scenario of the config, jezero)")
    p.add_argument("--out", default=None, help="dataset folder to write (required unless --list)")
    p.add_argument("--list", action="store_true", help="list the scenario presets and exit")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: config seed)")
    p.add_argument("--frames", type=int, default=None, help="number of frames (overrides)")
    p.add_argument("--altitude", type=float, default=None,
                   help="flight altitude above the terrain, m (overrides)")
    p.add_argument("--focal-px", type=float, default=None,
                   help="the camera's focal length in pixels (default: the scenario's camera, "
                        "f = 500 px)")
    p.add_argument("--image-size", default=None, metavar="WxH",
                   help="the camera's image size, e.g. 1024x768 (default: 640x480)")
    p.add_argument("--distortion", default=None, metavar="K1,K2,P1,P2",
                   help="the camera's lens distortion (OpenCV radial-tangential), e.g. "
                        "--distortion=-0.25,0.08,0,0 (with '=': the value starts with a "
                        "minus; default: an ideal pinhole)")
    p.add_argument("--config", default=None, help="lorna_geo config .yaml/.toml")
    p.add_argument("--no-depth", action="store_true", help="do not write true depth maps")
    p.add_argument("--rangefinder", action="store_true",
                   help="also fly the scenario's laser range finder (writes rangefinder.csv: "
                        "the metric scale reconstruct's bundle adjustment uses)")


def run(args: argparse.Namespace) -> int:
    if args.list:
        for name in scenario_names():
            print(f"{name:16s} {load_scenario(name).description}")
        return 0
    if not args.out:
        raise LornaError("--out DIR is required (the dataset folder to write)")
    over: dict = {"sim": {}}
    if args.scenario is not None:
        over["sim"]["scenario"] = args.scenario
    if args.frames is not None:
        over["sim"]["n_frames"] = args.frames
    if args.altitude is not None:
        over["sim"]["altitude_m"] = args.altitude
    if args.no_depth:
        over["sim"]["write_depth"] = False
    if args.rangefinder:
        over["sim"]["rangefinder"] = True
    if args.seed is not None:
        over["seed"] = args.seed
    config = load_config(args.config, over)
    cam: dict = {}
    if args.focal_px is not None:
        cam["focal_px"] = args.focal_px
    if args.image_size is not None:
        try:
            w, h = (int(v) for v in args.image_size.lower().split("x"))
        except ValueError:
            raise LornaError(f"--image-size {args.image_size!r}: expected WIDTHxHEIGHT in "
                             "pixels, e.g. 640x480") from None
        cam.update(image_width=w, image_height=h)
    if args.distortion is not None:
        try:
            k = [float(v) for v in args.distortion.split(",")]
        except ValueError:
            k = []
        if len(k) != 4:
            raise LornaError(f"--distortion {args.distortion!r}: expected four numbers "
                             "K1,K2,P1,P2, e.g. -0.25,0.08,0,0")
        cam["distortion"] = k
    scn = load_scenario(config.sim.scenario, overrides=cam or None)
    if config.sim.rangefinder:
        scn = dataclasses.replace(scn, rangefinder=dataclasses.replace(scn.rangefinder, enabled=True))
    out = prepare_run_dir(args.out, config)
    t0 = time.perf_counter()
    simulate(scn, out, seed=config.seed, progress=TerminalProgress(f"simulating {scn.name}"),
             n_frames=config.sim.n_frames, altitude_m=config.sim.altitude_m,
             write_depth=config.sim.write_depth)
    print(f"{out}: scenario {scn.name}, seed {config.seed}, "
          + ("with range finder, " if scn.rangefinder.enabled else "")
          + f"{time.perf_counter() - t0:.1f} s")
    return 0
