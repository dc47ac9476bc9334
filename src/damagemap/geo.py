"""Coordinates: WGS84 <-> a local metric CRS (UTM zone of the photos' centroid), GeoJSON I/O.

Conventions used by every stage:
- pixel: x right, y down, origin at the top-left corner of the full-resolution photo;
- local: UTM easting/northing in metres, z = height as the EXIF gives it (above mean sea level
  for GPS altitude tags);
- published GeoJSON: RFC 7946, lon/lat order, at most 7 decimals (~1 cm), outer rings
  counter-clockwise and holes clockwise.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from pyproj import CRS, Transformer
from shapely.geometry import mapping, shape
from shapely.geometry.base import BaseGeometry
from shapely.geometry.polygon import orient

from damagemap.errors import InputError
from damagemap.workdir import write_text_atomic

WGS84 = CRS.from_epsg(4326)
GEOJSON_DECIMALS = 7


def utm_epsg(lon: float, lat: float) -> int:
    """EPSG code of the WGS84 UTM zone containing (lon, lat)."""
    if not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
        raise InputError(f"coordinates out of range: lon={lon}, lat={lat}")
    zone = int(math.floor((lon + 180.0) / 6.0)) % 60 + 1
    return (32600 if lat >= 0 else 32700) + zone


class LocalFrame:
    """A local metric CRS (UTM) and its transforms to and from WGS84."""

    def __init__(self, epsg: int) -> None:
        self.epsg = int(epsg)
        self.crs = CRS.from_epsg(self.epsg)
        self._to_local = Transformer.from_crs(WGS84, self.crs, always_xy=True)
        self._to_wgs84 = Transformer.from_crs(self.crs, WGS84, always_xy=True)

    @classmethod
    def for_points(cls, lons: Sequence[float], lats: Sequence[float]) -> LocalFrame:
        """The UTM zone of the centroid of the given points."""
        if len(lons) == 0:
            raise InputError("no coordinates to choose a local coordinate system from")
        # Circular mean of the longitudes: a flight across the antimeridian (179.9 and -179.9)
        # must get zone 60/1, not the Greenwich zone an arithmetic mean (0) would give.
        rad = np.radians(np.asarray(lons, float))
        lon = float(np.degrees(np.arctan2(np.mean(np.sin(rad)), np.mean(np.cos(rad)))))
        return cls(utm_epsg(lon, float(np.mean(lats))))

    @property
    def crs_name(self) -> str:
        return f"EPSG:{self.epsg}"

    def to_local(self, lon: Any, lat: Any) -> tuple[np.ndarray, np.ndarray]:
        x, y = self._to_local.transform(np.asarray(lon, float), np.asarray(lat, float))
        return np.asarray(x), np.asarray(y)

    def to_wgs84(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        lon, lat = self._to_wgs84.transform(np.asarray(x, float), np.asarray(y, float))
        return np.asarray(lon), np.asarray(lat)

    def geometry_to_local(self, geom: BaseGeometry) -> BaseGeometry:
        return shapely.transform(
            geom, lambda xy: np.column_stack(self.to_local(xy[:, 0], xy[:, 1]))
        )

    def geometry_to_wgs84(self, geom: BaseGeometry) -> BaseGeometry:
        return shapely.transform(
            geom, lambda xy: np.column_stack(self.to_wgs84(xy[:, 0], xy[:, 1]))
        )


def transform_geometry(
    geom: BaseGeometry, src: CRS | str | int, dst: CRS | str | int
) -> BaseGeometry:
    """Reproject a shapely geometry between any two CRSs (x/y = lon/lat order for geographic)."""
    tr = Transformer.from_crs(CRS.from_user_input(src), CRS.from_user_input(dst), always_xy=True)
    return shapely.transform(geom, lambda xy: np.column_stack(tr.transform(xy[:, 0], xy[:, 1])))


def _orient_rfc7946(geom: BaseGeometry) -> BaseGeometry:
    if geom.geom_type == "Polygon":
        return orient(geom, sign=1.0)
    if geom.geom_type == "MultiPolygon":
        return shapely.MultiPolygon([orient(p, sign=1.0) for p in geom.geoms])
    if geom.geom_type == "GeometryCollection":
        return shapely.GeometryCollection([_orient_rfc7946(g) for g in geom.geoms])
    return geom


def geometry_to_geojson(geom: BaseGeometry | None) -> dict[str, Any] | None:
    """A WGS84 shapely geometry as an RFC 7946 geometry object (rounded, ring order fixed)."""
    if geom is None or geom.is_empty:
        return None
    geom = (
        shapely.set_precision(geom, 10.0**-GEOJSON_DECIMALS) if geom.geom_type != "Point" else geom
    )
    if geom.is_empty:  # A sliver thinner than the 7-decimal grid collapses: publish null.
        return None
    geom = _orient_rfc7946(geom)
    out = mapping(geom)
    return _round_coords(out)


def _round_coords(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _round_coords(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        if obj and all(isinstance(v, int | float) for v in obj):
            return [round(float(v), GEOJSON_DECIMALS) for v in obj]
        return [_round_coords(v) for v in obj]
    return obj


def feature(geom: BaseGeometry | None, properties: dict[str, Any]) -> dict[str, Any]:
    return {"type": "Feature", "geometry": geometry_to_geojson(geom), "properties": properties}


#: Top-level member naming the run's local metric CRS in every GeoJSON file damagemap
#: writes (a foreign member, RFC 7946 section 6.1; the coordinates stay WGS84).
CRS_KEY = "local_crs"


def write_geojson(
    path: str | Path, features: Iterable[dict[str, Any]], extra: dict[str, Any] | None = None
) -> Path:
    """Write an RFC 7946 FeatureCollection atomically, compact (no indentation).

    Members of ``extra`` go at the top level, before ``features`` so a reader that peeks at
    the head of a large file finds them; one feature per line keeps diffs readable.
    """
    head: dict[str, Any] = {"type": "FeatureCollection"}
    if extra:
        head.update({k: v for k, v in extra.items() if k not in ("type", "features")})
    sep = (",", ":")
    parts = [json.dumps(head, separators=sep, allow_nan=False)[:-1]]
    body = ",\n".join(json.dumps(f, separators=sep, allow_nan=False) for f in features)
    parts.append(',"features":[\n' + body + ("\n" if body else "") + "]}\n")
    return write_text_atomic(path, "".join(parts))


def read_geojson(path: str | Path) -> list[dict[str, Any]]:
    """Features of a GeoJSON FeatureCollection (as dicts)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path} not found") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path} is not valid GeoJSON: {exc}") from None
    if data.get("type") != "FeatureCollection":
        raise InputError(f"{path} is not a GeoJSON FeatureCollection")
    return list(data.get("features", []))


def feature_geometry(feat: dict[str, Any]) -> BaseGeometry | None:
    geom = feat.get("geometry")
    return shape(geom) if geom else None
