"""Read whatever outputs a run folder holds, for the map and the figures.

The report runs after ``localize`` and, optionally, ``evaluate``; any file may be missing
(a run without evaluation, a detections file without CAM overlays, a photo folder moved
away), so every loader here returns an empty value instead of failing and the callers draw
what exists.
"""

from __future__ import annotations

import base64
import io
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from damagemap.errors import DamagemapError
from damagemap.evaluate import load_extent as evaluate_load_extent
from damagemap.geo import WGS84, LocalFrame, feature_geometry, read_geojson, transform_geometry
from damagemap.ingest import STATUS_IGNORED
from damagemap.progress import log
from damagemap.statuses import STATUS_USED
from damagemap.workdir import WorkDir

#: Displayed reference / boundary geometries are simplified until they have at most this
#: many vertices, so a parish-sized flood extent does not make the page tens of MB.
MAX_DISPLAY_VERTICES = 150_000


def is_used(footprint: dict[str, Any]) -> bool:
    """A footprints.geojson feature kept by the filters (status ``used``)."""
    return (footprint.get("properties") or {}).get("status") == STATUS_USED


@dataclass
class RunOutputs:
    """Everything the report draws, loaded once from ``OUT/``."""

    work: WorkDir
    #: images.geojson entries that are photo files: every status but ``ignored`` (``ok``,
    #: ``no_gps``, ``unreadable``, ``duplicate``, ``name_conflict``). What the report counts
    #: and draws as photos.
    images: list[dict[str, Any]] = field(default_factory=list)
    #: images.geojson entries with status ``ignored`` (not photos: other extensions, hidden
    #: files, sub-folders not searched): counted apart, never drawn.
    ignored: list[dict[str, Any]] = field(default_factory=list)
    footprints: list[dict[str, Any]] = field(default_factory=list)
    #: detections.json ``images`` entries by image name (as in images.geojson).
    detections: dict[str, dict[str, Any]] = field(default_factory=dict)
    model: dict[str, Any] = field(default_factory=dict)
    damage: list[dict[str, Any]] = field(default_factory=list)
    damage_footprints: list[dict[str, Any]] = field(default_factory=list)
    damage_points: list[dict[str, Any]] = field(default_factory=list)
    report: dict[str, Any] = field(default_factory=dict)
    georeference: dict[str, Any] = field(default_factory=dict)
    evaluation: dict[str, Any] | None = None
    run: dict[str, Any] = field(default_factory=dict)
    #: Reference flood extent and evaluation boundary in WGS84 (None when not evaluated or
    #: unreadable).
    reference: BaseGeometry | None = None
    boundary: BaseGeometry | None = None
    #: Geometries and unions computed once per layer (:meth:`geometries`, :meth:`union`).
    _memo: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def used_footprints(self) -> list[dict[str, Any]]:
        """The footprints kept by the filters (status ``used``): the photos of (b) and (c)."""
        return [f for f in self.footprints if is_used(f)]

    @property
    def images_dir(self) -> Path | None:
        value = self.run.get("images_dir")
        return Path(value) if value else None

    def photo_path(self, image: str) -> Path | None:
        """The original photo, when the photo folder recorded in run.json still has it."""
        folder = self.images_dir
        if folder is None:
            return None
        path = folder / image
        return path if path.is_file() else None

    def footprint_by_image(self) -> dict[str, dict[str, Any]]:
        return {str(f["properties"].get("image")): f for f in self.footprints}

    def memoized(self, key: str, sources: tuple[Any, ...], make: Callable[[], Any]) -> Any:
        """``make()``, computed once per ``key`` while ``sources`` (the objects it is made
        from) are the same objects, and lists among them keep their length."""
        sizes = tuple(len(s) if isinstance(s, list) else None for s in sources)
        hit = self._memo.get(key)
        if (
            hit is not None
            and len(hit[0]) == len(sources)
            and all(a is b for a, b in zip(hit[0], sources, strict=True))
            and hit[1] == sizes
        ):
            return hit[2]
        value = make()
        self._memo[key] = (sources, sizes, value)
        return value

    def geometries(self, layer: str) -> list[BaseGeometry | None]:
        """:func:`feature_geometry` of each feature of ``layer`` (``images``, ``footprints``,
        ``used_footprints``, ``damage``, ``damage_footprints``, ``damage_points``), in order.

        Computed once: the map and the figures read the same layers several times, and
        building shapely geometries from large GeoJSON layers dominates their cost."""
        if layer == "used_footprints":
            geoms = self.geometries("footprints")
            return [g for f, g in zip(self.footprints, geoms, strict=True) if is_used(f)]
        features: list[dict[str, Any]] = getattr(self, layer)
        geometries: list[BaseGeometry | None] = self.memoized(
            "geometries:" + layer, (features,), lambda: feature_geometries(features)
        )
        return geometries

    def union(self, layer: str) -> BaseGeometry | None:
        """:func:`union_of_geometries` of ``layer``'s features (see :meth:`geometries`),
        computed once."""
        source: list[Any] = self.footprints if layer == "used_footprints" else getattr(self, layer)
        union: BaseGeometry | None = self.memoized(
            "union:" + layer, (source,), lambda: union_of_geometries(self.geometries(layer))
        )
        return union


def is_ignored(feat: dict[str, Any]) -> bool:
    """An images.geojson entry ingest listed as not a photo (status ``ignored``)."""
    props = feat.get("properties")
    return isinstance(props, dict) and props.get("status") == STATUS_IGNORED


def _features(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    try:
        return read_geojson(path)
    except DamagemapError as exc:
        log.warning("report: skipping %s (%s)", path.name, exc)
        return []


def _json(path: Path) -> Any:
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        log.warning("report: skipping %s (%s)", path.name, exc)
        return None


def load_outputs(work: WorkDir) -> RunOutputs:
    """Load every output that exists in ``work``; missing ones stay empty."""
    out = RunOutputs(work=work)
    entries = _features(work.images_geojson)
    out.images = [f for f in entries if not is_ignored(f)]
    out.ignored = [f for f in entries if is_ignored(f)]
    out.footprints = _features(work.footprints_geojson)
    out.damage = _features(work.damage_geojson)
    out.damage_footprints = _features(work.damage_footprints_geojson)
    out.damage_points = _features(work.damage_points_geojson)
    det = _json(work.detections_json)
    if isinstance(det, dict):
        out.model = det.get("model") or {}
        out.detections = {
            str(d.get("image")): d for d in det.get("images", []) if isinstance(d, dict)
        }
    out.report = _json(work.report_json) or {}
    out.georeference = _json(work.georeference_json) or {}
    out.run = _json(work.run_json) or {}
    # Only a finished evaluation counts: after a failed re-evaluation the marker is gone and
    # the evaluation.json left behind scores an older reference or older polygons.
    evaluation = _json(work.evaluation_json) if work.marker("evaluate") is not None else None
    out.evaluation = evaluation if isinstance(evaluation, dict) else None
    if out.evaluation is not None:
        # The reference is drawn only for an evaluated run: then it is known to be readable and
        # to be the extent the printed precisions refer to.
        frame = run_frame(out)
        ref = out.run.get("reference") or (out.evaluation.get("reference") or {}).get("path")
        if ref:
            out.reference = load_extent(Path(ref), "reference", frame)
        bnd = out.run.get("boundary") or (out.evaluation.get("boundary") or {}).get("path")
        if bnd:
            out.boundary = load_extent(Path(bnd), "boundary", frame)
    return out


def run_frame(out: RunOutputs) -> LocalFrame | None:
    """The run's local UTM frame: the footprints' ``crs``, else the zone of the photos."""
    # One frame object per run, so what is drawn in it can be memoized with it.
    frame: LocalFrame | None = out.memoized(
        "frame", (out.footprints, out.images), lambda: _run_frame(out)
    )
    return frame


def _run_frame(out: RunOutputs) -> LocalFrame | None:
    for f in out.footprints:
        crs = str(f["properties"].get("crs") or "")
        if crs.upper().startswith("EPSG:") and crs[5:].isdigit():
            return LocalFrame(int(crs[5:]))
    lons, lats = [], []
    for f in out.images + out.footprints:
        g = feature_geometry(f)
        if g is not None and not g.is_empty:
            c = g.centroid
            lons.append(c.x)
            lats.append(c.y)
    return LocalFrame.for_points(lons, lats) if lons else None


def load_extent(path: Path, what: str, frame: LocalFrame | None) -> BaseGeometry | None:
    """A reference or boundary file (any GDAL vector format, any CRS) as one WGS84 geometry.

    Uses the evaluate stage's loader when the run's frame is known (so the map shows exactly
    the polygons that were scored, repaired the same way), else reads the file with pyogrio.
    Failures are logged, never raised: the map is still useful without the layer.
    """
    if not path.exists():
        log.warning("report: %s %s not found; map drawn without it", what, path)
        return None
    try:
        geom = _load_with_evaluate(path, what, frame)
        if geom is None:
            geom = _load_with_pyogrio(path)
    except Exception as exc:  # A broken reference must not lose the whole report.
        log.warning("report: cannot read %s %s (%s); map drawn without it", what, path, exc)
        return None
    if geom is None or geom.is_empty:
        return None
    return simplify_for_display(geom)


def _load_with_evaluate(path: Path, what: str, frame: LocalFrame | None) -> BaseGeometry | None:
    if frame is None:
        return None
    extent = evaluate_load_extent(path, frame, what)  # geometry in the run's local frame
    return frame.geometry_to_wgs84(extent.geometry)


def _load_with_pyogrio(path: Path) -> BaseGeometry | None:
    import pyogrio.raw

    meta, _fids, wkb, _fields = pyogrio.raw.read(path, read_geometry=True)
    geoms = [g for g in shapely.from_wkb(wkb) if g is not None and not g.is_empty]
    if not geoms:
        return None
    geom = shapely.union_all(shapely.make_valid(geoms))
    crs = meta.get("crs")
    if crs and str(crs).upper() not in ("EPSG:4326", "OGC:CRS84"):
        geom = transform_geometry(geom, crs, WGS84)
    return geom


def simplify_for_display(geom: BaseGeometry) -> BaseGeometry:
    """Fewer vertices for drawing only (never used for metrics)."""
    tolerance = 1e-6  # degrees, ~0.1 m
    while shapely.get_num_coordinates(geom) > MAX_DISPLAY_VERTICES and tolerance < 0.01:
        geom = shapely.simplify(geom, tolerance, preserve_topology=True)
        tolerance *= 3
    return geom


def feature_geometries(features: list[dict[str, Any]]) -> list[BaseGeometry | None]:
    """``[feature_geometry(f) for f in features]``, the same geometries, built faster.

    Plain 2D polygons (closed rings of at least 4 finite points, the polygons damagemap
    writes) are built in one vectorized call; any other geometry goes through
    :func:`feature_geometry`, so odd input keeps its exact conversion (and its errors)."""
    result: list[BaseGeometry | None] = [None] * len(features)
    rings: list[np.ndarray] = []
    ring_ends: list[int] = [0]
    polygon_ends: list[int] = [0]
    fast: list[int] = []
    for i, f in enumerate(features):
        geom = f.get("geometry")
        polygon = _plain_polygon_rings(geom) if geom else None
        if polygon is None:
            result[i] = feature_geometry(f)
            continue
        fast.append(i)
        for ring in polygon:
            rings.append(ring)
            ring_ends.append(ring_ends[-1] + len(ring))
        polygon_ends.append(len(ring_ends) - 1)
    if fast:
        built = shapely.from_ragged_array(
            shapely.GeometryType.POLYGON,
            np.concatenate(rings),
            (np.asarray(ring_ends, dtype=np.int64), np.asarray(polygon_ends, dtype=np.int64)),
        )
        for i, g in zip(fast, built.tolist(), strict=True):
            result[i] = g
    return result


def _plain_polygon_rings(geom: Any) -> list[np.ndarray] | None:
    """The rings of a GeoJSON Polygon as (n, 2) float arrays when :func:`feature_geometry`
    would make exactly that polygon of them; else None (then it converts the geometry)."""
    if not isinstance(geom, dict) or geom.get("type") != "Polygon":
        return None
    coords = geom.get("coordinates")
    if not isinstance(coords, list) or not coords:
        return None
    rings = []
    for ring in coords:
        if not isinstance(ring, list) or len(ring) < 4:
            return None
        try:
            arr = np.asarray(ring, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            return None
        # Unclosed rings (closed by shapely), 3D or non-finite points: the slow path decides.
        if arr.ndim != 2 or arr.shape[1] != 2 or not np.isfinite(arr).all():
            return None
        if arr[0, 0] != arr[-1, 0] or arr[0, 1] != arr[-1, 1]:
            return None
        rings.append(arr)
    return rings


def union_of_geometries(geometries: list[BaseGeometry | None]) -> BaseGeometry | None:
    """The union of features' geometries (:func:`feature_geometry`; null, empty and
    non-finite ones left out)."""
    geoms = [
        g
        for g in geometries
        if g is not None and not g.is_empty and bool(np.isfinite(shapely.get_coordinates(g)).all())
    ]
    return shapely.union_all(geoms) if geoms else None


def thumbnail_data_uri(path: Path, max_width: int, quality: int = 70) -> str | None:
    """A small JPEG of ``path`` as a ``data:`` URI (None when the file cannot be read)."""
    from PIL import Image

    try:
        with Image.open(path) as src:
            img = src.convert("RGB")
        if img.width > max_width:
            img = img.resize((max_width, max(1, round(img.height * max_width / img.width))))
        buf = io.BytesIO()
        img.save(buf, "JPEG", quality=quality, optimize=True)
    except OSError as exc:
        log.warning("report: no thumbnail for %s (%s)", path.name, exc)
        return None
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")
