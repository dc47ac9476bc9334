"""EXIF tags like a real DSLR writes them (GPS, time, optics, pixel size), via piexif."""

from __future__ import annotations

import io
import math
from datetime import datetime
from fractions import Fraction

import piexif


def _rational(value: float, denominator: int = 10000) -> tuple[int, int]:
    frac = Fraction(value).limit_denominator(denominator)
    return (frac.numerator, frac.denominator)


def _dms(value: float) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
    """Degrees as EXIF (deg, min, sec) rationals; seconds to 1/10000 (about 0.3 mm)."""
    value = abs(value)
    deg = int(value)
    minutes_f = (value - deg) * 60.0
    minutes = int(minutes_f)
    seconds = (minutes_f - minutes) * 60.0
    sec_num = int(round(seconds * 10000))
    if sec_num >= 600000:  # Rounding carried into the next minute.
        sec_num -= 600000
        minutes += 1
        if minutes == 60:
            minutes = 0
            deg += 1
    return ((deg, 1), (minutes, 1), (sec_num, 10000))


def build_exif(
    *,
    lat: float,
    lon: float,
    alt: float,
    time: datetime,
    focal_mm: float,
    sensor_width_mm: float,
    sensor_height_mm: float,
    width: int,
    height: int,
    make: str,
    model: str,
) -> bytes:
    """EXIF block (bytes for piexif.insert) with GPS lat/lon/alt, DateTimeOriginal and optics."""
    stamp = time.strftime("%Y:%m:%d %H:%M:%S").encode()
    diag = math.hypot(sensor_width_mm, sensor_height_mm)
    focal35 = int(round(focal_mm * math.hypot(36.0, 24.0) / diag))
    zeroth = {
        piexif.ImageIFD.Make: make.encode(),
        piexif.ImageIFD.Model: model.encode(),
        piexif.ImageIFD.Orientation: 1,
        piexif.ImageIFD.DateTime: stamp,
        piexif.ImageIFD.Software: b"damagemap simulate",
    }
    exif = {
        piexif.ExifIFD.DateTimeOriginal: stamp,
        # Hundredths of a second, as cameras write them: orders photos taken within a second.
        piexif.ExifIFD.SubSecTimeOriginal: f"{time.microsecond // 10000:02d}".encode(),
        piexif.ExifIFD.DateTimeDigitized: stamp,
        piexif.ExifIFD.FocalLength: _rational(focal_mm, 100),
        piexif.ExifIFD.FocalLengthIn35mmFilm: focal35,
        piexif.ExifIFD.PixelXDimension: int(width),
        piexif.ExifIFD.PixelYDimension: int(height),
        # Focal-plane resolution in pixels per centimetre (unit 3) gives the sensor size.
        piexif.ExifIFD.FocalPlaneXResolution: _rational(width / (sensor_width_mm / 10.0), 1000),
        piexif.ExifIFD.FocalPlaneYResolution: _rational(height / (sensor_height_mm / 10.0), 1000),
        piexif.ExifIFD.FocalPlaneResolutionUnit: 3,
        piexif.ExifIFD.ExposureTime: (1, 1000),
        piexif.ExifIFD.FNumber: (8, 1),
        piexif.ExifIFD.ISOSpeedRatings: 200,
    }
    gps = {
        piexif.GPSIFD.GPSVersionID: (2, 3, 0, 0),
        piexif.GPSIFD.GPSLatitudeRef: b"N" if lat >= 0 else b"S",
        piexif.GPSIFD.GPSLatitude: _dms(lat),
        piexif.GPSIFD.GPSLongitudeRef: b"E" if lon >= 0 else b"W",
        piexif.GPSIFD.GPSLongitude: _dms(lon),
        piexif.GPSIFD.GPSAltitudeRef: 0 if alt >= 0 else 1,
        piexif.GPSIFD.GPSAltitude: _rational(abs(alt), 100),
        piexif.GPSIFD.GPSMapDatum: b"WGS-84",
    }
    return bytes(
        piexif.dump({"0th": zeroth, "Exif": exif, "GPS": gps, "1st": {}, "thumbnail": None})
    )


def insert_exif(jpeg: bytes, exif: bytes) -> bytes:
    """JPEG bytes with the EXIF block inserted (no file is touched)."""
    out = io.BytesIO()
    piexif.insert(exif, jpeg, out)
    return out.getvalue()
