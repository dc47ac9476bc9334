"""Ingest: scan a photo folder and read GPS, capture time and optics of every photo.

Writes ``OUT/images.geojson``: one RFC 7946 Feature per photo file found (Point geometry in
WGS84, or null geometry when the photo has no usable position), with properties
``image``, ``status`` and ``reason`` plus the fields of :class:`PhotoRecord`. Photos that
cannot be used are listed with a reason, never dropped silently.

Decisions (documented here because later stages rely on them):

- Positions come from the EXIF GPS IFD; a LADI-style metadata CSV (``--ladi-metadata``) is
  the fallback for photos without usable EXIF GPS, matched by file name against the basename
  of its ``url`` / ``s3_path`` column. ``gps_source`` says which one was used.
- A missing latitude/longitude reference (N/S, E/W) is taken from the other photos of the
  folder (one flight rarely crosses the equator or the prime meridian); when no photo has a
  reference, N/E is assumed, as exiftool does. The photo stays usable and ``reason`` notes it.
- Out-of-range coordinates, NaN (a zero denominator) and (0, 0) "null island" mean no GPS.
- The Point geometry is 2D: the EXIF altitude is above mean sea level, while a third GeoJSON
  coordinate would mean height above the WGS84 ellipsoid, so the altitude is only a property.
- Every photo is decoded (a 1/8 draft for JPEG, which is cheap) so truncated files are found
  here, not half way through structure from motion.
- The same bytes twice (SHA-256) keeps the first copy in path order; the others are
  ``duplicate``.
- Records are sorted by capture time (photos without a time last), then by path.
- No photo files at all is an :class:`InputError` and nothing is written. When photos exist
  but none is usable, ``images.geojson`` is still written (so the user can read every reason)
  and then an :class:`InputError` says why.
"""

from __future__ import annotations

import csv
import hashlib
import math
import re
import warnings
from collections import Counter
from dataclasses import asdict, dataclass, fields
from datetime import UTC, datetime, timedelta
from pathlib import Path, PurePosixPath
from typing import Any
from urllib.parse import unquote, urlparse

from PIL import Image, UnidentifiedImageError
from shapely.geometry import Point

from damagemap.config import IngestSettings
from damagemap.errors import InputError
from damagemap.geo import GEOJSON_DECIMALS, feature, read_geojson, write_geojson
from damagemap.progress import log, track
from damagemap.workdir import WorkDir

#: ``status`` values in images.geojson. Later stages only use photos with status "ok".
STATUS_OK = "ok"
STATUS_NO_GPS = "no_gps"
STATUS_UNREADABLE = "unreadable"
STATUS_DUPLICATE = "duplicate"
STATUSES = (STATUS_OK, STATUS_NO_GPS, STATUS_UNREADABLE, STATUS_DUPLICATE)

#: ``gps_source`` values.
GPS_FROM_EXIF = "exif"
GPS_FROM_LADI = "ladi"

# EXIF tag numbers (Pillow's ExifTags.Base / GPS, spelled out so this file reads on its own).
_IFD_EXIF = 0x8769
_IFD_GPS = 0x8825
_TAG_MAKE = 0x010F
_TAG_MODEL = 0x0110
_TAG_ORIENTATION = 0x0112
_TAG_DATETIME = 0x0132
_TAG_DATETIME_ORIGINAL = 0x9003
_TAG_DATETIME_DIGITIZED = 0x9004
_TAG_OFFSET_TIME = 0x9010
_TAG_OFFSET_TIME_ORIGINAL = 0x9011
_TAG_OFFSET_TIME_DIGITIZED = 0x9012
_TAG_SUBSEC_TIME = 0x9290
_TAG_SUBSEC_TIME_ORIGINAL = 0x9291
_TAG_SUBSEC_TIME_DIGITIZED = 0x9292
_TAG_FOCAL_LENGTH = 0x920A
_TAG_FOCAL_35MM = 0xA405
_TAG_PIXEL_X_DIMENSION = 0xA002
_TAG_PIXEL_Y_DIMENSION = 0xA003
_TAG_FOCAL_PLANE_X_RES = 0xA20E
_TAG_FOCAL_PLANE_RES_UNIT = 0xA210
_GPS_LAT_REF = 1
_GPS_LAT = 2
_GPS_LON_REF = 3
_GPS_LON = 4
_GPS_ALT_REF = 5
_GPS_ALT = 6
_GPS_TIMESTAMP = 7
_GPS_DATESTAMP = 29

#: FocalPlaneResolutionUnit -> millimetres per unit (2 = inch, 3 = cm, 4 = mm, 5 = um).
_RES_UNIT_MM = {1: 25.4, 2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
#: Diagonal of a 36 x 24 mm frame: the 35 mm equivalent focal length scales by diagonals.
_FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)


@dataclass
class PhotoRecord:
    """What ingest knows about one photo (the properties of its images.geojson Feature)."""

    #: Path relative to the photo folder, '/'-separated (the file name for a flat folder).
    image: str
    #: One of STATUSES: "ok", "no_gps", "unreadable", "duplicate".
    status: str
    #: Why the photo is not usable; on an "ok" photo, a note on an assumption ingest made
    #: (e.g. "GPSLongitudeRef missing, assumed W"). None when there is nothing to say.
    reason: str | None = None
    #: WGS84 degrees, rounded to 7 decimals like the Point geometry.
    lat: float | None = None
    lon: float | None = None
    #: Altitude in metres as the GPS tag gives it (above mean sea level); None when absent.
    alt: float | None = None
    #: "exif" or "ladi" (metadata CSV).
    gps_source: str | None = None
    #: Capture time, ISO 8601 (with UTC offset when the EXIF gives one).
    time: str | None = None
    focal_mm: float | None = None
    focal_35mm: float | None = None
    #: Sensor width in mm when the EXIF focal-plane resolution gives it.
    sensor_width_mm: float | None = None
    make: str | None = None
    model: str | None = None
    #: Pixel size of the stored image (before applying the EXIF orientation).
    width: int | None = None
    height: int | None = None
    #: EXIF orientation tag (1 = upright; others are rotated/flipped when displayed).
    orientation: int = 1
    sha256: str | None = None
    #: Focal length in pixels of the stored image, from the sensor width or else the 35 mm
    #: equivalent (None when neither is known); a starting value for camera calibration.
    focal_px: float | None = None
    #: File size in bytes.
    file_size: int | None = None

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK

    def properties(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_properties(cls, props: dict[str, Any]) -> PhotoRecord:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in props.items() if k in names})


def load_photos(work: WorkDir) -> list[PhotoRecord]:
    """All photo records of a run, in capture order (as ingest wrote them)."""
    if not work.images_geojson.exists():
        raise InputError(f"{work.images_geojson} not found: run 'damagemap ingest' first")
    return [PhotoRecord.from_properties(f["properties"]) for f in read_geojson(work.images_geojson)]


def usable_photos(work: WorkDir) -> list[PhotoRecord]:
    """Photos with status "ok" (readable, with GPS, not duplicates)."""
    return [p for p in load_photos(work) if p.ok]


# -- scanning -----------------------------------------------------------------------------


def find_photos(
    images_dir: Path, extensions: list[str], recursive: bool = True, exclude: Path | None = None
) -> list[Path]:
    """Photo files under ``images_dir``, sorted by relative path.

    Extensions match case-insensitively. Hidden files and folders (name starting with '.',
    e.g. macOS ``._IMG.jpg`` resource forks) are skipped, and so is ``exclude`` (the run's
    output folder when it sits inside the photo folder, whose CAM overlays are JPEGs too).
    """
    exts = {e.lower() if e.startswith(".") else f".{e.lower()}" for e in extensions}
    excluded = exclude.resolve() if exclude is not None else None
    if excluded is not None and not excluded.is_relative_to(images_dir.resolve()):
        excluded = None  # Outside the photo folder: no need to resolve every file below.
    pattern = "**/*" if recursive else "*"
    found = []
    for path in images_dir.glob(pattern):
        rel = path.relative_to(images_dir)
        if any(part.startswith(".") for part in rel.parts):
            continue
        if path.suffix.lower() not in exts or not path.is_file():
            continue
        if excluded is not None and path.resolve().is_relative_to(excluded):
            continue
        found.append(path)
    return sorted(found, key=lambda p: p.relative_to(images_dir).as_posix())


# -- EXIF parsing -------------------------------------------------------------------------


@dataclass
class _Gps:
    """Raw GPS reading of one photo; ``lat_ref``/``lon_ref`` None when the tag is missing."""

    lat: float | None = None
    lon: float | None = None
    lat_ref: str | None = None
    lon_ref: str | None = None
    alt: float | None = None
    problem: str | None = None
    utc_time: datetime | None = None


def _to_float(value: Any) -> float:
    """An EXIF number (int, float or Pillow's IFDRational) as a float; NaN for a 0/0 rational.

    Pillow decodes RATIONAL tags to IFDRational, so a tuple of ints is a list of whole
    numbers (a camera writing degrees and minutes as LONGs), never a (numerator, denominator).
    """
    return float(value)


def _dms_to_degrees(value: Any) -> float:
    """Degrees from 1 (decimal degrees), 2 (degrees, decimal minutes) or 3 (d, m, s) numbers."""
    parts = [_to_float(v) for v in value] if isinstance(value, tuple | list) else [_to_float(value)]
    if not 1 <= len(parts) <= 3:
        raise ValueError(f"expected 1-3 numbers, got {len(parts)}")
    if any(math.isnan(p) for p in parts):
        return float("nan")
    scale = (1.0, 60.0, 3600.0)
    return sum(p / s for p, s in zip(parts, scale, strict=False))


def _text(value: Any) -> str | None:
    """An EXIF ASCII value as a stripped str (bytes decoded, NULs removed); None when empty."""
    if value is None:
        return None
    if isinstance(value, bytes):
        value = value.decode("utf-8", errors="replace")
    text = str(value).replace("\x00", "").strip()
    return text or None


def _ref(value: Any) -> str | None:
    text = _text(value)
    return text.upper()[:1] if text else None


def _read_gps(gps: dict[int, Any]) -> _Gps:
    out = _Gps()
    if not gps:
        out.problem = "no GPS tags in EXIF"
        return out
    if _GPS_LAT not in gps or _GPS_LON not in gps:
        out.problem = "GPS tags have no latitude/longitude"
        return out
    try:
        out.lat = _dms_to_degrees(gps[_GPS_LAT])
        out.lon = _dms_to_degrees(gps[_GPS_LON])
    except (TypeError, ValueError, ZeroDivisionError) as exc:
        out.problem = f"unreadable GPS latitude/longitude ({exc})"
        return out
    out.lat_ref = _ref(gps.get(_GPS_LAT_REF))
    out.lon_ref = _ref(gps.get(_GPS_LON_REF))
    if out.lat_ref not in (None, "N", "S"):
        out.problem = f"invalid GPSLatitudeRef {out.lat_ref!r}"
    elif out.lon_ref not in (None, "E", "W"):
        out.problem = f"invalid GPSLongitudeRef {out.lon_ref!r}"
    if _GPS_ALT in gps:
        try:
            alt = _to_float(gps[_GPS_ALT])
        except (TypeError, ValueError, ZeroDivisionError):
            alt = float("nan")
        if math.isfinite(alt):
            # GPSAltitudeRef 1 = below sea level (stored as a BYTE: int, or bytes via piexif).
            ref = gps.get(_GPS_ALT_REF, 0)
            if isinstance(ref, bytes):
                ref = ref[0] if ref else 0
            out.alt = -abs(alt) if ref == 1 else alt
    out.utc_time = _gps_time(gps)
    return out


def _gps_time(gps: dict[int, Any]) -> datetime | None:
    """UTC time from GPSDateStamp + GPSTimeStamp (a fallback when the EXIF has no capture time)."""
    date = _text(gps.get(_GPS_DATESTAMP))
    stamp = gps.get(_GPS_TIMESTAMP)
    if not date or not isinstance(stamp, tuple | list) or len(stamp) != 3:
        return None
    try:
        day = datetime.strptime(date, "%Y:%m:%d")
        h, m, s = (_to_float(v) for v in stamp)
        if not all(math.isfinite(v) for v in (h, m, s)):
            return None
        return (day + timedelta(hours=h, minutes=m, seconds=s)).replace(tzinfo=UTC)
    except (TypeError, ValueError, OverflowError):
        return None


_OFFSET_RE = re.compile(r"^[+-]\d{2}:\d{2}$")


def _capture_time(exif_ifd: dict[int, Any], ifd0: dict[int, Any], gps: _Gps) -> str | None:
    """ISO 8601 capture time: DateTimeOriginal (+ sub-seconds, + offset), then fallbacks."""
    candidates = (
        (
            exif_ifd.get(_TAG_DATETIME_ORIGINAL),
            _TAG_SUBSEC_TIME_ORIGINAL,
            _TAG_OFFSET_TIME_ORIGINAL,
        ),
        (
            exif_ifd.get(_TAG_DATETIME_DIGITIZED),
            _TAG_SUBSEC_TIME_DIGITIZED,
            _TAG_OFFSET_TIME_DIGITIZED,
        ),
        (ifd0.get(_TAG_DATETIME), _TAG_SUBSEC_TIME, _TAG_OFFSET_TIME),
    )
    for raw, subsec_tag, offset_tag in candidates:
        text = _text(raw)
        if not text:
            continue
        try:
            stamp = datetime.strptime(text[:19], "%Y:%m:%d %H:%M:%S")
        except ValueError:
            continue  # "0000:00:00 00:00:00" and other placeholders.
        iso = stamp.isoformat()
        subsec = _text(exif_ifd.get(subsec_tag))
        if subsec and subsec.isdigit():
            iso += "." + subsec
        offset = _text(exif_ifd.get(offset_tag))
        if offset and _OFFSET_RE.match(offset):
            iso += offset
        return iso
    if gps.utc_time is not None:
        return gps.utc_time.isoformat()
    return None


def _positive(value: Any) -> float | None:
    try:
        number = _to_float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return number if math.isfinite(number) and number > 0 else None


def _read_optics(record: PhotoRecord, exif_ifd: dict[int, Any]) -> None:
    """Focal length, its 35 mm equivalent, sensor width and focal length in pixels."""
    record.focal_mm = _positive(exif_ifd.get(_TAG_FOCAL_LENGTH))
    record.focal_35mm = _positive(exif_ifd.get(_TAG_FOCAL_35MM))
    width, height = record.width or 0, record.height or 0
    xres = _positive(exif_ifd.get(_TAG_FOCAL_PLANE_X_RES))
    unit = exif_ifd.get(_TAG_FOCAL_PLANE_RES_UNIT, 2)
    unit_mm = _RES_UNIT_MM.get(unit if isinstance(unit, int) else 2)
    if xres and unit_mm and width:
        # FocalPlaneXResolution counts pixels of the image as the camera wrote it; a resized
        # copy usually keeps that and PixelXDimension together, so prefer PixelXDimension.
        px_width = exif_ifd.get(_TAG_PIXEL_X_DIMENSION)
        px = px_width if isinstance(px_width, int) and px_width > 0 else width
        sensor = px / xres * unit_mm
        if 0.5 < sensor < 100.0:  # Phone sensors to medium format; anything else is a bad tag.
            record.sensor_width_mm = sensor
    if record.focal_35mm is None and record.focal_mm and record.sensor_width_mm and width:
        # 35 mm equivalent by the diagonal ratio, the usual definition of the crop factor.
        diagonal = record.sensor_width_mm * math.hypot(1.0, height / width)
        record.focal_35mm = record.focal_mm * _FULL_FRAME_DIAGONAL_MM / diagonal
    if width and height:
        if record.focal_mm and record.sensor_width_mm:
            record.focal_px = record.focal_mm / record.sensor_width_mm * width
        elif record.focal_35mm:
            record.focal_px = (
                record.focal_35mm / _FULL_FRAME_DIAGONAL_MM * math.hypot(width, height)
            )


def _sha256(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def _read_photo(path: Path, rel: str) -> tuple[PhotoRecord, _Gps]:
    """Read one photo; never raises for a bad file (the record says what is wrong)."""
    record = PhotoRecord(image=rel, status=STATUS_OK)
    gps = _Gps()
    try:
        record.file_size = path.stat().st_size
        record.sha256 = _sha256(path)
    except OSError as exc:
        record.status, record.reason = STATUS_UNREADABLE, f"cannot read file: {exc.strerror or exc}"
        return record, gps
    if record.file_size == 0:
        record.status, record.reason = STATUS_UNREADABLE, "empty file"
        return record, gps
    try:
        with warnings.catch_warnings(record=True) as caught:
            # Large aerial frames trip Pillow's decompression-bomb *warning*; the draft decode
            # below keeps memory small, so only the hard error (over twice the limit) counts.
            # Other warnings (Pillow's "Corrupt EXIF data") are recorded, not printed over the
            # progress bar.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            warnings.simplefilter("always", UserWarning)
            with Image.open(path) as img:
                record.width, record.height = img.size
                try:
                    exif = img.getexif()
                    ifd0 = dict(exif)
                    exif_ifd = dict(exif.get_ifd(_IFD_EXIF))
                    gps_ifd = dict(exif.get_ifd(_IFD_GPS))
                    exif_problem = None
                except Exception as exc:  # noqa: BLE001 - any malformed EXIF is "no EXIF".
                    ifd0, exif_ifd, gps_ifd = {}, {}, {}
                    exif_problem = f"unreadable EXIF ({exc})"
                # Decode the pixels (a 1/8 draft for JPEG) to catch truncated/corrupt data.
                if img.format in ("JPEG", "MPO"):
                    img.draft("RGB", (max(1, img.width // 8), max(1, img.height // 8)))
                img.load()
    except UnidentifiedImageError:
        record.status, record.reason = STATUS_UNREADABLE, "not a readable image"
        return record, gps
    except Image.DecompressionBombError as exc:
        record.status, record.reason = (
            STATUS_UNREADABLE,
            f"image too large to decode safely ({exc})",
        )
        return record, gps
    except (OSError, SyntaxError, ValueError) as exc:
        # Pillow reports truncation as OSError("image file is truncated ...") and broken
        # headers as SyntaxError/ValueError.
        record.status, record.reason = STATUS_UNREADABLE, f"corrupt or truncated image ({exc})"
        return record, gps
    except Exception as exc:  # noqa: BLE001 - malformed files raise struct.error, KeyError, ...
        # One odd file must not stop a flight of hundreds: it is listed, not fatal.
        record.status = STATUS_UNREADABLE
        record.reason = f"corrupt image ({type(exc).__name__}: {exc})"
        return record, gps

    record.make = _text(ifd0.get(_TAG_MAKE))
    record.model = _text(ifd0.get(_TAG_MODEL))
    orientation = ifd0.get(_TAG_ORIENTATION, 1)
    record.orientation = (
        orientation if isinstance(orientation, int) and 1 <= orientation <= 8 else 1
    )
    _read_optics(record, exif_ifd)
    gps = _read_gps(gps_ifd) if exif_problem is None else _Gps(problem=exif_problem)
    corrupt = [str(w.message).strip() for w in caught if "exif" in str(w.message).lower()]
    if corrupt and gps.problem:
        gps.problem = f"{gps.problem} (EXIF is damaged: {corrupt[0]})"
    record.time = _capture_time(exif_ifd, ifd0, gps)
    return record, gps


def _check_position(lat: float | None, lon: float | None) -> str | None:
    """Why (lat, lon) is not a usable position, or None when it is."""
    if lat is None or lon is None or math.isnan(lat) or math.isnan(lon):
        return "GPS latitude/longitude is not a number"
    if not (-90.0 <= lat <= 90.0) or not (-180.0 <= lon <= 180.0):
        return f"GPS position out of range (lat={lat:.6f}, lon={lon:.6f})"
    if abs(lat) < 1e-6 and abs(lon) < 1e-6:
        return "GPS position is (0, 0) ('null island': a placeholder written without a fix)"
    return None


def _majority(values: list[str]) -> str | None:
    return Counter(values).most_common(1)[0][0] if values else None


def _apply_gps(
    record: PhotoRecord, gps: _Gps, lat_ref: str, lon_ref: str, guessed: list[str]
) -> None:
    assert gps.lat is not None and gps.lon is not None
    lat = -abs(gps.lat) if lat_ref == "S" else gps.lat
    lon = -abs(gps.lon) if lon_ref == "W" else gps.lon
    problem = _check_position(lat, lon)
    if problem:
        record.status, record.reason = STATUS_NO_GPS, problem
        return
    record.lat, record.lon = round(lat, GEOJSON_DECIMALS), round(lon, GEOJSON_DECIMALS)
    record.alt = None if gps.alt is None else round(gps.alt, 3)
    record.gps_source = GPS_FROM_EXIF
    if guessed:
        record.reason = "; ".join(guessed)


# -- LADI metadata ------------------------------------------------------------------------


@dataclass
class _LadiRow:
    lat: float | None
    lon: float | None
    alt: float | None
    time: str | None
    problem: str | None = None


_LADI_REQUIRED = ("gps_lat", "gps_lon")


def _parse_number(text: str | None) -> float | None:
    if text is None or not text.strip():
        return None
    try:
        return float(text)
    except ValueError:
        return float("nan")


def _ladi_time(text: str | None) -> str | None:
    if not text or not text.strip():
        return None
    try:
        return datetime.fromisoformat(text.strip()).isoformat()
    except ValueError:
        return None


def read_ladi_metadata(path: Path) -> dict[str, _LadiRow]:
    """LADI-style metadata rows keyed by photo file name (the basename of ``url``/``s3_path``).

    A name listed twice with different positions is ambiguous: its row carries a problem and
    the photo is not placed from it.
    """
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            header = [h.strip() for h in (reader.fieldnames or [])]
            missing = [c for c in _LADI_REQUIRED if c not in header]
            if missing:
                raise InputError(f"{path}: LADI metadata CSV lacks column(s) {', '.join(missing)}")
            if "url" not in header and "s3_path" not in header:
                raise InputError(f"{path}: LADI metadata CSV needs a 'url' or 's3_path' column")
            rows: dict[str, _LadiRow] = {}
            for raw in reader:
                row = {(k or "").strip(): v for k, v in raw.items()}
                lat, lon = _parse_number(row.get("gps_lat")), _parse_number(row.get("gps_lon"))
                entry = _LadiRow(
                    lat, lon, _parse_number(row.get("gps_alt")), _ladi_time(row.get("timestamp"))
                )
                if entry.alt is not None and not math.isfinite(entry.alt):
                    entry.alt = None
                names = {_basename(row.get("url")), _basename(row.get("s3_path"))} - {None}
                for name in names:
                    assert name is not None
                    previous = rows.get(name)
                    if previous is not None and (previous.lat, previous.lon) != (lat, lon):
                        previous.problem = (
                            f"LADI metadata lists {name} more than once with different positions"
                        )
                    elif previous is None:
                        rows[name] = entry
    except OSError as exc:
        raise InputError(f"cannot read LADI metadata {path}: {exc.strerror or exc}") from None
    except (csv.Error, UnicodeDecodeError) as exc:
        raise InputError(f"{path} is not a readable CSV file: {exc}") from None
    return rows


def _basename(value: str | None) -> str | None:
    """File name at the end of a URL or s3:// path (percent-escapes decoded)."""
    if not value or not value.strip():
        return None
    name = PurePosixPath(unquote(urlparse(value.strip()).path)).name
    return name or None


def _apply_ladi(record: PhotoRecord, row: _LadiRow, exif_problem: str | None) -> bool:
    """Place ``record`` from a LADI row; True on success, else the reason is recorded."""
    if row.problem:
        record.reason = f"{exif_problem}; {row.problem}"
        return False
    if row.lat is None or row.lon is None:
        record.reason = f"{exif_problem}; LADI metadata row has no gps_lat/gps_lon"
        return False
    problem = _check_position(row.lat, row.lon)
    if problem:
        record.reason = f"{exif_problem}; LADI metadata: {problem}"
        return False
    record.status, record.reason = STATUS_OK, None
    record.lat, record.lon = round(row.lat, GEOJSON_DECIMALS), round(row.lon, GEOJSON_DECIMALS)
    record.alt = row.alt
    record.gps_source = GPS_FROM_LADI
    if record.time is None:
        record.time = row.time
    return True


# -- the stage ----------------------------------------------------------------------------


def _time_key(record: PhotoRecord) -> tuple[int, datetime, str]:
    """Sort key: capture time (aware times compared in UTC, naive ones as given), then path."""
    if record.time:
        try:
            stamp = datetime.fromisoformat(record.time)
            if stamp.tzinfo is not None:
                stamp = stamp.astimezone(UTC).replace(tzinfo=None)
            return (0, stamp, record.image)
        except ValueError:
            pass
    return (1, datetime.min, record.image)


def ingest(
    images_dir: Path,
    work: WorkDir,
    settings: IngestSettings,
    ladi_metadata: Path | None = None,
) -> dict[str, Any]:
    """Scan ``images_dir`` and write ``images.geojson``; returns counts per status.

    Raises :class:`InputError` when the folder has no photo files (nothing written), or when
    it has photos but none is usable (``images.geojson`` is written first, listing why).
    """
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise InputError(f"photo folder not found: {images_dir}")
    paths = find_photos(images_dir, settings.extensions, settings.recursive, exclude=work.root)
    if not paths:
        where = "" if settings.recursive else " (sub-folders not searched)"
        raise InputError(
            f"no photos ({', '.join(settings.extensions)}) found in {images_dir}{where}"
        )
    ladi = read_ladi_metadata(Path(ladi_metadata)) if ladi_metadata is not None else {}

    readings: list[tuple[PhotoRecord, _Gps]] = []
    for path in track(paths, desc="ingest", total=len(paths)):
        readings.append(_read_photo(path, path.relative_to(images_dir).as_posix()))

    # Missing hemisphere references default to what the rest of the flight says.
    lat_default = _majority([g.lat_ref for _, g in readings if g.lat_ref]) or "N"
    lon_default = _majority([g.lon_ref for _, g in readings if g.lon_ref]) or "E"

    seen: dict[str, str] = {}
    records: list[PhotoRecord] = []
    for record, gps in readings:
        records.append(record)
        if record.status == STATUS_UNREADABLE:
            continue
        if settings.skip_duplicates and record.sha256 is not None:
            first = seen.setdefault(record.sha256, record.image)
            if first != record.image:
                record.status, record.reason = STATUS_DUPLICATE, f"same content as {first}"
                continue
        if gps.problem is None and gps.lat is not None:
            guessed = []
            if gps.lat_ref is None:
                guessed.append(f"GPSLatitudeRef missing, assumed {lat_default}")
            if gps.lon_ref is None:
                guessed.append(f"GPSLongitudeRef missing, assumed {lon_default}")
            _apply_gps(record, gps, gps.lat_ref or lat_default, gps.lon_ref or lon_default, guessed)
        else:
            record.status, record.reason = STATUS_NO_GPS, gps.problem or "no GPS position"
        if record.status == STATUS_NO_GPS and ladi:
            row = ladi.get(PurePosixPath(record.image).name)
            if row is None:
                record.reason = f"{record.reason}; not listed in the LADI metadata"
            else:
                _apply_ladi(record, row, record.reason)

    records.sort(key=_time_key)
    summary = _summary(records, ladi_metadata is not None)
    features = [
        feature(Point(r.lon, r.lat) if r.ok and r.lon is not None else None, r.properties())
        for r in records
    ]
    extra: dict[str, Any] = {}
    if summary["bbox"] is not None:
        extra["bbox"] = summary["bbox"]
    write_geojson(work.images_geojson, features, extra)
    for r in records:
        if not r.ok:
            log.debug("%s: %s (%s)", r.image, r.status, r.reason)
    skipped = ", ".join(f"{summary[s]} {s}" for s in STATUSES[1:] if summary[s])
    log.info(
        "ingest: %d photos, %d usable%s",
        len(records),
        summary["ok"],
        f" ({skipped})" if skipped else "",
    )
    if summary["ok"] == 0:
        raise InputError(_why_none_usable(images_dir, work, summary, ladi_metadata is not None))
    return summary


def _summary(records: list[PhotoRecord], used_ladi: bool) -> dict[str, Any]:
    counts = Counter(r.status for r in records)
    located = [r for r in records if r.ok and r.lat is not None and r.lon is not None]
    bbox = None
    if located:
        lons = [r.lon for r in located if r.lon is not None]
        lats = [r.lat for r in located if r.lat is not None]
        bbox = [round(min(lons), 7), round(min(lats), 7), round(max(lons), 7), round(max(lats), 7)]
    times = sorted(r.time for r in located if r.time)
    summary: dict[str, Any] = {"photos": len(records)}
    summary.update({s: counts.get(s, 0) for s in STATUSES})
    summary["with_gps"] = len(located)
    summary["gps_from_ladi"] = sum(1 for r in located if r.gps_source == GPS_FROM_LADI)
    summary["bbox"] = bbox
    summary["first_time"] = times[0] if times else None
    summary["last_time"] = times[-1] if times else None
    if not used_ladi:
        del summary["gps_from_ladi"]
    return summary


def _why_none_usable(
    images_dir: Path, work: WorkDir, summary: dict[str, Any], used_ladi: bool
) -> str:
    parts = [f"{summary[s]} {s}" for s in STATUSES[1:] if summary[s]]
    hint = ""
    if summary[STATUS_NO_GPS] == summary["photos"] and not used_ladi:
        hint = "; none has GPS EXIF: give their positions with --ladi-metadata CSV"
    elif summary[STATUS_UNREADABLE] == summary["photos"]:
        hint = "; no photo could be decoded"
    return (
        f"no usable photos in {images_dir} ({summary['photos']} found: {', '.join(parts)}){hint}; "
        f"reasons per photo in {work.images_geojson}"
    )
