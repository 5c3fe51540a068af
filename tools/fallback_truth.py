#!/usr/bin/env python
"""How the rig's close looks of a flight read against the truth: every distinct fall-back
spot of a kept run folder (``fly --out``, ``tools/replay_trials.py --out``), its read
touchdown roughness beside the true hazard map at its true position, and the share truly
safe per band of the read value.

    .venv/bin/python tools/fallback_truth.py RUN [--radius 0.15]

The true roughness is the highest of the brute-force roughness map within ``--radius`` m of
the spot's true position; "safe" means every cell there is safe.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lorna_geo.core.dem import Dem  # noqa: E402
from lorna_geo.core.lander import load_lander  # noqa: E402
from lorna_geo.sim.ground_truth import hazard_maps  # noqa: E402

BANDS = ((0.0, 0.06), (0.06, 0.07), (0.07, np.inf))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--radius", type=float, default=0.15)
    a = ap.parse_args()
    gt, rep = a.run / "ground_truth" / "dem.npz", a.run / "report.json"
    for p in (gt, rep):
        if not p.is_file():
            ap.error(f"{p} is missing: RUN must be a kept run folder (fly --out)")
    d = Dem.load_npz(gt)
    report = json.loads(rep.read_text())
    hz = hazard_maps(Dem(d.height, d.x0, d.y0, d.resolution), load_lander(report.get("landing", {}).get(
        "lander", "default")))
    k = int(np.ceil(a.radius / d.resolution))
    ii, jj = np.mgrid[-k:k + 1, -k:k + 1]
    disk = np.hypot(ii, jj) * d.resolution <= a.radius

    def truth(x: float, y: float) -> tuple[float, bool]:
        i, j = int((y - d.y0) / d.resolution), int((x - d.x0) / d.resolution)
        if not (k <= i < d.shape[0] - k and k <= j < d.shape[1] - k):
            return float("nan"), False
        r = hz.roughness_m[i - k:i + k + 1, j - k:j + k + 1][disk]
        s = hz.safe[i - k:i + k + 1, j - k:j + k + 1][disk]
        return float(r.max()), bool(s.all())

    rows, seen = [], set()
    for f in report.get("fallbacks", []):
        key = (round(f["spot"][0], 2), round(f["spot"][1], 2))
        if key in seen:
            continue
        seen.add(key)
        rows.append((f["purpose"], float(f["read_m"]), *truth(*f["true_xy"]), float(f["t"])))
    rows.sort(key=lambda r: r[1])
    print("purpose    read_m  true_m  safe   t_s")
    for p, read, tr, safe, t in rows:
        print(f"{p:9s}  {read:.3f}   {tr:.3f}   {str(safe):5s}  {t:.0f}")
    for lo, hi in BANDS:
        sub = [r for r in rows if lo <= r[1] < hi]
        print(f"read in [{lo:.2f}, {hi:.2f}): {len(sub)} spots, {sum(r[3] for r in sub)} truly safe")
    return 0


if __name__ == "__main__":
    sys.exit(main())
