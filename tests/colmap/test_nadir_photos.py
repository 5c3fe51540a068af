"""Real nadir photos (brighton_beach subset): EXIF/XMP priors whose gimbal yaw is flipped on
the return leg are corrected from the image geometry, then BA, dense map and sites."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from lorna_geo.colmap.compare import is_nadir
from lorna_geo.colmap.nadir import nadir_map_and_sites
from lorna_geo.colmap.ours import run_ours
from lorna_geo.dataset.contract import read_dataset
from lorna_geo.dataset.photos import ImportConfig, import_photos
from tests.conftest import shared_data

LEG1 = ["DJI_0020.JPG", "DJI_0021.JPG", "DJI_0022.JPG", "DJI_0023.JPG"]
LEG2 = ["DJI_0024.JPG", "DJI_0025.JPG"]  # EXIF gimbal yaw −132…−140°, images as leg 1


@pytest.fixture(scope="module")
def brighton_small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = shared_data("brighton_beach")
    src = tmp_path_factory.mktemp("bb_src")
    for n in LEG1 + LEG2:
        shutil.copyfile(root / "images" / n, src / n)
    out = tmp_path_factory.mktemp("bb") / "ds"
    import_photos(src, out, ImportConfig(width=640, check_yaw=False))  # run_ours checks
    return out


def test_flipped_yaw_is_corrected_and_all_register(brighton_small: Path) -> None:
    ds = read_dataset(brighton_small)
    assert is_nadir(ds)
    run = run_ours(ds)
    flipped = [n for n in run.notes if "contradicts the image geometry" in n]
    assert len(flipped) == 2 and all(any(s[:8] in n for s in LEG2) for n in flipped)
    assert len(run.registered) == 6
    priors = {f.image: f.wTc for f in ds.frames}
    d = [np.linalg.norm(run.wTc[n][:3, 3] - priors[n][:3, 3]) for n in run.registered]
    assert max(d) < 6.0  # within ~3σ of the 2 m GPS prior
    for k in range(len(LEG1) + len(LEG2) - 1):
        a, b = run.images[k], run.images[k + 1]
        # refined image "up" directions agree between the legs (as the images show)
        assert run.wTc[a][:3, 1] @ run.wTc[b][:3, 1] > 0.95
    e = run.reprojection_errors_px()
    assert np.nanmedian(e) < 0.5

    out = brighton_small.parent / "map"
    s = nadir_map_and_sites(ds, run.wTc, out, ground_z=float(np.median(run.points[:, 2])))
    assert s["points_fused"] > 10_000 and len(s["pairs"]) >= 2
    assert (out / "debug.png").is_file() and (out / "dem_layer3.npz").is_file()
    sites = json.loads((out / "sites.json").read_text())
    assert sites["frame"] == "enu"


def _leg(step_m: float, n: int, turn_at: int | None = None) -> dict[str, np.ndarray]:
    """Nadir poses 40 m up along x, ``step_m`` apart; from ``turn_at`` on the camera is
    tilted 30° about its x axis (its optical axis leaves the leg's by more than 20°)."""
    from lorna_geo.core.poses import nadir_wTc

    out = {}
    for k in range(n):
        T = nadir_wTc([step_m * k, 0.0, 40.0])
        if turn_at is not None and k >= turn_at:
            c, s = np.cos(np.radians(30.0)), np.sin(np.radians(30.0))
            T = T.copy()
            T[:3, :3] = T[:3, :3] @ np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])
        out[f"{k:02d}"] = T
    return out


def test_dense_partner_is_the_one_nearest_the_target_ratio() -> None:
    """A photo pairs with the next one on its leg whose baseline/depth ratio is nearest
    PARTNER_TARGET_RATIO (0.35): at 0.15 between shots the second (0.30), at 0.36 the
    next; never across a turn, never one that sees under half its sparse points."""
    from lorna_geo.colmap.nadir import PARTNER_TARGET_RATIO, _partner
    from lorna_geo.core.camera import Camera

    assert pytest.approx(0.35) == PARTNER_TARGET_RATIO
    cam = Camera(640, 480, 500.0, 500.0, 319.5, 239.5)
    wTc = _leg(6.0, 8)  # ratio 0.15
    names = sorted(wTc)
    assert _partner(cam, names, wTc, 0, 40.0, None, 0.03, 0.8, 20.0)[:2] == ("02", pytest.approx(0.3))
    assert _partner(cam, names, wTc, 6, 40.0, None, 0.03, 0.8, 20.0)[0] == "07"  # the last pair
    wide = _leg(14.4, 4)  # 0.36: the next one
    assert _partner(cam, sorted(wide), wide, 0, 40.0, None, 0.03, 0.8, 20.0)[0] == "01"
    turned = _leg(6.0, 6, turn_at=2)  # the second photo after k = 0 is past a turn
    assert _partner(cam, sorted(turned), turned, 0, 40.0, None, 0.03, 0.8, 20.0)[0] == "01"
    # sparse points at x −20…−9.5 m: photo 0 (footprint x ±25.6 m) and 01 (6 m on) see
    # them all, 02 (12 m on) 39 %, so 02 is not a partner
    rng = np.random.default_rng(0)
    P = np.c_[rng.uniform(-20.0, -9.5, 400), rng.uniform(-15.0, 15.0, 400), np.zeros(400)]
    b, ratio, axes = _partner(cam, names, wTc, 0, 40.0, P, 0.03, 0.8, 20.0)
    assert b == "01" and axes
    # nothing in the band: the next photo comes back for the caller to skip
    assert _partner(cam, names, wTc, 0, 40.0, None, 0.5, 0.55, 20.0)[0] == "01"
