from __future__ import annotations

import pytest

from lorna_geo.core.errors import LornaError
from lorna_geo.pipeline.montecarlo import MonteCarloConfig, plan_trials, wilson_interval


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
