from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from lorna_geo.cli.main import main
from lorna_geo.core.errors import DatasetError
from lorna_geo.dataset.contract import Frame, read_dataset, write_dataset
from tests.dataset.conftest import CAM, make_frames


def test_round_trip_keeps_poses_and_images_exactly(tmp_path, rng):
    frames = make_frames(rng, 6)
    images = {f.image: rng.integers(0, 256, (48, 64), dtype=np.uint8) for f in frames}
    # already-encoded bytes (a JPEG from a camera) are copied verbatim:
    raw = {"cam_a.jpg": b"\xff\xd8 not really decoded here"}
    write_dataset(tmp_path / "ds", CAM, frames, images)
    ds = read_dataset(tmp_path / "ds")
    assert ds.camera == CAM and [f.image for f in ds.frames] == [f.image for f in frames]
    for a, b in zip(ds.frames, frames, strict=True):
        np.testing.assert_allclose(a.wTc, b.wTc, atol=1e-9, rtol=0)
        assert a.timestamp == b.timestamp
    for k, f in enumerate(frames):
        np.testing.assert_array_equal(ds.load_image(k), images[f.image])
    write_dataset(tmp_path / "raw", CAM, [Frame("cam_a.jpg", 0.0, frames[0].wTc)], raw)
    assert (tmp_path / "raw/images/cam_a.jpg").read_bytes() == raw["cam_a.jpg"]


def test_ground_truth_is_found(small_dataset):
    ds = read_dataset(small_dataset)
    assert ds.has_true_dem and ds.has_true_depth and ds.true_frames is not None
    assert ds.true_dem().safe is not None
    assert ds.load_depth(0, true=True).shape == (48, 64)


def _check_exit(path: Path, capsys) -> str:
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0]
    return err[0]


def test_missing_camera_yaml(small_dataset, capsys):
    (small_dataset / "camera.yaml").unlink()
    with pytest.raises(DatasetError, match=r"camera.yaml.*missing"):
        read_dataset(small_dataset)
    assert "camera.yaml" in _check_exit(small_dataset, capsys)


def test_bad_camera_field(small_dataset, capsys):
    p = small_dataset / "camera.yaml"
    p.write_text(p.read_text().replace("fx: 50.0", "fx: -50.0"))
    msg = _check_exit(small_dataset, capsys)
    assert "camera.yaml" in msg and "fx" in msg


def test_absent_image_is_named(small_dataset, capsys):
    (small_dataset / "images/img_002.png").unlink()
    with pytest.raises(DatasetError) as e:
        read_dataset(small_dataset)
    assert "img_002.png" in str(e.value) and e.value.field == "image"
    assert "img_002.png" in _check_exit(small_dataset, capsys)


def test_unreadable_image_is_named(small_dataset, capsys):
    (small_dataset / "images/img_001.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(DatasetError, match=r"img_001.png.*cannot be decoded"):
        read_dataset(small_dataset)
    assert "img_001.png" in _check_exit(small_dataset, capsys)


def test_bad_header(small_dataset, capsys):
    p = small_dataset / "frames.csv"
    lines = p.read_text().splitlines()
    lines[0] = "image,time,tx,ty,tz,qx,qy,qz,qw"
    p.write_text("\n".join(lines))
    with pytest.raises(DatasetError) as e:
        read_dataset(small_dataset)
    assert e.value.field == "header" and "frames.csv" in str(e.value)
    assert "header" in _check_exit(small_dataset, capsys)


def _edit_row(small_dataset: Path, row: int, col: int, value: str) -> None:
    p = small_dataset / "frames.csv"
    lines = p.read_text().splitlines()
    cells = lines[row].split(",")
    cells[col] = value
    lines[row] = ",".join(cells)
    p.write_text("\n".join(lines) + "\n")


def test_non_finite_pose(small_dataset, capsys):
    _edit_row(small_dataset, 2, 3, "nan")
    with pytest.raises(DatasetError) as e:
        read_dataset(small_dataset)
    assert e.value.field == "ty" and "non-finite" in str(e.value)
    assert "frames.csv" in _check_exit(small_dataset, capsys)


def test_quaternion_norm(small_dataset, capsys):
    p = small_dataset / "frames.csv"
    lines = p.read_text().splitlines()
    cells = lines[1].split(",")
    cells[8] = repr(float(cells[8]) + 0.01)
    lines[1] = ",".join(cells)
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError) as e:
        read_dataset(small_dataset)
    assert "quaternion norm" in str(e.value) and e.value.field == "qx,qy,qz,qw"
    assert "quaternion" in _check_exit(small_dataset, capsys)


def test_tiny_quaternion_denormalisation_is_accepted(small_dataset):
    p = small_dataset / "frames.csv"
    lines = p.read_text().splitlines()
    cells = lines[1].split(",")
    cells[8] = repr(float(cells[8]) * 1.0002)
    lines[1] = ",".join(cells)
    p.write_text("\n".join(lines) + "\n")
    read_dataset(small_dataset)


def test_image_size_mismatch(small_dataset, capsys):
    import cv2

    cv2.imwrite(str(small_dataset / "images/img_003.png"), np.zeros((40, 64), np.uint8))
    with pytest.raises(DatasetError) as e:
        read_dataset(small_dataset)
    assert "img_003.png" in str(e.value) and "64x40" in str(e.value)
    assert e.value.field == "width,height"
    assert "camera.yaml" in _check_exit(small_dataset, capsys)


def test_duplicate_timestamps(small_dataset, capsys):
    t = (small_dataset / "frames.csv").read_text().splitlines()[1].split(",")[1]
    _edit_row(small_dataset, 3, 1, t)
    with pytest.raises(DatasetError) as e:
        read_dataset(small_dataset)
    assert e.value.field == "timestamp" and "duplicate" in str(e.value)
    assert "duplicate timestamp" in _check_exit(small_dataset, capsys)


def test_check_prints_summary(small_dataset, capsys):
    assert main(["check", str(small_dataset)]) == 0
    out = capsys.readouterr().out
    assert "frames: 4" in out and "true poses" in out and "dem.npz 12x10" in out


def test_check_on_missing_folder(tmp_path, capsys):
    assert "not found" in _check_exit(tmp_path / "nothing", capsys)
    shutil.rmtree(tmp_path, ignore_errors=True)


def test_rangefinder_round_trip_and_no_return(tmp_path, rng):
    frames = make_frames(rng, 3)
    images = {f.image: rng.integers(0, 256, (48, 64), dtype=np.uint8) for f in frames}
    ranges = {frames[0].image: (31.25, 0.05), frames[1].image: None, frames[2].image: (29.5, 0.04)}
    ds = read_dataset(write_dataset(tmp_path / "ds", CAM, frames, images, ranges=ranges))
    assert ds.range_of(0) == (31.25, 0.05) and ds.range_of(1) is None
    assert ds.range_of(2) == (29.5, 0.04) and len(ds.ranges) == 2
    # a dataset without the file has no returns
    assert read_dataset(write_dataset(tmp_path / "plain", CAM, frames, images)).ranges == {}


@pytest.mark.parametrize(("row", "field", "words"), [
    ("ghost.png,30.0,0.05", "image", "not in frames.csv"),
    ("{img},-3.0,0.05", "range_m", "positive distance"),
    ("{img},inf,0.05", "range_m", "positive distance"),
    ("{img},30.0,0", "sigma_m", "positive 1-sigma"),
    ("{img},30.0,nan", "sigma_m", "positive 1-sigma"),
    ("{img},thirty,0.05", "range_m,sigma_m", "must be numbers"),
    ("{img},30.0", "line 2", "2 columns"),
])
def test_rangefinder_bad_rows_are_named(small_dataset, row, field, words):
    img = read_dataset(small_dataset).frames[0].image
    (small_dataset / "rangefinder.csv").write_text("image,range_m,sigma_m\n" + row.format(img=img) + "\n")
    with pytest.raises(DatasetError) as e:
        read_dataset(small_dataset)
    assert e.value.field == field and words in str(e.value) and "rangefinder.csv" in str(e.value)


def test_rangefinder_bad_header_and_duplicates(small_dataset):
    img = read_dataset(small_dataset).frames[0].image
    p = small_dataset / "rangefinder.csv"
    p.write_text(f"image,range\n{img},30\n")
    with pytest.raises(DatasetError, match="bad header") as e:
        read_dataset(small_dataset)
    assert e.value.field == "header"
    p.write_text(f"image,range_m,sigma_m\n{img},30,0.1\n{img},31,0.1\n")
    with pytest.raises(DatasetError, match="listed twice"):
        read_dataset(small_dataset)


def test_a_working_view_sees_the_same_ground_at_fewer_pixels(tmp_path, rng):
    """Dataset.at_width: the camera scaled, the images resized to it (reduced JPEG decode,
    then area averaging), poses unchanged; a world point projects where the full camera
    puts it, divided by the scale (pixel-centre convention)."""
    import cv2

    from lorna_geo.colmap.ours import _in_image_pixels
    from lorna_geo.core.camera import Camera

    cam = Camera(800, 600, 700.0, 700.0, 399.5, 299.5)
    frames = make_frames(rng, 2)
    frames = [Frame(f.image.replace(".png", ".jpg"), f.timestamp, f.wTc) for f in frames]
    # smooth texture, so that area averaging and the DCT-scaled decode agree closely
    big = cv2.GaussianBlur(rng.integers(0, 256, (600, 800), dtype=np.uint8), (0, 0), 6)
    big = cv2.normalize(big, None, 0, 255, cv2.NORM_MINMAX)
    images = {}
    for f in frames:
        ok, buf = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 98])
        images[f.image] = buf.tobytes()
    ds = read_dataset(write_dataset(tmp_path / "ds", cam, frames, images))
    for width, reduced in ((400, True), (300, False), (250, False)):
        v = ds.at_width(width)
        assert v.camera.width == width and v.scale == pytest.approx(width / 800)
        img = v.load_image(1, grayscale=True)
        assert img.shape == (v.camera.height, v.camera.width)
        ref = cv2.resize(big, (v.camera.width, v.camera.height), interpolation=cv2.INTER_AREA)
        assert np.median(np.abs(img.astype(int) - ref)) <= 2, (width, reduced)
        for a, b in zip(v.frames, ds.frames, strict=True):
            np.testing.assert_array_equal(a.wTc, b.wTc)
        # the view's pixels back in the images' own: the same ray
        pc = np.column_stack([rng.uniform(-3, 3, (50, 2)), rng.uniform(5, 9, 50)])
        back = _in_image_pixels(v.camera.project(pc), v.camera, ds.camera)
        np.testing.assert_allclose(back, ds.camera.project(pc), atol=1e-9)
        # a view of a view is the view of the full images
        assert v.at_width(200).camera == ds.at_width(200).camera
        assert v.at_width(5000).camera == ds.camera
    assert ds.at_width(800) is ds and ds.at_width(4000) is ds
    for bad in (0, -5, 2.5):
        with pytest.raises(ValueError, match="width must be a positive int"):
            ds.at_width(bad)  # type: ignore[arg-type]
