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

from damagemap.config import GeoreferenceSettings, from_fields
from damagemap.dem import CameraModel, Surface, project_pixels
from damagemap.georeference.homography import apply_homography
from damagemap.polygons import clip_half_plane
from damagemap.statuses import (
    STATUS_HORIZON,
    STATUS_LOW_INLIERS,
    STATUS_TOO_ELONGATED,
    STATUS_TOO_LARGE,
    STATUS_USED,
)

#: Longest ray (m) cast for a DEM footprint border: effectively unlimited, like the homography.
DEM_MAX_RANGE_M = 50_000.0
#: A border point with w at or below this maps to infinity or behind the camera (a float
#: tolerance: w of a point that sees the ground is of order 1).
HORIZON_W_EPS = 1e-9
#: The below-horizon region stops where w falls to this share of the border's largest w:
#: ground distance grows like 1/w, so there it is far beyond any clip radius, yet finite.
CLIP_W_SHARE = 1e-4
#: DEM clip: rays are cast this factor past the clip disk's slant range, plus this many DEM
#: cells, so the outline's far edge lies outside the disk (the disk, not the rows, shapes it).
CLIP_CAST_FACTOR = 1.5
CLIP_CAST_CELLS = 3.0


_DEFAULTS = GeoreferenceSettings()


@dataclass
class FootprintFilters:
    """Thresholds of the footprint filters: the georeference settings of the same names
    (:meth:`from_settings`; the defaults are theirs)."""

    min_inlier_ratio: float = _DEFAULTS.min_inlier_ratio
    max_area_km2: float = _DEFAULTS.max_footprint_area_km2
    max_aspect: float = _DEFAULTS.max_footprint_aspect
    horizon: str = _DEFAULTS.horizon
    clip_min_depression_deg: float = _DEFAULTS.clip_min_depression_deg
    clip_max_range_m: float = _DEFAULTS.clip_max_range_m

    @classmethod
    def from_settings(cls, settings: GeoreferenceSettings) -> FootprintFilters:
        return from_fields(
            cls, settings, max_area_km2="max_footprint_area_km2", max_aspect="max_footprint_aspect"
        )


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

    @classmethod
    def horizon_only(cls, reason: str) -> Footprint:
        """A horizon photo with no usable footprint (no geometry, area or aspect)."""
        return cls(None, STATUS_HORIZON, reason, None, None, True)


def border_pixels(width: int, height: int, per_side: int = 32) -> np.ndarray:
    """Points along the photo border, counter-clockwise in pixel space, not closed."""
    t = np.linspace(0.0, 1.0, per_side, endpoint=False)
    w, h = float(width), float(height)
    top = np.column_stack([t * w, np.zeros_like(t)])
    right = np.column_stack([np.full_like(t, w), t * h])
    bottom = np.column_stack([w - t * w, np.full_like(t, h)])
    left = np.column_stack([np.zeros_like(t), h - t * h])
    return np.vstack([top, right, bottom, left])


def crosses_horizon(h: np.ndarray, width: int, height: int, eps: float = HORIZON_W_EPS) -> bool:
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


def _below_horizon_pixels(h: np.ndarray, width: int, height: int, w_min: float) -> np.ndarray:
    """The image rectangle where w(x, y) >= w_min (a convex polygon, :func:`clip_half_plane`).

    The ring starts at the crossing of the closing edge when there is one, as it always did
    here (the densified footprint below keeps its vertex order, so its outputs are unchanged).
    """
    rect = [(0.0, 0.0), (float(width), 0.0), (float(width), float(height)), (0.0, float(height))]
    a, b, c = float(h[2, 0]), float(h[2, 1]), float(h[2, 2])
    region = clip_half_plane(rect, a, b, c, w_min)
    closing_crosses = (a * rect[-1][0] + b * rect[-1][1] + c - w_min >= 0) != (c - w_min >= 0)
    return np.roll(region, 1, axis=0) if closing_crosses and len(region) else region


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
    radius = clip_radius(filters, camera_height_m)
    _, w_border = apply_homography(h, border_pixels(width, height, 4))
    w_max = float(np.max(w_border))
    if w_max <= 0:
        return None
    # Close to the line at infinity ground distance grows like 1/w: stop where it is still
    # far beyond the clip radius but finite (w_min is tiny compared with the photo's w).
    w_min = CLIP_W_SHARE * w_max
    region = _below_horizon_pixels(h, width, height, w_min)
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
            return Footprint.horizon_only("the photo's border crosses the horizon")
        geom = clip_below_horizon(h, width, height, nadir_xy, camera_height_m, filters)
        if geom is None:
            return Footprint.horizon_only("horizon photo: nothing left after clipping")
        clipped = True
    else:
        geom = footprint_polygon(h, width, height)
        if geom is None:
            return Footprint.horizon_only("degenerate footprint (border maps to a line)")
    return verdict(geom, inlier_ratio, filters, horizon, clipped)


def verdict(
    geom: BaseGeometry,
    inlier_ratio: float,
    filters: FootprintFilters,
    crosses: bool,
    clipped: bool,
) -> Footprint:
    """The filters on a footprint polygon (shared by the homography and the DEM footprints)."""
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
    return Footprint(geom, status, reason, area, aspect, crosses, clipped)


def clip_radius(filters: FootprintFilters, camera_height_m: float) -> float:
    """Horizontal clip range (m) around the nadir point for ``horizon = "clip"``."""
    depression = np.radians(filters.clip_min_depression_deg)
    return float(min(filters.clip_max_range_m, max(camera_height_m, 1.0) / np.tan(depression)))


def assess_dem(
    camera: CameraModel,
    surface: Surface,
    inlier_ratio: float,
    filters: FootprintFilters,
    camera_height_m: float,
    per_side: int = 32,
    rows: int = 64,
) -> Footprint:
    """Footprint by casting the (densified) image border onto a DEM surface, and its verdict.

    Horizon rules as with the homography: a border ray that misses the terrain (up into the
    sky, beyond the range, or off the DEM) makes the photo a ``horizon`` photo. With
    ``horizon = "clip"`` the part of the photo whose rays hit within the clip range is kept:
    per image column, rays are cast from the bottom row up and the lowest run of hits is
    kept (oblique photos see farther toward the top); that region's ground outline is then
    cut to the clip disk around the nadir point.
    """
    w, h = camera.width, camera.height
    radius = clip_radius(filters, camera_height_m)
    # Like the homography (no range limit), the whole border must reach the terrain; the
    # DEM's extent is the practical limit (a ray leaving it misses).
    border = border_pixels(w, h, per_side)
    pts, hit = project_pixels(camera, surface, border, DEM_MAX_RANGE_M)
    if hit.all():
        geom = _polygon(pts[:, :2])
        if geom is None:
            return Footprint.horizon_only("degenerate footprint (border maps to a line)")
        return verdict(geom, inlier_ratio, filters, False, False)
    if filters.horizon != "clip":
        return Footprint.horizon_only(
            "part of the photo's border does not reach the terrain (sky, range or DEM edge)"
        )
    # Rays that hit beyond the clip disk are cut by it anyway; casting half as far again
    # keeps the outline's far edge outside the disk (the disk, not the row spacing, shapes it).
    slant = float(np.hypot(radius, camera_height_m))
    clip_range = CLIP_CAST_FACTOR * slant + CLIP_CAST_CELLS * surface.step
    geom = _clip_dem(camera, surface, clip_range, radius, per_side, rows)
    if geom is None:
        return Footprint.horizon_only("horizon photo: nothing left after clipping")
    return verdict(geom, inlier_ratio, filters, True, True)


def _clip_dem(
    camera: CameraModel,
    surface: Surface,
    max_range: float,
    radius: float,
    per_side: int,
    rows: int,
) -> BaseGeometry | None:
    w, h = float(camera.width), float(camera.height)
    xs = np.linspace(0.0, w, per_side + 1)
    ys = np.linspace(h, 0.0, rows + 1)  # Bottom (near) to top (far).
    grid = np.array([(x, y) for x in xs for y in ys])
    pts, hit = project_pixels(camera, surface, grid, max_range)
    pts = pts.reshape(len(xs), len(ys), 3)
    hit = hit.reshape(len(xs), len(ys))
    lower, upper = [], []
    for i in range(len(xs)):
        # Number of consecutive hits from the bottom row up.
        run = int(np.argmin(hit[i])) if not hit[i].all() else len(ys)
        if run < 2:
            continue
        lower.append(pts[i, 0, :2])
        upper.append(pts[i, run - 1, :2])
    if len(lower) < 2:
        return None
    poly = _polygon(np.vstack([np.asarray(lower), np.asarray(upper)[::-1]]))
    if poly is None:
        return None
    nadir = camera.center
    disk = Point(float(nadir[0]), float(nadir[1])).buffer(radius, quad_segs=32)
    clipped = poly.intersection(disk)
    return clipped if not clipped.is_empty and clipped.area > 0 else None
