"""Polygon helpers shared by localize, evaluate and report (no run folder, no stage).

Every geometry the stages compute is polygonal: a traced mask, a footprint, a damage region,
a reference extent. GEOS operations on them (``make_valid``, intersections) may return
lines and points besides the polygons; these helpers keep the polygonal part.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

#: The empty geometry every helper returns for "nothing".
EMPTY = shapely.GeometryCollection()


def polygonal(geom: BaseGeometry | None) -> BaseGeometry:
    """The polygonal part of ``geom`` (lines and points from make_valid/intersections dropped)."""
    if geom is None or geom.is_empty:
        return EMPTY
    if geom.geom_type in ("Polygon", "MultiPolygon"):
        return geom
    parts = [p for p in shapely.get_parts(geom) if p.geom_type in ("Polygon", "MultiPolygon")]
    if not parts:
        return EMPTY
    return shapely.union_all(parts)


def repair(geom: BaseGeometry) -> BaseGeometry:
    """A valid polygonal version of ``geom`` (GEOS "structure" make_valid).

    The "structure" method reads rings as area boundaries (shells minus holes), which is
    what a traced mask or a flood polygon means, and is about twice as fast as "linework"
    on the real EBR layer; collapsed parts (zero-area slivers) are dropped.
    """
    return polygonal(shapely.make_valid(geom, method="structure", keep_collapsed=False))


def union(geoms: Iterable[BaseGeometry | None]) -> BaseGeometry:
    """The union of the non-empty geometries (``EMPTY`` for none)."""
    parts = [g for g in geoms if g is not None and not g.is_empty]
    return shapely.union_all(parts) if parts else EMPTY


def clip_half_plane(
    vertices: Sequence[Sequence[float]] | np.ndarray,
    a: float,
    b: float,
    c: float,
    margin: float = 0.0,
) -> np.ndarray:
    """The convex polygon ``vertices`` (a ring, not closed) cut to the half-plane
    ``a x + b y + c - margin >= 0`` (Sutherland-Hodgman, one edge): its vertices as a (K, 2)
    array, K < 3 when nothing of area is left. Used for the part of a photo below its horizon
    line (where the homography's third coordinate w = a x + b y + c stays above a margin) by
    the footprints and by localize."""
    pts = [(float(p[0]), float(p[1])) for p in vertices]
    out: list[tuple[float, float]] = []
    for i, p in enumerate(pts):
        q = pts[(i + 1) % len(pts)]
        fp, fq = a * p[0] + b * p[1] + c - margin, a * q[0] + b * q[1] + c - margin
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            t = fp / (fp - fq)
            out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return np.asarray(out, float).reshape(-1, 2)
