from __future__ import annotations

import math

import numpy as np
import pytest

from lorna_geo.core.dem import Dem
from lorna_geo.core.landing_site import LandingSite
from lorna_geo.lsd.scoring import challenge_scores, safe_area_recall, site_precision


def _site(x, y):
    return LandingSite((x, y, 0.0), 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0, 0.0, 0.0)


def test_site_precision_and_tolerance():
    safe = np.zeros((10, 10), bool)
    safe[2:8, 2:8] = True
    truth = Dem(np.zeros((10, 10)), 0, 0, 1.0, safe=safe)
    sites = [_site(4.5, 4.5), _site(2.5, 2.5), _site(0.5, 0.5), _site(50, 50)]
    assert site_precision(sites, truth) == 0.5
    assert site_precision(sites, truth, tolerance_m=1.0) == 0.25
    assert math.isnan(site_precision([], truth))


def test_safe_area_recall_same_and_other_grid():
    safe = np.zeros((10, 10), bool)
    safe[:5] = True
    truth = Dem(np.zeros((10, 10)), 0, 0, 1.0, safe=safe)
    det = np.zeros((10, 10), bool)
    det[:2] = True
    assert safe_area_recall(det, truth) == pytest.approx(0.4)
    half = np.repeat([[True], [False], [False], [False], [False]], 5, 1)
    coarse = Dem(np.zeros((5, 5)), 0, 0, 2.0, safe=half)
    assert safe_area_recall(coarse, truth) == pytest.approx(0.4)
    with pytest.raises(ValueError):
        safe_area_recall(np.zeros((3, 3), bool), truth)


def test_challenge_scores():
    truth = np.array([[1, 1, 0, 0]], bool)
    safe = np.array([[1, 0, 1, 0]], bool)
    s = challenge_scores(safe, truth)
    assert s["accuracy"] == 0.5 and s["safe_precision"] == 0.5 and s["safe_recall"] == 0.5
    assert s["safe_f1"] == pytest.approx(0.5)
