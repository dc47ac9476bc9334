"""Ingest: scan a photo folder and read GPS, capture time and optics of every photo.

Writes ``OUT/images.geojson``: one RFC 7946 Feature per photo file found (Point geometry in
WGS84, or null geometry when the photo has no usable position), with properties
``image``, ``status`` and ``reason`` plus the fields of :class:`PhotoRecord`. Photos that
cannot be used are listed with a reason, never dropped silently.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from damagemap.errors import InputError
from damagemap.geo import read_geojson
from damagemap.workdir import WorkDir

#: ``status`` values in images.geojson. Later stages only use photos with status "ok".
STATUS_OK = "ok"
STATUS_NO_GPS = "no_gps"
STATUS_UNREADABLE = "unreadable"
STATUS_DUPLICATE = "duplicate"


@dataclass
class PhotoRecord:
    """What ingest knows about one photo (the properties of its images.geojson Feature)."""

    #: Path relative to the photo folder, '/'-separated (the file name for a flat folder).
    image: str
    status: str
    reason: str | None = None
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


def ingest(
    images_dir: Path,
    work: WorkDir,
    settings: Any,
    ladi_metadata: Path | None = None,
) -> dict[str, Any]:
    """Scan ``images_dir`` and write ``images.geojson``; returns counts per status."""
    raise NotImplementedError  # Filled in by the ingest work (issue 2).
