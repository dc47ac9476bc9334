"""Localize: damage polygons from pixel space to the ground, merged into three estimates.

Reads ``images.geojson`` (ingest), ``footprints.geojson`` (georeference: per-photo status,
footprint and pixel -> local homography) and ``detections.json`` (detect or any other
detector), and writes the paper's three estimates:

(a) **GPS** (``damage_points.geojson``): the GPS points of photos classified as damage;
(b) **footprints** (``damage_footprints.geojson``): the whole footprints of the *used*
    photos classified as damage (SfM + binary classification);
(c) **SfM + CAM** (``damage.geojson``): the damage polygons of those photos mapped through
    their homographies and clipped to their footprints (with a DEM run: ray-cast onto the
    DEM through each photo's stored camera, :func:`project_dem`).

Overlapping photos are evidence. (b) and (c) are written as a partition of their union
(a planar overlay of all polygon and footprint boundaries): every region carries ``votes``
(how many damage photos cover it), ``seen`` (how many used photos see it), ``agreement``
(votes / seen) and its provenance (``images``, ``probabilities``). ``votes >= k`` selects the
regions that at least k photos call damage; the GeoPackage also holds those selections
dissolved, one layer per level in ``localize.votes_levels``.

Everything is computed in the run's local UTM frame (the ``crs`` of the footprints) and
published in WGS84 (GeoJSON) and in that UTM CRS (GeoPackage, optional FileGDB).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError
from shapely.geometry import Point, Polygon, box
from shapely.geometry.base import BaseGeometry

from damagemap.config import LocalizeSettings
from damagemap.dem import CameraModel, Dem, Surface, project_pixels
from damagemap.errors import ConfigError, InputError
from damagemap.geo import LocalFrame, feature, geometry_to_geojson, read_geojson, write_geojson
from damagemap.gis import Layer, write_layers
from damagemap.ingest import STATUS_IGNORED, load_photos
from damagemap.progress import log, track
from damagemap.workdir import STAGES, WorkDir

#: Footprint statuses (georeference contract). Only "used" photos enter (b) and (c); the
#: filtered ones keep their geometry so the evaluation's gamma grid can re-admit them.
STATUS_USED = "used"
GRID_STATUSES = ("used", "too_large", "too_elongated")

#: Defaults of the overlay's snapping grid (metres) and smallest piece (m2); a run uses
#: ``localize.grid_size_m`` and ``localize.min_region_area_m2``.
GRID_SIZE_M = LocalizeSettings.grid_size_m
MIN_REGION_AREA_M2 = LocalizeSettings.min_region_area_m2

EMPTY = shapely.GeometryCollection()


@dataclass
class PhotoInput:
    """Everything localize knows about one photo, joined from the three input files."""

    image: str
    ingest_status: str
    lon: float | None = None
    lat: float | None = None
    width: int | None = None
    height: int | None = None
    #: Georeference status, or None when SfM did not register the photo.
    footprint_status: str | None = None
    #: Why SfM left the photo out (georeference.json status, e.g. no_overlap) when it has no
    #: footprint.
    sfm_status: str | None = None
    #: Footprint in the local frame (None when null, e.g. a dropped horizon photo).
    footprint: BaseGeometry | None = None
    homography: np.ndarray | None = None
    area_km2: float | None = None
    aspect_ratio: float | None = None
    inlier_ratio: float | None = None
    #: Detection (None fields = the photo is not in detections.json).
    probability: float | None = None
    is_damage: bool | None = None
    #: Damage polygons in full-resolution pixel coordinates.
    pixel_polygons: list[Polygon] = field(default_factory=list)
    #: Why a detection or footprint could not be used (recorded, never raised).
    problems: list[str] = field(default_factory=list)
    #: The registered camera (local frame) and the DEM as its ground, when the run used a
    #: DEM: damage polygons are then ray-cast onto the terrain instead of the homography.
    camera: CameraModel | None = None
    surface: Surface | None = None

    @property
    def used(self) -> bool:
        """Georeferenced and kept by the footprint filters (the paper's "used" photos)."""
        return (
            self.footprint_status == STATUS_USED
            and self.footprint is not None
            and self.homography is not None
        )

    @property
    def damage(self) -> bool:
        return bool(self.is_damage)


@dataclass
class LocalizeInputs:
    frame: LocalFrame
    photos: list[PhotoInput]
    model: dict[str, Any]
    #: Names in footprints/detections that ingest does not list (ignored, counted).
    unknown_images: list[str]
    #: images.geojson entries ingest listed as ``ignored`` (not photos): left out of
    #: ``photos``, of every layer and of the photo counts; only counted.
    ignored: list[str] = field(default_factory=list)


# -- reading the inputs -------------------------------------------------------------------


def _homography(value: Any) -> np.ndarray | None:
    try:
        h = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None
    if h.shape != (3, 3) or not np.all(np.isfinite(h)) or abs(np.linalg.det(h)) < 1e-300:
        return None
    return h


def _pixel_polygon(raw: Any) -> Polygon | None:
    """A detections.json polygon ({"exterior", "holes"}) as a valid shapely polygon."""
    if not isinstance(raw, dict):
        return None
    try:
        exterior = np.asarray(raw.get("exterior", []), dtype=float)
        holes = [np.asarray(h, dtype=float) for h in raw.get("holes", []) or []]
    except (TypeError, ValueError):
        return None
    if exterior.ndim != 2 or exterior.shape[0] < 3 or exterior.shape[1] != 2:
        return None
    if not np.all(np.isfinite(exterior)):
        return None
    holes = [
        h
        for h in holes
        if h.ndim == 2 and h.shape[0] >= 3 and h.shape[1] == 2 and np.all(np.isfinite(h))
    ]
    poly = Polygon(exterior, holes)
    if not poly.is_valid:
        # Traced contours can self-touch; make_valid keeps every covered pixel.
        poly = repair(poly)  # type: ignore[assignment]
    return poly if not poly.is_empty else None


def repair(geom: BaseGeometry) -> BaseGeometry:
    """A valid polygonal version of ``geom`` (GEOS "structure" make_valid).

    The "structure" method reads rings as area boundaries (shells minus holes), which is
    what a traced mask or a flood polygon means, and is about twice as fast as "linework"
    on the real EBR layer; collapsed parts (zero-area slivers) are dropped.
    """
    return _polygonal(shapely.make_valid(geom, method="structure", keep_collapsed=False))


def _polygonal(geom: BaseGeometry | None) -> BaseGeometry:
    """The polygonal part of ``geom`` (lines and points from make_valid/intersections dropped)."""
    if geom is None or geom.is_empty:
        return EMPTY
    if geom.geom_type in ("Polygon", "MultiPolygon"):
        return geom
    parts = [p for p in shapely.get_parts(geom) if p.geom_type in ("Polygon", "MultiPolygon")]
    if not parts:
        return EMPTY
    return shapely.union_all(parts)


def local_frame_for(work: WorkDir, footprint_features: list[dict[str, Any]]) -> LocalFrame:
    """The run's local CRS: the footprints' ``crs``, else the UTM zone of the photos."""
    codes = Counter(
        str(f.get("properties", {}).get("crs"))
        for f in footprint_features
        if f.get("properties", {}).get("crs")
    )
    if codes:
        code = codes.most_common(1)[0][0]
        if len(codes) > 1:
            log.warning("localize: footprints name several CRSs %s; using %s", sorted(codes), code)
        try:
            return LocalFrame(int(code.upper().removeprefix("EPSG:")))
        except ValueError:
            raise InputError(
                f"{work.footprints_geojson}: unsupported crs {code!r} (expected EPSG:326xx/327xx)"
            ) from None
    located = [p for p in load_photos(work) if p.ok and p.lon is not None and p.lat is not None]
    return LocalFrame.for_points(
        [p.lon for p in located if p.lon is not None], [p.lat for p in located if p.lat is not None]
    )


def load_inputs(work: WorkDir) -> LocalizeInputs:
    """Join images.geojson, footprints.geojson and detections.json by image name.

    Entries ingest listed as ``ignored`` (not photos: a .txt, a sub-folder not searched) are
    not photos here: only their names are kept (``ignored``), for the counts.
    """
    records = load_photos(work)
    ignored = [p.image for p in records if p.status == STATUS_IGNORED]
    photos = {
        p.image: PhotoInput(
            image=p.image,
            ingest_status=p.status,
            lon=p.lon,
            lat=p.lat,
            width=p.width,
            height=p.height,
        )
        for p in records
        if p.status != STATUS_IGNORED
    }
    if not work.footprints_geojson.exists():
        raise InputError(f"{work.footprints_geojson} not found: run 'damagemap georeference' first")
    fp_features = read_geojson(work.footprints_geojson)
    frame = local_frame_for(work, fp_features)
    unknown: list[str] = []

    for feat in fp_features:
        props = feat.get("properties") or {}
        name = props.get("image")
        photo = photos.get(str(name)) if name is not None else None
        if photo is None:
            unknown.append(str(name))
            continue
        photo.footprint_status = str(props.get("status"))
        photo.homography = _homography(props.get("homography"))
        if photo.homography is None and photo.footprint_status in GRID_STATUSES:
            photo.problems.append("footprint has no valid 3x3 homography")
        geom = feat.get("geometry")
        if geom:
            local = frame.geometry_to_local(shapely.geometry.shape(geom))
            local = _polygonal(local) if local.is_valid else repair(local)
            photo.footprint = None if local.is_empty else local
        photo.area_km2 = _float_or_none(props.get("area_km2"))
        photo.aspect_ratio = _float_or_none(props.get("aspect_ratio"))
        photo.inlier_ratio = _float_or_none(props.get("inlier_ratio"))
    # Photos SfM did not register have no footprint; georeference.json says why.
    georef = work.read_json(work.georeference_json) if work.georeference_json.exists() else {}
    _attach_dem(photos, fp_features, georef, frame)
    entries = georef.get("images") if isinstance(georef, dict) else None
    for entry in entries if isinstance(entries, list) else []:
        photo = photos.get(str(entry.get("image"))) if isinstance(entry, dict) else None
        if photo is not None and photo.footprint_status is None and entry.get("status"):
            photo.sfm_status = str(entry["status"])

    detections = work.read_json(work.detections_json)
    if not isinstance(detections, dict) or not isinstance(detections.get("images"), list):
        raise InputError(
            f"{work.detections_json} has no 'images' list (see the detections.json schema)"
        )
    model = detections.get("model") if isinstance(detections.get("model"), dict) else {}
    assert isinstance(model, dict)
    default_threshold = _float_or_none(model.get("threshold"))
    for entry in detections["images"]:
        if not isinstance(entry, dict) or "image" not in entry:
            continue
        photo = photos.get(str(entry["image"]))
        if photo is None:
            unknown.append(str(entry["image"]))
            continue
        photo.probability = _float_or_none(entry.get("probability"))
        is_damage = entry.get("is_damage")
        if isinstance(is_damage, bool):
            photo.is_damage = is_damage
        elif photo.probability is not None:
            # No decision given: apply the model's threshold (0.5 without one).
            photo.is_damage = photo.probability >= (
                default_threshold if default_threshold is not None else 0.5
            )
        else:
            photo.is_damage = False
            photo.problems.append("detection has neither is_damage nor probability")
        sx = sy = 1.0
        det_w, det_h = entry.get("width"), entry.get("height")
        sized = isinstance(det_w, int) and isinstance(det_h, int) and det_w > 0 and det_h > 0
        if sized and photo.width and photo.height and (det_w, det_h) != (photo.width, photo.height):
            # Polygons traced on a resized copy: scale them to the photo's pixels, which
            # is what the homography expects.
            sx, sy = photo.width / float(det_w), photo.height / float(det_h)  # type: ignore[arg-type]
            photo.problems.append(
                f"detections measured on {det_w}x{det_h}, scaled to {photo.width}x{photo.height}"
            )
        if photo.width is None and isinstance(det_w, int) and isinstance(det_h, int):
            photo.width, photo.height = det_w, det_h
        bad = 0
        for raw in entry.get("polygons") or []:
            poly = _pixel_polygon(raw)
            if poly is None:
                bad += 1
                continue
            if (sx, sy) != (1.0, 1.0):
                poly = shapely.affinity.scale(poly, sx, sy, origin=(0, 0))
            photo.pixel_polygons.append(poly)
        if bad:
            photo.problems.append(f"{bad} unreadable polygon(s) skipped")
    return LocalizeInputs(
        frame,
        sorted(photos.values(), key=lambda p: p.image),
        model,
        sorted(set(unknown)),
        sorted(ignored),
    )


def _attach_dem(
    photos: dict[str, PhotoInput],
    fp_features: list[dict[str, Any]],
    georef: Any,
    frame: LocalFrame,
) -> None:
    """With a DEM run (georeference.json ``dem``), give each photo its camera and terrain."""
    info = georef.get("dem") if isinstance(georef, dict) else None
    if not isinstance(info, dict) or not info.get("path"):
        return
    dem: Dem | None = None
    for feat in fp_features:
        props = feat.get("properties") or {}
        photo = photos.get(str(props.get("image")))
        offset = _float_or_none(props.get("dem_offset_m"))
        if photo is None or not isinstance(props.get("camera"), dict) or offset is None:
            continue
        try:
            camera = CameraModel.from_json(props["camera"])
        except (KeyError, TypeError, ValueError) as exc:
            photo.problems.append(f"unreadable camera ({exc}); homography used")
            continue
        if dem is None:
            # The georeference stage read this file; gone or changed since is the user's to fix.
            dem = Dem(str(info["path"]), frame.epsg)
        photo.camera = camera
        photo.surface = Surface.from_dem(dem, offset_z=offset)


def _float_or_none(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


# -- projection ---------------------------------------------------------------------------


def apply_homography(h: np.ndarray, geom: BaseGeometry) -> BaseGeometry:
    """Map every vertex of ``geom`` through the 3x3 homography ``h`` (pixel -> local).

    A homography maps straight lines to straight lines, so mapping the vertices maps the
    polygon exactly, provided no edge crosses the horizon line (see :func:`visible_region`).
    """

    def fn(xy: np.ndarray) -> np.ndarray:
        hom = np.column_stack([xy, np.ones(len(xy))]) @ h.T
        return hom[:, :2] / hom[:, 2:3]

    return shapely.transform(geom, fn)


#: Longest polygon edge (pixels) before ray casting: between vertices the ground image of a
#: straight pixel edge is curved by the relief (and the lens), so edges are densified first.
DEM_EDGE_PX = 4.0


def project_dem(
    camera: CameraModel,
    surface: Surface,
    pixel: BaseGeometry,
    footprint: BaseGeometry | None,
) -> BaseGeometry:
    """Map a pixel-space geometry onto the DEM by casting a ray through every (densified) vertex.

    Rays that miss the terrain (sky above the horizon, beyond the range) are sent to a point
    far along their horizontal direction, past the footprint: the footprint clip that follows
    then cuts the polygon where the visible ground ends, as with the homography.
    """
    dense = shapely.segmentize(pixel, DEM_EDGE_PX)
    centre = camera.center
    if footprint is not None and not footprint.is_empty:
        xy = shapely.get_coordinates(footprint)
        reach = float(np.max(np.hypot(xy[:, 0] - centre[0], xy[:, 1] - centre[1])))
    else:
        reach = 3000.0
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


def _inverse(h: np.ndarray) -> np.ndarray:
    return np.linalg.inv(h)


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
        px = _inverse(h) @ np.array([ground.x, ground.y, 1.0])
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
    half = _half_plane(a, b, c - 1e-6 * w_max, rect)
    return half


def _half_plane(a: float, b: float, c: float, rect: Polygon | None) -> BaseGeometry:
    """{(x, y): a x + b y + c >= 0} intersected with ``rect`` (Sutherland-Hodgman on a convex box)."""
    if rect is None:
        # No photo size known: a large square stands in for the plane.
        rect = box(-1e7, -1e7, 1e7, 1e7)
    pts = list(rect.exterior.coords)[:-1]
    out: list[tuple[float, float]] = []
    for i in range(len(pts)):
        p, q = pts[i], pts[(i + 1) % len(pts)]
        fp, fq = a * p[0] + b * p[1] + c, a * q[0] + b * q[1] + c
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            t = fp / (fp - fq)
            out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return Polygon(out) if len(out) >= 3 else EMPTY


def project_footprint_damage(photo: PhotoInput) -> BaseGeometry:
    """Estimate (b) for one photo: its footprint (local frame)."""
    return photo.footprint if photo.footprint is not None else EMPTY


def project_cam_damage(photo: PhotoInput, clip_to_footprint: bool = True) -> BaseGeometry:
    """Estimate (c) for one photo: its damage polygons on the ground (local frame, polygonal)."""
    if photo.homography is None or not photo.pixel_polygons:
        return EMPTY
    pixel = shapely.union_all(photo.pixel_polygons)
    if photo.camera is not None and photo.surface is not None:
        pixel = _polygonal(
            shapely.intersection(pixel, box(0, 0, photo.camera.width, photo.camera.height))
        )
        if pixel.is_empty:
            return EMPTY
        ground = project_dem(photo.camera, photo.surface, pixel, photo.footprint)
    else:
        pixel = _polygonal(shapely.intersection(pixel, visible_region(photo)))
        if pixel.is_empty:
            return EMPTY
        ground = apply_homography(photo.homography, pixel)
    if not ground.is_valid:
        ground = repair(ground)
    ground = _polygonal(ground)
    if clip_to_footprint and photo.footprint is not None:
        ground = _polygonal(shapely.intersection(ground, photo.footprint))
    return ground


# -- planar overlay with votes --------------------------------------------------------------


@dataclass
class Region:
    """One face group of the overlay: the ground covered by exactly the same damage photos."""

    geometry: BaseGeometry
    #: Indices (into the sources) of the damage photos covering it.
    sources: tuple[int, ...]
    #: How many used photos see it (footprint covers it), damage or not.
    seen: int


def overlay(
    sources: Sequence[BaseGeometry],
    context: Sequence[BaseGeometry] = (),
    grid_size: float = GRID_SIZE_M,
    min_area: float = MIN_REGION_AREA_M2,
) -> list[Region]:
    """Partition the union of ``sources`` by which sources (and how many ``context``) cover it.

    All boundaries are snapped to ``grid_size`` and noded together (``union_all`` of the
    rings), ``polygonize`` gives the faces of the arrangement, and each face is tested once
    with an interior point. :func:`clean_pieces` then merges (or drops) every connected piece
    under ``min_area`` m2 and fills the holes under it, and the pieces with the same covering
    set and ``seen`` count are dissolved into one region: no region, and no part of one, is
    smaller than ``min_area``.
    """
    srcs = [shapely.set_precision(g, grid_size) if not g.is_empty else EMPTY for g in sources]
    ctx = [shapely.set_precision(g, grid_size) for g in context if not g.is_empty]
    live = [i for i, g in enumerate(srcs) if not g.is_empty and g.area > 0]
    if not live:
        return []
    # Context boundaries only matter where they cross some damage.
    damage_union = shapely.union_all([srcs[i] for i in live])
    rings = [shapely.boundary(srcs[i]) for i in live]
    rings += [shapely.boundary(c) for c in ctx if c.intersects(damage_union)]
    noded = shapely.union_all(rings, grid_size=grid_size)
    faces = [
        f for f in shapely.get_parts(shapely.polygonize(shapely.get_parts(noded))) if f.area > 0
    ]
    if not faces:
        return []
    probes = shapely.point_on_surface(np.array(faces, dtype=object))
    src_tree = shapely.STRtree([srcs[i] for i in live])
    pairs = src_tree.query(probes, predicate="within")
    covering: dict[int, list[int]] = {}
    for face_i, src_j in zip(pairs[0].tolist(), pairs[1].tolist(), strict=True):
        covering.setdefault(face_i, []).append(live[src_j])
    seen_count: Counter[int] = Counter()
    if ctx:
        ctx_pairs = shapely.STRtree(ctx).query(probes, predicate="within")
        seen_count.update(ctx_pairs[0].tolist())
    keys: list[tuple[tuple[int, ...], int] | None] = [
        (tuple(sorted(covering[i])), seen_count.get(i, 0)) if i in covering else None
        for i in range(len(faces))
    ]
    # Pieces: the connected parts of the faces with one key (a face arrangement is a
    # coverage, so the faces of one key dissolve cheaply).
    by_key: dict[tuple[tuple[int, ...], int], list[BaseGeometry]] = {}
    for face, key in zip(faces, keys, strict=True):
        if key is not None:
            by_key.setdefault(key, []).append(face)
    pieces: list[tuple[BaseGeometry, tuple[tuple[int, ...], int]]] = []
    for key, parts in by_key.items():
        for part in shapely.get_parts(_dissolve_faces(parts, grid_size)):
            if part.geom_type == "Polygon" and part.area > 0:
                pieces.append((part, key))
    groups = clean_pieces(pieces, min_area, grid_size)
    regions = [Region(geom, key[0], key[1]) for key, geom in groups.items()]
    regions = [r for r in regions if not r.geometry.is_empty and r.geometry.area > 0]
    # Most-agreed regions first, then by provenance: a stable order for identical reruns.
    regions.sort(key=lambda r: (-len(r.sources), r.sources, -r.seen))
    return regions


def _dissolve_faces(parts: Sequence[BaseGeometry], grid_size: float = GRID_SIZE_M) -> BaseGeometry:
    """Union of faces of one arrangement: they share exact edges (a polygon coverage), so
    the cheap coverage union applies; a general union is the fallback."""
    if len(parts) == 1:
        return parts[0]
    try:
        merged = shapely.coverage_union_all(list(parts))
    except shapely.errors.GEOSException:
        merged = shapely.union_all(list(parts), grid_size=grid_size)
    if not merged.is_valid:
        merged = shapely.union_all(list(parts), grid_size=grid_size)
    return merged if merged.is_valid else repair(merged)


def clean_pieces(
    pieces: Sequence[tuple[BaseGeometry, Any]], min_area: float, grid_size: float = GRID_SIZE_M
) -> dict[Any, BaseGeometry]:
    """Merge connected pieces under ``min_area`` into neighbours; returns one geometry per key.

    Smallest first, a piece under ``min_area`` joins the adjacent piece it shares the longest
    border with and takes its key when that piece is larger (so a cluster of tiny pieces
    touching only each other grows until it reaches ``min_area`` or runs out of neighbours); a
    cluster still under ``min_area`` with no neighbour left is dropped. Pieces that touch at a
    point only are not neighbours. Holes under ``min_area`` that no other piece fills are
    filled by the piece around them. Every returned geometry is valid and polygonal, and each
    of its parts covers at least ``min_area`` (up to the snapping grid).
    """
    import heapq

    n = len(pieces)
    if n == 0:
        return {}
    geoms = [g for g, _ in pieces]
    areas = [float(g.area) for g in geoms]
    parent = list(range(n))
    key_of: list[Any] = [k for _, k in pieces]
    size = list(areas)
    members: list[list[int]] = [[i] for i in range(n)]

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    # Shared border lengths, needed only around the small pieces (big ones never initiate).
    small = [i for i in range(n) if areas[i] < min_area]
    adjacency: dict[int, dict[int, float]] = {i: {} for i in range(n)}
    if small:
        tree = shapely.STRtree(geoms)
        left, right = tree.query([geoms[i] for i in small], predicate="intersects")
        a = np.array([small[i] for i in left.tolist()], dtype=int)
        b = right.astype(int)
        keep = a != b
        a, b = a[keep], b[keep]
        if len(a):
            bounds = shapely.boundary(np.array(geoms, dtype=object))
            # The intersection of two boundaries noded on one grid is their common edges
            # (a line) or touching points (length 0).
            shared = shapely.length(shapely.intersection(bounds[a], bounds[b], grid_size=grid_size))
            for i, j, length in zip(a.tolist(), b.tolist(), shared.tolist(), strict=True):
                if length > 0:
                    adjacency[i][j] = max(adjacency[i].get(j, 0.0), length)
                    adjacency[j][i] = max(adjacency[j].get(i, 0.0), length)
    heap = [(areas[i], i) for i in small]
    heapq.heapify(heap)
    dropped: set[int] = set()
    while heap:
        area, root = heapq.heappop(heap)
        if find(root) != root or root in dropped or area != size[root]:
            continue  # stale entry
        if size[root] >= min_area:
            continue
        borders: dict[int, float] = {}
        for m in members[root]:
            for j, length in adjacency[m].items():
                rj = find(j)
                if rj != root and rj not in dropped:
                    borders[rj] = borders.get(rj, 0.0) + length
        if not borders:
            dropped.add(root)
            continue
        best = max(borders, key=lambda r: (borders[r], size[r], -r))
        # The larger of the two keeps its key (votes, seen) and absorbs the other.
        big, little = (best, root) if size[best] >= size[root] else (root, best)
        parent[little] = big
        size[big] += size[little]
        members[big].extend(members[little])
        members[little] = []
        if size[big] < min_area:
            heapq.heappush(heap, (size[big], big))
    by_key: dict[Any, list[BaseGeometry]] = {}
    for root in range(n):
        if find(root) != root or root in dropped:
            continue
        geom = _dissolve_faces([geoms[m] for m in members[root]], grid_size)
        by_key.setdefault(key_of[root], []).append(geom)
    out: dict[Any, BaseGeometry] = {}
    all_geoms = [g for parts in by_key.values() for g in parts]
    tree = shapely.STRtree(all_geoms) if all_geoms else None
    for key, parts in by_key.items():
        merged = _polygonal(_dissolve_faces(parts, grid_size))
        merged = _fill_small_holes(merged, min_area, all_geoms, tree)
        merged = _polygonal(merged if merged.is_valid else repair(merged))
        if not merged.is_empty and merged.area > 0:
            out[key] = merged
    return out


def _fill_small_holes(
    geom: BaseGeometry,
    min_area: float,
    others: Sequence[BaseGeometry],
    tree: shapely.STRtree | None,
) -> BaseGeometry:
    """``geom`` with its interior rings under ``min_area`` removed, unless another piece fills them."""
    if min_area <= 0 or geom.is_empty:
        return geom
    polys = []
    changed = False
    for poly in shapely.get_parts(geom):
        if poly.geom_type != "Polygon" or not poly.interiors:
            polys.append(poly)
            continue
        kept = []
        for ring in poly.interiors:
            hole = Polygon(ring)
            if hole.area >= min_area:
                kept.append(ring)
                continue
            filled_by_other = False
            if tree is not None:
                for j in tree.query(hole, predicate="intersects").tolist():
                    if shapely.area(shapely.intersection(others[j], hole)) > 0.5 * hole.area:
                        filled_by_other = True
                        break
            if filled_by_other:
                kept.append(ring)
            else:
                changed = True
        polys.append(Polygon(poly.exterior, kept) if changed else poly)
    if not changed:
        return geom
    return shapely.union_all(polys) if len(polys) > 1 else polys[0]


def dissolve_votes(regions: Sequence[Region], k: int) -> BaseGeometry:
    """The ground at least ``k`` damage photos agree on (one dissolved geometry)."""
    parts = [r.geometry for r in regions if len(r.sources) >= k]
    return shapely.union_all(parts, grid_size=GRID_SIZE_M) if parts else EMPTY


# -- the stage ----------------------------------------------------------------------------


#: Column types of the region layers (used for the schema of an empty layer).
REGION_DTYPES = {
    "region": "int32",
    "votes": "int32",
    "seen": "int32",
    "agreement": "float64",
    "images": "object",
    "probabilities": "object",
    "max_probability": "float64",
    "mean_probability": "float64",
    "area_m2": "float64",
    "area_ha": "float64",
    "area_acres": "float64",
    "area_km2": "float64",
}

#: Square metres per hectare and per international acre (4046.8564224 m2).
M2_PER_HA = 10_000.0
M2_PER_ACRE = 4046.8564224


def area_fields(area_m2: float) -> dict[str, float]:
    """``area_m2``, ``area_ha``, ``area_acres`` and ``area_km2`` (kept for compatibility)."""
    return {
        "area_m2": round(area_m2, 2),
        "area_ha": round(area_m2 / M2_PER_HA, 6),
        "area_acres": round(area_m2 / M2_PER_ACRE, 6),
        "area_km2": round(area_m2 / 1e6, 8),
    }


def _region_properties(region: Region, photos: Sequence[PhotoInput], rid: int) -> dict[str, Any]:
    probs = [photos[i].probability for i in region.sources]
    known = [p for p in probs if p is not None]
    seen = max(region.seen, len(region.sources))
    return {
        "region": rid,
        "votes": len(region.sources),
        "seen": seen,
        "agreement": round(len(region.sources) / seen, 4),
        "images": [photos[i].image for i in region.sources],
        "probabilities": [None if p is None else round(p, 4) for p in probs],
        "max_probability": round(max(known), 4) if known else None,
        "mean_probability": round(sum(known) / len(known), 4) if known else None,
        **area_fields(float(region.geometry.area)),
    }


def _region_layer(
    name: str, regions: Sequence[Region], photos: Sequence[PhotoInput]
) -> tuple[Layer, list[dict[str, Any]]]:
    props = [_region_properties(r, photos, i + 1) for i, r in enumerate(regions)]
    columns = {key: [p[key] for p in props] for key in REGION_DTYPES}
    return Layer(name, "MultiPolygon", [r.geometry for r in regions], columns, REGION_DTYPES), props


def localize(work: WorkDir, settings: LocalizeSettings) -> dict[str, Any]:
    """Build the three estimates and write every output; returns the stage summary."""
    start = time.perf_counter()
    inputs = load_inputs(work)
    frame, photos = inputs.frame, inputs.photos
    used = [p for p in photos if p.used]
    used_damage = [p for p in used if p.damage]
    if not used:
        log.warning(
            "localize: no georeferenced photo passed the footprint filters; the estimates are empty"
        )
    elif not used_damage:
        log.warning("localize: no used photo is classified as damage; the estimates are empty")

    cam_geoms: list[BaseGeometry] = []
    for p in track(used_damage, desc="localize", total=len(used_damage)):
        cam_geoms.append(project_cam_damage(p, settings.clip_to_footprint))
    fp_geoms = [project_footprint_damage(p) for p in used_damage]
    context = [p.footprint for p in used if p.footprint is not None]

    grid, min_area = settings.grid_size_m, settings.min_region_area_m2
    cam_regions = _publishable(overlay(cam_geoms, context, grid, min_area), frame)
    fp_regions = _publishable(overlay(fp_geoms, context, grid, min_area), frame)
    cam_layer, cam_props = _region_layer("damage", cam_regions, used_damage)
    fp_layer, fp_props = _region_layer("damage_footprints", fp_regions, used_damage)

    # (a) GPS points of every located photo classified as damage (georeferenced or not,
    # as in the paper's baseline); "georeferenced" says which ones (b) and (c) also use.
    point_photos = [
        p
        for p in photos
        if p.damage and p.ingest_status == "ok" and p.lon is not None and p.lat is not None
    ]
    point_props = [
        {
            "image": p.image,
            "probability": None if p.probability is None else round(p.probability, 4),
            "georeferenced": p.used,
            "footprint_status": p.footprint_status,
        }
        for p in point_photos
    ]
    points_wgs = [Point(p.lon, p.lat) for p in point_photos]
    points_local = [frame.geometry_to_local(g) for g in points_wgs]

    out_crs = output_crs(settings, frame)
    extra = {
        "local_crs": frame.crs_name,
        "votes_levels": list(settings.votes_levels),
        "min_region_area_m2": settings.min_region_area_m2,
    }
    write_geojson(
        work.damage_geojson,
        [
            feature(frame.geometry_to_wgs84(r.geometry), pr)
            for r, pr in zip(cam_regions, cam_props, strict=True)
        ],
        {**extra, "estimate": "sfm+cam"},
    )
    write_geojson(
        work.damage_footprints_geojson,
        [
            feature(frame.geometry_to_wgs84(r.geometry), pr)
            for r, pr in zip(fp_regions, fp_props, strict=True)
        ],
        {**extra, "estimate": "sfm+footprints"},
    )
    write_geojson(
        work.damage_points_geojson,
        [feature(g, pr) for g, pr in zip(points_wgs, point_props, strict=True)],
        {"local_crs": frame.crs_name, "estimate": "gps"},
    )
    to_out = _reprojector(frame, out_crs)

    layers = [
        _photos_layer(
            photos, frame, {id(p): g for p, g in zip(used_damage, cam_geoms, strict=True)}
        ),
        _footprints_layer(photos),
        cam_layer,
        fp_layer,
        Layer(
            "damage_points",
            "Point",
            list(points_local),
            {
                k: [pr[k] for pr in point_props]
                for k in ("image", "probability", "georeferenced", "footprint_status")
            },
        ),
    ]
    levels = sorted(set(settings.votes_levels))
    vote_areas: dict[str, dict[str, float]] = {"cam": {}, "footprints": {}}
    for k in levels:
        for est, regions, prefix in (
            ("cam", cam_regions, "damage"),
            ("footprints", fp_regions, "damage_footprints"),
        ):
            dissolved = dissolve_votes(regions, k)
            vote_areas[est][str(k)] = round(dissolved.area / 1e6, 6)
            present = not dissolved.is_empty
            layers.append(
                Layer(
                    f"{prefix}_votes_ge_{k}",
                    "MultiPolygon",
                    [dissolved] if present else [],
                    {
                        "votes_min": [k] if present else [],
                        **{
                            name: [value] if present else []
                            for name, value in area_fields(float(dissolved.area)).items()
                        },
                    },
                    {"votes_min": "int32", **dict.fromkeys(area_fields(0.0), "float64")},
                    description=(
                        f"{LAYER_DESCRIPTIONS[prefix].split(':')[0]}: the ground at least {k}"
                        f" damage photo(s) agree on (votes >= {k}), dissolved into one feature"
                    ),
                )
            )
    for layer in layers:
        layer.description = layer.description or LAYER_DESCRIPTIONS.get(layer.name, "")
        layer.geometries = [None if g is None else to_out(g) for g in layer.geometries]
    write_layers(work.gpkg, layers, out_crs, "gpkg")
    if "gdb" in settings.formats:
        write_layers(work.gdb, layers, out_crs, "gdb")
    # The new estimates make an earlier evaluation of the old ones stale: remove it rather than
    # let the map and summaries show numbers for other polygons. Only now that every output is
    # written: a localize that fails (a full disk) leaves the previous run's files intact.
    for stale in (work.evaluation_json, work.evaluation_md, work.figures_dir / "closeup.png"):
        if stale.exists():
            log.info("localize: removing %s (it scored the previous estimates)", stale.name)
            stale.unlink()

    cam_union = dissolve_votes(cam_regions, 1)
    fp_union = dissolve_votes(fp_regions, 1)
    seen_union = shapely.union_all(context) if context else EMPTY
    fp_counts = Counter(
        p.footprint_status or p.sfm_status or "not_registered"
        for p in photos
        if p.ingest_status == "ok"
    )
    problems = {p.image: p.problems for p in photos if p.problems}
    summary: dict[str, Any] = {
        "local_crs": frame.crs_name,
        "output_crs": _crs_label(out_crs),
        "min_region_area_m2": min_area,
        # Photo files (every ingest status but ignored), as ingest's summary counts them.
        "photos": len(photos),
        "ignored": len(inputs.ignored),
        "usable": sum(1 for p in photos if p.ingest_status == "ok"),
        "footprint_status": dict(sorted(fp_counts.items())),
        "detected": sum(1 for p in photos if p.is_damage is not None),
        "damage_photos": sum(1 for p in photos if p.damage),
        "used": len(used),
        "used_damage": len(used_damage),
        "gps_points": len(point_photos),
        "cam_regions": len(cam_regions),
        "footprint_regions": len(fp_regions),
        "area_km2": {
            "cam": round(cam_union.area / 1e6, 6),
            "footprints": round(fp_union.area / 1e6, 6),
            "seen": round(seen_union.area / 1e6, 6),
        },
        "area_ha": {
            "cam": round(cam_union.area / M2_PER_HA, 4),
            "footprints": round(fp_union.area / M2_PER_HA, 4),
            "seen": round(seen_union.area / M2_PER_HA, 4),
        },
        "area_acres": {
            "cam": round(cam_union.area / M2_PER_ACRE, 4),
            "footprints": round(fp_union.area / M2_PER_ACRE, 4),
            "seen": round(seen_union.area / M2_PER_ACRE, 4),
        },
        "votes_area_km2": vote_areas,
        "formats": ["geojson", "gpkg"] + (["gdb"] if "gdb" in settings.formats else []),
        "clip_to_footprint": settings.clip_to_footprint,
    }
    if inputs.unknown_images:
        summary["unknown_images"] = len(inputs.unknown_images)
        log.warning(
            "localize: %d image name(s) in footprints/detections are not in images.geojson (ignored)",
            len(inputs.unknown_images),
        )
    if problems:
        summary["photos_with_problems"] = len(problems)
    log.info(
        "localize: %d used photos, %d classified as damage; CAM %.3f km2, footprints %.3f km2",
        len(used),
        len(used_damage),
        summary["area_km2"]["cam"],
        summary["area_km2"]["footprints"],
    )
    write_report_json(
        work,
        localize_summary={**summary, "problems": problems},
        localize_seconds=time.perf_counter() - start,
    )
    return summary


#: ``gpkg_contents.description`` of each layer (and the style's description).
LAYER_DESCRIPTIONS = {
    "photos": "One point per photo at its GPS position: ingest and georeference status, "
    "damage probability and decision, CAM area on the ground",
    "footprints": "Ground footprint of every registered photo with its filter status "
    "(used, low_inliers, horizon, too_large, too_elongated)",
    "damage": "Estimate (c) SfM + CAM: CAM damage polygons mapped through the homographies, "
    "partitioned into regions with votes (damage photos covering it) and seen (used photos)",
    "damage_footprints": "Estimate (b) SfM + binary classification: footprints of the used "
    "damage photos, partitioned into regions with votes and seen",
    "damage_points": "Estimate (a): GPS points of the photos classified as damage",
}


def output_crs(settings: LocalizeSettings, frame: LocalFrame) -> CRS:
    """The CRS of the GIS outputs: ``localize.crs`` or the run's UTM zone."""
    if settings.crs is None:
        return frame.crs
    try:
        return CRS.from_user_input(settings.crs)
    except CRSError:
        raise ConfigError(f"localize.crs: unknown CRS {settings.crs!r}") from None


def _crs_label(crs: CRS) -> str:
    code = crs.to_authority()
    return f"{code[0]}:{code[1]}" if code else crs.to_string()


def _reprojector(frame: LocalFrame, target: CRS) -> Any:
    """A function taking local-frame geometries to ``target`` (identity for the frame itself)."""
    if target.equals(frame.crs):
        return lambda g: g
    tr = Transformer.from_crs(frame.crs, target, always_xy=True)

    def fn(geom: BaseGeometry) -> BaseGeometry:
        out = shapely.transform(geom, lambda xy: np.column_stack(tr.transform(xy[:, 0], xy[:, 1])))
        return out if out.is_valid else repair(out)

    return fn


def _publishable(regions: list[Region], frame: LocalFrame) -> list[Region]:
    """The regions whose WGS84 GeoJSON geometry is not null (never publish an empty feature)."""
    kept = []
    for r in regions:
        if geometry_to_geojson(frame.geometry_to_wgs84(r.geometry)) is None:
            log.warning(
                "localize: dropping a region of %.3g m2 that vanishes at GeoJSON precision",
                r.geometry.area,
            )
            continue
        kept.append(r)
    return kept


def _photos_layer(
    photos: Sequence[PhotoInput], frame: LocalFrame, cam: dict[int, BaseGeometry]
) -> Layer:
    """The GPKG ``photos`` layer: one record per photo file ingest listed, usable or not.

    Every ingest status but ``ignored`` has a record (``status`` says which; a point only for
    ``ok`` photos, else a null geometry), so the layer lists the same photos as the report's
    counts. Entries ingest ``ignored`` (not photos: other extensions, hidden files, folders
    not searched) are not written: the layer's contract is one record per photo, and they
    stay listed with their reason in ``images.geojson`` (counted in ``report.json`` as
    ``counts.ingest.ignored``). ``photos`` here comes from :func:`load_inputs`, which leaves
    them out.
    """
    geoms: list[BaseGeometry | None] = []
    cols: dict[str, list[Any]] = {
        k: []
        for k in (
            "image",
            "status",
            "footprint_status",
            "used",
            "probability",
            "is_damage",
            "n_polygons",
            "cam_area_m2",
            "cam_area_km2",
            "problems",
        )
    }
    for p in photos:
        located = p.lon is not None and p.lat is not None and p.ingest_status == "ok"
        geoms.append(frame.geometry_to_local(Point(p.lon, p.lat)) if located else None)
        cols["image"].append(p.image)
        cols["status"].append(p.ingest_status)
        cols["footprint_status"].append(p.footprint_status or p.sfm_status)
        cols["used"].append(p.used)
        cols["probability"].append(p.probability)
        cols["is_damage"].append(p.is_damage)
        cols["n_polygons"].append(len(p.pixel_polygons))
        g = cam.get(id(p))
        cols["cam_area_m2"].append(None if g is None else round(g.area, 2))
        cols["cam_area_km2"].append(None if g is None else round(g.area / 1e6, 6))
        cols["problems"].append("; ".join(p.problems) or None)
    return Layer("photos", "Point", geoms, cols)


def _footprints_layer(photos: Sequence[PhotoInput]) -> Layer:
    listed = [p for p in photos if p.footprint_status is not None]
    return Layer(
        "footprints",
        "MultiPolygon",
        [p.footprint for p in listed],
        {
            "image": [p.image for p in listed],
            "status": [p.footprint_status for p in listed],
            "area_m2": [
                None if p.footprint is None else round(p.footprint.area, 2) for p in listed
            ],
            "area_ha": [
                None if p.footprint is None else round(p.footprint.area / M2_PER_HA, 6)
                for p in listed
            ],
            "area_acres": [
                None if p.footprint is None else round(p.footprint.area / M2_PER_ACRE, 6)
                for p in listed
            ],
            "area_km2": [p.area_km2 for p in listed],
            "aspect_ratio": [p.aspect_ratio for p in listed],
            "inlier_ratio": [p.inlier_ratio for p in listed],
            "is_damage": [p.is_damage for p in listed],
            "probability": [p.probability for p in listed],
        },
    )


# -- report.json ------------------------------------------------------------------------------


def write_report_json(
    work: WorkDir,
    localize_summary: dict[str, Any] | None = None,
    localize_seconds: float | None = None,
    evaluation_summary: dict[str, Any] | None = None,
    evaluate_seconds: float | None = None,
) -> dict[str, Any]:
    """Create or update ``OUT/report.json``: counts per stage and status, areas, timings.

    ``counts.ingest`` has the images.geojson entries per status and ``photos``, the photo
    files (every status but ``ignored``: those entries are not photos).

    Localize writes it; evaluate updates its ``evaluation`` section. Counts are re-read from
    the stage outputs and timings from the stage markers, so the file is consistent with
    whatever is on disk (a resumed run reports the time each stage took when it ran).
    """
    current: dict[str, Any] = {}
    if work.report_json.exists():
        try:
            loaded = work.read_json(work.report_json)
            current = loaded if isinstance(loaded, dict) else {}
        except InputError:
            current = {}
    counts: dict[str, Any] = {}
    if work.images_geojson.exists():
        with contextlib.suppress(InputError):
            statuses = Counter(p.status for p in load_photos(work))
            # Entries per status, plus "photos": the photo files, every status but "ignored"
            # (those are not photos; counted under "ignored" only), as ingest counts them.
            counts["ingest"] = dict(sorted(statuses.items()))
            counts["ingest"]["photos"] = sum(statuses.values()) - statuses[STATUS_IGNORED]
    if work.footprints_geojson.exists():
        with contextlib.suppress(InputError):
            counts["georeference"] = dict(
                sorted(
                    Counter(
                        str((f.get("properties") or {}).get("status"))
                        for f in read_geojson(work.footprints_geojson)
                    ).items()
                )
            )
    if work.detections_json.exists():
        try:
            det = work.read_json(work.detections_json)
            entries = [e for e in det.get("images", []) if isinstance(e, dict)]
            counts["detect"] = {
                "damage": sum(1 for e in entries if e.get("is_damage") is True),
                "no_damage": sum(1 for e in entries if e.get("is_damage") is False),
                "photos": len(entries),
            }
            # Usable photos an imported detections.json does not list (counted as no damage).
            missing = det.get("missing_images")
            missing = [str(m) for m in missing] if isinstance(missing, list) else []
            counts["detect"]["detections_missing"] = len(missing)
            if missing:
                counts["detect"]["detections_missing_images"] = missing
        except (InputError, AttributeError):
            pass
    timings: dict[str, float] = {}
    for stage in STAGES:
        marker = work.marker(stage)
        if marker and isinstance(marker.get("summary"), dict) and "seconds" in marker["summary"]:
            timings[stage] = float(marker["summary"]["seconds"])
    if localize_seconds is not None:
        timings["localize"] = round(localize_seconds, 3)
    if evaluate_seconds is not None:
        timings["evaluate"] = round(evaluate_seconds, 3)
    report: dict[str, Any] = {"counts": counts, "timings_s": timings}
    # Georeference sub-steps (extract, match, map, register): wall and CPU seconds, "cached"
    # when reused (then the cost when it ran), from its stage marker.
    geo = (work.marker("georeference") or {}).get("summary")
    if isinstance(geo, dict) and isinstance(geo.get("timings"), dict):
        report["substeps_s"] = {"georeference": geo["timings"]}
    if localize_summary is not None:
        report["localize"] = localize_summary
        counts["localize"] = {
            k: localize_summary[k]
            for k in ("used", "used_damage", "gps_points", "cam_regions", "footprint_regions")
            if k in localize_summary
        }
        report["areas_km2"] = localize_summary.get("area_km2", {})
    else:
        for key in ("localize", "areas_km2"):
            if key in current:
                report[key] = current[key]
        if "localize" in current.get("counts", {}):
            counts["localize"] = current["counts"]["localize"]
    if evaluation_summary is not None:
        report["evaluation"] = evaluation_summary
    elif "evaluation" in current and localize_summary is None:
        # A fresh localize makes an older evaluation stale; otherwise keep it.
        report["evaluation"] = current["evaluation"]
    work.write_json(work.report_json, report)
    return report
