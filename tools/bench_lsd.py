#!/usr/bin/env python
"""Landing-site detection benchmark (lorna_geo.bench.lsd): ms per full detection on
1000×1000 maps beside the brute-force exact reference, and on the challenge DEMs.

    .venv/bin/python tools/bench_lsd.py [--quick]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lorna_geo.bench.lsd import run  # noqa: E402

if __name__ == "__main__":
    res = run(quick="--quick" in sys.argv)
    for k, v in res.items():
        print(f"{k}: {v:.6g}" if isinstance(v, float) else f"{k}: {v}")
