import json

import pytest

from lorna_geo.core.landing_site import LandingSite, load_sites, save_sites, sites_from_json

SITE = LandingSite((1.0, 2.0, -0.5), 3.2, 0.04, 2.5, 0.02, 0.3, 0.97, 3, 30.0, 12.5)


def test_json_round_trip(tmp_path):
    p = tmp_path / "sites.json"
    save_sites(p, [SITE, SITE])
    data = json.loads(p.read_text())
    assert data["frame"] == "enu"
    assert set(data["sites"][0]) == {
        "position", "size_m", "roughness_m", "slope_deg", "uncertainty_m",
        "obstacle_altitude_m", "p_safe", "layer", "detection_altitude_m", "timestamp"}
    assert load_sites(p) == [SITE, SITE]


def test_bad_sites_are_rejected():
    with pytest.raises(ValueError, match="p_safe"):
        LandingSite((0, 0, 0), 1, 0, 0, 0, 0, 1.5, 0, 0, 0)
    with pytest.raises(ValueError, match="position"):
        LandingSite((0, float("nan"), 0), 1, 0, 0, 0, 0, 0.5, 0, 0, 0)
    d = SITE.to_dict()
    del d["p_safe"]
    with pytest.raises(ValueError, match="missing field"):
        LandingSite.from_dict(d)
    with pytest.raises(ValueError, match="frame"):
        sites_from_json('{"frame": "ned", "sites": []}')
