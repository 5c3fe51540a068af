"""The acceptance configuration of the sfm benchmark is the product's resolution-aware
choice (lorna_geo.sfm.resolution) plus the benchmark's own knowledge of its flights' drift."""

from __future__ import annotations

import dataclasses

import pytest

from lorna_geo.bench.sfm import acceptance_config
from lorna_geo.config import LornaConfig
from lorna_geo.core.camera import Camera
from lorna_geo.core.lander import Lander
from lorna_geo.sfm.resolution import (
    ROCK_RETENTION_P10,
    map_finest_m,
    resolve_config,
    roughness_margin_m,
)


def test_margin_from_retention_where_the_camera_resolves_the_limit() -> None:
    # a rock at the 0.10 m limit read at the retained share must land on the detector limit
    m = roughness_margin_m(0.10, gsd_m=0.06)
    assert 0.10 - m == pytest.approx(ROCK_RETENTION_P10 * 0.10)
    assert roughness_margin_m(0.10, gsd_m=0.2) == 0.0  # limit hazards below resolution


def test_acceptance_config_is_the_products_choice() -> None:
    base = LornaConfig()
    cfg, lander = acceptance_config(40, 30.0, 500.0)
    cam = Camera(640, 480, 500.0, 500.0, 319.5, 239.5)
    prod, prod_lander, _ = resolve_config(cam, 30.0, Lander(), base)
    assert cfg.sfm.dense == prod.sfm.dense and cfg.sfm.multiview == prod.sfm.multiview
    assert cfg.lsd == prod.lsd and lander == prod_lander
    # only the drift model and the map window are the benchmark's own
    assert cfg.sfm.keyframes.prior_model == "drift" and prod.sfm.keyframes.prior_model == "absolute"
    assert dataclasses.replace(cfg.sfm.keyframes, prior_model="absolute", drift_sigma_pos_m=0.02,
                               drift_sigma_yaw_deg=0.05, prior_sigma_pos_m=0.5,
                               prior_sigma_yaw_deg=1.0) == prod.sfm.keyframes
    assert cfg.sfm.dense.downscale == 2.0
    assert cfg.sfm.dense.sigma_d_px == pytest.approx(2.0 * base.sfm.dense.sigma_d_px)
    assert lander.roughness_margin_m == pytest.approx(roughness_margin_m(0.10, 0.06))
    rig, _ = acceptance_config(4, 5.0, 256.0, stereo=True)
    assert rig.sfm.dense == base.sfm.dense and not rig.sfm.multiview.enabled
    far_cfg, far = acceptance_config(60, 100.0, 500.0)
    assert far.roughness_margin_m == 0.0 and not far_cfg.sfm.multiview.enabled
    assert far_cfg.map.finest_resolution_m == pytest.approx(0.2)


def test_resolve_config_profiles_and_pins() -> None:
    cam = Camera(640, 480, 400.0, 400.0, 319.5, 239.5)
    base = LornaConfig()
    fast, fl, r = resolve_config(cam, 30.0, Lander(), base, "fast")
    assert fast == base and fl == Lander() and r.ground_pixel_m == pytest.approx(0.075)
    auto, al, r = resolve_config(cam, 30.0, Lander(), base, "auto", pinned={"sfm.dense.downscale"})
    assert auto.sfm.dense.downscale == 1.0 and "sfm.dense.downscale=1.0" in r.kept
    assert auto.sfm.multiview.enabled and al.roughness_margin_m == pytest.approx(0.065)
    assert r.resolved_width_m == pytest.approx(2.75 * 0.075)
    assert r.resolved_height_m == pytest.approx(0.5 * 2.75 * 0.075)
    # from 45 m no margin: a rock read at 35 % of its height trips the 0.1 m limit only
    # from 0.286 m tall (0.571 m wide): that, not 3 px, is what the prior counts up to
    _, far, r45 = resolve_config(cam, 45.0, Lander(), base)
    assert far.roughness_margin_m == 0.0
    # and the footprint plane's slope errs by ~9° per metre of ground pixel (RMS) without
    # the ×2 pairs: the detector stops two of those under the limit; with them, no margin
    assert far.slope_margin_deg == pytest.approx(2 * 9.0 * 45.0 / 400.0)
    assert r45.slope_margin_deg == far.slope_margin_deg and al.slope_margin_deg == 0.0
    assert "slope margin 2.0°" in "\n".join(r45.markdown())
    _, own_s, r_own = resolve_config(cam, 45.0, Lander(slope_margin_deg=1.0), base)
    assert own_s.slope_margin_deg == 1.0 and any("slope_margin" in k for k in r_own.kept)
    # keyframes with the ×2 pairs: ~16 pairs over each ground point of a long flight (its
    # footprint decides), every 0.05 × depth on a short (or unknown) one
    wide = Camera(960, 720, 400.0, 400.0, 479.5, 359.5)  # a footprint 1.5 times as long
    c, _, _ = resolve_config(wide, 30.0, Lander(), base, track_length_m=200.0)
    assert c.sfm.keyframes.keyframe_ratio == pytest.approx((54.0 - 12.0) / (16 * 30.0))
    assert c.sfm.keyframes.buffer_size == 6
    for track, want in ((None, 0.05), (16.5, 0.05), (43.5, 0.05), (200.0, 0.05)):
        c, _, _ = resolve_config(cam, 30.0, Lander(), base, track_length_m=track)
        assert c.sfm.keyframes.keyframe_ratio == pytest.approx(want, abs=2e-3), track
        assert c.sfm.keyframes.buffer_size == (12 if want < 0.075 else 6)
    _, high, _ = resolve_config(cam, 400.0, Lander(), base)
    assert high.slope_margin_deg == pytest.approx(5.0)  # at most half the slope limit
    assert r45.resolved_height_m == pytest.approx(0.1 / 0.35)
    assert r45.resolved_width_m == pytest.approx(0.2 / 0.35)
    # a lander that carries its own margin keeps it
    _, own, r = resolve_config(cam, 30.0, Lander(roughness_margin_m=0.02), base)
    assert own.roughness_margin_m == 0.02 and any("roughness_margin" in k for k in r.kept)
    with pytest.raises(Exception, match="profile"):
        resolve_config(cam, 30.0, Lander(), base, "turbo")
    for gsd, want in ((0.04, 0.1), (0.125, 0.1), (0.15, 0.2), (0.25, 0.2), (0.375, 0.4)):
        assert map_finest_m(gsd) == pytest.approx(want), gsd
