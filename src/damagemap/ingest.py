"""Ingest: scan a photo folder and read GPS, capture time and optics of every photo.

Writes ``OUT/images.geojson``: one RFC 7946 Feature per entry of the photo folder (Point
geometry in WGS84, or null geometry when the photo has no usable position), with properties
``image``, ``status`` and ``reason`` plus the fields of :class:`PhotoRecord`. Entries that
cannot be used are listed with a reason, never dropped silently. ``status`` is one of:

- ``ok``: readable, with a position; later stages use these (detect also ``no_gps``).
- ``no_gps``: readable, no usable position (the reason says why).
- ``unreadable``: not decodable (corrupt, truncated, a header that lies about its size, over
  ``ingest.max_pixels``), not readable (permissions), not a regular file (FIFO, socket,
  device: never opened), a broken link or link loop, a folder that cannot be listed, or a
  name that cannot travel through every stage (not valid UTF-8, control characters such as
  a newline): the reason says to rename it. Such entries never reach later stages.
- ``duplicate``: the same bytes (SHA-256) as an earlier photo in path order.
- ``name_conflict``: a photo whose outputs (``masks/``, ``cam/``) would be the file of an
  earlier one (``a.jpg`` next to ``a.JPG``; ``A.jpg`` next to ``a.jpg``, case-insensitive
  disks in mind); see :meth:`damagemap.workdir.WorkDir.mask_name`.
- ``ignored``: not a photo (another extension: "not a photo (.txt)"), a hidden file with a
  photo extension (``..foo.jpg``, macOS ``._IMG.jpg``), a sub-folder not searched
  (``ingest.recursive = false``) or a symbolic link to a folder already scanned (a loop).
  Not counted as photos (``summary["photos"]``), counted as ``ignored``.

Hidden files without a photo extension, hidden folders and the run's own output folder are
left out. Folder entries end with ``/``; names are always valid UTF-8 (undecodable bytes and
control characters are shown as ``\\xNN``). Symbolic links to photos and to folders are
followed (each real folder once).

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
  here, not half way through structure from motion. Before that, the size its header claims
  must be at most ``ingest.max_pixels`` (also Pillow's decompression-bomb limit while ingest
  reads) and the file must hold at least ``ingest.min_bytes_per_megapixel`` of it.
- Files are opened with ``O_NONBLOCK`` and refused unless regular, so a FIFO swapped in
  after the scan cannot hang ingest. Input files are only read.
- EXIF comes from JPEG APP1, PNG ``eXIf`` (or an ImageMagick raw profile) and TIFF IFDs.
  Broken GPS values (0/0, negative, infinite, text, wrong counts) mean ``no_gps`` with the
  reason; a broken altitude is left out of an otherwise ``ok`` photo (noted in ``reason``).
- The stage is keyed by every listed entry's size, mtime_ns, ctime_ns and inode
  (:func:`damagemap.pipeline.folder_signature`): a photo re-tagged in place with its mtime
  put back (``exiftool -P``) changes the ctime and is re-read.
- The same bytes twice (SHA-256) keeps the first copy in path order; the others are
  ``duplicate``.
- Records are sorted by capture time (photos without a time last), then by path.
- No photo files at all is an :class:`InputError` and nothing is written. When photos exist
  but none is usable, ``images.geojson`` is still written (so the user can read every reason)
  and then an :class:`InputError` says why.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import math
import os
import re
import stat
import unicodedata
import warnings
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, fields
from datetime import UTC, datetime, timedelta
from pathlib import Path, PurePosixPath
from typing import Any, BinaryIO
from urllib.parse import unquote, urlparse

from PIL import Image, UnidentifiedImageError
from shapely.geometry import Point

from damagemap.config import IngestSettings
from damagemap.digest import stream_digest
from damagemap.errors import InputError
from damagemap.geo import GEOJSON_DECIMALS, feature, read_geojson, write_geojson
from damagemap.progress import log, track
from damagemap.statuses import IMAGE_STATUSES as STATUSES
from damagemap.statuses import (  # images.geojson's status words (a file contract)
    PHOTO_STATUSES,
    STATUS_DUPLICATE,
    STATUS_IGNORED,
    STATUS_NAME_CONFLICT,
    STATUS_NO_GPS,
    STATUS_OK,
    STATUS_UNREADABLE,
)
from damagemap.workdir import WorkDir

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

#: Altitudes beyond this (metres, above the stratosphere) are broken tags, not positions.
_MAX_ALTITUDE_M = 100_000.0
#: FocalPlaneResolutionUnit -> millimetres per unit (2 = inch, 3 = cm, 4 = mm, 5 = um).
_RES_UNIT_MM = {1: 25.4, 2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
#: Diagonal of a 36 x 24 mm frame: the 35 mm equivalent focal length scales by diagonals.
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)


@dataclass
class PhotoRecord:
    """What ingest knows about one photo (the properties of its images.geojson Feature)."""

    #: Path relative to the photo folder, '/'-separated (the file name for a flat folder).
    image: str
    #: One of STATUSES: "ok", "no_gps", "unreadable", "duplicate", "name_conflict", "ignored".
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
    records = [
        PhotoRecord.from_properties(f["properties"]) for f in read_geojson(work.images_geojson)
    ]
    # Later stages decode what ingest accepted (at most ingest.max_pixels): Pillow's own
    # decompression-bomb limit must not refuse those photos in a process of its own.
    largest = max(((r.width or 0) * (r.height or 0) for r in records if r.ok), default=0)
    if Image.MAX_IMAGE_PIXELS is not None and largest > Image.MAX_IMAGE_PIXELS:
        Image.MAX_IMAGE_PIXELS = largest
    return records


def usable_photos(work: WorkDir) -> list[PhotoRecord]:
    """Photos with status "ok" (readable, with GPS, not duplicates)."""
    return [p for p in load_photos(work) if p.ok]


def classifiable_photos(work: WorkDir) -> list[PhotoRecord]:
    """Photos detect can classify: readable, not duplicates, with or without GPS."""
    return [p for p in load_photos(work) if p.status in (STATUS_OK, STATUS_NO_GPS)]


# -- scanning -----------------------------------------------------------------------------

#: ``FolderEntry.kind`` values: a photo to read, a file ingest lists but does not read.
_KIND_PHOTO = "photo"

_FILE_TYPES = (
    (stat.S_ISFIFO, "a named pipe (FIFO)"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
)


@dataclass
class FolderEntry:
    """One entry of the photo folder as the scan found it (before any byte is read).

    ``kind`` is ``"photo"`` (a regular file with a photo extension, to be read) or the
    status it is listed with without being opened (``ignored`` or ``unreadable``).
    """

    #: Path relative to the photo folder, '/'-separated, always valid UTF-8 (a name that is
    #: not is shown with ``\\xNN`` escapes; such an entry is never a photo).
    rel: str
    path: Path
    kind: str
    reason: str | None = None
    #: ``os.stat`` of the entry (symbolic links followed); None when it cannot be taken.
    st: os.stat_result | None = None

    def signature(self) -> list[Any]:
        """What keys the ingest stage: content changes show in size, mtime, ctime or inode.

        ctime_ns changes on every in-place write even when the mtime is set back (as
        ``exiftool -P`` does), and a file replaced by a rename gets a new inode.
        """
        if self.st is None:
            return [self.rel, self.kind, self.reason]
        st = self.st
        return [self.rel, self.kind, st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]


def _printable(name: str) -> str:
    """``name`` as valid, printable UTF-8: undecodable bytes and control characters escaped."""
    raw = name.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
    return "".join(f"\\x{ord(c):02x}" if unicodedata.category(c) == "Cc" else c for c in raw)


def name_problem(name: str) -> str | None:
    """Why a file or folder name cannot travel through every stage, or None when it can.

    Names that are not valid UTF-8 cannot be written to JSON, GeoPackage or COLMAP's
    database (and made OpenCV crash); control characters (newline, tab, ...) break the
    line-based files COLMAP reads and every log line. Spaces, ``<>``, ``..`` and any
    printable Unicode are fine.
    """
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return "name is not valid UTF-8"
    controls = sorted({c for c in name if unicodedata.category(c) == "Cc"})
    if controls:
        shown = ", ".join(repr(c) for c in controls)
        return f"name contains control characters ({shown})"
    return None


def _is_within(path: str, folder: str) -> bool:
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


@dataclass
class _FolderScan:
    """The state of one :func:`scan_folder`: the entries found so far and the real paths
    of the folders already scanned (each real folder is scanned once)."""

    root: Path
    root_real: str
    exts: set[str]
    recursive: bool
    #: Real path of the run's output folder when given (left out of the scan).
    excluded: str | None
    #: Real path of every folder scanned or queued -> its listed name (``"."`` the root).
    visited: dict[str, str]
    entries: list[FolderEntry]

    def walk(
        self, folder: Path, prefix: str, folder_real: str, pending: list[tuple[Path, str, str]]
    ) -> None:
        """List one folder; its sub-folders to scan go to ``pending`` (no recursion, so
        no depth limit)."""
        children = self._list(folder, prefix)
        if children is None:
            return
        for child in children:
            self._child(child, folder, prefix, folder_real, pending)

    def _list(self, folder: Path, prefix: str) -> list[os.DirEntry[str]] | None:
        """The folder's entries by name; None (the folder listed ``unreadable``) when it
        cannot be listed. The photo folder itself (``prefix`` empty) raises InputError."""
        try:
            with os.scandir(folder) as it:
                return sorted(it, key=lambda e: e.name)
        except OSError as exc:
            if not prefix:
                raise InputError(
                    f"cannot list the photo folder {self.root}: {exc.strerror or exc}"
                ) from None
            self.entries.append(
                FolderEntry(
                    prefix,
                    folder,
                    STATUS_UNREADABLE,
                    f"cannot list folder: {exc.strerror or exc}",
                )
            )
            return None

    def _child(
        self,
        child: os.DirEntry[str],
        folder: Path,
        prefix: str,
        folder_real: str,
        pending: list[tuple[Path, str, str]],
    ) -> None:
        """List one entry of ``folder`` (a sub-folder to scan goes to ``pending``)."""
        name = child.name
        path = folder / name
        rel = prefix + _printable(name)
        hidden = name.startswith(".")
        try:
            is_link = child.is_symlink()
            st = os.stat(path)
        except OSError as exc:
            if not hidden:
                self.entries.append(
                    FolderEntry(rel, path, STATUS_UNREADABLE, _stat_problem(path, exc))
                )
            return
        if stat.S_ISDIR(st.st_mode):
            if not hidden:
                self._subfolder(name, path, rel, folder_real, is_link, st, pending)
            return
        if (
            is_link
            and self.excluded is not None
            and _is_within(os.path.realpath(path), self.excluded)
        ):
            return
        if stat.S_ISREG(st.st_mode):
            self._file(name, path, rel, hidden, st)
            return
        if hidden:
            return
        what = next((w for test, w in _FILE_TYPES if test(st.st_mode)), "not a regular file")
        reason = f"not a regular file: {what}; not opened"
        self.entries.append(FolderEntry(rel, path, STATUS_UNREADABLE, reason, st))

    def _subfolder(
        self,
        name: str,
        path: Path,
        rel: str,
        folder_real: str,
        is_link: bool,
        st: os.stat_result,
        pending: list[tuple[Path, str, str]],
    ) -> None:
        """A (not hidden) sub-folder: queued in ``pending``, or listed with why not."""
        # Only a link can change the real path (realpath costs a call per level).
        real = os.path.realpath(path) if is_link else os.path.join(folder_real, name)
        if self.excluded is not None and _is_within(real, self.excluded):
            return  # The run's own output folder.
        if not self.recursive:
            reason = "sub-folder not searched (ingest.recursive = false)"
            self.entries.append(FolderEntry(rel + "/", path, STATUS_IGNORED, reason, st))
        elif real in self.visited:
            reason = (
                f"symbolic link to a folder already scanned ({self.visited[real]}): "
                "not followed twice"
            )
            self.entries.append(FolderEntry(rel + "/", path, STATUS_IGNORED, reason, st))
        elif is_link and _is_within(self.root_real, real):
            reason = "symbolic link to a folder that contains the photo folder (a loop)"
            self.entries.append(FolderEntry(rel + "/", path, STATUS_IGNORED, reason, st))
        elif (problem := name_problem(name)) is not None:
            reason = f"folder {problem}: rename the folder"
            self.entries.append(FolderEntry(rel + "/", path, STATUS_UNREADABLE, reason, st))
        else:
            self.visited[real] = rel + "/"
            pending.append((path, rel + "/", real))

    def _file(self, name: str, path: Path, rel: str, hidden: bool, st: os.stat_result) -> None:
        """A regular file: a photo, or listed ``ignored``/``unreadable`` with why (a hidden
        file without a photo extension is left out)."""
        suffix = os.path.splitext(name)[1].lower()
        if hidden:
            if suffix in self.exts:
                reason = "hidden file (name starts with '.'): not read; rename it if it is a photo"
                self.entries.append(FolderEntry(rel, path, STATUS_IGNORED, reason, st))
            return
        if suffix not in self.exts:
            reason = f"not a photo ({suffix or 'no extension'}; see ingest.extensions)"
            self.entries.append(FolderEntry(rel, path, STATUS_IGNORED, reason, st))
        elif (problem := name_problem(name)) is not None:
            reason = f"file {problem}: rename the file"
            self.entries.append(FolderEntry(rel, path, STATUS_UNREADABLE, reason, st))
        else:
            self.entries.append(FolderEntry(rel, path, _KIND_PHOTO, None, st))


def _stat_problem(path: Path, exc: OSError) -> str:
    """Why an entry that ``os.stat`` refused is unreadable."""
    if exc.errno == errno.ENOENT and os.path.islink(path):
        target = _printable(os.readlink(path))
        return f"broken symbolic link (to {target})"
    if exc.errno == errno.ELOOP:
        return "symbolic link loop"
    return f"cannot read: {exc.strerror or exc}"


def scan_folder(
    images_dir: Path, extensions: list[str], recursive: bool = True, exclude: Path | None = None
) -> list[FolderEntry]:
    """Every entry of the photo folder, sorted by relative path; never opens a file.

    - Regular files with an extension in ``extensions`` (case-insensitive) are photos;
      symbolic links to photos are photos too (their target is read).
    - Sub-folders are searched when ``recursive``; symbolic links to folders are followed
      once: a folder whose real path was already scanned (a loop, or a second link to it)
      and a link to a folder that contains the photo folder are listed ``ignored``.
    - Other files are ``ignored`` ("not a photo (.txt)"), and so are hidden files with a
      photo extension (name starting with '.', e.g. macOS ``._IMG.jpg`` resource forks).
      Other hidden files and hidden folders are left out, and so is ``exclude`` (the run's
      output folder when it sits inside the photo folder).
    - Broken links, link loops, FIFOs, sockets, devices, folders that cannot be listed and
      names that cannot travel (see :func:`name_problem`) are ``unreadable`` with a reason.

    Raises :class:`InputError` when ``images_dir`` itself cannot be listed, or when its path
    is not valid UTF-8 or has control characters.
    """
    exts = {e.lower() if e.startswith(".") else f".{e.lower()}" for e in extensions}
    root = Path(images_dir)
    root_real = os.path.realpath(root)
    if (problem := name_problem(root_real)) is not None:
        # COLMAP, OpenCV and GDAL get the folder's path as UTF-8 text.
        raise InputError(f"the photo folder's path {_printable(root_real)!r}: {problem}; rename it")
    excluded = os.path.realpath(exclude) if exclude is not None else None
    scan = _FolderScan(root, root_real, exts, recursive, excluded, {root_real: "."}, [])
    stack: list[tuple[Path, str, str]] = [(root, "", root_real)]
    while stack:
        pending: list[tuple[Path, str, str]] = []
        scan.walk(*stack.pop(), pending)
        stack.extend(reversed(pending))
    return sorted(scan.entries, key=lambda e: e.rel)


def find_photos(
    images_dir: Path, extensions: list[str], recursive: bool = True, exclude: Path | None = None
) -> list[Path]:
    """Paths of the photos :func:`scan_folder` finds (regular files with a photo extension)."""
    return [
        e.path
        for e in scan_folder(images_dir, extensions, recursive, exclude)
        if e.kind == _KIND_PHOTO
    ]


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
    #: A broken optional tag that was left out (the photo stays usable).
    note: str | None = None


def _to_float(value: Any) -> float:
    """An EXIF number (int, float or Pillow's IFDRational) as a float; NaN for a 0/0 rational.

    Pillow decodes RATIONAL tags to IFDRational, so a tuple of ints is a list of whole
    numbers (a camera writing degrees and minutes as LONGs), never a (numerator, denominator).
    """
    return float(value)


def _dms_to_degrees(value: Any) -> float:
    """Degrees from 1 (decimal degrees), 2 (degrees, decimal minutes) or 3 (d, m, s) numbers."""
    if isinstance(value, str | bytes):
        raise ValueError(f"text {_text(value)!r} instead of numbers")
    parts = [_to_float(v) for v in value] if isinstance(value, tuple | list) else [_to_float(value)]
    if not 1 <= len(parts) <= 3:
        raise ValueError(f"expected 1-3 numbers, got {len(parts)}")
    if any(math.isnan(p) for p in parts):
        return float("nan")
    if not all(math.isfinite(p) for p in parts):
        raise ValueError("an infinite number")
    if any(p < 0 for p in parts):
        # The GPS IFD stores unsigned magnitudes; the hemisphere is in the N/S, E/W tags.
        raise ValueError("a negative number (the hemisphere belongs in the Ref tag)")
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
    except (TypeError, ValueError, ZeroDivisionError, OverflowError) as exc:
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
        except (TypeError, ValueError, ZeroDivisionError, OverflowError):
            alt = float("nan")
        # GPSAltitudeRef 1 = below sea level (stored as a BYTE: int, or bytes via piexif).
        ref = gps.get(_GPS_ALT_REF, 0)
        if isinstance(ref, bytes):
            ref = ref[0] if ref else 0
        if math.isfinite(alt) and abs(alt) <= _MAX_ALTITUDE_M:
            out.alt = -abs(alt) if ref == 1 else alt
        else:
            # An optional field: the position stays usable, the reason says what was dropped.
            out.note = "GPSAltitude is not a usable number; altitude left out"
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
        if subsec and subsec.isascii() and subsec.isdigit():
            iso += "." + subsec[:6]
        offset = _text(exif_ifd.get(offset_tag))
        if offset and _OFFSET_RE.match(offset):
            iso += offset
        try:
            datetime.fromisoformat(iso)  # Later stages parse it: keep only what parses.
        except ValueError:
            iso = stamp.isoformat()
        return iso
    if gps.utc_time is not None:
        return gps.utc_time.isoformat()
    return None


def _positive(value: Any) -> float | None:
    try:
        number = _to_float(value)
    except (TypeError, ValueError, ZeroDivisionError, OverflowError):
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
        record.focal_35mm = record.focal_mm * FULL_FRAME_DIAGONAL_MM / diagonal
    if width and height:
        if record.focal_mm and record.sensor_width_mm:
            record.focal_px = record.focal_mm / record.sensor_width_mm * width
        elif record.focal_35mm:
            record.focal_px = record.focal_35mm / FULL_FRAME_DIAGONAL_MM * math.hypot(width, height)


def open_photo(path: Path) -> BinaryIO:
    """Open ``path`` for reading without ever blocking: a FIFO swapped in after the scan
    opens at once (``O_NONBLOCK``) and is refused, like any file that is not regular."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise OSError(errno.EINVAL, "not a regular file")
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


@contextlib.contextmanager
def pillow_pixel_limit(max_pixels: int) -> Iterator[None]:
    """Pillow's decompression-bomb limit set to ``max_pixels`` (its hard error is at twice it)."""
    previous = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = max_pixels
    try:
        yield
    finally:
        Image.MAX_IMAGE_PIXELS = previous


def _header_problem(record: PhotoRecord, settings: IngestSettings) -> str | None:
    """Why the size the header claims is not to be believed, or None."""
    width, height = record.width or 0, record.height or 0
    if width <= 0 or height <= 0:
        return f"header gives an empty image ({width} x {height} pixels)"
    pixels = width * height
    if pixels > settings.max_pixels:
        return (
            f"{width} x {height} = {pixels / 1e6:.1f} megapixels is over ingest.max_pixels "
            f"({settings.max_pixels / 1e6:.1f} megapixels)"
        )
    size = record.file_size or 0
    if size < pixels / 1e6 * settings.min_bytes_per_megapixel:
        return (
            f"header claims {width} x {height} pixels but the file has only {size} bytes "
            f"({size / (pixels / 1e6):.1f} bytes per megapixel, under "
            f"ingest.min_bytes_per_megapixel = {settings.min_bytes_per_megapixel:g}): "
            "a damaged or forged header"
        )
    return None


def _read_photo(
    path: Path, rel: str, settings: IngestSettings | None = None
) -> tuple[PhotoRecord, _Gps]:
    """Read one photo; never raises for a bad file (the record says what is wrong)."""
    settings = settings or IngestSettings()
    record = PhotoRecord(image=rel, status=STATUS_OK)
    gps = _Gps()
    try:
        fh = open_photo(path)
    except OSError as exc:
        record.status, record.reason = STATUS_UNREADABLE, f"cannot read file: {exc.strerror or exc}"
        return record, gps
    with fh, pillow_pixel_limit(settings.max_pixels):
        try:
            record.file_size = os.fstat(fh.fileno()).st_size
            record.sha256 = stream_digest(fh)
            fh.seek(0)
        except OSError as exc:
            record.status = STATUS_UNREADABLE
            record.reason = f"cannot read file: {exc.strerror or exc}"
            return record, gps
        if record.file_size == 0:
            record.status, record.reason = STATUS_UNREADABLE, "empty file"
            return record, gps
        problem, tags = _decode(fh, record, settings)
    if problem is not None or tags is None:
        record.status, record.reason = STATUS_UNREADABLE, problem or "not a readable image"
        return record, gps
    ifd0, exif_ifd, gps_ifd, exif_problem, corrupt = tags
    try:
        record.make = _text(ifd0.get(_TAG_MAKE))
        record.model = _text(ifd0.get(_TAG_MODEL))
        orientation = ifd0.get(_TAG_ORIENTATION, 1)
        record.orientation = (
            orientation if isinstance(orientation, int) and 1 <= orientation <= 8 else 1
        )
        _read_optics(record, exif_ifd)
        gps = _read_gps(gps_ifd) if exif_problem is None else _Gps(problem=exif_problem)
        if corrupt and gps.problem:
            gps.problem = f"{gps.problem} (EXIF is damaged: {corrupt[0]})"
        record.time = _capture_time(exif_ifd, ifd0, gps)
    except Exception as exc:  # noqa: BLE001 - a tag no parser above expected: no EXIF, not fatal.
        record.make = record.model = record.time = None
        record.focal_mm = record.focal_35mm = record.sensor_width_mm = record.focal_px = None
        record.orientation = 1
        gps = _Gps(problem=f"unreadable EXIF ({type(exc).__name__}: {exc})")
    return record, gps


#: (IFD0, EXIF IFD, GPS IFD, why the EXIF could not be read, Pillow's EXIF warnings).
_Tags = tuple[dict[int, Any], dict[int, Any], dict[int, Any], str | None, list[str]]


def _decode(
    fh: BinaryIO, record: PhotoRecord, settings: IngestSettings
) -> tuple[str | None, _Tags | None]:
    """Header, EXIF and a decode of the pixels: (why the photo is unreadable, its tags).

    Sets ``record.width``/``record.height`` from the header.
    """
    try:
        with warnings.catch_warnings(record=True) as caught:
            # The hard decompression-bomb error (twice ingest.max_pixels) still counts; the
            # warning is replaced by the header checks below. Other warnings (Pillow's
            # "Corrupt EXIF data") are recorded, not printed over the progress bar.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            warnings.simplefilter("always", UserWarning)
            with Image.open(fh) as img:
                record.width, record.height = (int(v) for v in img.size)
                problem = _header_problem(record, settings)
                if problem is not None:
                    return problem, None
                try:
                    exif = img.getexif()  # JPEG APP1, PNG eXIf (or a raw profile), TIFF IFDs.
                    ifd0 = dict(exif)
                    exif_ifd = dict(exif.get_ifd(_IFD_EXIF))
                    gps_ifd = dict(exif.get_ifd(_IFD_GPS))
                    exif_problem = None
                except Exception as exc:  # noqa: BLE001 - any malformed EXIF is "no EXIF".
                    ifd0, exif_ifd, gps_ifd = {}, {}, {}
                    exif_problem = f"unreadable EXIF ({type(exc).__name__}: {exc})"
                # Decode the pixels (a 1/8 draft for JPEG) to catch truncated/corrupt data.
                if img.format in ("JPEG", "MPO"):
                    img.draft("RGB", (max(1, img.width // 8), max(1, img.height // 8)))
                img.load()
    except UnidentifiedImageError:
        return "not a readable image (unknown or damaged format)", None
    except Image.DecompressionBombError as exc:
        limit = f"over twice ingest.max_pixels = {settings.max_pixels}"
        return f"image too large to decode safely ({limit}: {exc})", None
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        # Pillow reports truncation as OSError("image file is truncated ...") and broken
        # headers as SyntaxError/ValueError.
        return f"corrupt or truncated image ({exc})", None
    except MemoryError:
        return "image too large to decode in the memory available", None
    except Exception as exc:  # noqa: BLE001 - malformed files raise struct.error, KeyError, ...
        # One odd file must not stop a flight of hundreds: it is listed, not fatal.
        return f"corrupt image ({type(exc).__name__}: {exc})", None
    corrupt = [str(w.message).strip() for w in caught if "exif" in str(w.message).lower()]
    return None, (ifd0, exif_ifd, gps_ifd, exif_problem, corrupt)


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


#: COLMAP 4.2 reads its pair list split at spaces (a photo "a b.jpg" is never matched): the
#: photo is usable for detection and its GPS point, but structure from motion misses it.
_SPACE_NOTE = (
    "the name contains a space: structure from motion (COLMAP's pair list) cannot match "
    "this photo; rename it to georeference it"
)


def _flag_name_conflicts(records: list[PhotoRecord]) -> None:
    """Give ``name_conflict`` to a photo (ok or no_gps) whose outputs (``masks/``, ``cam/``) would
    have the name of an earlier one's, letter case ignored (see :meth:`WorkDir.mask_png`).

    Only ``a.jpg`` next to ``a.JPG`` (or ``A.jpg`` next to ``a.jpg``) meet this: other names
    map to distinct outputs. Ignoring case keeps the outputs apart on case-insensitive disks.
    """
    owners: dict[str, str] = {}
    # Photos without GPS are classified too (damagemap detect), so they take part.
    candidates = (r for r in records if r.status in (STATUS_OK, STATUS_NO_GPS))
    for record in sorted(candidates, key=lambda r: r.image):
        outputs = {
            ("masks/" + WorkDir.mask_name(record.image)).casefold(),
            ("cam/" + WorkDir.cam_overlay_name(record.image)).casefold(),
        }
        clash = next((owners[o] for o in outputs if o in owners), None)
        if clash is not None:
            record.status = STATUS_NAME_CONFLICT
            record.reason = (
                f"name differs from {clash} only in letter case (or extension case): their "
                "outputs under masks/ and cam/ would be the same file; rename one"
            )
            continue
        owners.update(dict.fromkeys(outputs, record.image))


def _check_listed(entries: list[FolderEntry], images_dir: Path, settings: IngestSettings) -> None:
    """No photo files at all (only ignored entries, or none) is an InputError."""
    listed = [e for e in entries if e.kind != STATUS_IGNORED]
    if not listed:
        where = "" if settings.recursive else " (sub-folders not searched)"
        others = f"; {len(entries)} other file(s) ignored" if entries else ""
        raise InputError(
            f"no photos ({', '.join(settings.extensions)}) found in {images_dir}{where}{others}"
        )


#: One photo as read: its record and its GPS tags (placed later, with the whole flight).
PhotoReading = tuple[PhotoRecord, _Gps]
#: How the photos are read: ``read_photos(photos, settings)`` wherever (here, with progress,
#: or in batches on Dask workers); ``photos`` are ``(path, name)`` pairs, in order.
PhotoReader = Callable[[list[tuple[str, str]], IngestSettings], list[PhotoReading]]


def read_photos(photos: Iterable[tuple[str, str]], settings: IngestSettings) -> list[PhotoReading]:
    """Read ``(path, name)`` photos: the per-photo part of ingest, a pure function of the
    files (a cluster runs it per batch)."""
    return [_read_photo(Path(path), rel, settings) for path, rel in photos]


def _read_here(photos: list[tuple[str, str]], settings: IngestSettings) -> list[PhotoReading]:
    """The default :data:`PhotoReader`: one photo after the other, with progress."""
    return read_photos(track(photos, desc="ingest", total=len(photos)), settings)


def _read_entries(
    entries: list[FolderEntry], settings: IngestSettings, reader: PhotoReader | None = None
) -> list[tuple[PhotoRecord, _Gps]]:
    """Read every photo (through ``reader``); the other entries become records as listed."""
    photos = [(str(e.path), e.rel) for e in entries if e.kind == _KIND_PHOTO]
    read = iter((reader or _read_here)(photos, settings))
    readings: list[tuple[PhotoRecord, _Gps]] = []
    for entry in entries:
        if entry.kind == _KIND_PHOTO:
            readings.append(next(read))
        else:
            # Listed, never opened: not a photo, or not something that can be read safely.
            record = PhotoRecord(image=entry.rel, status=entry.kind, reason=entry.reason)
            if entry.st is not None and stat.S_ISREG(entry.st.st_mode):
                record.file_size = entry.st.st_size
            readings.append((record, _Gps()))
    return readings


def _place_records(
    readings: list[tuple[PhotoRecord, _Gps]], settings: IngestSettings, ladi: dict[str, _LadiRow]
) -> list[PhotoRecord]:
    """The records in path order with duplicates marked and positions set: EXIF GPS, then
    the LADI metadata for photos still without one."""
    # Missing hemisphere references default to what the rest of the flight says.
    lat_default = _majority([g.lat_ref for _, g in readings if g.lat_ref]) or "N"
    lon_default = _majority([g.lon_ref for _, g in readings if g.lon_ref]) or "E"

    seen: dict[str, str] = {}
    records: list[PhotoRecord] = []
    for record, gps in readings:
        records.append(record)
        if record.status in (STATUS_UNREADABLE, STATUS_IGNORED):
            continue
        if settings.skip_duplicates and record.sha256 is not None:
            first = seen.setdefault(record.sha256, record.image)
            if first != record.image:
                record.status, record.reason = STATUS_DUPLICATE, f"same content as {first}"
                continue
        _place_from_exif(record, gps, lat_default, lon_default)
        if record.status == STATUS_NO_GPS and ladi:
            row = ladi.get(PurePosixPath(record.image).name)
            if row is None:
                record.reason = f"{record.reason}; not listed in the LADI metadata"
            else:
                _apply_ladi(record, row, record.reason)
    return records


def _place_from_exif(record: PhotoRecord, gps: _Gps, lat_default: str, lon_default: str) -> None:
    """The EXIF position (missing references taken from the defaults, noted in the reason),
    or no_gps with why."""
    if gps.problem is None and gps.lat is not None:
        guessed = []
        if gps.lat_ref is None:
            guessed.append(f"GPSLatitudeRef missing, assumed {lat_default}")
        if gps.lon_ref is None:
            guessed.append(f"GPSLongitudeRef missing, assumed {lon_default}")
        if gps.note:
            guessed.append(gps.note)
        _apply_gps(record, gps, gps.lat_ref or lat_default, gps.lon_ref or lon_default, guessed)
    else:
        record.status, record.reason = STATUS_NO_GPS, gps.problem or "no GPS position"


def _note_spaces(records: list[PhotoRecord]) -> None:
    """Usable photos with a space in the name: their reason says SfM cannot match them."""
    for record in records:
        if record.ok and " " in record.image:
            note = _SPACE_NOTE if not record.reason else f"{record.reason}; {_SPACE_NOTE}"
            record.reason = note


def _write_images_geojson(
    work: WorkDir, records: list[PhotoRecord], summary: dict[str, Any]
) -> None:
    """``images.geojson``: every record, a Point where usable, the bbox of the usable ones."""
    features = [
        feature(Point(r.lon, r.lat) if r.ok and r.lon is not None else None, r.properties())
        for r in records
    ]
    extra: dict[str, Any] = {}
    if summary["bbox"] is not None:
        extra["bbox"] = summary["bbox"]
    write_geojson(work.images_geojson, features, extra)


def _log_outcome(records: list[PhotoRecord], summary: dict[str, Any]) -> None:
    """Each unusable entry at debug level, then the counts on one info line."""
    for r in records:
        if not r.ok:
            log.debug("%s: %s (%s)", r.image, r.status, r.reason)
    skipped = ", ".join(f"{summary[s]} {s}" for s in PHOTO_STATUSES[1:] if summary[s])
    ignored = summary[STATUS_IGNORED]
    log.info(
        "ingest: %d photos, %d usable%s%s",
        summary["photos"],
        summary["ok"],
        f" ({skipped})" if skipped else "",
        f"; {ignored} other file(s) ignored" if ignored else "",
    )


def ingest(
    images_dir: Path,
    work: WorkDir,
    settings: IngestSettings,
    ladi_metadata: Path | None = None,
    require_gps: bool = True,
    reader: PhotoReader | None = None,
) -> dict[str, Any]:
    """Scan ``images_dir`` and write ``images.geojson``; returns counts per status.

    ``reader`` reads the photos elsewhere (the Dask driver of :mod:`damagemap.cluster`: in
    batches on the workers); the same records either way.

    Raises :class:`InputError` when the folder has no photo files (nothing written), or when
    it has photos but none is usable (``images.geojson`` is written first, listing why).
    With ``require_gps=False`` (``damagemap detect``: classifying a photo needs no position)
    photos without GPS count as usable for that check.
    """
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise InputError(f"photo folder not found: {images_dir}")
    entries = scan_folder(images_dir, settings.extensions, settings.recursive, exclude=work.root)
    _check_listed(entries, images_dir, settings)
    ladi = read_ladi_metadata(Path(ladi_metadata)) if ladi_metadata is not None else {}
    readings = _read_entries(entries, settings, reader)
    records = _place_records(readings, settings, ladi)
    _flag_name_conflicts(records)
    _note_spaces(records)

    records.sort(key=_time_key)
    summary = _summary(records, ladi_metadata is not None)
    _write_images_geojson(work, records, summary)
    _log_outcome(records, summary)
    if summary["ok"] + (0 if require_gps else summary[STATUS_NO_GPS]) == 0:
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
    # "photos" counts photo files (every status but ignored); "entries" every listed entry.
    summary: dict[str, Any] = {"photos": len(records) - counts.get(STATUS_IGNORED, 0)}
    summary.update({s: counts.get(s, 0) for s in STATUSES})
    summary["entries"] = len(records)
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
    parts = [f"{summary[s]} {s}" for s in PHOTO_STATUSES[1:] if summary[s]]
    hint = ""
    if summary[STATUS_NO_GPS] == summary["photos"] and not used_ladi:
        hint = "; none has GPS EXIF: give their positions with --ladi-metadata CSV"
    elif summary[STATUS_UNREADABLE] == summary["photos"]:
        hint = "; no photo could be decoded"
    return (
        f"no usable photos in {images_dir} ({summary['photos']} found: {', '.join(parts)}){hint}; "
        f"reasons per photo in {work.images_geojson}"
    )
