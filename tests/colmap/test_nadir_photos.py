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
