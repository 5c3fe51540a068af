#!/usr/bin/env python
"""Site precision and safe-area recall of ``detect_sites`` on the TRUE DEMs of the
simulator scenarios, scored against the simulator's exact ground truth
(``lorna_geo.sim.ground_truth.hazard_maps``) for each scenario's lander.

    .venv/bin/python tools/lsd_sim_table.py [--scenarios jezero rocky cratered slope]
        [--seeds 20] [--size 150] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lorna_geo.bench.lsd import sim_table  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", default=["jezero", "rocky", "cratered", "slope"])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--size", type=float, default=None, help="terrain side (m); default the scenario's")
    ap.add_argument("--json", dest="json_out", default=None)
    args = ap.parse_args()
    rows = sim_table(args.scenarios, range(args.seeds), args.size, progress=True)
    hdr = (f"{'scenario':<10} {'seeds':>5} {'sites':>6} {'precision':>9} {'recall':>7} "
           f"{'min recall':>10} {'true safe':>9} {'det ms':>7}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['scenario']:<10} {r['seeds']:>5} {r['sites']:>6} {r['site_precision']:9.4f} "
              f"{r['safe_area_recall']:7.4f} {r['min_recall']:10.4f} {r['true_safe_fraction']:9.3f} "
              f"{1e3 * r['median_detect_s']:7.0f}")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
