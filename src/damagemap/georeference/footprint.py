"""Footprints (the image border projected to the ground) and the paper's filters.

- horizon: the border crosses the homography's line at infinity (w = h31 x + h32 y + h33
  <= 0 somewhere on the border), so part of the photo maps to infinity or "behind" the
  camera. The paper drops these; ``horizon = "clip"`` keeps the part nearer than
  ``min(clip_max_range_m, height / tan(clip_min_depression_deg))`` from the nadir point.
- low_inliers: fewer than ``min_inlier_ratio`` of the 2D-3D correspondences fit the homography.
- too_large: area > gamma_area (km2); too_elongated: the side ratio of the minimum rotated
  rectangle > gamma_aspect. Filtered photos keep their geometry so the evaluation can re-filter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Point, Polygon
from shapely.geometry.base import BaseGeometry

from damagemap.georeference.homography import apply_homography

STATUS_USED = "used"
STATUS_LOW_INLIERS = "low_inliers"
STATUS_HORIZON = "horizon"
STATUS_TOO_LARGE = "too_large"
STATUS_TOO_ELONGATED = "too_elongated"


@dataclass
class FootprintFilters:
    """Thresholds of the footprint filters (from GeoreferenceSettings)."""

    min_inlier_ratio: float = 0.2
    max_area_km2: float = 5.0
    max_aspect: float = 4.0
    horizon: str = "drop"
    clip_min_depression_deg: float = 10.0
    clip_max_range_m: float = 3000.0


@dataclass
class Footprint:
    """A photo's footprint in the local metric frame, with its filter verdict."""

    geometry: BaseGeometry | None
    status: str
    reason: str | None
    area_km2: float | None
    aspect_ratio: float | None
    crosses_horizon: bool
    clipped: bool = False


def border_pixels(width: int, height: int, per_side: int = 32) -> np.ndarray:
    """Points along the photo border, counter-clockwise in pixel space, not closed."""
    t = np.linspace(0.0, 1.0, per_side, endpoint=False)
    w, h = float(width), float(height)
    top = np.column_stack([t * w, np.zeros_like(t)])
    right = np.column_stack([np.full_like(t, w), t * h])
    bottom = np.column_stack([w - t * w, np.full_like(t, h)])
    left = np.column_stack([np.zeros_like(t), h - t * h])
    return np.vstack([top, right, bottom, left])


def crosses_horizon(h: np.ndarray, width: int, height: int, eps: float = 1e-9) -> bool:
    """True when some border point maps to infinity or behind the camera (w <= 0 or flips sign)."""
    _, w = apply_homography(h, border_pixels(width, height))
    return bool((w <= eps).any() or not np.all(np.sign(w) == np.sign(w[0])))


def aspect_ratio(geom: BaseGeometry) -> float:
    """Long / short side of the minimum rotated rectangle (inf for a degenerate shape)."""
    rect = shapely.minimum_rotated_rectangle(geom)
    if rect.geom_type != "Polygon":
        return float("inf")
    xy = np.asarray(rect.exterior.coords)[:4]
    sides = np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)
    short, long_ = float(min(sides[0], sides[1])), float(max(sides[0], sides[1]))
    return long_ / short if short > 0 else float("inf")


def _polygon(points: np.ndarray) -> BaseGeometry | None:
    if len(points) < 3 or not np.isfinite(points).all():
        return None
    poly = shapely.make_valid(Polygon(points))
    if poly.geom_type == "GeometryCollection":
        polys = [g for g in poly.geoms if g.geom_type in ("Polygon", "MultiPolygon")]
        poly = shapely.union_all(polys) if polys else None
    return poly if poly is not None and not poly.is_empty and poly.area > 0 else None


def footprint_polygon(h: np.ndarray, width: int, height: int) -> BaseGeometry | None:
    """The whole photo border mapped to the ground (only meaningful without the horizon)."""
    pts, _ = apply_homography(h, border_pixels(width, height))
    return _polygon(pts)


def _clip_rect_halfplane(h: np.ndarray, width: int, height: int, w_min: float) -> np.ndarray:
    """Sutherland-Hodgman: the image rectangle where w(x, y) >= w_min (convex polygon)."""
    rect = [(0.0, 0.0), (float(width), 0.0), (float(width), float(height)), (0.0, float(height))]
    a, b, c = float(h[2, 0]), float(h[2, 1]), float(h[2, 2])

    def f(p: tuple[float, float]) -> float:
        return a * p[0] + b * p[1] + c - w_min

    out: list[tuple[float, float]] = []
    for i, cur in enumerate(rect):
        prev = rect[i - 1]
        fc, fp = f(cur), f(prev)
        if fc >= 0:
            if fp < 0:
                s = fp / (fp - fc)
                out.append((prev[0] + s * (cur[0] - prev[0]), prev[1] + s * (cur[1] - prev[1])))
            out.append(cur)
        elif fp >= 0:
            s = fp / (fp - fc)
            out.append((prev[0] + s * (cur[0] - prev[0]), prev[1] + s * (cur[1] - prev[1])))
    return np.asarray(out, float)


def clip_below_horizon(
    h: np.ndarray,
    width: int,
    height: int,
    nadir_xy: np.ndarray,
    camera_height_m: float,
    filters: FootprintFilters,
) -> BaseGeometry | None:
    """The part of the ground the photo sees within the clip range of the nadir point.

    Pixels below the horizon (w > 0) form a convex part of the image; its image under the
    homography is convex too (lines map to lines). We cut it just short of the line at
    infinity, then intersect with the disk of radius min(clip_max_range, h / tan(depression)).
    """
    depression = np.radians(filters.clip_min_depression_deg)
    radius = min(filters.clip_max_range_m, max(camera_height_m, 1.0) / np.tan(depression))
    _, w_border = apply_homography(h, border_pixels(width, height, 4))
    w_max = float(np.max(w_border))
    if w_max <= 0:
        return None
    # Close to the line at infinity ground distance grows like 1/w: stop where it is still
    # far beyond the clip radius but finite (w_min is tiny compared with the photo's w).
    w_min = 1e-4 * w_max
    region = _clip_rect_halfplane(h, width, height, w_min)
    if len(region) < 3:
        return None
    # Densify so the polygon follows the region exactly after the disk intersection.
    ring = np.vstack([region, region[:1]])
    dense = np.vstack(
        [np.linspace(ring[i], ring[i + 1], 16, endpoint=False) for i in range(len(region))]
    )
    pts, w = apply_homography(h, dense)
    if (w <= 0).any():
        return None
    poly = _polygon(pts)
    if poly is None:
        return None
    disk = Point(float(nadir_xy[0]), float(nadir_xy[1])).buffer(radius, quad_segs=32)
    clipped = poly.intersection(disk)
    return clipped if not clipped.is_empty and clipped.area > 0 else None


def assess(
    h: np.ndarray,
    width: int,
    height: int,
    inlier_ratio: float,
    filters: FootprintFilters,
    nadir_xy: np.ndarray | None = None,
    camera_height_m: float | None = None,
) -> Footprint:
    """Footprint and status of one photo (local metric frame)."""
    horizon = crosses_horizon(h, width, height)
    clipped = False
    if horizon:
        if filters.horizon != "clip" or nadir_xy is None or camera_height_m is None:
            return Footprint(
                None, STATUS_HORIZON, "the photo's border crosses the horizon", None, None, True
            )
        geom = clip_below_horizon(h, width, height, nadir_xy, camera_height_m, filters)
        if geom is None:
            return Footprint(
                None, STATUS_HORIZON, "horizon photo: nothing left after clipping", None, None, True
            )
        clipped = True
    else:
        geom = footprint_polygon(h, width, height)
        if geom is None:
            return Footprint(
                None,
                STATUS_HORIZON,
                "degenerate footprint (border maps to a line)",
                None,
                None,
                True,
            )
    area = float(geom.area) / 1e6
    aspect = aspect_ratio(geom)
    status: str
    reason: str | None
    if inlier_ratio < filters.min_inlier_ratio:
        status, reason = (
            STATUS_LOW_INLIERS,
            f"inlier ratio {inlier_ratio:.2f} < {filters.min_inlier_ratio}",
        )
    elif area > filters.max_area_km2:
        status, reason = STATUS_TOO_LARGE, f"footprint {area:.2f} km2 > {filters.max_area_km2} km2"
    elif aspect > filters.max_aspect:
        status, reason = (
            STATUS_TOO_ELONGATED,
            f"footprint aspect {aspect:.2f} > {filters.max_aspect}",
        )
    else:
        status, reason = STATUS_USED, ("clipped below the horizon" if clipped else None)
    return Footprint(geom, status, reason, area, aspect, horizon, clipped)
