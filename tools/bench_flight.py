#!/usr/bin/env python
"""Flight benchmark (lorna_geo.bench.flight): COMMAND_LONG → ACK round trip on loopback
beside a bare UDP echo, and the simulated vehicle's step rate at speed-up 10 beside its
lock-step maximum.

    .venv/bin/python tools/bench_flight.py [--quick]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lorna_geo.bench.flight import run  # noqa: E402

if __name__ == "__main__":
    res = run(quick="--quick" in sys.argv)
    for k, v in res.items():
        print(f"{k}: {v:.6g}" if isinstance(v, float) else f"{k}: {v}")
