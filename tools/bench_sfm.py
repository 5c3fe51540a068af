"""Benchmark of the sfm stage (``lorna_geo.bench.sfm``); ``--accept`` runs the issue's
accuracy flights (jezero at 30 m and 100 m with drifting priors, the stereo rig at 5 m)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lorna_geo.bench import sfm  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--accept", metavar="DIR", help="run the acceptance flights into DIR")
    p.add_argument("--seeds", type=int, nargs="+", default=[1])
    p.add_argument("--altitudes", type=float, nargs="+", default=[30.0, 100.0])
    p.add_argument("--no-rangefinder", action="store_true",
                   help="--accept without the range finder's returns (camera and priors only)")
    p.add_argument("--retention", metavar="DATASET", nargs="+",
                   help="dense-step rock-height retention (true poses, acceptance dense "
                        "settings) of these simulated 30 m datasets")
    p.add_argument("--retention-heights", type=float, nargs=2, default=[0.1, 0.3],
                   metavar=("LO", "HI"), help="rock heights (m) of --retention")
    p.add_argument("--retention-bins", type=float, nargs="*", default=[],
                   help="--retention also per rock diameter bin (edges in ground pixels)")
    p.add_argument("--json", help="also write the figures to this file")
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(name)s: %(message)s")
    if a.retention:
        acc = sfm.acceptance_config(40, 30.0, 500.0)[0].sfm  # its dense settings and pairs
        res = {d: sfm.dense_rock_retention(d, acc.dense, acc.keyframes.pair_target_ratio,
                                           n_pairs=6, heights_m=tuple(a.retention_heights),
                                           size_bins_px=tuple(a.retention_bins))
               for d in a.retention}
    else:
        res = (sfm.acceptance(a.accept, tuple(a.altitudes), tuple(a.seeds),
                              rangefinder=not a.no_rangefinder) if a.accept
               else sfm.run(quick=a.quick))
    text = json.dumps(res, indent=2, default=float)
    print(text)
    if a.json:
        Path(a.json).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
