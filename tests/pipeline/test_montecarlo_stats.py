from __future__ import annotations

import pytest

from lorna_geo.core.errors import ConfigError, LornaError
from lorna_geo.pipeline.montecarlo import (
    MonteCarloConfig,
    _save_trial,
    check_plan,
    plan_trials,
    summarize,
    wilson_interval,
    with_lander_scenario,
)
from lorna_geo.sim.scenarios import load_scenario


def test_wilson_interval_known_values():
    # Reference values (Wilson 1927; e.g. statsmodels proportion_confint method="wilson").
    lo, hi = wilson_interval(98, 100)
    assert lo == pytest.approx(0.92995, abs=1e-4) and hi == pytest.approx(0.99450, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.27753, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_plan_is_deterministic_and_prefix_stable():
    cfg = MonteCarloConfig(seed=7)
    a, b = plan_trials(12, cfg), plan_trials(30, cfg)
    assert a == b[:12]
    assert {s.scenario for s in a} == {"jezero", "rocky", "cratered"}
    assert len({s.seed for s in b}) == 30
    assert plan_trials(5, MonteCarloConfig(seed=8)) != plan_trials(5, cfg)
    with pytest.raises(LornaError, match="at least 1"):
        plan_trials(0, cfg)


def test_plan_crosses_scenarios_with_landers_and_keeps_the_default_plan():
    base = MonteCarloConfig(seed=7)
    both = MonteCarloConfig(seed=7, scenarios=("jpl_challenge", "hirise"), landers=("jpl2015", "default"))
    specs = plan_trials(8, both)
    # every scenario meets every lander, in a fixed order
    assert [(s.scenario, s.lander) for s in specs[:4]] == [
        ("jpl_challenge", "jpl2015"), ("hirise", "jpl2015"),
        ("jpl_challenge", "default"), ("hirise", "default")]
    # the lander is drawn from no random stream: the default plan is the one it was
    assert all(s.lander is None for s in plan_trials(12, base))
    assert [s.seed for s in plan_trials(8, base)] == [s.seed for s in specs]


def test_check_plan_names_the_unknown_scenario_or_lander():
    check_plan(MonteCarloConfig(scenarios=("jpl_challenge_s4", "hirise", "jezero"),
                                landers=("jpl2015", None)))
    with pytest.raises(ConfigError, match="no_such_place"):
        check_plan(MonteCarloConfig(scenarios=("jezero", "no_such_place")))
    with pytest.raises(ConfigError, match="no_such_lander"):
        check_plan(MonteCarloConfig(landers=("no_such_lander",)))
    with pytest.raises(LornaError, match="at least one lander"):
        check_plan(MonteCarloConfig(landers=()))


def test_lander_scenario_file_flies_the_same_scenario_with_the_lander(tmp_path):
    spec = plan_trials(1, MonteCarloConfig(scenarios=("jpl_challenge",), landers=("default",)))[0]
    out = with_lander_scenario(spec, tmp_path)
    scn, orig = load_scenario(out.scenario), load_scenario("jpl_challenge")
    assert orig.lander == "jpl2015" and scn.lander == "default"
    assert scn.name == "jpl_challenge" and scn.dem_path == orig.dem_path and scn.terrain == orig.terrain
    assert out.seed == spec.seed and out.index == spec.index


def _result(outcome: str, safe: bool | None, discarded: int, lander: str) -> dict:
    landed = outcome.startswith("landed")
    return {"landed": landed, "safe_in_ground_truth": safe, "outcome": outcome,
            "sites_discarded": discarded, "flight_seconds": 100.0, "wall_seconds": 10.0,
            "miss_distance_m": 0.05, "position": [0.0, 0.0, 0.0], "lander": lander}


def test_summary_counts_verified_landings_discards_and_emergency_safety(tmp_path):
    cfg = MonteCarloConfig(seed=3, scenarios=("jpl_challenge", "hirise"), landers=("jpl2015", "default"))
    specs = plan_trials(6, cfg)
    results = [_result("landed", True, 0, "jpl2015"),                # jpl_challenge / jpl2015
               _result("landed (emergency)", False, 21, "jpl2015"),  # hirise / jpl2015: on a hazard
               _result("landed", True, 2, "default"),                # jpl_challenge / default
               _result("landed (emergency)", True, 5, "default"),    # hirise / default: safe
               _result("landed", True, 1, "jpl2015"),                # jpl_challenge / jpl2015
               _result("timed out", None, 3, "jpl2015")]             # hirise / jpl2015: no landing
    for s, r in zip(specs, results, strict=True):
        _save_trial(tmp_path, s, r)
    summ = summarize(tmp_path, specs)
    assert summ["verified_landings"] == 3 and summ["verified_rate"] == pytest.approx(0.5)
    assert summ["emergency"] == {"landings": 2, "safe": 1, "on_hazard": 1}
    # discards per landing: over the 5 landings only (0, 21, 2, 5, 1)
    assert summ["discards_per_landing"]["median"] == 2.0
    assert summ["discards_per_landing"]["max"] == 21.0
    groups = {(g["scenario"], g["lander"]): g for g in summ["per_scenario_lander"]}
    g = groups[("hirise", "jpl2015")]
    assert (g["trials"], g["verified"], g["emergency_on_hazard"], g["not_landed"]) == (2, 0, 1, 1)
    assert groups[("jpl_challenge", "jpl2015")]["median_discards"] == 0.5
    md = (tmp_path / "summary.md").read_text()
    assert "landed on a verified site: 3/6 = 50.0 %" in md
    assert "emergency landings: 2 (1 safe in ground truth, 1 on a hazard)" in md
    assert "| hirise | default | 1 | 1 | 0 (0 %) | 5.0 | 1 / 0 | 0 | 0 |" in md
    rows = (tmp_path / "results.csv").read_text().splitlines()
    assert rows[0].split(",")[3] == "lander" and len(rows) == 7
    assert (tmp_path / "montecarlo.png").stat().st_size > 0


def test_summary_adds_up_the_flights_stage_seconds(tmp_path):
    """summary.json's stage_seconds: each stage summed over the trials that report one,
    largest first; summary.md gives the shares of their total."""
    specs = plan_trials(3, MonteCarloConfig(seed=5))
    stages = [{"render": 3.0, "sfm": 1.0, "vehicle": 0.5}, {"render": 2.0, "sfm": 3.5}, None]
    for s, st in zip(specs, stages, strict=True):
        r = _result("landed", True, 0, "default")
        if st is not None:  # a trial file written before stage_seconds existed has none
            r["stage_seconds"] = st
        _save_trial(tmp_path, s, r)
    summ = summarize(tmp_path, specs)
    assert summ["stage_seconds"] == {"render": 5.0, "sfm": 4.5, "vehicle": 0.5}
    assert list(summ["stage_seconds"]) == ["render", "sfm", "vehicle"]
    md = (tmp_path / "summary.md").read_text()
    assert "render 5.0 s (50 %), sfm 4.5 s (45 %), vehicle 0.5 s (5 %)" in md
