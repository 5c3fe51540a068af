"""Drone photo importer: EXIF GPS + DJI XMP → ENU pose priors, intrinsics, skip report."""

from __future__ import annotations

import csv
import dataclasses
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lorna_geo.cli.main import main
from lorna_geo.core.camera import Camera
from lorna_geo.core.errors import DatasetError
from lorna_geo.core.poses import is_rotation
from lorna_geo.dataset.contract import read_dataset, write_camera_yaml
from lorna_geo.dataset.photos import (
    ImportConfig,
    LocalEnu,
    PriorSigma,
    camera_from_meta,
    gimbal_rotation,
    import_photos,
    parse_dji_xmp,
    read_photo_meta,
    read_prior_sigmas,
    utm_from_geodetic,
    write_prior_sigmas,
)
from tests.conftest import shared_data

SUBSET = ["DJI_0018.JPG", "DJI_0019.JPG", "DJI_0020.JPG"]


def _index() -> dict[str, dict[str, str]]:
    root = shared_data("brighton_beach")
    with open(root / "exif_index.csv") as f:
        return {r["file"]: r for r in csv.DictReader(f)}


@pytest.fixture(scope="module")
def photo_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three real DJI photos + a corrupt JPEG + a JPEG without EXIF."""
    root = shared_data("brighton_beach")
    d = tmp_path_factory.mktemp("photos")
    for n in SUBSET:
        shutil.copyfile(root / "images" / n, d / n)
    data = (root / "images" / SUBSET[0]).read_bytes()
    (d / "DJI_9998.JPG").write_bytes(data[:5000])  # truncated: header and EXIF only
    cv2.imwrite(str(d / "DJI_9999.jpg"), np.full((90, 160, 3), 128, np.uint8))  # no EXIF
    return d


def test_reads_exif_and_xmp() -> None:
    root = shared_data("brighton_beach")
    idx = _index()
    for n in ("DJI_0018.JPG", "DJI_0024.JPG"):
        m = read_photo_meta(root / "images" / n)
        r = idx[n]
        assert m.lat == pytest.approx(float(r["lat"]), abs=1e-9)
        assert m.lon == pytest.approx(float(r["lon"]), abs=1e-9)
        assert m.gps_alt == pytest.approx(float(r["alt"]), abs=1e-3)
        assert m.relative_alt == pytest.approx(float(r["RelativeAltitude"]))
        assert m.gimbal_yaw == pytest.approx(float(r["GimbalYawDegree"]))
        assert m.gimbal_pitch == pytest.approx(float(r["GimbalPitchDegree"]))
        assert m.flight_roll == pytest.approx(float(r["FlightRollDegree"]))
        assert (m.width, m.height, m.model, m.focal_mm) == (4000, 2250, "FC300S", 3.61)
    cam = camera_from_meta(read_photo_meta(root / "images" / "DJI_0018.JPG"))
    # f = 3.61 mm on a 6.17 mm wide 1/2.3" sensor at 4000 px ≈ 2340 px (README: ≈ 2300)
    assert 2250 < cam.fx < 2400 and cam.cx == pytest.approx(1999.5)


def test_import_with_skips(photo_dir: Path, tmp_path: Path) -> None:
    rep = import_photos(photo_dir, tmp_path / "ds", ImportConfig(width=400))
    assert sorted(rep.imported) == SUBSET
    assert set(rep.skipped) == {"DJI_9998.JPG", "DJI_9999.jpg"}
    assert "corrupt" in rep.skipped["DJI_9998.JPG"]
    assert "no GPS" in rep.skipped["DJI_9999.jpg"]
    ds = read_dataset(tmp_path / "ds")
    assert (ds.camera.width, ds.camera.height) == (400, 225)
    assert ds.camera.fx == pytest.approx(2340.9 / 10, rel=0.01)
    P = np.array([f.wTc[:3, 3] for f in ds.frames])
    np.testing.assert_allclose(P[0], [0.0, 0.0, 39.8], atol=1e-6)  # origin at the first image
    steps = np.linalg.norm(np.diff(P[:, :2], axis=0), axis=1)
    assert np.all((steps > 11) & (steps < 16))  # ~13.5 m spacing (SOURCE.md)
    # flying north-east (GPS track) with the gimbal yaw ≈ 45°
    heading = np.degrees(np.arctan2(P[-1, 0] - P[0, 0], P[-1, 1] - P[0, 1]))
    assert 35 < heading < 55
    for f in ds.frames:
        R = f.wTc[:3, :3]
        assert is_rotation(R)
        assert R[2, 2] < -0.999  # nadir: optical axis down
        up_img = -R[:, 1]  # image "up" (−y) points along the gimbal yaw
        assert 35 < np.degrees(np.arctan2(up_img[0], up_img[1])) < 55
    sig = read_prior_sigmas(tmp_path / "ds")
    s = sig[ds.frames[0].image]
    np.testing.assert_allclose(s.sigma_pos_m, [2.0, 2.0, 0.5], atol=1e-3)
    np.testing.assert_allclose(np.degrees(s.sigma_rot_rad), [1.0, 1.0, 3.0], atol=1e-2)
    assert (tmp_path / "ds" / "import_report.json").is_file()


def test_camera_override_and_cli(photo_dir: Path, tmp_path: Path) -> None:
    cam_yaml = tmp_path / "cam.yaml"
    write_camera_yaml(cam_yaml, Camera(2000, 1125, 1150.0, 1150.0, 1000.0, 560.0))
    assert main(["import-photos", str(photo_dir), "--out", str(tmp_path / "ds"),
                 "--width", "500", "--camera", str(cam_yaml)]) == 0
    ds = read_dataset(tmp_path / "ds")
    assert ds.camera.width == 500 and ds.camera.fx == pytest.approx(1150.0 / 4, rel=1e-3)
    # a calibrated camera.yaml is held as given: no lens calibration under "auto"
    from lorna_geo.colmap.config import OursConfig
    from lorna_geo.colmap.ours import lens_prior
    from lorna_geo.dataset.photos import recorded_nominal_camera

    assert not recorded_nominal_camera(ds.root) and lens_prior(ds, OursConfig()) is None
    assert lens_prior(ds, OursConfig(lens="calibrate")) is not None
    with pytest.raises(ValueError, match="ours.lens"):
        OursConfig(lens="free")  # type: ignore[arg-type]


def test_no_usable_photo(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="not found"):
        import_photos(tmp_path / "nope", tmp_path / "o")
    (tmp_path / "in").mkdir()
    with pytest.raises(DatasetError, match="no photos"):
        import_photos(tmp_path / "in", tmp_path / "o")
    cv2.imwrite(str(tmp_path / "in" / "a.jpg"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(DatasetError, match="no GPS"):
        import_photos(tmp_path / "in", tmp_path / "o")


def test_xmp_parsing_and_gimbal_conventions() -> None:
    x = b'<x drone-dji:RelativeAltitude="+39.80" drone-dji:GimbalYawDegree="-140.00"/>'
    assert parse_dji_xmp(x) == {"relative_alt": 39.8, "gimbal_yaw": -140.0}
    assert parse_dji_xmp(None) == {}
    R = gimbal_rotation(0.0, 0.0)
    np.testing.assert_allclose(R[:, 2], [0, 1, 0], atol=1e-12)  # looking north
    np.testing.assert_allclose(R[:, 0], [1, 0, 0], atol=1e-12)  # image x east
    R = gimbal_rotation(90.0, -90.0)
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)  # nadir
    np.testing.assert_allclose(-R[:, 1], [1, 0, 0], atol=1e-12)  # image up → east


@settings(max_examples=50, deadline=None)
@given(st.floats(-180, 180), st.floats(-90, 30), st.floats(-30, 30))
def test_gimbal_rotation_is_rotation(yaw: float, pitch: float, roll: float) -> None:
    R = gimbal_rotation(yaw, pitch, roll)
    assert is_rotation(R, 1e-9)
    assert R[2, 2] == pytest.approx(np.sin(np.radians(pitch)), abs=1e-9)


def test_geodesy() -> None:
    E, N = utm_from_geodetic(0.0, -93.0, 15)
    assert E[0] == pytest.approx(500000.0, abs=1e-6) and N[0] == pytest.approx(0.0, abs=1e-6)
    # one degree of latitude on the central meridian at 45° ≈ 0.9996 · 111132.95 m
    N1 = utm_from_geodetic(44.5, -93.0, 15)[1][0]
    N2 = utm_from_geodetic(45.5, -93.0, 15)[1][0]
    dn = N2 - N1
    assert dn == pytest.approx(0.9996 * 111132.95, rel=2e-5)
    enu = LocalEnu(46.8426, -91.9945, 158.5)
    np.testing.assert_allclose(enu.to_enu(46.8426, -91.9945, 158.5), [[0, 0, 0]], atol=1e-6)
    p = enu.to_enu(46.8426 + 1e-4, -91.9945, 158.5)[0]
    assert p[1] == pytest.approx(11.12, abs=0.02) and abs(p[0]) < 1e-6
    # UTM → ENU agrees with geodetic → ENU to a millimetre
    la, lo = 46.8426 + 3e-4, -91.9945 - 5e-4
    E, N = utm_from_geodetic(la, lo, 15)
    np.testing.assert_allclose(enu.utm_to_enu([[E[0], N[0], 160.0]], 15),
                               enu.to_enu(la, lo, 160.0), atol=1e-3)


def test_prior_sigmas_roundtrip(tmp_path: Path) -> None:
    write_prior_sigmas(tmp_path, {"a.jpg": PriorSigma(np.array([0.1, 0.2, 0.3]),
                                                      np.array([1.0, 2.0, 3.0]))})
    s = read_prior_sigmas(tmp_path)["a.jpg"]
    np.testing.assert_allclose(s.sigma_pos_m, [1, 2, 3])
    (tmp_path / "priors_sigma.csv").write_text("bad,header\n")
    with pytest.raises(DatasetError, match="header"):
        read_prior_sigmas(tmp_path)
    assert read_prior_sigmas(tmp_path / "none") is None


def _geotagged_jpeg(path: Path, lat: float, lon: float, alt: float, rng: np.random.Generator) -> None:
    """A textured JPEG with EXIF GPS and focal length only (no maker XMP), as a non-DJI
    camera writes it."""
    from PIL import Image

    def dms(v: float) -> tuple[float, float, float]:
        v = abs(v)
        d, m = int(v), int((v - int(v)) * 60)
        return (float(d), float(m), (v - d - m / 60) * 3600)

    im = Image.fromarray(rng.integers(0, 255, (300, 400, 3), dtype=np.uint8))
    ex = im.getexif()
    ex[271], ex[272] = "Canon", "Canon PowerShot TEST"
    gps = ex.get_ifd(0x8825)
    gps.update({1: "N" if lat >= 0 else "S", 2: dms(lat), 3: "E" if lon >= 0 else "W",
                4: dms(lon), 5: b"\x00", 6: alt})
    exif = ex.get_ifd(0x8769)
    exif[41989] = 28  # 35 mm equivalent focal length
    im.save(path, exif=ex.tobytes(), quality=92)


def test_photos_without_gimbal_attitude(tmp_path: Path) -> None:
    """No gimbal data: nadir with the image top along the GPS track, loose rotation priors
    (tilt 20°, yaw 60°) and the 5 m geotag sigma; the report says where the attitude came
    from."""
    rng = np.random.default_rng(0)
    src = tmp_path / "src"
    src.mkdir()
    for k in range(3):  # flying due east, 20 m apart
        _geotagged_jpeg(src / f"IMG_{k}.jpg", 41.0, -83.3 + k * 20 / (111_320 * np.cos(np.radians(41))),
                        300.0, rng)
    rep = import_photos(src, tmp_path / "ds", ImportConfig(width=None))
    assert sorted(rep.imported) == ["IMG_0.jpg", "IMG_1.jpg", "IMG_2.jpg"]
    assert all(m["attitude_source"].startswith("none") for m in rep.metadata.values())
    ds = read_dataset(tmp_path / "ds")
    for f in ds.frames:
        R = f.wTc[:3, :3]
        assert R[2, 2] < -0.999  # nadir guess
        up = -R[:, 1]
        assert np.degrees(np.arctan2(up[0], up[1])) == pytest.approx(90.0, abs=1.0)  # east
    s = read_prior_sigmas(tmp_path / "ds")[ds.frames[1].image]
    np.testing.assert_allclose(s.sigma_pos_m, [5.0, 5.0, 4.0], atol=1e-6)
    np.testing.assert_allclose(np.degrees(s.sigma_rot_rad), [20.0, 20.0, 60.0], atol=1e-6)
    assert ds.origin is not None and ds.origin.lat_deg == pytest.approx(41.0, abs=1e-6)


def test_the_photos_stay_full_size_and_the_sfm_width_is_recorded(photo_dir: Path,
                                                                 tmp_path: Path) -> None:
    """By default the photos are written as taken and the SfM's 1000 px recorded; our SfM
    then sees them through a 1000-px view and hands its observations back in full-size
    pixels (they reproject there: errors in full-size px, 4× those at 1000 px)."""
    from lorna_geo.colmap.config import OursConfig
    from lorna_geo.colmap.ours import run_ours, sfm_view
    from lorna_geo.dataset.photos import recorded_sfm_width

    rep = import_photos(photo_dir, tmp_path / "ds", ImportConfig(check_yaw=False))
    ds = read_dataset(tmp_path / "ds")
    assert (ds.camera.width, ds.camera.height) == (4000, 2250)
    assert rep.sfm_width_px == 1000 == recorded_sfm_width(tmp_path / "ds")
    view = sfm_view(ds, OursConfig())
    assert view.camera.width == 1000 and view.load_image(0).shape[:2] == (562, 1000)
    assert sfm_view(ds, OursConfig(max_width_px=0)) is ds
    run = run_ours(ds)
    small = run_ours(view, OursConfig(max_width_px=0))
    assert len(run.registered) == len(small.registered) == 3
    # EXIF's camera is nominal, so the BA fits its lens; three photos do not determine
    # it (about 1 ± 12 px at the corners), so the camera is held as given
    assert rep.camera_nominal and run.lens["held"] and small.lens["held"]
    assert run.lens["corner_shift_px"] < 2 * run.lens["corner_shift_sigma_px"]
    assert run.camera == ds.camera
    # kept regardless: fitted at 1000 px, handed back at 4000
    keep = OursConfig(lens_min_significance=0.0)
    cal = run_ours(ds, keep)
    cal_small = run_ours(view, dataclasses.replace(keep, max_width_px=0))
    assert cal.camera.has_distortion and cal.camera.dist[2:] == (0.0, 0.0)
    assert cal.camera.dist == cal_small.camera.dist
    assert cal.camera.fx / ds.camera.fx == pytest.approx(cal_small.camera.fx / view.camera.fx)
    assert (cal.camera.cx, cal.camera.cy, cal.camera.width) == (ds.camera.cx, ds.camera.cy, 4000)
    assert not run_ours(ds, OursConfig(lens="fixed")).lens
    # a strong lens is matched again through itself: the second round starts from the
    # first's lens (the prior on it) and reports f against EXIF's
    again = run_ours(ds, dataclasses.replace(keep, lens_rematch_px=0.0))
    assert again.lens["first_round_corner_shift_px"] == pytest.approx(
        cal.lens["corner_shift_px"])
    assert again.lens["nominal_f_px"] == pytest.approx(view.camera.fx)
    assert len(again.registered) == 3
    assert again.camera.has_distortion and again.camera.width == 4000
    assert again.camera.cx == ds.camera.cx
    for n in run.registered:
        np.testing.assert_allclose(run.wTc[n], small.wTc[n], atol=1e-9)
    s = np.array([4000 / 1000, 2250 / view.camera.height])  # the view's rows: 562
    np.testing.assert_allclose(run.obs_uv, (small.obs_uv + 0.5) * s - 0.5, atol=1e-9)
    e_full, e_small = run.reprojection_errors_px(), small.reprojection_errors_px()
    np.testing.assert_allclose(np.nanmedian(e_full), 4.0 * np.nanmedian(e_small), rtol=2e-3)
    # --width still narrows the images; a set narrower than the SfM width records none
    rep2 = import_photos(photo_dir, tmp_path / "ds2", ImportConfig(width=640, check_yaw=False))
    assert rep2.sfm_width_px is None and recorded_sfm_width(tmp_path / "ds2") is None
