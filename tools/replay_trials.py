#!/usr/bin/env python
"""Fly chosen trials of a Monte Carlo plan again, one at a time in this process (after the
workers' warm-up), optionally keeping each trial's full run folder: to investigate a trial
of a run, or to time it alone. Flights are deterministic, so a trial lands where it did in
the run (same code and libraries).

    .venv/bin/python tools/replay_trials.py --trials 4,53 [--out DIR] [--threads N] [--seed S]

Prints one JSON line a trial: outcome, touchdown, safe in ground truth, flight, wall and
CPU seconds, and both real-time factors. With ``--out`` the run folders (report.json with
the verifications, final checks, emergency looks and fall-backs, each with its true
position) are kept in DIR/trial_NNNN.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lorna_geo.pipeline.montecarlo import MonteCarloConfig, plan_trials, run_trial  # noqa: E402
from lorna_geo.pipeline.warmup import restore_malloc_thresholds, warm_up  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", required=True, help="comma-separated trial indices, e.g. 4,53")
    ap.add_argument("--out", help="keep each trial's run folder in this directory")
    ap.add_argument("--threads", type=int, default=0, help="threads of a flight (0 = all cores)")
    ap.add_argument("--seed", type=int, default=MonteCarloConfig().seed, help="the plan's seed")
    a = ap.parse_args()
    try:
        idx = [int(s) for s in a.trials.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--trials must be comma-separated integers, got {a.trials!r}")
    if not idx or min(idx) < 0:
        ap.error("--trials needs at least one index >= 0")
    specs = plan_trials(max(idx) + 1, MonteCarloConfig(seed=a.seed))
    restore_malloc_thresholds()  # as a Monte Carlo worker does
    warm_up()
    opts: dict[str, object] = {"threads": a.threads}
    if a.out:
        opts["out_dir"] = a.out
    for k in idx:
        r = run_trial(specs[k], opts)
        fs, ws, cs = r["flight_seconds"], r["wall_seconds"], r["cpu_seconds"]
        print(json.dumps({"trial": k, "scenario": specs[k].scenario, "fault": specs[k].fault,
                          "outcome": r["outcome"], "position": r["position"],
                          "safe_in_ground_truth": r["safe_in_ground_truth"],
                          "sites_discarded": r["sites_discarded"], "flight_s": fs, "wall_s": ws,
                          "cpu_s": cs, "rtf_wall": fs / ws, "rtf_cpu": fs / cs}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
