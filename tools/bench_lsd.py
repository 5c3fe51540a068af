#!/usr/bin/env python
"""Landing-site detection benchmark (lorna_geo.bench.lsd): CPU ms per full detection on
1000×1000 simulator maps beside the brute-force exact reference (and the cells where their
landing maps differ), and on the challenge DEMs; medians of 7 repeats, one thread.

    .venv/bin/python tools/bench_lsd.py [--quick]
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

# One core: BLAS / OpenMP pools must be sized before numpy and Open3D load.
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lorna_geo.bench.lsd import run  # noqa: E402

if __name__ == "__main__":
    res = run(quick="--quick" in sys.argv)
    for k, v in res.items():
        print(f"{k}: {v:.6g}" if isinstance(v, float) else f"{k}: {v}")
