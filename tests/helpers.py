"""The tests' one helper module (``tests/`` is on ``sys.path`` via conftest.py).

- Photos: :func:`make_photo` writes a JPEG/TIFF with real EXIF GPS, time and optics tags (or
  a raw EXIF blob), :func:`noise_photo` one of random texture, :func:`truncate` cuts one.
- The CLI in process: :func:`invoke`, :func:`error_lines`, :func:`assert_one_line_error`.
- Fingerprints: :func:`tree_digest` proves a folder (the photos) was not changed.
- Simulated flights: :data:`SMALL_FLIGHT` / :data:`FAST_SFM` (the flight conftest.py simulates
  once per session, with one real SfM run: fixtures ``small_flight``, ``small_run``) and
  :func:`truth_detections` (a detections.json traced from the simulator's true masks).
"""

from __future__ import annotations

import json
import os
from fractions import Fraction
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import piexif
from click.testing import CliRunner, Result
from PIL import Image

#: Where the real data lives for tests that use it (absent in a user's fresh clone).
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def rational(value: float, max_den: int = 1_000_000) -> tuple[int, int]:
    """A non-negative float as an EXIF RATIONAL (numerator, denominator)."""
    frac = Fraction(abs(value)).limit_denominator(max_den)
    return frac.numerator, frac.denominator


def dms(value: float) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
    """Unsigned degrees as EXIF (degrees, minutes, seconds) rationals."""
    value = abs(value)
    deg = int(value)
    minutes_f = (value - deg) * 60.0
    minutes = int(minutes_f)
    seconds = (minutes_f - minutes) * 60.0
    return (deg, 1), (minutes, 1), rational(seconds, 100_000)


def gps_ifd(
    lat: float | None,
    lon: float | None,
    alt: float | None = None,
    *,
    refs: bool = True,
) -> dict[int, Any]:
    """A piexif GPS IFD for a signed position (refs N/S, E/W; altitude ref 1 below sea level)."""
    ifd: dict[int, Any] = {piexif.GPSIFD.GPSVersionID: (2, 3, 0, 0)}
    if lat is not None:
        ifd[piexif.GPSIFD.GPSLatitude] = dms(lat)
        if refs:
            ifd[piexif.GPSIFD.GPSLatitudeRef] = "S" if lat < 0 else "N"
    if lon is not None:
        ifd[piexif.GPSIFD.GPSLongitude] = dms(lon)
        if refs:
            ifd[piexif.GPSIFD.GPSLongitudeRef] = "W" if lon < 0 else "E"
    if alt is not None:
        ifd[piexif.GPSIFD.GPSAltitude] = rational(alt, 1000)
        ifd[piexif.GPSIFD.GPSAltitudeRef] = 1 if alt < 0 else 0
    return ifd


def make_photo(
    path: str | Path,
    lat: float | None = None,
    lon: float | None = None,
    alt: float | None = None,
    *,
    time: str | None = "2016:08:15 12:00:00",
    subsec: str | None = None,
    offset: str | None = None,
    focal_mm: float | None = 4.3,
    focal_35mm: int | None = None,
    focal_plane_x_res: float | None = None,
    focal_plane_unit: int = 2,
    make: str | None = "TestCam",
    model: str | None = "Model 1",
    size: tuple[int, int] = (64, 48),
    orientation: int | None = None,
    refs: bool = True,
    gps: dict[int, Any] | None = None,
    pixels: np.ndarray | None = None,
    seed: int = 0,
    fmt: str | None = None,
    exif: bytes | None = None,
) -> Path:
    """Write a photo with EXIF tags and return its path.

    ``lat``/``lon`` are signed degrees (None: no GPS tags at all); ``gps`` replaces the GPS
    IFD entirely (for malformed cases), ``exif`` the whole EXIF block (raw bytes, for hostile
    cases). ``refs=False`` drops the N/S and E/W references.
    ``pixels`` (HxWx3 uint8) gives the image content; otherwise seeded noise, so two photos
    differ unless they share a seed and tags. The format follows the suffix (.jpg / .tif).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if pixels is None:
        rng = np.random.default_rng(seed)
        pixels = rng.integers(0, 256, size=(size[1], size[0], 3), dtype=np.uint8)
    img = Image.fromarray(pixels, "RGB")
    zeroth: dict[int, Any] = {}
    exif_ifd: dict[int, Any] = {}
    if make is not None:
        zeroth[piexif.ImageIFD.Make] = make
    if model is not None:
        zeroth[piexif.ImageIFD.Model] = model
    if orientation is not None:
        zeroth[piexif.ImageIFD.Orientation] = orientation
    if time is not None:
        exif_ifd[piexif.ExifIFD.DateTimeOriginal] = time
    if subsec is not None:
        exif_ifd[piexif.ExifIFD.SubSecTimeOriginal] = subsec
    if offset is not None:
        exif_ifd[piexif.ExifIFD.OffsetTimeOriginal] = offset
    if focal_mm is not None:
        exif_ifd[piexif.ExifIFD.FocalLength] = rational(focal_mm, 1000)
    if focal_35mm is not None:
        exif_ifd[piexif.ExifIFD.FocalLengthIn35mmFilm] = focal_35mm
    if focal_plane_x_res is not None:
        exif_ifd[piexif.ExifIFD.FocalPlaneXResolution] = rational(focal_plane_x_res, 1000)
        exif_ifd[piexif.ExifIFD.FocalPlaneYResolution] = rational(focal_plane_x_res, 1000)
        exif_ifd[piexif.ExifIFD.FocalPlaneResolutionUnit] = focal_plane_unit
    exif_ifd[piexif.ExifIFD.PixelXDimension] = img.width
    exif_ifd[piexif.ExifIFD.PixelYDimension] = img.height
    if gps is None:
        gps = gps_ifd(lat, lon, alt, refs=refs) if lat is not None or lon is not None else {}
    blob = exif
    if blob is None:
        ifds = {"0th": zeroth, "Exif": exif_ifd, "GPS": gps, "1st": {}, "thumbnail": None}
        blob = piexif.dump(ifds)
    fmt = fmt or ("TIFF" if path.suffix.lower() in (".tif", ".tiff") else "JPEG")
    kwargs: dict[str, Any] = {"exif": blob}
    if fmt == "JPEG":
        kwargs["quality"] = 90
    img.save(path, fmt, **kwargs)
    return path


def truncate(path: str | Path, keep: float = 0.5) -> Path:
    """Cut a file to ``keep`` of its bytes (a photo copied off a card half way)."""
    path = Path(path)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


#: A small, fast simulated flight for end-to-end tests with real SfM (8 photos of 600 px, flat
#: ground, no horizon frames); tests override single fields, e.g. ``dem_relief_m``.
SMALL_FLIGHT: dict[str, object] = {
    "images": 8,
    "width": 600,
    "agl_m": 250.0,
    "ground_resolution_m": 1.0,
    "max_texels": 1_500_000,
    "fine_resolution_m": 1.0,
    "max_fine_texels": 0,
    "max_range_m": 1500.0,
    "horizon_fraction": 0.0,
    "seed": 3,
}
#: CLI settings that keep SfM on SMALL_FLIGHT quick: small SIFT images and both cores.
FAST_SFM = ["--set", "georeference.sift_max_image_size=600", "--set", "georeference.num_threads=2"]


def noise_photo(path: Path, lat: float | None, lon: float | None, seed: int) -> Path:
    """A GPS-tagged 320 x 240 photo of random texture: plenty of features, overlapping nothing."""
    pixels = np.random.default_rng(seed).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    alt = 300.0 if lat is not None else None
    return make_photo(path, lat, lon, alt, size=(320, 240), pixels=pixels, seed=seed)


# -- the CLI in process ---------------------------------------------------------------------------


def invoke(*args: str | os.PathLike[str]) -> Result:
    """``damagemap ARGS`` through click's CliRunner (stdout and stderr apart)."""
    from damagemap.cli import cli

    return CliRunner().invoke(cli, [os.fspath(a) for a in args])


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("damagemap: error:")]


def assert_one_line_error(result: Result, fragment: str) -> str:
    """Exit 2, no traceback, one ``damagemap: error:`` line that contains ``fragment``."""
    assert result.exit_code == 2, (result.output, result.exception)
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(
        result.exception
    )
    errors = error_lines(result.stderr)
    assert len(errors) == 1, result.stderr
    assert fragment in errors[0], errors[0]
    return errors[0]


# -- vector files ---------------------------------------------------------------------------------


def write_polygon_geojson(path: Path, ring: list[list[float]]) -> Path:
    """A FeatureCollection of one Polygon (``ring``: lon/lat pairs, closed), e.g. a reference."""
    geometry = {"type": "Polygon", "coordinates": [ring]}
    feature = {"type": "Feature", "properties": {}, "geometry": geometry}
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [feature]}))
    return path


# -- fingerprints ---------------------------------------------------------------------------------


def tree_digest(folder: Path) -> dict[str, str]:
    """{relative path (bytes-safe): sha256 or link target} of everything under ``folder``."""
    import hashlib

    out: dict[str, str] = {}
    for root, dirs, files in os.walk(os.fsencode(folder)):
        for name in sorted(dirs + files):
            full = os.path.join(root, name)
            rel = os.fsdecode(os.path.relpath(full, os.fsencode(folder)))
            if os.path.islink(full):
                out[rel] = "link:" + os.fsdecode(os.readlink(full))
            elif os.path.isfile(full):
                try:
                    with open(full, "rb") as fh:
                        out[rel] = hashlib.sha256(fh.read()).hexdigest()
                except PermissionError:
                    out[rel] = "unreadable"
            elif os.path.isdir(full):
                out[rel] = "dir"
            else:
                out[rel] = "special"
    return out


# -- simulated flights ----------------------------------------------------------------------------


def truth_detections(sim: Path, target: Path) -> int:
    """A detections.json traced from ``SIM/truth/masks/STEM.png`` with cv2.findContours;
    returns how many photos it marks as damage."""
    entries = []
    for photo in sorted((sim / "images").glob("*.jpg")):
        mask = cv2.imread(str(sim / "truth" / "masks" / f"{photo.stem}.png"), cv2.IMREAD_GRAYSCALE)
        assert mask is not None, photo
        binary = (mask > 0).astype(np.uint8)
        polygons = []
        if binary.mean() >= 0.05:
            contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
            for i, contour in enumerate(contours):
                # Outer borders only (holes have a parent); drop specks.
                if hierarchy[0][i][3] != -1 or cv2.contourArea(contour) < 0.001 * binary.size:
                    continue
                ring = [[float(x) + 0.5, float(y) + 0.5] for x, y in contour[:, 0]]
                if len(ring) >= 3:
                    polygons.append({"exterior": ring, "holes": []})
        entries.append(
            {
                "image": photo.name,
                "probability": round(float(binary.mean()), 4),
                "is_damage": bool(polygons),
                "width": int(mask.shape[1]),
                "height": int(mask.shape[0]),
                "polygons": polygons,
            }
        )
    target.write_text(json.dumps({"model": {"name": "truth masks"}, "images": entries}))
    return sum(1 for e in entries if e["is_damage"])
