"""Drone photo sets (EXIF GPS + DJI XMP) → a dataset in the contract (DESIGN §4).

Pose priors
    Position from EXIF GPS (latitude, longitude) and, when present, DJI's barometric
    ``RelativeAltitude`` (height above the take-off point; far steadier than GPS height),
    otherwise the GPS altitude. Orientation from the DJI gimbal angles, which are absolute
    (world-referenced) on stabilised gimbals: ``GimbalYawDegree`` (clockwise from true
    north), ``GimbalPitchDegree`` (0 = horizon, −90 = nadir), ``GimbalRollDegree``. The flight
    attitude (``Flight*Degree``) is kept in the import report only: the gimbal decouples it.

Local frame
    ENU, metres, tangent plane at the origin (first image or centroid of the GPS fixes);
    z = 0 at the take-off point height (``AbsoluteAltitude − RelativeAltitude`` of the first
    image) when DJI data is there, else at the origin image's GPS altitude minus its
    relative altitude, i.e. the first image's GPS height. ``import_report.json`` records
    the origin (lat, lon, h), and ``origin.yaml`` (the contract's geodetic origin) makes the
    dataset georeferenced: other geodata (a LAZ in UTM) can be brought into the frame and
    reconstruct writes GeoTIFF / GeoJSON / LAS outputs (:mod:`lorna_geo.dataset.geo`,
    pyproj).

Covariances (honest defaults, configurable in :class:`ImportConfig`)
    GPS horizontal σ 2.0 m (consumer GNSS, no RTK), barometric relative altitude σ 0.5 m
    (GPS altitude 4 m without it), gimbal tilt σ 1° and yaw σ 3° (the gimbal holds its angle
    to ~0.02° but its absolute yaw comes from the compass). Written per image to the side
    file ``priors_sigma.csv`` (:func:`write_prior_sigmas`), expressed in the camera frame
    as the BA's pose priors are (rotation σ in rad about camera x, y, z; position σ in m
    along camera x, y, z; diagonal of the rotated covariance).

Yaw check (``ImportConfig.check_yaw``, on by default; run by the image-geometry checks that
:func:`lorna_geo.colmap.photo_import.import_photos` — the CLI's importer — passes in)
    The gimbal yaw is the one prior that can be grossly wrong: brighton_beach's return leg
    (DJI_0024–0029) has ``GimbalYawDegree`` (and ``FlightYawDegree``) ≈ −135° while its
    images have the orientation of the outbound leg (+45°), as the essential matrices
    between the legs and the direction of travel seen in the images both say — 180° off, 60
    of its 3° σ, which no robust BA recovers from. So after writing the images the importer
    matches the nadir photos (SIFT, the pairs the priors suggest, essential-matrix RANSAC:
    :func:`lorna_geo.colmap.ours.check_prior_yaws`), solves the yaw of every image from
    the relative rotations (maximum-inlier spanning tree, neighbour re-vote), and fixes
    the free yaw gauge with the GPS track (the direction between two GPS positions against
    the same baseline seen in the images), so the absolute yaw comes from GPS + images,
    not from the compass. Priors contradicted by ≥ ``yaw_fix_min_deg`` (20°, far outside
    the σ) are turned by the measured amount in ``frames.csv``; the EXIF values stay in
    the report's ``metadata``, the check (gauge, per-image residuals, corrections) in its
    ``yaw_check``. Smaller disagreements are left to the BA and its priors.

Intrinsics
    EXIF focal length (mm) over the sensor width (mm, from a small table of drone cameras
    or EXIF FocalPlaneXResolution), else the 35-mm-equivalent focal length, or a camera.yaml
    override; pixel sizes scaled to the working width.

Photos without GPS, unreadable or corrupt files are skipped and listed with the reason in
``import_report.json`` (and the returned :class:`ImportReport`); nothing crashes on them.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.core.errors import DatasetError
from lorna_geo.core.io import atomic_write_json
from lorna_geo.core.poses import make_pose
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.dataset.contract import (
    IMPORT_REPORT,
    Frame,
    read_camera_yaml,
    read_import_report,
    read_origin,
    reduced_decode_flag,
    write_dataset,
    write_frames_csv,
)
from lorna_geo.dataset.geo import LocalEnu, utm_from_geodetic
from lorna_geo.dataset.priors import (
    PRIORS_SIGMA_FILE,
    PriorSigma,
    camera_sigma,
    read_prior_sigmas,
    write_prior_sigmas,
)

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")

# Sensor width in mm of common drone cameras (EXIF Model), for focal mm → px.
SENSOR_WIDTH_MM = {
    "FC300S": 6.17, "FC300X": 6.17, "FC300C": 6.17,  # Phantom 3 (1/2.3")
    "FC330": 6.17, "FC220": 6.17, "FC350": 6.17,  # Phantom 4, Mavic Pro, Inspire X3
    "FC6310": 13.2, "FC6310S": 13.2, "FC6310R": 13.2,  # Phantom 4 Pro (1")
    "L1D-20C": 13.2, "FC7303": 6.3, "FC3170": 6.3, "FC2103": 6.17,
}

# --------------------------------------------------------------------------------------------
# Metadata
# --------------------------------------------------------------------------------------------
@dataclass
class PhotoMeta:
    """What the importer reads from one photo. Angles in degrees, heights in metres."""

    file: str
    width: int
    height: int
    lat: float
    lon: float
    gps_alt: float | None = None
    relative_alt: float | None = None
    absolute_alt: float | None = None
    gimbal_roll: float | None = None
    gimbal_pitch: float | None = None
    gimbal_yaw: float | None = None
    flight_roll: float | None = None
    flight_pitch: float | None = None
    flight_yaw: float | None = None
    focal_mm: float | None = None
    focal35_mm: float | None = None
    focal_plane_x_res: float | None = None  # px per unit (EXIF FocalPlaneXResolution)
    focal_plane_unit: int | None = None
    make: str = ""
    model: str = ""
    datetime: str = ""


class PhotoSkipError(Exception):
    """A photo that cannot be used; the message says why."""


def _rat(v: object) -> float:
    return float(v)  # PIL IFDRational / tuples are float()-able element-wise


def _dms(v: object, ref: object) -> float:
    d, m, s = (_rat(x) for x in v)  # type: ignore[union-attr]
    sign = -1.0 if str(ref).strip("\x00 ").upper() in ("S", "W") else 1.0
    return sign * (d + m / 60.0 + s / 3600.0)


_XMP_KEYS = {
    "RelativeAltitude": "relative_alt", "AbsoluteAltitude": "absolute_alt",
    "GimbalRollDegree": "gimbal_roll", "GimbalPitchDegree": "gimbal_pitch",
    "GimbalYawDegree": "gimbal_yaw", "FlightRollDegree": "flight_roll",
    "FlightPitchDegree": "flight_pitch", "FlightYawDegree": "flight_yaw",
}


def parse_dji_xmp(xmp: bytes | str | None) -> dict[str, float]:
    """DJI ``drone-dji:*`` attributes (or elements) of an XMP packet → PhotoMeta fields."""
    if not xmp:
        return {}
    text = xmp.decode("utf-8", "replace") if isinstance(xmp, bytes | bytearray) else str(xmp)
    out: dict[str, float] = {}
    for key, fld in _XMP_KEYS.items():
        m = (re.search(rf'drone-dji:{key}\s*=\s*"([^"]+)"', text)
             or re.search(rf"<drone-dji:{key}>([^<]+)</drone-dji:{key}>", text))
        if m:
            try:
                out[fld] = float(m.group(1))
            except ValueError:
                log.warning("XMP %s=%r is not a number; ignored", key, m.group(1))
    return out


def read_photo_meta(path: str | Path) -> PhotoMeta:
    """EXIF + DJI XMP of one photo. Raises :class:`PhotoSkipError` with the reason when the file
    is unreadable or has no GPS position."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        with Image.open(path) as im:
            w, h = im.size
            exif = im.getexif()
            xmp = im.info.get("xmp")
            # Decode (JPEG: at 1/8 scale through DCT scaling, fast) so that truncated or
            # corrupt files fail here, not later.
            im.draft("RGB", (max(1, w // 8), max(1, h // 8)))
            im.load()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise PhotoSkipError(f"unreadable or corrupt image ({type(e).__name__}: {e})") from None
    gps = exif.get_ifd(0x8825) if exif else {}
    if not gps or 2 not in gps or 4 not in gps:
        raise PhotoSkipError("no GPS position in EXIF (GPSLatitude/GPSLongitude missing)")
    try:
        lat, lon = _dms(gps[2], gps.get(1, "N")), _dms(gps[4], gps.get(3, "E"))
    except (TypeError, ValueError, ZeroDivisionError) as e:
        raise PhotoSkipError(f"malformed EXIF GPS ({e})") from None
    if not (np.isfinite(lat) and np.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180):
        raise PhotoSkipError(f"EXIF GPS out of range (lat {lat}, lon {lon})")
    meta = PhotoMeta(path.name, int(w), int(h), lat, lon)
    if 6 in gps:
        alt = _rat(gps[6])
        meta.gps_alt = -alt if gps.get(5) in (b"\x01", 1) else alt
    ex = exif.get_ifd(0x8769)

    def num(tag: int) -> float | None:
        v = ex.get(tag)
        try:
            f = float(v) if v is not None else None
        except (TypeError, ValueError):
            return None
        return f if f is not None and np.isfinite(f) and f > 0 else None

    meta.focal_mm = num(37386)
    meta.focal35_mm = num(41989)
    meta.focal_plane_x_res = num(41486)
    unit = ex.get(41488)
    meta.focal_plane_unit = int(unit) if isinstance(unit, int) else None
    meta.make = str(exif.get(271, "")).strip("\x00 ")
    meta.model = str(exif.get(272, "")).strip("\x00 ")
    meta.datetime = str(ex.get(36867) or exif.get(306) or "").strip("\x00 ")
    for k, v in parse_dji_xmp(xmp).items():
        setattr(meta, k, v)
    return meta


def camera_from_meta(meta: PhotoMeta) -> Camera:
    """Pinhole intrinsics at the photo's full size from EXIF (principal point at the image
    centre, no distortion). Raises :class:`PhotoSkipError` when EXIF has no usable focal length."""
    w, h = meta.width, meta.height
    f_px = None
    sensor = SENSOR_WIDTH_MM.get(meta.model.upper())
    if meta.focal_mm and sensor:
        f_px = meta.focal_mm / sensor * w
    elif meta.focal_mm and meta.focal_plane_x_res:
        mm_per_unit = {2: 25.4, 3: 10.0, 4: 1.0}.get(meta.focal_plane_unit or 2, 25.4)
        f_px = meta.focal_mm * meta.focal_plane_x_res / mm_per_unit
    elif meta.focal35_mm:
        # 35-mm equivalent refers to the 36 mm frame width on the long side.
        f_px = meta.focal35_mm / 36.0 * max(w, h)
    if f_px is None:
        raise PhotoSkipError("no focal length in EXIF (FocalLength with a known sensor, or "
                        "FocalLengthIn35mmFilm); give --camera camera.yaml")
    return Camera(w, h, f_px, f_px, (w - 1) / 2.0, (h - 1) / 2.0)


def gimbal_rotation(yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> NDArray[np.float64]:
    """Camera→world rotation (3, 3), ENU world, OpenCV optical camera, from DJI gimbal
    angles: yaw clockwise from north, pitch up from the horizon (−90 = nadir, image top
    towards the yaw heading), roll clockwise about the optical axis seen from behind."""
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    heading = np.array([np.sin(y), np.cos(y), 0.0])
    right = np.array([np.cos(y), -np.sin(y), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    fwd = np.cos(p) * heading + np.sin(p) * up
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd], axis=1)
    c, s = np.cos(r), np.sin(r)
    return R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------------------------
# Import
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ImportConfig:
    """Importer settings. Sigmas are 1-σ; angles in degrees (DESIGN §3)."""

    # width (px) of the images written; None: as the camera took them. The dense step
    # then reads them at the width that resolves the lander's limit rock (reconstruct's
    # resolution-aware choice), which a fixed working width would cap
    width: int | None = None
    # the width (px) the SfM works at (features, matching, the BA; and the import's own
    # checks of the priors against the images), recorded in import_report.json: the poses
    # do not depend on how wide the images are stored (lewis at 2000 px: 1.19° from a
    # COLMAP at 2000 px against 0.80° at 1000 px). None: the images' width
    sfm_width: int | None = 1000
    origin: str = "first"  # "first" image or "centroid" of the GPS fixes
    sigma_gps_horizontal_m: float = 2.0
    # a geotag without the drone's flight data (no DJI XMP: a camera-side or logger GPS):
    # its fix is not synchronised with the shutter by the flight controller, and at
    # survey speeds (10-20 m/s) a fraction of a second is metres. 2 m there held
    # odm_data_seneca's cameras 2.2 m from COLMAP's after Sim(3); 5 m: 0.29 m
    sigma_geotag_horizontal_m: float = 5.0
    sigma_relative_alt_m: float = 0.5
    sigma_gps_alt_m: float = 4.0
    sigma_tilt_deg: float = 1.0
    sigma_yaw_deg: float = 3.0
    default_pitch_deg: float = -90.0  # when the photo has no gimbal data (assume nadir)
    # photos without gimbal attitude: the nadir guess (yaw from the GPS track) is held
    # loosely until the images say better (colmap.photo_import's attitude check)
    sigma_tilt_unknown_deg: float = 20.0
    sigma_yaw_unknown_deg: float = 60.0
    jpeg_quality: int = 95
    # check the prior yaws against the image geometry (nadir sets; see the module docstring)
    check_yaw: bool = True
    yaw_fix_min_deg: float = 20.0
    yaw_check_features: int = 3000
    # photos without gimbal attitude: rotations from the images (rotation averaging + GPS
    # gauge, colmap.attitude) replace the nadir guess, held at this σ (all three axes)
    attitude_from_images: bool = False
    sigma_attitude_images_deg: float = 3.0
    attitude_neighbors: int = 6


@dataclass
class ImportReport:
    """What was imported and what was skipped (file → reason)."""

    out: str
    imported: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    origin: dict[str, float] = field(default_factory=dict)
    camera: dict[str, object] = field(default_factory=dict)
    camera_source: str = ""
    # the camera is EXIF's nominal focal length with an unknown lens (no camera.yaml
    # override): the SfM calibrates it (OursConfig.lens "auto")
    camera_nominal: bool = False
    metadata: dict[str, dict[str, object]] = field(default_factory=dict)
    # the width (px) the SfM works at (ImportConfig.sfm_width, never above the images')
    sfm_width_px: int | None = None
    # references for reconstruct/compare-colmap: {"cloud": LAS/LAZ path, "colmap": bool}
    reference: dict[str, object] = field(default_factory=dict)
    # prior-yaw check: gauge info and {file: correction deg} of the priors corrected
    yaw_check: dict[str, object] = field(default_factory=dict)
    # attitude from the images (photos without gimbal data): per photo tilt/yaw or why not
    attitude_check: dict[str, object] = field(default_factory=dict)

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def _timestamp(meta: PhotoMeta) -> float | None:
    try:
        return datetime.strptime(meta.datetime, "%Y:%m:%d %H:%M:%S").timestamp()
    except ValueError:
        return None


def _track_yaws_deg(enu: NDArray[np.float64]) -> list[float]:
    """Heading (deg clockwise from north) of the GPS track at each photo: the direction
    from the previous photo to the next (one-sided at the ends; 0 for a single photo)."""
    n = len(enu)
    out = []
    for k in range(n):
        a, b = enu[max(k - 1, 0), :2], enu[min(k + 1, n - 1), :2]
        d = b - a
        out.append(float(np.degrees(np.arctan2(d[0], d[1]))) if np.hypot(*d) > 1e-6 else 0.0)
    return out


def _read_8bit(path: Path, full_width: int, target_width: int) -> NDArray[np.uint8] | None:
    """The photo as 8-bit BGR: JPEGs decoded at reduced size; 16-bit images (multispectral
    TIFFs) stretched from their 0.5–99.5 % range, which OpenCV's 8-bit conversion would
    leave at a few grey levels."""
    img = cv2.imread(str(path), reduced_decode_flag(full_width, target_width))
    if img is None or path.suffix.lower() not in (".tif", ".tiff", ".png"):
        return img
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16:
        return img
    lo, hi = np.percentile(raw, [0.5, 99.5])
    u8 = np.clip((raw.astype(np.float32) - lo) * (255.0 / max(hi - lo, 1.0)), 0, 255).astype(np.uint8)
    return cv2.cvtColor(u8, cv2.COLOR_GRAY2BGR) if u8.ndim == 2 else u8[:, :, :3]


#: A check of the EXIF priors against the images, run by :func:`import_photos` once the
#: images and frames.csv are written: (dataset root, frames, world-axis prior sigmas
#: {image: (rotation σ rad about world x, y, z; position σ m)}, report, progress) → the
#: checked frames. It may tighten or widen the sigmas in place and record what it did
#: in the report. The image-geometry checks live above the dataset layer
#: (:func:`lorna_geo.colmap.photo_import.import_photos` passes them).
PriorCheck = Callable[[Path, list[Frame], dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]],
                       "ImportReport", ProgressFn], list[Frame]]


def import_photos(
    src: str | Path,
    out: str | Path,
    cfg: ImportConfig | None = None,
    camera_yaml: str | Path | None = None,
    progress: ProgressFn = null_progress,
    reference_cloud: str | Path | None = None,
    colmap_reference: bool = False,
    check: PriorCheck | None = None,
) -> ImportReport:
    """Import a folder of geotagged photos into a contract dataset at ``out``.

    Writes ``camera.yaml`` (EXIF-derived or the ``camera_yaml`` override, at the images'
    width), ``images/`` (JPEG, as wide as the photos or ``cfg.width`` px), ``frames.csv`` (wTc
    priors in local ENU, sorted by capture time then name), ``priors_sigma.csv`` and
    ``import_report.json`` (origin, skipped files with reasons, raw metadata, and the
    references ``reconstruct`` compares against: ``reference_cloud``, a LAS/LAZ in UTM such
    as ODM's model.laz — its absolute path is recorded, nothing is copied — and
    ``colmap_reference``, run pycolmap as a reference model), and ``origin.yaml`` (the
    ENU frame's geodetic origin). ``check``: the priors' check against the images
    (:data:`PriorCheck`; none here, the photo importer of :mod:`lorna_geo.colmap` passes
    the image-geometry checks). Raises
    :class:`DatasetError` when no photo is usable or the reference cloud is absent.
    """
    cfg = cfg or ImportConfig()
    src, out = Path(src), Path(out)
    if not src.is_dir():
        raise DatasetError(src, "photo folder not found")
    files = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise DatasetError(src, f"no photos ({', '.join(IMAGE_SUFFIXES)}) in the folder")
    rep = ImportReport(out=str(out))
    if reference_cloud is not None:
        if not Path(reference_cloud).is_file():
            raise DatasetError(reference_cloud, "reference point cloud not found")
        rep.reference["cloud"] = str(Path(reference_cloud).resolve())
    if colmap_reference:
        rep.reference["colmap"] = True
    metas: list[PhotoMeta] = []
    for p in files:
        try:
            metas.append(read_photo_meta(p))
        except PhotoSkipError as e:
            rep.skipped[p.name] = str(e)
            log.warning("skipping %s: %s", p.name, e)
    override = read_camera_yaml(camera_yaml) if camera_yaml is not None else None
    cams: dict[str, Camera] = {}
    kept: list[PhotoMeta] = []
    for m in metas:
        if override is not None:
            if (m.width, m.height) != (override.width, override.height) and \
                    abs(m.width / m.height - override.width / override.height) > 1e-3:
                rep.skipped[m.file] = (f"{m.width}x{m.height} does not match the aspect of the "
                                       f"camera override {override.width}x{override.height}")
                continue
            cams[m.file] = override.scaled(m.width / override.width) \
                if m.width != override.width else override
        else:
            try:
                cams[m.file] = camera_from_meta(m)
            except PhotoSkipError as e:
                rep.skipped[m.file] = str(e)
                continue
        kept.append(m)
    # One camera per dataset (the contract): keep photos of the most common size.
    if kept:
        sizes = [(m.width, m.height) for m in kept]
        main = max(set(sizes), key=sizes.count)
        for m in [m for m in kept if (m.width, m.height) != main]:
            rep.skipped[m.file] = f"size {m.width}x{m.height} differs from the set's {main[0]}x{main[1]}"
        kept = [m for m in kept if (m.width, m.height) == main]
    if not kept:
        raise DatasetError(src, "no usable photo: " + "; ".join(f"{k}: {v}" for k, v in
                                                                 rep.skipped.items()))
    kept.sort(key=lambda m: (_timestamp(m) or 0.0, m.file))
    cam_full = cams[kept[0].file]
    s = 1.0 if cfg.width is None or cfg.width >= cam_full.width else cfg.width / cam_full.width
    camera = cam_full.scaled(s) if s != 1.0 else cam_full
    rep.camera_source = "camera.yaml override" if override is not None else (
        f"EXIF focal {kept[0].focal_mm} mm, model {kept[0].model!r}")
    rep.camera_nominal = override is None
    rep.camera = camera.to_dict()
    if cfg.sfm_width is not None and cfg.sfm_width < camera.width:
        rep.sfm_width_px = int(cfg.sfm_width)

    # Origin: horizontal at the first image (or the centroid); vertical at the take-off
    # height when DJI relative altitude exists.
    m0 = kept[0]
    lat0, lon0 = (m0.lat, m0.lon) if cfg.origin == "first" else (
        float(np.mean([m.lat for m in kept])), float(np.mean([m.lon for m in kept])))
    if cfg.origin not in ("first", "centroid"):
        raise ValueError(f"ImportConfig.origin must be 'first' or 'centroid', got {cfg.origin!r}")
    abs0 = m0.absolute_alt if m0.absolute_alt is not None else m0.gps_alt
    h0 = (abs0 or 0.0) - (m0.relative_alt or 0.0)
    enu = LocalEnu(lat0, lon0, h0)
    rep.origin = {"lat": lat0, "lon": lon0, "h": h0}

    frames, images = [], {}
    sig_world: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
    track_yaw = _track_yaws_deg(enu.to_enu([m.lat for m in kept], [m.lon for m in kept], h0))
    t_first = _timestamp(kept[0])
    used_ts: set[float] = set()
    for k, m in enumerate(kept):
        progress(k + 1, len(kept), m.file)
        img = _read_8bit(src / m.file, m.width, camera.width)
        if img is None:
            rep.skipped[m.file] = "OpenCV cannot decode the image"
            continue
        if (img.shape[1], img.shape[0]) != (camera.width, camera.height):
            img = cv2.resize(img, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
        if m.relative_alt is not None:
            z = h0 + m.relative_alt
            sig_z = cfg.sigma_relative_alt_m
        else:
            z = m.gps_alt if m.gps_alt is not None else h0
            sig_z = cfg.sigma_gps_alt_m
        p = enu.to_enu(m.lat, m.lon, z)[0]
        if m.gimbal_pitch is not None or m.gimbal_yaw is not None:
            source, sig_tilt, sig_yaw = "gimbal", cfg.sigma_tilt_deg, cfg.sigma_yaw_deg
            yaw = m.gimbal_yaw if m.gimbal_yaw is not None else (m.flight_yaw or 0.0)
        else:  # no attitude: nadir, image top along the flight direction (GPS track)
            source = ("flight yaw, nadir assumed" if m.flight_yaw is not None
                      else "none: nadir, yaw of the GPS track")
            sig_tilt, sig_yaw = cfg.sigma_tilt_unknown_deg, cfg.sigma_yaw_unknown_deg
            yaw = m.flight_yaw if m.flight_yaw is not None else track_yaw[k]
        R = gimbal_rotation(yaw, m.gimbal_pitch if m.gimbal_pitch is not None
                            else cfg.default_pitch_deg, m.gimbal_roll or 0.0)
        ts = _timestamp(m)
        ts = float(k) if ts is None or t_first is None else ts - t_first
        while ts in used_ts:  # EXIF time has 1 s resolution
            ts += 1e-3
        used_ts.add(ts)
        name = Path(m.file).stem + ".jpg"
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        if not ok:
            rep.skipped[m.file] = "OpenCV could not re-encode the image"
            continue
        images[name] = buf.tobytes()
        frames.append(Frame(name, ts, make_pose(R, p)))
        sig_xy = (cfg.sigma_gps_horizontal_m if m.relative_alt is not None or source == "gimbal"
                  else cfg.sigma_geotag_horizontal_m)
        sig_world[name] = (np.radians([sig_tilt, sig_tilt, sig_yaw]),
                           np.array([sig_xy, sig_xy, sig_z]))
        rep.imported.append(m.file)
        rep.metadata[m.file] = {k2: v for k2, v in asdict(m).items() if v not in (None, "")}
        rep.metadata[m.file]["attitude_source"] = source
    if not frames:
        raise DatasetError(src, "no usable photo after decoding")
    write_dataset(out, camera, frames, images, origin=enu.origin())
    if check is not None and len(frames) >= 2:
        checked = check(out, frames, sig_world, rep, progress)
        if any(not np.array_equal(a.wTc, b.wTc) for a, b in zip(frames, checked, strict=True)):
            write_frames_csv(out / "frames.csv", checked)
        frames = checked
    # sigmas in the camera frame of the (possibly corrected) prior, as the BA takes them
    sigmas = {fr.image: PriorSigma(camera_sigma(fr.wTc[:3, :3], sig_world[fr.image][0]),
                                   camera_sigma(fr.wTc[:3, :3], sig_world[fr.image][1]))
              for fr in frames}
    write_prior_sigmas(out, sigmas)
    atomic_write_json(out / IMPORT_REPORT, rep.to_dict())
    log.info("imported %d photos into %s, skipped %d", len(frames), out, len(rep.skipped))
    return rep


def recorded_sfm_width(root: str | Path) -> int | None:
    """The SfM working width (px) import-photos recorded for the dataset at ``root``
    (``import_report.json`` → ``sfm_width_px``); None without one (the images' width)."""
    w = (read_import_report(root) or {}).get("sfm_width_px")
    return int(w) if isinstance(w, int | float) and w > 0 else None


def recorded_nominal_camera(root: str | Path) -> bool:
    """Whether import-photos took the camera of the dataset at ``root`` from the photos'
    EXIF (``camera_nominal``; older reports: a ``camera_source`` of "EXIF …"), not from a
    calibrated camera.yaml. False without an import report."""
    rep = read_import_report(root) or {}
    if isinstance(rep.get("camera_nominal"), bool):
        return bool(rep["camera_nominal"])
    return str(rep.get("camera_source", "")).startswith("EXIF")


def source_name(rep: ImportReport, image: str) -> str:
    """The source photo name of a dataset image (``DJI_0018.jpg`` ← ``DJI_0018.JPG``)."""
    stem = Path(image).stem
    return next(f for f in rep.imported if Path(f).stem == stem)


def read_import_origin(root: str | Path) -> LocalEnu | None:
    """The ENU frame of a dataset with a geodetic origin (``origin.yaml``, or the origin
    an older import-photos recorded in ``import_report.json``); None without one."""
    o = read_origin(root)
    return LocalEnu.of(o) if o is not None else None


__all__ = ["PRIORS_SIGMA_FILE", "ImportConfig", "ImportReport", "LocalEnu", "PhotoMeta",
           "PhotoSkipError", "PriorCheck", "PriorSigma", "camera_from_meta", "gimbal_rotation",
           "import_photos", "parse_dji_xmp", "read_import_origin", "read_photo_meta", "recorded_sfm_width",
           "read_prior_sigmas", "source_name", "utm_from_geodetic", "write_prior_sigmas"]
