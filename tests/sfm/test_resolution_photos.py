"""The resolution-aware choice for a real photo survey (lorna_geo.sfm.resolution, photos=True):
the customary SGBM on the images as imported, no multi-view check or keyframe knobs, and a
map window over the whole survey within the cell budget; the config's own values win."""

from __future__ import annotations

import dataclasses

import pytest

from lorna_geo.config import LornaConfig
from lorna_geo.core.camera import Camera
from lorna_geo.core.lander import Lander
from lorna_geo.sfm.resolution import (
    MAX_MAP_CELLS,
    PHOTO_DENSE,
    PHOTO_RESOLVED_PX,
    _get,
    resolve_config,
)

CAM = Camera(1000, 562, 585.0, 585.0, 499.5, 280.5)  # brighton_beach at 1000 px


def test_photo_survey_takes_the_photo_dense_settings_and_no_multiview() -> None:
    base = LornaConfig()
    cfg, lander, r = resolve_config(CAM, 40.0, Lander(), base, photos=True, survey_span_m=84.0)
    for key, value in PHOTO_DENSE.items():
        assert _get(cfg, key) == value, key
    assert not cfg.sfm.multiview.enabled and not r.multiview
    assert cfg.lsd.resolved_px == PHOTO_RESOLVED_PX
    # the keyframe knobs of a video-rate flight are not touched
    assert cfg.sfm.keyframes == base.sfm.keyframes
    # the margins still follow the ground pixel (6.8 cm: under the 0.10 m limit)
    assert lander.roughness_margin_m == pytest.approx(0.065)
    assert lander.slope_margin_deg > 0
    # a video-rate flight with the same camera keeps the rendered-ground settings (1 × 1
    # block on ×2 images, multi-view check)
    video, _, rv = resolve_config(CAM, 40.0, Lander(), base)
    assert video.sfm.dense.block_size == 1 and video.sfm.dense.downscale == 2.0 and rv.multiview


def test_the_map_window_covers_the_survey_within_the_cell_budget() -> None:
    base = LornaConfig()
    gsd = 40.0 / CAM.focal_px
    cfg, _, r = resolve_config(CAM, 40.0, Lander(), base, photos=True, survey_span_m=84.0)
    assert cfg.map.size_m == pytest.approx(84.0 + 1000 * gsd)  # spread + one footprint
    assert cfg.map.finest_resolution_m == pytest.approx(0.1)
    assert r.map_size_m == cfg.map.size_m
    # a 900 m survey: the finest layer coarsens by powers of two to stay within budget
    big, _, rb = resolve_config(CAM, 40.0, Lander(), base, photos=True, survey_span_m=900.0)
    assert big.map.finest_resolution_m == pytest.approx(0.4)
    assert big.map.size_m / big.map.finest_resolution_m <= MAX_MAP_CELLS
    assert big.map.size_m / (big.map.finest_resolution_m / 2) > MAX_MAP_CELLS
    assert f"{big.map.size_m:.0f} m window" in rb.markdown()[1]
    # a small survey keeps the default window
    small, _, _ = resolve_config(CAM, 40.0, Lander(), base, photos=True, survey_span_m=5.0)
    assert small.map.size_m == base.map.size_m


def test_the_config_keeps_its_own_photo_knobs() -> None:
    base = LornaConfig()
    own = dataclasses.replace(base, sfm=dataclasses.replace(
        base.sfm, dense=dataclasses.replace(base.sfm.dense, block_size=7)))
    cfg, _, r = resolve_config(CAM, 40.0, Lander(), own, photos=True, survey_span_m=84.0,
                               pinned={"map.size_m"})
    assert cfg.sfm.dense.block_size == 7  # a value other than the default is the user's
    assert cfg.map.size_m == base.map.size_m  # a pinned key too
    assert any(k.startswith("map.size_m") for k in r.kept)
    fast, _, _ = resolve_config(CAM, 40.0, Lander(), base, "fast", photos=True, survey_span_m=84.0)
    assert fast == base


def test_the_width_that_would_resolve_the_limit_rock() -> None:
    """brighton at 1000 px (6.8 cm): the 0.2 m limit rock is 3 px, the photo dense step needs
    5 px (4 cm): 1710 px, rounded up to 1800; at 2000 px nothing to say. The report line
    names the import width, or that the camera cannot."""
    from lorna_geo.colmap.photoset import _width_hint

    _, _, r = resolve_config(CAM, 40.0, Lander(), LornaConfig(), photos=True, survey_span_m=84.0)
    assert r.limit_rock_width_m == pytest.approx(0.2) and r.resolved_px == PHOTO_RESOLVED_PX
    assert r.width_for_limit_rock() == 1800
    cam2 = Camera(2000, 1124, 1170.0, 1170.0, 999.5, 561.5)
    _, _, r2 = resolve_config(cam2, 40.0, Lander(), LornaConfig(), photos=True, survey_span_m=84.0)
    assert r2.width_for_limit_rock() is None
    assert _width_hint(r2.to_dict(), None) is None
    assert "--width 1800" in _width_hint(r.to_dict(), None)
    msg = _width_hint(r.to_dict(), {"metadata": {"a": {"width": 1280}}})
    assert "more than the 1280 px" in msg and "--width" not in msg
    assert _width_hint({"bad": 1}, None) is None


def test_full_size_photos_are_read_at_the_width_that_resolves_the_limit_rock() -> None:
    """brighton as taken (4000 px, f = 2340 px) from 40 m: the 0.2 m limit rock needs 4 cm
    ground pixels, 1710 px → 1800; every figure is then of the photos at 1800 px. From 10 m
    the SfM's 1000 px already resolve it (never narrower than them); from 200 m even
    4000 px do not: all of them, and the rock prior covers the rest."""
    from lorna_geo.sfm.resolution import PHOTO_MAX_DENSE_PX, photo_dense_width

    full = CAM.scaled(4.0)
    cfg, lander, r = resolve_config(full, 40.0, Lander(), LornaConfig(), photos=True,
                                    survey_span_m=84.0, photo_min_width_px=1000)
    assert cfg.sfm.dense.downscale == pytest.approx(1800 / 4000)
    assert r.image_px == (1800, round(2248 * 0.45))
    assert r.ground_pixel_m == pytest.approx(40.0 / (full.focal_px * 0.45), rel=1e-3)
    assert r.ground_pixel_m <= r.limit_rock_width_m / PHOTO_RESOLVED_PX
    assert r.width_for_limit_rock() is None
    assert "read at 1800 px" in r.dense
    assert cfg.lsd.altitude_cell_ratio == pytest.approx(1.0 / (full.focal_px * 0.45), rel=1e-3)
    assert photo_dense_width(full, 10.0, 0.2, min_width_px=1000) == 1000
    assert photo_dense_width(full, 200.0, 0.2, min_width_px=1000) == min(4000, PHOTO_MAX_DENSE_PX)
    low, _, rl = resolve_config(full, 200.0, Lander(), LornaConfig(), photos=True,
                                survey_span_m=84.0, photo_min_width_px=1000)
    assert low.sfm.dense.downscale == 1.0 and rl.width_for_limit_rock() > 4000
    # the user's downscale is kept, and its figures follow it
    own = dataclasses.replace(LornaConfig(), sfm=dataclasses.replace(
        LornaConfig().sfm, dense=dataclasses.replace(LornaConfig().sfm.dense, downscale=0.25)))
    mine, _, rm = resolve_config(full, 40.0, Lander(), own, photos=True, survey_span_m=84.0)
    assert mine.sfm.dense.downscale == 0.25 and rm.image_px[0] == 1000
    # profile fast: today's settings, figures at the SfM's width
    fast, _, rf = resolve_config(full, 40.0, Lander(), LornaConfig(), "fast", photos=True,
                                 survey_span_m=84.0, photo_min_width_px=1000)
    assert fast == LornaConfig() and rf.image_px[0] == 1000
