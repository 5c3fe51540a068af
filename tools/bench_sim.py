"""Simulator benchmark: ``python tools/bench_sim.py [--quick]`` (same as ``lorna-geo bench sim``)."""

from __future__ import annotations

import sys

from lorna_geo.bench.sim import run

if __name__ == "__main__":
    for k, v in run(quick="--quick" in sys.argv).items():
        print(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}")
