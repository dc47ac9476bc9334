"""Coordinates: WGS84 <-> a local metric CRS (UTM zone of the photos' centroid), GeoJSON I/O.

Conventions used by every stage:
- pixel: x right, y down, origin at the top-left corner of the full-resolution photo;
- local: UTM easting/northing in metres, z = height as the EXIF gives it (above mean sea level
  for GPS altitude tags);
- published GeoJSON: RFC 7946, lon/lat order, at most 7 decimals (~1 cm), outer rings
  counter-clockwise and holes clockwise.
"""

from __future__ import annotations

import gc
import json
import math
import threading
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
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
        return shapely.transform(geom, self._xy_to_wgs84)

    def geometries_to_wgs84(self, geoms: Sequence[BaseGeometry]) -> list[BaseGeometry]:
        """:meth:`geometry_to_wgs84` of every geometry, in one transform call."""
        if not geoms:
            return []
        return list(shapely.transform(np.array(geoms, dtype=object), self._xy_to_wgs84).tolist())

    def _xy_to_wgs84(self, xy: np.ndarray) -> np.ndarray:
        return np.column_stack(self.to_wgs84(xy[:, 0], xy[:, 1]))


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
    return geometries_to_geojson([geom])[0]


def geometries_to_geojson(geoms: Sequence[BaseGeometry | None]) -> list[dict[str, Any] | None]:
    """:func:`geometry_to_geojson` of every geometry (None: null), batched.

    The snapping to the 7-decimal grid is one vectorised ``set_precision``, and the
    coordinates of all 2-D polygons and multipolygons are oriented and rounded in one array
    and cut into rings, parts and geometries; other types go one by one. Same objects as one
    at a time."""
    with _gc_paused():
        return _geometries_to_geojson(geoms)


def _geometries_to_geojson(geoms: Sequence[BaseGeometry | None]) -> list[dict[str, Any] | None]:
    out: list[dict[str, Any] | None] = [None] * len(geoms)
    present = [i for i, g in enumerate(geoms) if g is not None]
    arr = np.empty(len(present), dtype=object)
    arr[:] = [geoms[i] for i in present]
    live = ~shapely.is_empty(arr)
    present, arr = np.asarray(present, dtype=np.int64)[live].tolist(), arr[live]
    if not present:
        return out
    not_point = shapely.get_type_id(arr) != 0
    arr[not_point] = shapely.set_precision(arr[not_point], 10.0**-GEOJSON_DECIMALS)
    # A sliver thinner than the 7-decimal grid collapses: publish null.
    kept = ~shapely.is_empty(arr)
    kinds = shapely.get_type_id(arr)
    polygonal = kept & ((kinds == 3) | (kinds == 6)) & ~shapely.has_z(arr)
    for i, g in zip(
        np.asarray(present)[kept & ~polygonal].tolist(),
        arr[kept & ~polygonal].tolist(),
        strict=True,
    ):
        g = _orient_rfc7946(g)
        fast = _geojson_coordinates(g)
        out[i] = (
            {"type": g.geom_type, "coordinates": fast}
            if fast is not None
            else _round_coords(mapping(g))
        )
    where = np.asarray(present)[polygonal].tolist()
    for i, gj in zip(where, _polygonal_geojson(arr[polygonal]), strict=True):
        out[i] = gj
    return out


def _polygonal_geojson(arr: np.ndarray) -> list[dict[str, Any]]:
    """GeoJSON of non-empty 2-D polygons and multipolygons: ``orient_polygons`` does what
    :func:`_orient_rfc7946` does, in one call, for all but a multipolygon with an empty part
    (which ``MultiPolygon`` would drop), left to the one-by-one path."""
    if len(arr) == 0:
        return []
    names = np.where(shapely.get_type_id(arr) == 3, "Polygon", "MultiPolygon").tolist()
    coords = _polygonal_coordinates(shapely.orient_polygons(arr).tolist(), names)
    out: list[dict[str, Any]] = []
    for g, name, c in zip(arr.tolist(), names, coords, strict=True):
        if c is None:
            g = _orient_rfc7946(g)
            c = _polygonal_coordinates([g], [g.geom_type])[0]
            out.append(
                {"type": g.geom_type, "coordinates": c}
                if c is not None
                else _round_coords(mapping(g))
            )
        else:
            out.append({"type": name, "coordinates": c})
    return out


#: Nesting depth of :func:`_gc_paused` (threads included) and whether the collector was on.
_GC_LOCK = threading.Lock()
_GC_STATE = {"depth": 0, "enabled": False}


@contextmanager
def _gc_paused() -> Iterator[None]:
    """The cyclic garbage collector off while millions of coordinate lists are built: none can
    be part of a cycle, but their allocation would trigger collections that walk the whole
    heap again and again (about 8 of the 9 CPU-s spent building them at 1600 photos).
    Counted, so nested or concurrent pauses turn it back on only when the last one ends."""
    with _GC_LOCK:
        if _GC_STATE["depth"] == 0:
            _GC_STATE["enabled"] = gc.isenabled()
            gc.disable()
        _GC_STATE["depth"] += 1
    try:
        yield
    finally:
        with _GC_LOCK:
            _GC_STATE["depth"] -= 1
            if _GC_STATE["depth"] == 0 and _GC_STATE["enabled"]:
                gc.enable()


def _polygonal_coordinates(geoms: Sequence[BaseGeometry], names: Sequence[str]) -> list[Any]:
    """:func:`_geojson_coordinates` of 2-D polygons and multipolygons (``names``: their
    types), all rounded at once (None for one with an empty part, which ``mapping``
    handles)."""
    arr = np.empty(len(geoms), dtype=object)
    arr[:] = list(geoms)
    parts, part_of = shapely.get_parts(arr, return_index=True)
    empty_part = np.zeros(len(arr), dtype=bool)
    empty_part[part_of[shapely.is_empty(parts)]] = True
    rings, ring_part = shapely.get_rings(parts, return_index=True)
    flat = _round_array(shapely.get_coordinates(rings)).tolist()
    ring_lists = _split(flat, shapely.get_num_coordinates(rings))
    part_lists = _split(ring_lists, np.bincount(ring_part, minlength=len(parts)))
    geom_lists = _split(part_lists, np.bincount(part_of, minlength=len(arr)))
    return [
        None if bad else (polys[0] if name == "Polygon" else polys)
        for name, bad, polys in zip(names, empty_part.tolist(), geom_lists, strict=True)
    ]


def geojson_is_null(geoms: Sequence[BaseGeometry | None]) -> np.ndarray:
    """Per geometry, whether :func:`geometry_to_geojson` gives null (vectorised)."""
    arr = np.array(list(geoms), dtype=object)
    null = np.array([g is None for g in arr.tolist()], dtype=bool)
    if null.all():
        return null
    present = arr[~null]
    is_point = shapely.get_type_id(present) == 0
    precise = np.where(is_point, present, shapely.set_precision(present, 10.0**-GEOJSON_DECIMALS))
    null[~null] = shapely.is_empty(present) | shapely.is_empty(precise)
    return null


#: Geometry types whose GeoJSON coordinates :func:`_geojson_coordinates` builds from one
#: vectorised rounding of every coordinate (the others go through ``mapping``).
_FAST_TYPES = frozenset(
    ("Point", "LineString", "Polygon", "MultiPoint", "MultiLineString", "MultiPolygon")
)


def _geojson_coordinates(geom: BaseGeometry) -> Any:
    """The GeoJSON ``coordinates`` of ``geom`` (what ``mapping`` + :func:`_round_coords`
    give, as lists), or None for a type (or an empty part) this does not handle."""
    kind = geom.geom_type
    if kind not in _FAST_TYPES:
        return None
    parts = shapely.get_parts(geom) if kind.startswith("Multi") else np.array([geom])
    if shapely.is_empty(parts).any():
        return None
    flat = _round_array(shapely.get_coordinates(geom, include_z=bool(geom.has_z))).tolist()
    if kind == "Point":
        return flat[0]
    if kind in ("LineString", "MultiPoint"):
        return flat
    if kind == "MultiLineString":
        return _split(flat, shapely.get_num_coordinates(parts))
    rings, ring_part = shapely.get_rings(parts, return_index=True)
    ring_lists = _split(flat, shapely.get_num_coordinates(rings))
    if kind == "Polygon":
        return ring_lists
    per_part = np.bincount(ring_part, minlength=len(parts))
    return _split(ring_lists, per_part)


def _split(items: list[Any], counts: np.ndarray) -> list[list[Any]]:
    """``items`` cut into consecutive lists of ``counts`` items each."""
    out, at = [], 0
    for c in counts.tolist():
        out.append(items[at : at + c])
        at += c
    return out


def _round_array(values: np.ndarray) -> np.ndarray:
    """``round(v, GEOJSON_DECIMALS)`` of every value, bit for bit as Python's ``round``.

    ``n / 10**d`` with ``n`` the integer nearest ``v * 10**d`` is what ``round`` returns
    (the double nearest the decimal ``n * 10**-d``: IEEE division is correctly rounded)
    whenever ``v * 10**d`` is clearly not half-way between integers and ``n`` is exact;
    the remaining values (near half-way, huge or not finite) are rounded one by one."""
    scale = 10.0**GEOJSON_DECIMALS
    scaled = values * scale
    nearest = np.rint(scaled)
    out = nearest / scale
    with np.errstate(invalid="ignore"):
        unsure = ~(np.abs(scaled - nearest) < 0.25) | ~(np.abs(values) < 1e8)
    if unsure.any():
        out[unsure] = [round(float(v), GEOJSON_DECIMALS) for v in values[unsure].tolist()]
    return out


def _round_coords(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _round_coords(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        if obj and all(isinstance(v, int | float) for v in obj):
            return [round(float(v), GEOJSON_DECIMALS) for v in obj]
        return [_round_coords(v) for v in obj]
    return obj


def feature(geom: BaseGeometry | None, properties: dict[str, Any]) -> dict[str, Any]:
    return geojson_feature(geometry_to_geojson(geom), properties)


def geojson_feature(geometry: dict[str, Any] | None, properties: dict[str, Any]) -> dict[str, Any]:
    """A GeoJSON Feature of an already converted geometry (:func:`geometries_to_geojson`)."""
    return {"type": "Feature", "geometry": geometry, "properties": properties}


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
    # One encoder for every feature: what json.dumps builds anew for each call.
    encode = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
    parts = [encode(head)[:-1]]
    body = ",\n".join(encode(f) for f in features)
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
