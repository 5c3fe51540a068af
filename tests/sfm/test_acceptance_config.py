"""The acceptance configuration of the sfm benchmark (lorna_geo.bench.sfm): opt-in only,
nothing of it leaks into the defaults the stereo rig and the closed loop use."""

from __future__ import annotations

import pytest

from lorna_geo.bench.sfm import ROCK_RETENTION_P10, acceptance_config, roughness_margin_m
from lorna_geo.config import LornaConfig


def test_margin_from_retention_where_the_camera_resolves_the_limit() -> None:
    # a rock at the 0.10 m limit read at the retained share must land on the detector limit
    m = roughness_margin_m(0.10, gsd_m=0.06)
    assert 0.10 - m == pytest.approx(ROCK_RETENTION_P10 * 0.10)
    assert roughness_margin_m(0.10, gsd_m=0.2) == 0.0  # limit hazards below resolution


def test_acceptance_config_is_opt_in() -> None:
    base = LornaConfig()
    cfg, lander = acceptance_config(40, 30.0, 500.0)
    assert cfg.sfm.dense.downscale == 2.0
    assert cfg.sfm.dense.sigma_d_px == pytest.approx(2.0 * base.sfm.dense.sigma_d_px)
    assert lander.roughness_margin_m == pytest.approx(roughness_margin_m(0.10, 0.06))
    rig, rig_lander = acceptance_config(4, 5.0, 256.0, stereo=True)
    assert rig.sfm.dense == base.sfm.dense  # the rig keeps the default dense settings
    # the defaults themselves are untouched
    assert LornaConfig().sfm == base.sfm and base.sfm.dense.downscale == 1.0
    assert base.sfm.keyframes.pair_target_ratio == 0.25
    far_cfg, far = acceptance_config(60, 100.0, 500.0)
    assert far.roughness_margin_m == 0.0
    # the multi-view site check goes with the margin: on at 30 m, off at 100 m and on the rig
    assert cfg.sfm.multiview.enabled and not base.sfm.multiview.enabled
    assert not far_cfg.sfm.multiview.enabled and not rig.sfm.multiview.enabled
    assert cfg.sfm.multiview.retention == base.sfm.multiview.retention
