"""Benchmark of the sfm stage (``lorna_geo.bench.sfm``); ``--accept`` runs the issue's
accuracy flights (jezero at 30 m and 100 m with drifting priors, the stereo rig at 5 m);
``--profile-cost DATASET`` the issue's cost figure, reconstruct with profile auto against
profile fast (:func:`lorna_geo.bench.sfm.profile_cost`)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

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
    p.add_argument("--mv-retention", metavar="DIR",
                   help="multi-view rock-height retention on the 30 m runs of an --accept DIR "
                        "(run_30m_sN with frames_refined.csv, jezero_30m_sN) for --seeds")
    p.add_argument("--mv-speed", metavar="DIR",
                   help="time the site detection with and without the multi-view check on "
                        "the 30 m runs of an --accept DIR for --seeds")
    p.add_argument("--profile-cost", metavar="DATASET",
                   help="time reconstruct of DATASET with profile auto against profile fast "
                        "(interleaved in this process, medians of --repeats)")
    p.add_argument("--repeats", type=int, default=5, help="rounds of --profile-cost")
    p.add_argument("--out", default="runs/profile_cost",
                   help="run folders of --profile-cost (OUT/fast, OUT/auto)")
    p.add_argument("--json", help="also write the figures to this file")
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(name)s: %(message)s")
    if a.profile_cost:
        res = sfm.profile_cost(a.profile_cost, a.out, a.repeats)
    elif a.mv_retention:
        mvc = sfm.acceptance_config(40, 30.0, 500.0)[0].sfm.multiview
        per = {s: sfm.multiview_retention(Path(a.mv_retention) / f"run_30m_s{s}",
                                          Path(a.mv_retention) / f"jezero_30m_s{s}", mvc)
               for s in a.seeds}
        mv = np.concatenate([r["ratios"] for r in per.values() if r])
        mp = np.concatenate([r["map_ratios"] for r in per.values() if r])
        res = {"pooled": {"n_rocks": len(mv), "multiview_p10": float(np.percentile(mv, 10)),
                          "multiview_median": float(np.median(mv)),
                          "map_p10": float(np.percentile(mp, 10)), "map_median": float(np.median(mp))},
               "per_seed": {s: {k: v for k, v in r.items() if not k.endswith("ratios")}
                            for s, r in per.items()}}
    elif a.mv_speed:
        cfg, lander = sfm.acceptance_config(40, 30.0, 500.0)
        res = {s: sfm.multiview_check_speed(Path(a.mv_speed) / f"run_30m_s{s}",
                                            Path(a.mv_speed) / f"jezero_30m_s{s}",
                                            cfg.sfm.multiview, lander, cfg.lsd)
               for s in a.seeds}
    elif a.retention:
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
