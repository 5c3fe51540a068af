"""``reconstruct`` on a real photo set (6 brighton_beach photos at 640 px): the importer's
yaw check, the photo-path dispatch, clouds, a DEM against ODM's model.laz, sites that the
independent reference cloud finds flat, and debug.png over the mosaic."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from lorna_geo.colmap.photo_import import import_photos
from lorna_geo.colmap.photoset import photo_set_reason
from lorna_geo.config import LornaConfig, load_config
from lorna_geo.core.camera import Camera
from lorna_geo.core.errors import ConfigError
from lorna_geo.core.poses import nadir_wTc
from lorna_geo.dataset.contract import Frame, read_dataset, write_dataset
from lorna_geo.dataset.photos import ImportConfig
from lorna_geo.pipeline.reconstruct import reconstruct
from tests.conftest import shared_data

PHOTOS = ["DJI_0020.JPG", "DJI_0021.JPG", "DJI_0022.JPG", "DJI_0023.JPG",  # outbound leg
          "DJI_0024.JPG", "DJI_0025.JPG"]  # return leg: EXIF yaw 180° off the images


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    root = shared_data("brighton_beach")
    src = tmp_path_factory.mktemp("bb6_src")
    for n in PHOTOS:
        shutil.copyfile(root / "images" / n, src / n)
    out = tmp_path_factory.mktemp("bb6") / "ds"
    rep = import_photos(src, out, ImportConfig(width=640), reference_cloud=root / "model.laz")
    return out, rep.to_dict()


@pytest.fixture(scope="module")
def run(imported: tuple[Path, dict], tmp_path_factory: pytest.TempPathFactory
        ) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("bb6_rec") / "run"
    # an Earth survey: the default sub-resolution rock prior is Mars' (Golombek k = 0.15),
    # which puts every site of this lawn and road under lsd.min_p_safe (p_safe 0.14); the
    # user who knows the field says it has no rocks below the map's resolution
    cfg = LornaConfig()
    cfg = dataclasses.replace(cfg, lsd=dataclasses.replace(cfg.lsd, rock_abundance_k=0.0))
    return out, reconstruct(imported[0], out, cfg, pinned=("lsd.rock_abundance_k",))


def test_importer_corrects_the_flipped_yaws_from_gps_and_images(imported: tuple[Path, dict]
                                                                 ) -> None:
    _, rep = imported
    yc = rep["yaw_check"]
    assert yc["gauge"].startswith("GPS")
    assert sorted(yc["corrected_deg"]) == ["DJI_0024.JPG", "DJI_0025.JPG"]
    for v in yc["corrected_deg"].values():
        assert 170.0 < abs(v) <= 180.0
    res = [yc["residual_deg"][n] for n in PHOTOS[:4]]
    assert sum(r is not None for r in res) >= 3  # one may have no verified pair at 640 px
    assert all(abs(r) < 6.0 for r in res if r is not None)  # EXIF yaws within 2σ there
    assert rep["reference"]["cloud"].endswith("model.laz")


def test_photo_set_is_dispatched_and_reconstructed(imported: tuple[Path, dict],
                                                  run: tuple[Path, dict]) -> None:
    out, rep = run
    assert rep["mode"] == "photos"
    ph = rep["photos"]
    assert ph["registered"] == len(PHOTOS) and not ph["notes"]  # yaws fixed at import
    assert ph["clouds"] >= 3 and ph["dense_points"] > 20_000
    assert max(rep["map"]["observed_cells"]) > 20_000
    for f in ("dem_layer3.npz", "cloud.ply", "sites.json", "debug.png", "ours_model",
              "sites_on_mosaic.png", "sites_closeups.png", "report.md"):
        assert (out / f).exists(), f
    # debug.png = the detection panels stacked above the mosaic with the sites
    dbg = cv2.imread(str(out / "debug.png"))
    assert dbg.shape[0] > dbg.shape[1]
    assert "Photo-set path" in (out / "report.md").read_text()
    # the photo path's own choice: the height above ground from its SfM (the DJI relative
    # altitude says 40 m), the photo dense settings, no multi-view check, the map over the
    # survey, and the frame kept level (gimbal priors, cameras on them)
    res = rep["resolution"]
    assert res["altitude_source"].startswith("SfM") and 35.0 < res["altitude_agl_m"] < 42.0
    assert res["dense"].startswith("photo pairs") and not res["multiview"]
    assert res["resolved_px"] == 5.0 and res["map_size_m"] >= 100.0
    assert ph["level"]["leveled"] is False and ph["level"]["ground_tilt_deg"] < 5.0


def test_dem_against_model_laz(run: tuple[Path, dict]) -> None:
    """Our DEM against the DEM gridded from ODM's model.laz: shape within 1.2 m RMS; the
    bias is the nadir focal/depth degeneracy (ODM's self-calibrated focal length is ~8 %
    below the EXIF one), i.e. a depth ratio of ~0.92, not a datum offset."""
    _, rep = run
    d = rep["reference_comparison"]["dem_difference"]["ours_dense-reference"]
    assert d["cells"] > 20_000
    assert d["rmse_debiased_m"] < 1.2
    assert -4.5 < d["bias_median_m"] < -2.0
    assert 0.89 < d["depth_scale"]["reference_over_ours_depth"] < 0.95


def test_sites_are_flat_in_the_reference_cloud(run: tuple[Path, dict]) -> None:
    _, rep = run
    assert rep["sites"]["n"] >= 1
    checks = rep["reference_comparison"]["sites_reference_check"]
    assert len(checks) == rep["sites"]["n"]
    lander = rep["lander"]
    for c in checks:
        assert c["points"] >= 50  # ODM has ~90 points/m² here
        assert c["slope_deg"] < lander["max_slope_deg"]
        assert c["roughness_p95_m"] < lander["max_roughness_m"]
    sites = json.loads((run[0] / "sites.json").read_text())["sites"]
    assert np.allclose([s["position"][:2] for s in sites], [c["position"] for c in checks])


def test_photo_set_detection(tmp_path: Path) -> None:
    """Without the import marker: nadir frames moving ≥ 20 % of the image between shots are
    a photo set; a video-rate flight (2 %) or a simulated one is not."""
    cam = Camera(160, 120, 100.0, 100.0, 79.5, 59.5)
    img = np.full((120, 160, 3), 90, np.uint8)

    def make(step_m: float, name: str, sim: bool = False) -> Path:
        frames = [Frame(f"{k:03d}.png", float(k), nadir_wTc([step_m * k, 0.0, 40.0]))
                  for k in range(5)]
        root = tmp_path / name
        write_dataset(root, cam, frames, {f.image: img for f in frames})
        if sim:
            (root / "scenario.json").write_text("{}")
        return root

    assert photo_set_reason(read_dataset(make(12.0, "photos"))) is not None  # 30 px of 120
    assert photo_set_reason(read_dataset(make(1.0, "video"))) is None
    assert photo_set_reason(read_dataset(make(12.0, "sim", sim=True))) is None


def test_unregistrable_photo_set_reports_instead_of_crashing(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    cam = Camera(320, 240, 250.0, 250.0, 159.5, 119.5)
    frames = [Frame(f"{k}.png", float(k), nadir_wTc([10.0 * k, 0.0, 40.0])) for k in range(3)]
    root = tmp_path / "noise"
    write_dataset(root, cam, frames,
                  {f.image: rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for f in frames})
    (root / "import_report.json").write_text(json.dumps({"origin": {}}))  # the marker
    rep = reconstruct(root, tmp_path / "run")
    assert rep["mode"] == "photos" and rep["photos"]["registered"] == 0
    assert set(rep["photos"]["unregistered_reasons"]) == {"0.png", "1.png", "2.png"}
    assert all("no image pair verified" in v for v in rep["photos"]["unregistered_reasons"].values())
    assert rep["photos"]["no_cloud_reason"] and rep["sites"]["n"] == 0
    assert "no verified matches" in (tmp_path / "run" / "report.md").read_text()
    # the photo path's settings are LornaConfig's photos section, as --config gives them
    rep = reconstruct(root, tmp_path / "run7",
                      load_config(overrides={"photos": {"ours": {"min_inliers": 7}}}))
    assert all(">= 7 inliers" in v for v in rep["photos"]["unregistered_reasons"].values())
    assert load_config(tmp_path / "run7" / "config.yaml").photos.ours.min_inliers == 7
    with pytest.raises(ConfigError, match="photos.ours.lens"):
        load_config(overrides={"photos": {"ours": {"lens": "pinhole"}}})
