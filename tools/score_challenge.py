#!/usr/bin/env python
"""Score the detector on the 2015 JPL/UIUC challenge sets against ``invHazard`` and print
a table beside pydem's published figures (../shared/data/README.md).

    .venv/bin/python tools/score_challenge.py [--lander jpl2015] [--repeats 5] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lorna_geo.bench.lsd import challenge_table  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lander", default="jpl2015")
    ap.add_argument("--repeats", type=int, default=5, help="timing repeats (median)")
    ap.add_argument("--json", dest="json_out", default=None)
    ap.add_argument("--data", default=None, help="jpl_hazard_2015 folder (default ../shared/data/...)")
    args = ap.parse_args()
    rows = challenge_table(args.lander, args.repeats, args.data)
    hdr = f"{'set':<20} {'method':<10} {'acc':>7} {'P_safe':>7} {'R_safe':>7} {'F1_safe':>7} {'time s':>8}"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        t = f"{r['time_s']:8.3f}" if r.get("time_s") is not None else f"{'1.6-2.0':>8}"
        print(f"{r['set']:<20} {r['method']:<10} {r['accuracy']:7.4f} {r['safe_precision']:7.4f} "
              f"{r['safe_recall']:7.4f} {r['safe_f1']:7.4f} {t}")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
