"""Evaluate, step 1: the reference extent (and boundary) in the run's local frame.

The reference (and the optional boundary) may be any vector source GDAL reads (Shapefile,
its folder, GeoJSON, GPKG, FileGDB, ...) in any CRS: it is reprojected into the run's local
UTM frame, empty records are skipped and invalid polygons repaired with ``make_valid``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from pyproj import CRS
from shapely.geometry.base import BaseGeometry

from damagemap.errors import InputError
from damagemap.geo import LocalFrame, transform_geometry
from damagemap.gis import VectorData, read_vector
from damagemap.polygons import polygonal, repair
from damagemap.progress import log


def km2(geom: BaseGeometry | None) -> float:
    """Area of ``geom`` in km2, rounded to 1 m2 (0 for None or empty)."""
    return 0.0 if geom is None or geom.is_empty else round(float(geom.area) / 1e6, 6)


@dataclass
class Extent:
    """A reference or boundary polygon set, dissolved, in the run's local frame."""

    geometry: BaseGeometry
    path: str
    crs: str
    features: int
    empty: int
    repaired: int
    dropped_non_polygon: int

    def describe(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "crs": self.crs,
            "features": self.features,
            "empty_records": self.empty,
            "repaired": self.repaired,
            "non_polygon_dropped": self.dropped_non_polygon,
            "area_km2": km2(self.geometry),
        }


def _looks_geographic(data: VectorData) -> bool:
    geoms = [g for g in data.geometries if g is not None and not g.is_empty]
    if not geoms:
        return False
    x0, y0, x1, y1 = shapely.total_bounds(geoms)
    return -180 <= x0 <= x1 <= 180 and -90 <= y0 <= y1 <= 90


def load_extent(path: str | Path, frame: LocalFrame, what: str) -> Extent:
    """Read a polygon layer in any format/CRS into one valid polygonal geometry (local frame)."""
    data = read_vector(path, what=what)
    crs = data.crs
    if crs is None:
        if _looks_geographic(data):
            log.warning(
                "%s %s has no CRS; its coordinates look like lon/lat, assuming WGS84", what, path
            )
            crs = CRS.from_epsg(4326)
        else:
            raise InputError(
                f"{what} {path} has no coordinate reference system (add a .prj or reproject it)"
            )
    empty = repaired = non_polygon = 0
    parts: list[BaseGeometry] = []
    for geom in data.geometries:
        if geom is None or geom.is_empty:
            empty += 1
            continue
        if geom.geom_type not in ("Polygon", "MultiPolygon", "GeometryCollection"):
            non_polygon += 1
            continue
        if not geom.is_valid:
            repaired += 1
            geom = repair(geom)
        poly = polygonal(geom)
        if poly.is_empty:
            non_polygon += 1
            continue
        parts.append(poly)
    if not parts:
        kinds = "only empty records" if empty and not non_polygon else "no polygons"
        raise InputError(f"{what} {path} has {kinds} ({len(data.geometries)} records)")
    local = _to_local(shapely.union_all(parts), crs, frame, what, path)
    if non_polygon:
        log.warning("%s %s: %d non-polygon record(s) ignored", what, path, non_polygon)
    name = crs.to_string() if crs.to_epsg() is None else f"EPSG:{crs.to_epsg()}"
    return Extent(local, str(path), name, len(data.geometries), empty, repaired, non_polygon)


def _to_local(
    merged: BaseGeometry, crs: CRS, frame: LocalFrame, what: str, path: str | Path
) -> BaseGeometry:
    """``merged`` reprojected into ``frame``, valid and polygonal; a CRS mistake is an error."""
    try:
        local = transform_geometry(merged, crs, frame.crs)
    except Exception as exc:  # pyproj raises several types for coordinates outside its CRS
        raise InputError(
            f"{what} {path} cannot be reprojected from {crs.to_string()} to {frame.crs_name}: "
            f"{exc} (wrong CRS in its .prj?)"
        ) from None
    coords = shapely.get_coordinates(local)
    if len(coords) and not np.isfinite(coords).all():
        bad = int((~np.isfinite(coords)).any(axis=1).sum())
        raise InputError(
            f"{what} {path}: {bad} of {len(coords)} vertices do not reproject from "
            f"{crs.to_string()} to {frame.crs_name} (not finite): its CRS is probably wrong "
            "(or it lies outside that CRS's area)"
        )
    if not local.is_valid:
        local = repair(local)
    local = polygonal(local)
    if local.is_empty or not local.area > 0:
        raise InputError(
            f"{what} {path} is empty once reprojected to {frame.crs_name} (zero area): "
            "check its CRS and geometries"
        )
    return local


def reference_distance_check(
    ref: Extent, photos: VectorData, footprints: VectorData, far_km: float
) -> dict[str, Any]:
    """How far the reference lies from what the run covers (GPS points and footprints).

    A reference that overlaps none of it and lies more than ``far_km`` away is almost always
    a CRS mistake (a .prj that does not match the coordinates, swapped lon/lat, feet taken
    for metres): logged as a warning and flagged ``likely_crs_mistake`` in evaluation.json.
    """
    covered = [g for g in (*photos.geometries, *footprints.geometries) if g is not None]
    covered = [g for g in covered if not g.is_empty]
    if not covered:
        return {"distance_to_photos_km": None, "likely_crs_mistake": False}
    extent = shapely.union_all(covered).envelope
    distance_km = float(ref.geometry.distance(extent)) / 1000.0
    far = not ref.geometry.intersects(extent) and distance_km > far_km
    if far:
        log.warning(
            "reference %s lies %.0f km from the photos and overlaps none of them: "
            "likely a CRS mistake (its .prj or lon/lat order?); %s says %s",
            ref.path,
            distance_km,
            ref.path,
            ref.crs,
        )
    return {"distance_to_photos_km": round(distance_km, 3), "likely_crs_mistake": far}
