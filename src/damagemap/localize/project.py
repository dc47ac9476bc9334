"""Localize, step 2: each used damage photo's polygons from pixels to the ground.

Estimate (b) is a photo's footprint as it is; estimate (c) maps its damage polygons through
its pixel -> local homography (cut at the horizon first, :func:`visible_region`) or, in a
DEM run, ray-casts them onto the terrain through its camera (:func:`project_dem`), then
clips them to the footprint.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import Polygon, box
from shapely.geometry.base import BaseGeometry

from damagemap.camera import CameraModel
from damagemap.config import LocalizeSettings
from damagemap.dem import Surface, project_pixels
from damagemap.localize.inputs import PhotoInput
from damagemap.polygons import EMPTY, clip_half_plane, polygonal, repair


def project_homography(h: np.ndarray, geom: BaseGeometry) -> BaseGeometry:
    """Map every vertex of ``geom`` through the 3x3 homography ``h`` (pixel -> local).

    A homography maps straight lines to straight lines, so mapping the vertices maps the
    polygon exactly, provided no edge crosses the horizon line (see :func:`visible_region`).
    """

    def fn(xy: np.ndarray) -> np.ndarray:
        hom = np.column_stack([xy, np.ones(len(xy))]) @ h.T
        return hom[:, :2] / hom[:, 2:3]

    return shapely.transform(geom, fn)


def project_dem(
    camera: CameraModel,
    surface: Surface,
    pixel: BaseGeometry,
    footprint: BaseGeometry | None,
    settings: LocalizeSettings | None = None,
) -> BaseGeometry:
    """Map a pixel-space geometry onto the DEM by casting a ray through every vertex, edges
    densified to ``settings.dem_edge_px`` first (``settings`` None: the defaults).

    Rays that miss the terrain (sky above the horizon, beyond the range) are sent to a point
    far along their horizontal direction, past the footprint (or ``dem_miss_reach_m`` without
    one): the footprint clip that follows then cuts the polygon where the visible ground
    ends, as with the homography.
    """
    settings = settings if settings is not None else LocalizeSettings()
    dense = shapely.segmentize(pixel, settings.dem_edge_px)
    centre = camera.center
    if footprint is not None and not footprint.is_empty:
        xy = shapely.get_coordinates(footprint)
        reach = float(np.max(np.hypot(xy[:, 0] - centre[0], xy[:, 1] - centre[1])))
    else:
        reach = settings.dem_miss_reach_m
    far = 2.0 * reach + 100.0

    def fn(px: np.ndarray) -> np.ndarray:
        origin, dirs = camera.rays(px)
        pts, hit = project_pixels(
            camera, surface, px, float(np.hypot(far, centre[2] - surface.min_height))
        )
        out = pts[:, :2].copy()
        if not hit.all():
            horiz = dirs[~hit, :2]
            norm = np.linalg.norm(horiz, axis=1, keepdims=True)
            horiz = np.divide(horiz, norm, out=np.zeros_like(horiz), where=norm > 0)
            out[~hit] = origin[:2] + far * horiz
        return out

    return shapely.transform(dense, fn)


def visible_region(photo: PhotoInput) -> BaseGeometry:
    """The part of the photo (pixel space) that maps to the ground in front of the camera.

    Pixels on the horizon line (third homogeneous coordinate w = 0) map to infinity and
    pixels beyond it to points behind the camera, so a polygon must be cut there before its
    vertices are mapped. The valid side of the line is the one containing the footprint (or,
    without one, the bottom edge of the photo, which an oblique camera always sees nearest).
    """
    assert photo.homography is not None
    h = photo.homography
    w_px = float(photo.width or 0)
    h_px = float(photo.height or 0)
    rect = box(0.0, 0.0, w_px, h_px) if w_px > 0 and h_px > 0 else None
    if photo.footprint is not None:
        ground = photo.footprint.representative_point()
        px = np.linalg.inv(h) @ np.array([ground.x, ground.y, 1.0])
        probe = px[:2] / px[2]
    else:
        probe = np.array([w_px / 2.0, h_px])
    sign = 1.0 if float(h[2] @ np.array([probe[0], probe[1], 1.0])) >= 0 else -1.0
    a, b, c = sign * h[2]
    # Keep w >= a small margin of its largest value over the photo, so the kept region maps
    # to finite (if far) ground; the footprint clip then bounds it.
    corners = (
        np.array([[0, 0], [w_px, 0], [w_px, h_px], [0, h_px]])
        if rect is not None
        else np.zeros((1, 2))
    )
    w_max = float(np.max(np.abs(corners @ np.array([a, b]) + c))) or 1.0
    return _half_plane(a, b, c - 1e-6 * w_max, rect)


def _half_plane(a: float, b: float, c: float, rect: Polygon | None) -> BaseGeometry:
    """{(x, y): a x + b y + c >= 0} intersected with ``rect`` (:func:`clip_half_plane`)."""
    if rect is None:
        # No photo size known: a large square stands in for the plane.
        rect = box(-1e7, -1e7, 1e7, 1e7)
    out = clip_half_plane(list(rect.exterior.coords)[:-1], a, b, c)
    return Polygon(out) if len(out) >= 3 else EMPTY


def project_footprint_damage(photo: PhotoInput) -> BaseGeometry:
    """Estimate (b) for one photo: its footprint (local frame)."""
    return photo.footprint if photo.footprint is not None else EMPTY


def project_cam_damage(photo: PhotoInput, settings: LocalizeSettings | None = None) -> BaseGeometry:
    """Estimate (c) for one photo: its damage polygons on the ground (local frame, polygonal),
    with ``settings`` (None: the defaults) for the footprint clip and the DEM ray casting."""
    settings = settings if settings is not None else LocalizeSettings()
    if photo.homography is None or not photo.pixel_polygons:
        return EMPTY
    pixel = shapely.union_all(photo.pixel_polygons)
    if photo.camera is not None and photo.surface is not None:
        pixel = polygonal(
            shapely.intersection(pixel, box(0, 0, photo.camera.width, photo.camera.height))
        )
        if pixel.is_empty:
            return EMPTY
        ground = project_dem(photo.camera, photo.surface, pixel, photo.footprint, settings)
    else:
        pixel = polygonal(shapely.intersection(pixel, visible_region(photo)))
        if pixel.is_empty:
            return EMPTY
        ground = project_homography(photo.homography, pixel)
    if not ground.is_valid:
        ground = repair(ground)
    ground = polygonal(ground)
    if settings.clip_to_footprint and photo.footprint is not None:
        ground = polygonal(shapely.intersection(ground, photo.footprint))
    return ground
