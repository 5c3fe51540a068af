#!/usr/bin/env python
"""Map benchmark (lorna_geo.bench.map): fused points/s vs a per-point Python loop, memory.

    .venv/bin/python tools/bench_map.py [--quick]
"""

from __future__ import annotations

import sys

from lorna_geo.bench.map import run

if __name__ == "__main__":
    res = run(quick="--quick" in sys.argv)
    for k, v in res.items():
        print(f"{k}: {v:.6g}" if isinstance(v, float) else f"{k}: {v}")
