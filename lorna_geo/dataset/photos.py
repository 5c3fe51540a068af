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
    the origin (lat, lon, h) so other geodata (a LAZ in UTM) can be brought into the frame
    (:class:`LocalEnu`, :func:`utm_from_geodetic`).

Covariances (honest defaults, configurable in :class:`ImportConfig`)
    GPS horizontal σ 2.0 m (consumer GNSS, no RTK), barometric relative altitude σ 0.5 m
    (GPS altitude 4 m without it), gimbal tilt σ 1° and yaw σ 3° (the gimbal holds its angle
    to ~0.02° but its absolute yaw comes from the compass). Written per image to the side
    file ``priors_sigma.csv`` (:func:`write_prior_sigmas`), expressed in the camera frame
    as the BA's pose priors are (rotation σ in rad about camera x, y, z; position σ in m
    along camera x, y, z; diagonal of the rotated covariance).

Yaw check (``ImportConfig.check_yaw``, on by default)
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

import csv
import io
import logging
import re
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.core.errors import DatasetError
from lorna_geo.core.io import atomic_write_json, atomic_write_text
from lorna_geo.core.poses import make_pose, rot_z
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.dataset.contract import Frame, read_camera_yaml, write_dataset

log = logging.getLogger(__name__)

PRIORS_SIGMA_FILE = "priors_sigma.csv"
PRIORS_SIGMA_HEADER = ["image", "sigma_rx_rad", "sigma_ry_rad", "sigma_rz_rad",
                       "sigma_tx_m", "sigma_ty_m", "sigma_tz_m"]
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")

# Sensor width in mm of common drone cameras (EXIF Model), for focal mm → px.
SENSOR_WIDTH_MM = {
    "FC300S": 6.17, "FC300X": 6.17, "FC300C": 6.17,  # Phantom 3 (1/2.3")
    "FC330": 6.17, "FC220": 6.17, "FC350": 6.17,  # Phantom 4, Mavic Pro, Inspire X3
    "FC6310": 13.2, "FC6310S": 13.2, "FC6310R": 13.2,  # Phantom 4 Pro (1")
    "L1D-20C": 13.2, "FC7303": 6.3, "FC3170": 6.3, "FC2103": 6.17,
}

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


# --------------------------------------------------------------------------------------------
# Prior sigmas side file
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PriorSigma:
    """Standard deviations of one pose prior, camera frame: rotation (3,) rad about the
    camera x, y, z axes; position (3,) m along them."""

    sigma_rot_rad: NDArray[np.float64]
    sigma_pos_m: NDArray[np.float64]


def write_prior_sigmas(root: str | Path, sigmas: dict[str, PriorSigma]) -> None:
    """Write ``<root>/priors_sigma.csv`` (one row per image)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(PRIORS_SIGMA_HEADER)
    for name, s in sigmas.items():
        w.writerow([name, *(repr(float(v)) for v in s.sigma_rot_rad),
                    *(repr(float(v)) for v in s.sigma_pos_m)])
    atomic_write_text(Path(root) / PRIORS_SIGMA_FILE, buf.getvalue())


def read_prior_sigmas(root: str | Path) -> dict[str, PriorSigma] | None:
    """Read ``<root>/priors_sigma.csv``; None when the dataset has none."""
    path = Path(root) / PRIORS_SIGMA_FILE
    if not path.is_file():
        return None
    rows = list(csv.reader(io.StringIO(path.read_text())))
    if not rows or [h.strip() for h in rows[0]] != PRIORS_SIGMA_HEADER:
        raise DatasetError(path, f"bad header; expected {','.join(PRIORS_SIGMA_HEADER)}",
                           field="header")
    out: dict[str, PriorSigma] = {}
    for lineno, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        try:
            v = np.array([float(x) for x in row[1:7]])
        except ValueError:
            raise DatasetError(path, f"line {lineno}: non-numeric sigma", field=f"line {lineno}"
                               ) from None
        if v.size != 6 or not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise DatasetError(path, f"line {lineno}: expected 6 positive finite sigmas",
                               field=f"line {lineno}")
        out[row[0].strip()] = PriorSigma(v[:3], v[3:])
    return out


# --------------------------------------------------------------------------------------------
# Geodesy: WGS84 → local ENU, and UTM (for reference geodata such as an ODM model.laz)
# --------------------------------------------------------------------------------------------
def geodetic_to_ecef(lat_deg: NDArray | float, lon_deg: NDArray | float,
                     h_m: NDArray | float) -> NDArray[np.float64]:
    """WGS84 latitude/longitude (deg), ellipsoidal height (m) → ECEF (N, 3) m."""
    lat, lon = np.radians(np.atleast_1d(lat_deg)), np.radians(np.atleast_1d(lon_deg))
    h = np.broadcast_to(np.asarray(h_m, float), lat.shape)
    n = WGS84_A / np.sqrt(1 - WGS84_E2 * np.sin(lat) ** 2)
    return np.stack([(n + h) * np.cos(lat) * np.cos(lon), (n + h) * np.cos(lat) * np.sin(lon),
                     (n * (1 - WGS84_E2) + h) * np.sin(lat)], axis=1)


@dataclass(frozen=True)
class LocalEnu:
    """Local tangent-plane ENU frame at (lat0, lon0, h0) (deg, deg, m)."""

    lat0: float
    lon0: float
    h0: float

    def _R(self) -> NDArray[np.float64]:
        la, lo = np.radians(self.lat0), np.radians(self.lon0)
        return np.array([[-np.sin(lo), np.cos(lo), 0.0],
                         [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)],
                         [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)]])

    def to_enu(self, lat_deg: NDArray | float, lon_deg: NDArray | float,
               h_m: NDArray | float) -> NDArray[np.float64]:
        """Geodetic → ENU (N, 3) m."""
        d = geodetic_to_ecef(lat_deg, lon_deg, h_m) - geodetic_to_ecef(self.lat0, self.lon0, self.h0)
        return d @ self._R().T

    def utm_to_enu_affine(self, zone: int, north: bool = True,
                          span_m: float = 500.0) -> NDArray[np.float64]:
        """2×3 affine A with [e, n] ≈ A·[E_utm, N_utm, 1] near the origin (fitted on a grid
        of ±span_m; sub-millimetre over a few hundred metres: UTM's convergence and scale
        factor are constant to first order there). Heights map as z = h − h0."""
        dlat = span_m / 111_000.0
        dlon = span_m / (111_000.0 * np.cos(np.radians(self.lat0)))
        la, lo = np.meshgrid(np.linspace(self.lat0 - dlat, self.lat0 + dlat, 7),
                             np.linspace(self.lon0 - dlon, self.lon0 + dlon, 7))
        la, lo = la.ravel(), lo.ravel()
        enu = self.to_enu(la, lo, self.h0)[:, :2]
        E, N = utm_from_geodetic(la, lo, zone, north)
        M = np.stack([E, N, np.ones_like(E)], axis=1)
        A, *_ = np.linalg.lstsq(M, enu, rcond=None)
        return A.T


def utm_from_geodetic(lat_deg: NDArray | float, lon_deg: NDArray | float, zone: int,
                      north: bool = True) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """WGS84 → UTM easting/northing (m) in ``zone`` (Krüger series to n⁴, < 1 mm in zone)."""
    lat, lon = np.radians(np.atleast_1d(lat_deg)), np.radians(np.atleast_1d(lon_deg))
    lon0 = np.radians(-183.0 + 6.0 * zone)
    n = WGS84_F / (2 - WGS84_F)
    A = WGS84_A / (1 + n) * (1 + n ** 2 / 4 + n ** 4 / 64)
    alpha = [n / 2 - 2 * n ** 2 / 3 + 5 * n ** 3 / 16 + 41 * n ** 4 / 180,
             13 * n ** 2 / 48 - 3 * n ** 3 / 5 + 557 * n ** 4 / 1440,
             61 * n ** 3 / 240 - 103 * n ** 4 / 140,
             49561 * n ** 4 / 161280]
    e = np.sqrt(WGS84_E2)
    t = np.sinh(np.arctanh(np.sin(lat)) - e * np.arctanh(e * np.sin(lat)))
    xi_p = np.arctan2(t, np.cos(lon - lon0))
    eta_p = np.arctanh(np.sin(lon - lon0) / np.sqrt(1 + t ** 2))
    xi, eta = xi_p.copy(), eta_p.copy()
    for j, a in enumerate(alpha, start=1):
        xi += a * np.sin(2 * j * xi_p) * np.cosh(2 * j * eta_p)
        eta += a * np.cos(2 * j * xi_p) * np.sinh(2 * j * eta_p)
    k0 = 0.9996
    E = 500000.0 + k0 * A * eta
    N = k0 * A * xi + (0.0 if north else 10_000_000.0)
    return E, N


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

    width: int | None = 1000
    origin: str = "first"  # "first" image or "centroid" of the GPS fixes
    sigma_gps_horizontal_m: float = 2.0
    sigma_relative_alt_m: float = 0.5
    sigma_gps_alt_m: float = 4.0
    sigma_tilt_deg: float = 1.0
    sigma_yaw_deg: float = 3.0
    default_pitch_deg: float = -90.0  # when the photo has no gimbal data (assume nadir)
    jpeg_quality: int = 95
    # check the prior yaws against the image geometry (nadir sets; see the module docstring)
    check_yaw: bool = True
    yaw_fix_min_deg: float = 20.0
    yaw_check_features: int = 3000


@dataclass
class ImportReport:
    """What was imported and what was skipped (file → reason)."""

    out: str
    imported: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    origin: dict[str, float] = field(default_factory=dict)
    camera: dict[str, object] = field(default_factory=dict)
    camera_source: str = ""
    metadata: dict[str, dict[str, object]] = field(default_factory=dict)
    # references for reconstruct/compare-colmap: {"cloud": LAS/LAZ path, "colmap": bool}
    reference: dict[str, object] = field(default_factory=dict)
    # prior-yaw check: gauge info and {file: correction deg} of the priors corrected
    yaw_check: dict[str, object] = field(default_factory=dict)

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def _timestamp(meta: PhotoMeta) -> float | None:
    try:
        return datetime.strptime(meta.datetime, "%Y:%m:%d %H:%M:%S").timestamp()
    except ValueError:
        return None


def _reduced_flag(full_width: int, target_width: int) -> int:
    """The fastest OpenCV decode flag that still yields at least ``target_width`` px."""
    for k, flag in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4),
                    (2, cv2.IMREAD_REDUCED_COLOR_2)):
        if full_width // k >= target_width:
            return flag
    return cv2.IMREAD_COLOR


def _camera_sigma(R_wc: NDArray, sig_world: NDArray) -> NDArray[np.float64]:
    """Diagonal of R_cw·diag(σ²)·R_wc, square-rooted: world-axis sigmas → camera axes."""
    C = R_wc.T @ np.diag(np.asarray(sig_world, float) ** 2) @ R_wc
    return np.sqrt(np.clip(np.diag(C), 1e-18, None))


def import_photos(
    src: str | Path,
    out: str | Path,
    cfg: ImportConfig | None = None,
    camera_yaml: str | Path | None = None,
    progress: ProgressFn = null_progress,
    reference_cloud: str | Path | None = None,
    colmap_reference: bool = False,
) -> ImportReport:
    """Import a folder of geotagged photos into a contract dataset at ``out``.

    Writes ``camera.yaml`` (EXIF-derived or the ``camera_yaml`` override, at the working
    width), ``images/`` (downscaled to ``cfg.width`` px wide, JPEG), ``frames.csv`` (wTc
    priors in local ENU, sorted by capture time then name), ``priors_sigma.csv`` and
    ``import_report.json`` (origin, skipped files with reasons, raw metadata, and the
    references ``reconstruct`` compares against: ``reference_cloud``, a LAS/LAZ in UTM such
    as ODM's model.laz — its absolute path is recorded, nothing is copied — and
    ``colmap_reference``, run pycolmap as a reference model). Raises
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
    rep.camera = camera.to_dict()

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
    t_first = _timestamp(kept[0])
    used_ts: set[float] = set()
    for k, m in enumerate(kept):
        progress(k + 1, len(kept), m.file)
        img = cv2.imread(str(src / m.file), _reduced_flag(m.width, camera.width))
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
        R = gimbal_rotation(m.gimbal_yaw if m.gimbal_yaw is not None else (m.flight_yaw or 0.0),
                            m.gimbal_pitch if m.gimbal_pitch is not None else cfg.default_pitch_deg,
                            m.gimbal_roll or 0.0)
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
        sig_world[name] = (np.radians([cfg.sigma_tilt_deg, cfg.sigma_tilt_deg, cfg.sigma_yaw_deg]),
                           np.array([cfg.sigma_gps_horizontal_m, cfg.sigma_gps_horizontal_m, sig_z]))
        rep.imported.append(m.file)
        rep.metadata[m.file] = {k2: v for k2, v in asdict(m).items() if v not in (None, "")}
    if not frames:
        raise DatasetError(src, "no usable photo after decoding")
    write_dataset(out, camera, frames, images)
    if cfg.check_yaw and len(frames) >= 2:
        frames = _check_yaws(out, frames, cfg, rep, progress)
    # sigmas in the camera frame of the (possibly corrected) prior, as the BA takes them
    sigmas = {fr.image: PriorSigma(_camera_sigma(fr.wTc[:3, :3], sig_world[fr.image][0]),
                                   _camera_sigma(fr.wTc[:3, :3], sig_world[fr.image][1]))
              for fr in frames}
    write_prior_sigmas(out, sigmas)
    atomic_write_json(out / "import_report.json", rep.to_dict())
    log.info("imported %d photos into %s, skipped %d", len(frames), out, len(rep.skipped))
    return rep


def _src_name(rep: ImportReport, image: str) -> str:
    """The source photo name of a dataset image (``DJI_0018.jpg`` ← ``DJI_0018.JPG``)."""
    stem = Path(image).stem
    return next(f for f in rep.imported if Path(f).stem == stem)


def _check_yaws(out: Path, frames: list[Frame], cfg: ImportConfig, rep: ImportReport,
                progress: ProgressFn) -> list[Frame]:
    """Correct prior yaws that the image geometry contradicts by ≥ ``cfg.yaw_fix_min_deg``
    (:func:`lorna_geo.colmap.ours.check_prior_yaws`), rewrite frames.csv, and record the
    check in ``rep.yaw_check``."""
    from lorna_geo.colmap.config import OursConfig
    from lorna_geo.colmap.ours import check_prior_yaws
    from lorna_geo.dataset.contract import read_dataset, write_frames_csv

    ds = read_dataset(out, check_images=False)
    psi, info = check_prior_yaws(ds, OursConfig(max_features=cfg.yaw_check_features),
                                 progress=lambda *a: None)
    fixed: dict[str, float] = {}
    out_frames = []
    for fr, a in zip(frames, psi, strict=True):
        T = fr.wTc.copy()
        if abs(np.degrees(a)) >= cfg.yaw_fix_min_deg:
            T[:3, :3] = rot_z(a) @ T[:3, :3]
            fixed[_src_name(rep, fr.image)] = float(np.degrees(a))
            log.info("%s: EXIF/XMP yaw contradicts the image geometry by %+.1f deg; prior "
                     "corrected", fr.image, np.degrees(a))
        out_frames.append(Frame(fr.image, fr.timestamp, T))
    unchecked = set(info.pop("unchecked", []))
    rep.yaw_check = {**info, "min_correction_deg": cfg.yaw_fix_min_deg,
                     "residual_deg": {_src_name(rep, f.image): None if k in unchecked
                                      else float(np.degrees(a))
                                      for k, (f, a) in enumerate(zip(frames, psi, strict=True))},
                     "corrected_deg": fixed}
    if fixed:
        write_frames_csv(out / "frames.csv", out_frames)
    progress(len(frames), len(frames), f"yaw check: {len(fixed)} corrected")
    return out_frames


def read_import_origin(root: str | Path) -> LocalEnu | None:
    """The ENU origin recorded by :func:`import_photos` in ``import_report.json``."""
    import json

    p = Path(root) / "import_report.json"
    if not p.is_file():
        return None
    o = json.loads(p.read_text()).get("origin") or {}
    if not {"lat", "lon", "h"} <= set(o):
        return None
    return LocalEnu(float(o["lat"]), float(o["lon"]), float(o["h"]))
