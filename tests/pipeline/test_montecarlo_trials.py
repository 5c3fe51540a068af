"""Full-size Monte Carlo trials that once went wrong, flown again as the plan flies them
(lock-step, full terrain and images, the plan's 40 m cruise): each must land on a site
the stereo rig verified, safe in ground truth.

Both are from ``lorna-geo montecarlo --trials 30 --seed 1``; at c259bb4 both ended in
emergency landings after a cruise that handed over no site, the rocky one on a hazard: the
cruise map's roughness margin (6.5 cm of the 0.10 m limit at 8 cm pixels) left no cell
under the limit (fixed in bc98ad8). One trial costs 15-30 s of CPU."""

from __future__ import annotations

import pytest

from lorna_geo.pipeline.montecarlo import TrialSpec, run_trial

TRIALS = {
    # trial 0: no fault
    "jezero": TrialSpec(index=0, seed=74845286, scenario="jezero", pose_noise_scale=1.4486494471372438,
                        sun_azimuth_deg=112.25932272377476, sun_elevation_deg=44.049690203765905,
                        start_offset_m=(0.23643249400513433, 9.009273926518706), fault=None),
    # trial 7: commands delayed
    "rocky": TrialSpec(index=7, seed=1192200066, scenario="rocky", pose_noise_scale=0.8434768951758227,
                       sun_azimuth_deg=313.82238791118175, sun_elevation_deg=36.90849017235533,
                       start_offset_m=(-2.806464681505048, 2.3309273157079673), fault="command_delay"),
}


@pytest.mark.parametrize("name", sorted(TRIALS))
def test_trial_lands_on_a_verified_site_safe_in_truth(name: str) -> None:
    r = run_trial(TRIALS[name], {"threads": 1})
    assert r["took_off"] and r["landed"] and r["disarmed"]
    # "landed": on a site the rig verified; "landed (emergency)" is the failure looked for
    assert r["outcome"] == "landed", r["outcome"]
    assert r["safe_in_ground_truth"] is True
    # a handful of discards over rocky ground (2 and 4 here); dozens mean the cruise's
    # candidates have lost their worth
    assert r["sites_discarded"] <= 8
    # touchdown within the verified site's landing margin
    assert r["miss_distance_m"] < 0.3
