"""Test photos made on the fly: JPEG/TIFF files with real EXIF GPS, time and optics tags.

``make_photo`` is shared by every stage's tests (import it with
``from helpers import make_photo``; ``tests/`` is on ``sys.path`` via conftest.py).
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import piexif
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
) -> Path:
    """Write a photo with EXIF tags and return its path.

    ``lat``/``lon`` are signed degrees (None: no GPS tags at all); ``gps`` replaces the GPS
    IFD entirely (for malformed cases). ``refs=False`` drops the N/S and E/W references.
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
    exif: dict[int, Any] = {}
    if make is not None:
        zeroth[piexif.ImageIFD.Make] = make
    if model is not None:
        zeroth[piexif.ImageIFD.Model] = model
    if orientation is not None:
        zeroth[piexif.ImageIFD.Orientation] = orientation
    if time is not None:
        exif[piexif.ExifIFD.DateTimeOriginal] = time
    if subsec is not None:
        exif[piexif.ExifIFD.SubSecTimeOriginal] = subsec
    if offset is not None:
        exif[piexif.ExifIFD.OffsetTimeOriginal] = offset
    if focal_mm is not None:
        exif[piexif.ExifIFD.FocalLength] = rational(focal_mm, 1000)
    if focal_35mm is not None:
        exif[piexif.ExifIFD.FocalLengthIn35mmFilm] = focal_35mm
    if focal_plane_x_res is not None:
        exif[piexif.ExifIFD.FocalPlaneXResolution] = rational(focal_plane_x_res, 1000)
        exif[piexif.ExifIFD.FocalPlaneYResolution] = rational(focal_plane_x_res, 1000)
        exif[piexif.ExifIFD.FocalPlaneResolutionUnit] = focal_plane_unit
    exif[piexif.ExifIFD.PixelXDimension] = img.width
    exif[piexif.ExifIFD.PixelYDimension] = img.height
    if gps is None:
        gps = gps_ifd(lat, lon, alt, refs=refs) if lat is not None or lon is not None else {}
    blob = piexif.dump({"0th": zeroth, "Exif": exif, "GPS": gps, "1st": {}, "thumbnail": None})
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
