"""Read, validate and write datasets in the contract of DESIGN §4::

    dataset/
      camera.yaml     model: pinhole, width, height, fx, fy, cx, cy, [dist], [stereo]
      images/         PNG or JPEG; [images_right/ for stereo]
      frames.csv      image,timestamp,tx,ty,tz,qx,qy,qz,qw   (wTc, quaternion x y z w)
      depth/          optional <image stem>.npy float32 metres along the optical axis
      rangefinder.csv optional image,range_m,sigma_m: a laser range finder boresighted
                      with the (left) camera — range (m) from the camera centre along
                      its optical axis to the terrain, 1-σ (m); empty range = no return
      ground_truth/   optional dem.npz, depth/, frames.csv
      origin.yaml     optional geodetic origin of the ENU world frame:
                      lat_deg, lon_deg (WGS84), height_m (of the ENU origin, the height
                      datum of the source: EXIF GPS altitude is usually above sea level)

``origin.yaml`` makes a dataset georeferenced: ``reconstruct`` then writes ``dem.tif``,
``sites.geojson`` and the cloud as LAS/LAZ besides the ENU outputs (DESIGN §4). The frame
is the local tangent plane at the origin (x east, y north, z up along the ellipsoid normal).
Datasets made by import-photos before origin.yaml existed carry the origin in
``import_report.json`` only; :func:`read_dataset` takes it from there.

``rangefinder.csv`` extends DESIGN §4 (LORNA's xVIO takes a laser range finder, thesis
§2): the one metric length a monocular camera cannot give itself, used by the sfm stage
to fix the scale its pose priors leave uncertain.

Every malformed input raises :class:`DatasetError` naming the file and the field.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import DatasetError
from lorna_geo.core.io import atomic_path, atomic_save_npy, atomic_write_bytes, atomic_write_text
from lorna_geo.core.poses import pose_from_tq, pose_to_tq
from lorna_geo.core.progress import ProgressFn, null_progress

log = logging.getLogger(__name__)

FRAMES_HEADER = ["image", "timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw"]
RANGE_HEADER = ["image", "range_m", "sigma_m"]
QUAT_NORM_TOL = 1e-3
ORIGIN_FILE = "origin.yaml"
IMPORT_REPORT = "import_report.json"  # written by import-photos (lorna_geo.dataset.photos)


@dataclass(frozen=True)
class GeodeticOrigin:
    """Where the dataset's ENU origin is on Earth: WGS84 latitude, longitude (deg) and
    the height (m) of the origin in the datum of its source."""

    lat_deg: float
    lon_deg: float
    height_m: float = 0.0

    def __post_init__(self) -> None:
        for name, lim in (("lat_deg", 90.0), ("lon_deg", 180.0), ("height_m", None)):
            v = float(getattr(self, name))
            if not np.isfinite(v) or (lim is not None and abs(v) > lim):
                raise ValueError(f"{name}={getattr(self, name)!r} must be finite"
                                 + (f" and within ±{lim:g}" if lim else ""))
            object.__setattr__(self, name, v)

    def to_dict(self) -> dict[str, float]:
        return {"lat_deg": self.lat_deg, "lon_deg": self.lon_deg, "height_m": self.height_m}


@dataclass(frozen=True, eq=False)
class Frame:
    """One row of ``frames.csv``: image file name, time (s), pose wTc (4×4)."""

    image: str
    timestamp: float
    wTc: NDArray[np.float64]

    @property
    def stem(self) -> str:
        return Path(self.image).stem


@dataclass(eq=False)
class Dataset:
    """A dataset on disk, validated. Images are loaded on demand."""

    root: Path
    camera: Camera
    frames: list[Frame]
    true_frames: list[Frame] | None = None
    has_depth: bool = False
    has_true_depth: bool = False
    has_true_dem: bool = False
    #: rangefinder.csv: image name → (range m, 1-σ m); frames without a return are absent
    ranges: dict[str, tuple[float, float]] = field(default_factory=dict)
    extra: dict[str, object] = field(default_factory=dict)
    #: origin.yaml: the geodetic origin of the ENU frame (None: a local frame only)
    origin: GeodeticOrigin | None = None
    #: the camera of the images on disk when ``camera`` is of a working view of them
    #: (:meth:`at_width`: :meth:`load_image` resizes them to ``camera``); None otherwise
    images_camera: Camera | None = None

    @property
    def is_stereo(self) -> bool:
        return self.camera.stereo is not None

    def at_width(self, width: int) -> Dataset:
        """This dataset as seen at ``width`` px (never wider than the images): the camera
        scaled, the images resized on load (OpenCV's reduced JPEG decode, then area
        averaging), the same frames and poses. Poses and world points are independent of
        the width; pixel quantities of the view are in its own pixels. ``self`` when the
        images are that narrow already."""
        full = self.images_camera or self.camera
        if not (isinstance(width, int | np.integer) and width > 0):
            raise ValueError(f"Dataset.at_width: width must be a positive int (px), got {width!r}")
        if width >= full.width:
            return self if self.images_camera is None else dataclasses.replace(
                self, camera=full, images_camera=None)
        return dataclasses.replace(self, camera=full.scaled(width / full.width),
                                   images_camera=full)

    def with_camera(self, camera: Camera) -> Dataset:
        """This dataset with the intrinsics ``camera`` (e.g. as a bundle adjustment
        calibrated them) for the images on disk: the same size, frames and poses."""
        full = self.images_camera or self.camera
        if (camera.width, camera.height) != (full.width, full.height):
            raise ValueError(f"Dataset.with_camera: the camera is {camera.width}x{camera.height}"
                             f", the images {full.width}x{full.height}")
        return dataclasses.replace(self, camera=camera, images_camera=None)

    @property
    def scale(self) -> float:
        """Width of ``camera`` over that of the images on disk (1 unless a working view)."""
        return 1.0 if self.images_camera is None else self.camera.width / self.images_camera.width

    def image_path(self, i: int, right: bool = False) -> Path:
        return self.root / ("images_right" if right else "images") / self.frames[i].image

    def load_image(self, i: int, right: bool = False, grayscale: bool = False) -> NDArray[np.uint8]:
        if self.images_camera is None:
            return _imread(self.image_path(i, right), grayscale=grayscale)
        c = self.camera
        img = _imread(self.image_path(i, right), grayscale=grayscale, target_width=c.width,
                      full_width=self.images_camera.width)
        if (img.shape[1], img.shape[0]) != (c.width, c.height):
            img = cv2.resize(img, (c.width, c.height), interpolation=cv2.INTER_AREA)
        return img

    def load_depth(self, i: int, true: bool = False) -> NDArray[np.float32]:
        folder = self.root / ("ground_truth/depth" if true else "depth")
        path = folder / f"{self.frames[i].stem}.npy"
        return _load_depth(path, self.camera)

    def true_dem(self) -> Dem:
        return Dem.load_npz(self.root / "ground_truth" / "dem.npz")

    def range_of(self, i: int) -> tuple[float, float] | None:
        """(range m, 1-σ m) of frame i's range-finder return, or None."""
        return self.ranges.get(self.frames[i].image)


# OpenCV's reduced decodes (JPEG DCT scaling: a fraction of a full decode's time)
_REDUCED = {True: {8: cv2.IMREAD_REDUCED_GRAYSCALE_8, 4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
                   2: cv2.IMREAD_REDUCED_GRAYSCALE_2},
            False: {8: cv2.IMREAD_REDUCED_COLOR_8, 4: cv2.IMREAD_REDUCED_COLOR_4,
                    2: cv2.IMREAD_REDUCED_COLOR_2}}


def reduced_decode_flag(full_width: int, target_width: int, grayscale: bool = False) -> int:
    """The fastest OpenCV decode flag (JPEG's 1/2, 1/4, 1/8 DCT scaling) that still yields
    at least ``target_width`` of an image ``full_width`` px wide; IMREAD_COLOR or
    IMREAD_GRAYSCALE when no reduction does."""
    for k in (8, 4, 2):
        if full_width // k >= target_width:
            return _REDUCED[grayscale][k]
    return cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR


def _imread(path: Path, grayscale: bool = False, target_width: int | None = None,
            full_width: int = 0) -> NDArray[np.uint8]:
    """The image at ``path``; with ``target_width``, a JPEG decoded reduced
    (:func:`reduced_decode_flag`, ``full_width`` its width) to at least that width."""
    if not path.is_file():
        raise DatasetError(path, f"image '{path.name}' is listed in frames.csv but absent",
                           field="image")
    flag = cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_UNCHANGED
    if target_width is not None and path.suffix.lower() in (".jpg", ".jpeg"):
        flag = reduced_decode_flag(full_width, target_width, grayscale)
    img = cv2.imread(str(path), flag)
    if img is None:
        raise DatasetError(path, f"image '{path.name}' cannot be decoded (corrupt or not "
                           "PNG/JPEG)", field="image")
    return img


def _load_depth(path: Path, camera: Camera) -> NDArray[np.float32]:
    if not path.is_file():
        raise DatasetError(path, "depth map not found", field="depth")
    try:
        d = np.load(path)
    except Exception as e:  # noqa: BLE001
        raise DatasetError(path, f"not a readable .npy ({e})", field="depth") from e
    if d.shape != (camera.height, camera.width):
        raise DatasetError(path, f"depth map is {d.shape[1]}x{d.shape[0]}, camera.yaml says "
                           f"{camera.width}x{camera.height}", field="depth")
    return d.astype(np.float32, copy=False)


def read_camera_yaml(path: str | Path) -> Camera:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "camera.yaml is missing (the dataset needs the intrinsics)")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise DatasetError(path, f"not valid YAML: {e}") from e
    if not isinstance(data, dict):
        raise DatasetError(path, "expected a mapping of camera fields")
    try:
        return Camera.from_dict(data)
    except (KeyError, ValueError) as e:
        msg = str(e).strip("'\"")
        fld = next((k for k in ("width", "height", "fx", "fy", "cx", "cy", "dist", "stereo",
                                "model") if f"'{k}'" in msg or msg.startswith(f"camera {k}")
                    or f" {k}" in msg), None)
        raise DatasetError(path, msg, field=fld) from e


def write_camera_yaml(path: str | Path, camera: Camera) -> None:
    atomic_write_text(path, yaml.safe_dump(camera.to_dict(), sort_keys=False))


def read_origin_yaml(path: str | Path) -> GeodeticOrigin:
    """Parse and validate ``origin.yaml`` (lat_deg, lon_deg, height_m)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "origin.yaml not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise DatasetError(path, f"not valid YAML: {e}") from e
    if not isinstance(data, dict) or not {"lat_deg", "lon_deg"} <= set(data):
        raise DatasetError(path, "expected a mapping with lat_deg, lon_deg (WGS84 degrees) "
                           "and height_m", field="lat_deg,lon_deg")
    try:
        return GeodeticOrigin(float(data["lat_deg"]), float(data["lon_deg"]),
                              float(data.get("height_m", 0.0)))
    except (TypeError, ValueError) as e:
        raise DatasetError(path, str(e), field=str(e).split("=")[0]) from None


def write_origin_yaml(path: str | Path, origin: GeodeticOrigin) -> None:
    atomic_write_text(path, yaml.safe_dump(origin.to_dict(), sort_keys=False))


def read_origin(root: str | Path) -> GeodeticOrigin | None:
    """The dataset's geodetic origin: ``origin.yaml`` (validated), else the one an older
    import-photos recorded in ``import_report.json``, else None (a local frame only)."""
    root = Path(root)
    if (root / ORIGIN_FILE).is_file():
        return read_origin_yaml(root / ORIGIN_FILE)
    return _legacy_import_origin(root)


def read_import_report(root: str | Path) -> dict[str, object] | None:
    """The ``import_report.json`` import-photos wrote into the dataset at ``root``, as a
    dict; None when there is none or it cannot be read."""
    import json

    p = Path(root) / IMPORT_REPORT
    if not p.is_file():
        return None
    try:
        rep = json.loads(p.read_text())
    except (json.JSONDecodeError, OSError, UnicodeDecodeError):
        return None
    return rep if isinstance(rep, dict) else None


def _legacy_import_origin(root: Path) -> GeodeticOrigin | None:
    """The origin an older import-photos recorded only in ``import_report.json``."""
    o = (read_import_report(root) or {}).get("origin")
    try:
        return GeodeticOrigin(float(o["lat"]), float(o["lon"]), float(o["h"])) if o else None
    except (KeyError, TypeError, ValueError):
        return None


def _csv_rows(path: Path, header_expected: list[str]) -> list[tuple[int, list[str]]]:
    """(line number, cells) of a CSV's non-blank rows after its exact header, each with the
    header's number of columns."""
    rows = list(csv.reader(io.StringIO(path.read_text())))
    if not rows:
        raise DatasetError(path, f"empty file; expected header {','.join(header_expected)}",
                           field="header")
    header = [h.strip() for h in rows[0]]
    if header != header_expected:
        raise DatasetError(path, f"bad header {','.join(header)!r}; expected "
                           f"{','.join(header_expected)!r}", field="header")
    out = []
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header_expected):
            raise DatasetError(path, f"line {lineno}: {len(row)} columns, expected "
                               f"{len(header_expected)}", field=f"line {lineno}")
        out.append((lineno, row))
    return out


def read_frames_csv(path: str | Path) -> list[Frame]:
    """Parse and validate ``frames.csv``: exact header, finite numbers, unit quaternions
    (|‖q‖ − 1| ≤ 1e-3), unique timestamps."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "frames.csv is missing")
    frames: list[Frame] = []
    seen: dict[float, int] = {}
    for lineno, row in _csv_rows(path, FRAMES_HEADER):
        name = row[0].strip()
        vals = []
        for col, text in zip(FRAMES_HEADER[1:], row[1:], strict=True):
            try:
                v = float(text)
            except ValueError:
                raise DatasetError(path, f"line {lineno}: {col}={text!r} is not a number",
                                   field=col) from None
            if not np.isfinite(v):
                raise DatasetError(path, f"line {lineno} ({name}): {col}={text} is not finite "
                                   "(non-finite pose)", field=col)
            vals.append(v)
        ts, t, q = vals[0], np.array(vals[1:4]), np.array(vals[4:8])
        qn = float(np.linalg.norm(q))
        if abs(qn - 1.0) > QUAT_NORM_TOL:
            raise DatasetError(path, f"line {lineno} ({name}): quaternion norm {qn:.6f} is off "
                               f"1 by more than {QUAT_NORM_TOL}", field="qx,qy,qz,qw")
        if ts in seen:
            raise DatasetError(path, f"line {lineno} ({name}): duplicate timestamp {ts} (also "
                               f"on line {seen[ts]})", field="timestamp")
        seen[ts] = lineno
        frames.append(Frame(name, ts, pose_from_tq(t, q)))
    return frames


def write_frames_csv(path: str | Path, frames: Iterable[Frame]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(FRAMES_HEADER)
    for f in frames:
        t, q = pose_to_tq(f.wTc)
        w.writerow([f.image, repr(float(f.timestamp)), *(repr(float(v)) for v in t),
                    *(repr(float(v)) for v in q)])
    atomic_write_text(path, buf.getvalue())


def read_rangefinder_csv(path: str | Path, images: Iterable[str]) -> dict[str, tuple[float, float]]:
    """Parse and validate ``rangefinder.csv`` (header image,range_m,sigma_m): every image
    listed in ``images`` (frames.csv) at most once, range > 0 and finite or empty (no
    return), sigma > 0 and finite. Returns image → (range_m, sigma_m) of the returns."""
    path = Path(path)
    known = set(images)
    out: dict[str, tuple[float, float]] = {}
    seen: set[str] = set()
    for lineno, row in _csv_rows(path, RANGE_HEADER):
        name, r_txt, s_txt = (c.strip() for c in row)
        if name not in known:
            raise DatasetError(path, f"line {lineno}: image {name!r} is not in frames.csv",
                               field="image")
        if name in seen:
            raise DatasetError(path, f"line {lineno}: image {name!r} listed twice", field="image")
        seen.add(name)
        if r_txt == "" or r_txt.lower() == "nan":
            continue  # no return (out of range, or the beam missed)
        try:
            r, sg = float(r_txt), float(s_txt)
        except ValueError:
            raise DatasetError(path, f"line {lineno} ({name}): range_m={r_txt!r}, "
                               f"sigma_m={s_txt!r} must be numbers", field="range_m,sigma_m") from None
        if not (np.isfinite(r) and r > 0):
            raise DatasetError(path, f"line {lineno} ({name}): range_m={r_txt} must be a "
                               "positive distance (empty for no return)", field="range_m")
        if not (np.isfinite(sg) and sg > 0):
            raise DatasetError(path, f"line {lineno} ({name}): sigma_m={s_txt} must be a "
                               "positive 1-sigma in metres", field="sigma_m")
        out[name] = (r, sg)
    return out


def write_rangefinder_csv(path: str | Path, ranges: Mapping[str, tuple[float, float] | None]
                          ) -> None:
    """Write ``rangefinder.csv``; a None (or non-finite) range is written empty (no return)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(RANGE_HEADER)
    for name, v in ranges.items():
        if v is None or not np.isfinite(v[0]):
            w.writerow([name, "", ""])
        else:
            w.writerow([name, repr(float(v[0])), repr(float(v[1]))])
    atomic_write_text(path, buf.getvalue())


def read_dataset(root: str | Path, check_images: bool = True,
                 progress: ProgressFn = null_progress) -> Dataset:
    """Open and validate a dataset. With ``check_images`` every image is decoded once and
    its size compared with ``camera.yaml``."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(root, "dataset folder not found")
    camera = read_camera_yaml(root / "camera.yaml")
    frames = read_frames_csv(root / "frames.csv")
    if not frames:
        raise DatasetError(root / "frames.csv", "no frames listed", field="image")
    folders = ["images"] + (["images_right"] if camera.stereo is not None else [])
    for k, fr in enumerate(frames):
        for folder in folders:
            p = root / folder / fr.image
            if not p.is_file():
                raise DatasetError(p, f"image '{fr.image}' is listed in frames.csv but absent "
                                   f"from {folder}/", field="image")
            if check_images:
                img = _imread(p)
                h, w = img.shape[:2]
                if (w, h) != (camera.width, camera.height):
                    raise DatasetError(p, f"image '{fr.image}' is {w}x{h}, camera.yaml says "
                                       f"{camera.width}x{camera.height}", field="width,height")
        progress(k + 1, len(frames), fr.image)
    gt = root / "ground_truth"
    true_frames = None
    if (gt / "frames.csv").is_file():
        true_frames = read_frames_csv(gt / "frames.csv")
        if [f.image for f in true_frames] != [f.image for f in frames]:
            raise DatasetError(gt / "frames.csv", "true poses must list the same images in the "
                               "same order as frames.csv", field="image")
    has_true_dem = (gt / "dem.npz").is_file()
    if has_true_dem:
        Dem.load_npz(gt / "dem.npz")  # validates
    ranges = (read_rangefinder_csv(root / "rangefinder.csv", [f.image for f in frames])
              if (root / "rangefinder.csv").is_file() else {})
    origin = read_origin(root)
    return Dataset(
        root=root, camera=camera, frames=frames, true_frames=true_frames,
        has_depth=(root / "depth").is_dir(),
        has_true_depth=(gt / "depth").is_dir(),
        has_true_dem=has_true_dem,
        ranges=ranges,
        origin=origin,
    )


def write_dataset(
    root: str | Path,
    camera: Camera,
    frames: list[Frame],
    images: Mapping[str, NDArray[np.uint8] | bytes],
    images_right: Mapping[str, NDArray[np.uint8] | bytes] | None = None,
    depth: Mapping[str, NDArray[np.floating]] | None = None,
    true_frames: list[Frame] | None = None,
    true_depth: Mapping[str, NDArray[np.floating]] | None = None,
    true_dem: Dem | None = None,
    ranges: Mapping[str, tuple[float, float] | None] | None = None,
    origin: GeodeticOrigin | None = None,
) -> Path:
    """Write a dataset. ``images`` maps file name → array (encoded by its extension) or the
    already-encoded file bytes (copied bit for bit). Depth maps are keyed by image name;
    ``ranges``: image name → (range m, 1-σ m) or None, written as rangefinder.csv;
    ``origin``: the ENU frame's geodetic origin, written as origin.yaml."""
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    write_camera_yaml(root / "camera.yaml", camera)
    for folder, imgs in (("images", images), ("images_right", images_right)):
        if imgs is None:
            continue
        (root / folder).mkdir(parents=True, exist_ok=True)
        for name, img in imgs.items():
            _write_image(root / folder / name, img)
    if depth:
        for name, d in depth.items():
            atomic_save_npy(root / "depth" / f"{Path(name).stem}.npy", np.asarray(d, np.float32))
    if true_frames is not None:
        write_frames_csv(root / "ground_truth" / "frames.csv", true_frames)
    if true_depth:
        for name, d in true_depth.items():
            atomic_save_npy(root / "ground_truth" / "depth" / f"{Path(name).stem}.npy",
                            np.asarray(d, np.float32))
    if true_dem is not None:
        true_dem.save_npz(root / "ground_truth" / "dem.npz")
    if ranges is not None:
        write_rangefinder_csv(root / "rangefinder.csv", ranges)
    if origin is not None:
        write_origin_yaml(root / ORIGIN_FILE, origin)
    # frames.csv last: a dataset is only complete once its index exists.
    write_frames_csv(root / "frames.csv", frames)
    return root


def _write_image(path: Path, img: NDArray[np.uint8] | bytes) -> None:
    if isinstance(img, bytes | bytearray):
        atomic_write_bytes(path, bytes(img))
        return
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), img):
            raise DatasetError(path, "OpenCV could not encode the image (extension?)")
