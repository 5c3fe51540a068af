"""Run the COLMAP-comparison benchmark (fountain-P11, ours vs pycolmap) and print it.

    .venv/bin/python tools/bench_colmap.py [--quick] [--width 1024] [--repeats 3] [--json F]
"""

from __future__ import annotations

import argparse
import json
import logging

from lorna_geo.bench.colmap import run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--json", default=None)
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    res = run(quick=a.quick, width=a.width, repeats=a.repeats)
    for k, v in res.items():
        print(f"{k}: {v:.6g}" if isinstance(v, float) else f"{k}: {v}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
